"""Paired comparison of two results files (`waymax_lite.compare` and its command)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from waymax_lite import cli, compare, results


def _record(name, agents, ids, **values):
    per = {
        results.SCENARIO_ID_KEY: list(ids),
        **{k: list(v) for k, v in values.items()},
    }
    return {
        "name": name,
        "label": results.run_label(name, agents),
        "agents": agents,
        "protocol": {},
        "summary": {k: 100 * float(np.mean(v)) for k, v in values.items()},
        "num_scenarios": len(ids),
        "seconds": 1.0,
        "scenario_steps_per_s": 1.0,
        "per_scenario": per,
        "extra": {},
    }


def _payload(*records):
    return results.results_payload(list(records), command="test", data="synthetic-val")


def _interval(delta):
    return [delta[k] for k in ("diff", "lo", "hi")]


def _values(rng, n):
    ar = rng.uniform(0.0, 1.0, n)
    off = (rng.uniform(size=n) < 0.1).astype(float)
    return {"AR[95:75]": ar, "OR": off, "CR": np.zeros(n), "PR": ar, "CLS": ar}


def test_paired_bootstrap_known_answers():
    rng = np.random.default_rng(0)
    ref = rng.normal(50.0, 10.0, 300)
    # The same shift on every scene: the interval collapses onto it.
    shift = compare.paired_bootstrap(ref + 2.0, ref)
    assert shift == pytest.approx({"diff": 2.0, "lo": 2.0, "hi": 2.0})
    # Pairing removes the scene spread both arms share: an unpaired copy of
    # the same +0.5 (scenes shuffled) gives a far wider interval.
    noisy = compare.paired_bootstrap(ref + rng.normal(0.5, 1.0, 300), ref)
    unpaired = compare.paired_bootstrap(rng.permutation(ref) + 0.5, ref)
    assert noisy["lo"] > 0.0 and noisy["lo"] < 0.5 < noisy["hi"]
    assert (noisy["hi"] - noisy["lo"]) < 0.3 * (unpaired["hi"] - unpaired["lo"])
    # Deterministic: the same seed gives the same interval.
    assert compare.paired_bootstrap(ref + 1.0, ref, seed=3) == compare.paired_bootstrap(
        ref + 1.0, ref, seed=3
    )


def test_runs_pair_by_mode_and_name_and_scenes_align_by_id():
    rng = np.random.default_rng(1)
    ids = [f"s{i}" for i in range(50)]
    base = {m: _values(rng, 50) for m in ("idm", "log")}
    better = {
        m: {**v, "AR[95:75]": np.minimum(v["AR[95:75]"] + 0.1, 2.0)}
        for m, v in base.items()
    }
    ref = _payload(
        _record("CarPLAN", "idm", ids, **base["idm"]),
        _record("CarPLAN", "log", ids, **base["log"]),
        _record("stationary", "idm", ids, **base["idm"]),
    )
    # The new file lists its scenes in another order.
    perm = rng.permutation(50)
    shuffled = {
        m: {k: np.asarray(v)[perm] for k, v in d.items()} for m, d in better.items()
    }
    new_ids = [ids[i] for i in perm]
    new = _payload(
        _record("baseline", "log", new_ids, **shuffled["log"]),
        _record("baseline", "idm", new_ids, **shuffled["idm"]),
    )
    # Different names pair only when asked to.
    with pytest.raises(ValueError, match="no runs to pair"):
        compare.compare_results(new, ref)
    rows = compare.compare_results(new, ref, run="baseline", ref_run="CarPLAN")
    assert [(r["agents"], r["reference"]) for r in rows] == [
        ("log", "CarPLAN (non-reactive)"),
        ("idm", "CarPLAN (reactive)"),
    ]
    for r in rows:
        d = r["deltas"]
        assert r["scenes"] == 50
        # +0.1 on every scene (x100 = +10), aligned by id despite the shuffle.
        assert _interval(d["AR[95:75]"]) == pytest.approx([10.0, 10.0, 10.0])
        assert _interval(d["OR"]) == pytest.approx([0.0, 0.0, 0.0])
    md = compare.compare_markdown(rows)
    assert (
        "| baseline (reactive) | CarPLAN (reactive) | 50 | +10.00 [+10.00, +10.00] |"
        in md
    )
    # Equal names pair by default (a policy evaluated twice).
    same = compare.compare_results(ref, ref, run="stationary")
    assert [r["new"] for r in same] == ["stationary (reactive)"]
    assert same[0]["deltas"]["CLS"]["diff"] == 0.0


def test_other_scenes_or_missing_values():
    rng = np.random.default_rng(2)
    v = _values(rng, 10)
    ref = _payload(_record("a", "idm", [f"s{i}" for i in range(10)], **v))
    other = _payload(_record("a", "idm", [f"t{i}" for i in range(10)], **v))
    with pytest.raises(ValueError, match="other scenes.*10 only in the first"):
        compare.compare_results(other, ref)
    # A value one file lacks (an old file without the CLS) is skipped.
    no_cls = _payload(
        _record(
            "a",
            "idm",
            [f"s{i}" for i in range(10)],
            **{k: x for k, x in v.items() if k != "CLS"},
        )
    )
    (row,) = compare.compare_results(no_cls, ref)
    assert "CLS" not in row["deltas"] and "AR[95:75]" in row["deltas"]
    assert "| - |" in compare.compare_markdown([row])


def test_compare_command(tmp_path, capsys):
    rng = np.random.default_rng(3)
    ids = [f"s{i}" for i in range(40)]
    v = {**_values(rng, 40), "OR": np.zeros(40)}
    worse = {**v, "OR": np.ones(40)}  # every scene off the road: +100 exactly
    for name, vals in (("ref", v), ("new", worse)):
        (tmp_path / f"{name}.json").write_text(
            json.dumps(_payload(_record("CarPLAN", "idm", ids, **vals)), default=list)
        )
    out = tmp_path / "cmp" / "rows.json"
    rc = cli.main(
        [
            "compare",
            str(tmp_path / "new.json"),
            str(tmp_path / "ref.json"),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "+100.00 [+100.00, +100.00]" in text
    d_or = 100.0
    rows = json.loads(out.read_text())
    assert rows[0]["deltas"]["OR"]["diff"] == pytest.approx(d_or)
    rc = cli.main(
        [
            "compare",
            str(tmp_path / "new.json"),
            str(tmp_path / "ref.json"),
            "--run",
            "nope",
        ]
    )
    assert rc == 1 and "no runs to pair" in capsys.readouterr().err
