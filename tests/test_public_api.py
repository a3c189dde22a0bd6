"""The public API: every package's __all__ resolves; waymax_lite stands alone."""

import importlib
import subprocess
import sys

import pytest

PACKAGES = ["waymax_lite", "waymax_lite.io", "waymax_lite.synthetic", "carplan_jax"]


@pytest.mark.parametrize("name", PACKAGES)
def test_all_names_resolve(name):
    module = importlib.import_module(name)
    assert module.__all__, f"{name} exports nothing"
    for attr in module.__all__:
        assert hasattr(module, attr), f"{name}.__all__ lists missing {attr!r}"


def test_waymax_lite_never_imports_carplan_jax():
    code = (
        "import sys, waymax_lite, waymax_lite.synthetic, waymax_lite.cli;"
        "bad = [m for m in sys.modules if m.startswith('carplan_jax')];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
