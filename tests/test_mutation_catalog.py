"""`bench/mutation_check.py`'s bugs still apply: each one's code is where it says.

The mutation check plants each bug and expects its tests to fail; a moved or
edited line would make it plant nothing, so every catalogued line must occur
exactly once in its file, and its tests must exist.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _catalog():
    spec = importlib.util.spec_from_file_location(
        "mutation_check", ROOT / "bench" / "mutation_check.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module.MUTATIONS


@pytest.mark.parametrize("mutation", _catalog(), ids=lambda m: m.name)
def test_each_mutation_finds_its_line_once(mutation):
    path = ROOT / mutation.file
    assert path.is_file(), mutation.file
    assert path.read_text().count(mutation.old) == 1, (mutation.name, mutation.file)
    assert mutation.old != mutation.new
    for test in mutation.tests:
        assert (ROOT / test).is_file(), test
