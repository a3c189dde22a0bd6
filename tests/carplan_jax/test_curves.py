"""Dev learning curves from training logs: values, resumed runs, the picture."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from carplan_jax.studies import curves


def _log(path, entries):
    path.write_text("".join(json.dumps(e) + "\n" for e in entries))
    return path


def _val(step, ar, o=1.0, c=2.0, ade=3.0):
    return {
        "step": step,
        "event": "val",
        "dev/AR[95:75]": ar,
        "dev/OR": o,
        "dev/CR": c,
        "dev/select": ar - 1e-5 * o,
        "val/ade": ade,
    }


def test_dev_curve_reads_validations_and_keeps_the_last_of_a_resumed_step(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    _log(
        run / "log.jsonl",
        [
            {"step": 0, "event": "start"},
            {"step": 50, "event": "train", "loss": 1.0},
            _val(100, 60.0),
            _val(200, 70.0),
            {"step": 100, "event": "start"},  # resumed from step 100
            _val(200, 75.0, ade=2.5),
        ],
    )
    curve = curves.dev_curve(run)
    assert [r["step"] for r in curve] == [100, 200]
    assert curve[1]["dev/AR[95:75]"] == 75.0 and curve[1]["val/ade"] == 2.5


def test_the_table_marks_the_step_selection_picks(tmp_path):
    a = _log(tmp_path / "a.jsonl", [_val(1, 80.0), _val(2, 90.0, o=0.5), _val(3, 85)])
    b = _log(tmp_path / "b.jsonl", [_val(1, 88.0), _val(2, 88.0, o=0.0)])
    text = curves.curves_markdown({"a": curves.dev_curve(a), "b": curves.dev_curve(b)})
    lines = text.splitlines()
    assert lines[0].startswith("| step | a: AR[95:75]")
    assert "**90.00 / 0.50 / 2.00 / 3.00** (selected)" in lines[3]
    # b: equal AR at steps 1 and 2, the lower OR wins.
    assert "**88.00 / 0.00" in lines[3] and "(selected)" not in lines[2]
    assert lines[4].endswith("|  |")  # b has no step 3


def test_main_writes_the_table_and_a_picture(tmp_path):
    log = _log(tmp_path / "train_log.jsonl", [_val(1000, 70.0), _val(2000, 86.0)])
    out = tmp_path / "out" / "curve"
    assert curves.main([f"v2={tmp_path}", f"again={log}", "--out", str(out)]) == 0
    assert "86.00" in out.with_suffix(".md").read_text()
    image = np.asarray(Image.open(out.with_suffix(".png")).convert("L"))
    assert image.shape[0] > 200 and image.std() > 5  # lines drawn, not blank
    with pytest.raises(SystemExit):
        curves.main([str(log), "--out", str(out)])  # not NAME=PATH


def _summary():
    delta = {"diff": 1.5, "lo": -0.5, "hi": 3.0}
    return {
        "modes": {
            "idm": {
                "Baseline": {"seeds": [0, 1]},
                "+DPE": {"delta": {k: delta for k in ("AR[95:75]", "OR", "CR")}},
                "CarPLAN": {"delta": {k: delta for k in ("AR[95:75]", "OR", "CR")}},
            }
        }
    }


def test_forest_plot_draws_every_variant_but_the_reference(tmp_path):
    from carplan_jax.studies import plots

    path = tmp_path / "forest.png"
    assert plots.forest_plot(_summary(), "idm", path) == ["+DPE", "CarPLAN"]
    image = np.asarray(Image.open(path).convert("L"))
    assert image.shape[1] > 600 and image.std() > 5


def test_study_curves_plot_one_line_per_seed_with_a_log(tmp_path):
    from carplan_jax.studies import plots

    for name, seed in (("baseline", 0), ("baseline", 1), ("carplan", 0)):
        run = tmp_path / name / f"seed{seed}"
        run.mkdir(parents=True)
        _log(run / "log.jsonl", [_val(1000, 60.0 + seed), _val(2000, 80.0)])
    cells = {
        "Baseline": {s: tmp_path / "baseline" / f"seed{s}" for s in (0, 1)},
        "CarPLAN": {s: tmp_path / "carplan" / f"seed{s}" for s in (0, 1, 2)},
    }
    drawn = plots.study_curves_plot(cells, tmp_path / "curves.png")
    assert drawn == {"Baseline": {0: 2, 1: 2}, "CarPLAN": {0: 2}}  # no log: left out
    assert (tmp_path / "curves.png").stat().st_size > 1000
