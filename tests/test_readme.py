"""The README's python code blocks run as written (in order, one namespace)."""

from __future__ import annotations

import pathlib
import re

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_python_blocks_are_found():
    text = "x\n```python\na = 1\n```\n```bash\nls\n```\n```python\nb = a\n```\n"
    assert python_blocks(text) == ["a = 1\n", "b = a\n"]


def test_readme_python_blocks_run(monkeypatch):
    blocks = python_blocks((ROOT / "README.md").read_text())
    assert blocks, "the README has no python example"
    monkeypatch.chdir(ROOT)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102
    # The embedding example drove the SDC 20 steps along its own plans.
    path = np.asarray(namespace["path"])
    final = namespace["final"]
    assert path.shape == (20, 2) and np.isfinite(path).all()
    assert int(final.timestep) == 30
    moved = np.linalg.norm(path[-1] - path[0])
    assert moved > 5.0, f"the SDC moved {moved:.1f} m in 2 s"
    sdc = int(final.object_metadata.sdc_index)
    got = np.stack([final.sim_trajectory.x[sdc, 30], final.sim_trajectory.y[sdc, 30]])
    np.testing.assert_allclose(got, path[-1], atol=1e-4)
