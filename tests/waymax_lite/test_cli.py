import json

from waymax_lite import cli


def test_eval_on_real_womd_file(womd_example_path, tmp_path, capsys):
    out = tmp_path / "res.json"
    rc = cli.main(
        [
            "eval",
            "--data",
            str(womd_example_path),
            "--policies",
            "log,stationary",
            "--agents",
            "log",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "| log (non-reactive) | 100.00 | 100.00 | 0.00 | 0.00 | 100.00 |" in text
    payload = json.loads(out.read_text())
    runs = {r["policy"]: r for r in payload["runs"]}
    assert runs["log"]["scenario_ids"] == ["a3bb37c25ce56418"]
    assert runs["stationary"]["summary"]["PR"] < 20.0
    assert (tmp_path / "res.md").read_text().startswith("| Model")
    # Every results file says which protocol produced it.
    assert payload["compat"] == "latentdriver"
    assert runs["log"]["protocol"]["compat"] == "latentdriver"
    assert runs["log"]["protocol"]["idm_invalidate_on_end"] is True
    assert "Protocol: compat=latentdriver" in (tmp_path / "res.md").read_text()


def test_eval_rejects_unknown_policy(capsys):
    assert cli.main(["eval", "--policies", "teleport", "--quiet"]) == 2
    assert "unknown policy" in capsys.readouterr().out


def test_eval_reports_unreadable_data(tmp_path, capsys):
    rc = cli.main(
        [
            "eval",
            "--data",
            str(tmp_path / "nope-*.tfrecord"),
            "--quiet",
            "--policies",
            "log",
        ]
    )
    assert rc == 1
    assert "error" in capsys.readouterr().err


def test_render_png_of_synthetic_scene(tmp_path):
    out = tmp_path / "scene.png"
    assert (
        cli.main(
            ["render", "--data", "synthetic-val", "--index", "1", "--out", str(out)]
        )
        == 0
    )
    assert out.stat().st_size > 1000
