"""The main job's targets report: verdicts against fixed bounds and against floors."""

import math

import pytest

from inmp.targets import TARGETS, Target, check, merge_metrics, report


def test_fixed_and_relative_bounds():
    lo = Target("plan", "plan_L2@4.0s", higher=False, bound=3.0)
    assert check(lo, {"plan_L2@4.0s": 2.5}) == (2.5, 3.0, "met")
    assert check(lo, {"plan_L2@4.0s": 3.5})[2] == "MISSED"
    rel = Target("pred", "L2@4.0s", higher=False, relative_to="cv_L2@4.0s", factor=0.9)
    assert check(rel, {"L2@4.0s": 1.7, "cv_L2@4.0s": 2.0}) == (1.7, 1.8, "met")
    assert check(rel, {"L2@4.0s": 1.9, "cv_L2@4.0s": 2.0})[2] == "MISSED"
    hi = Target("sr", "SR", higher=True, relative_to="ego_mlp/SR")
    value, threshold, verdict = check(hi, {"SR": 0.7})
    assert verdict == "n/a" and math.isnan(threshold)  # the baseline was not run


def test_report_merges_validation_and_closed_loop():
    m = merge_metrics({"val/plan_L2@4.0s": 2.0, "val/ego_cv_L2@4.0s": 9.0}, {"SR": 0.65})
    assert m["plan_L2@4.0s"] == 2.0 and m["SR"] == 0.65
    lines = report(m)
    assert len(lines) == len(TARGETS)
    sr = next(line for line in lines if line.startswith("closed loop SR"))
    assert "met" in sr and "0.650" in sr
    plan = next(line for line in lines if line.startswith("plan L2"))
    assert "met" in plan and "ego_cv_L2@4.0s 9.000" in plan
    ap = next(line for line in lines if line.startswith("vehicle AP@1m"))
    assert "n/a" in ap


def test_the_markdown_report_of_a_run_dir(tmp_path, capsys):
    import json

    from inmp.targets import main, markdown, run_metrics

    val = {"val/plan_L2@4.0s": 2.0, "val/ego_cv_L2@4.0s": 9.0, "val/AP_vehicle@1.0": 0.1}
    (tmp_path / "metrics.json").write_text(json.dumps({"metrics": val}))
    (tmp_path / "eval.json").write_text(json.dumps({"metrics": {"SR": 0.65, "plan_L2@4.0s": 4}}))
    m = run_metrics(tmp_path)
    assert m["SR"] == 0.65 and m["plan_L2@4.0s"] == 4 and m["AP_vehicle@1.0"] == 0.1
    rows = markdown(m)
    assert rows[0].startswith("| target |") and len(rows) == 2 + len(TARGETS)
    plan = next(r for r in rows if r.startswith("| plan L2"))
    assert plan.startswith("| plan L2@4s (m) | 4.000 | <= 3.000 | MISSED | ego_cv_L2@4.0s 9.000")
    out = tmp_path / "t.md"
    main([str(tmp_path), "--markdown", "--out", str(out)])
    assert out.read_text().splitlines() == rows
    main([str(tmp_path)])
    assert capsys.readouterr().out.splitlines() == report(m)
    (tmp_path / "metrics.json").unlink()
    with pytest.raises(FileNotFoundError, match="finished training run"):
        run_metrics(tmp_path)


def _run(root, name, experiment, sr, seeds):
    import json

    d = root / name
    d.mkdir()
    (d / "metrics.json").write_text(json.dumps({"metrics": {}}))
    rec = {"status": "completed", "experiment": experiment, "seeds": seeds, "metrics": {"SR": sr}}
    (d / "eval.json").write_text(json.dumps(rec))
    return d


def test_the_ego_mlp_floor_comes_from_a_sibling_run_on_the_same_seeds(tmp_path, capsys):
    from inmp.targets import baseline_metrics, main

    run = _run(tmp_path, "2026-01-02_10-00-00_inmp_s", "inmp_s", 0.65, [1, 2])
    old = _run(tmp_path, "2026-01-01_10-00-00_ego_mlp", "ego_mlp", 0.10, [1, 2])
    _run(tmp_path, "2026-01-03_10-00-00_ego_mlp", "ego_mlp", 0.90, [3, 4])  # other seeds
    _run(tmp_path, "2026-01-04_10-00-00_inmp_s", "inmp_s", 0.99, [1, 2])  # not a baseline
    assert baseline_metrics(run) == {"ego_mlp/SR": 0.10, "ego_mlp/run": str(old)}
    newer = _run(tmp_path, "2026-01-01_12-00-00_ego_mlp", "ego_mlp", 0.70, [1, 2])
    assert baseline_metrics(run)["ego_mlp/run"] == str(newer)  # the newest one
    main([str(run)])
    sr = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("SR above"))
    assert "needs >=   0.700  MISSED" in sr and "ego_mlp/SR 0.700" in sr
    main([str(run), "--baseline", str(old)])
    sr = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("SR above"))
    assert "needs >=   0.100  met" in sr
    with pytest.raises(ValueError, match="other closed-loop seeds"):
        baseline_metrics(run, [tmp_path / "2026-01-03_10-00-00_ego_mlp"])
    with pytest.raises(ValueError, match="not a finished run"):
        baseline_metrics(run, [tmp_path / "2026-01-04_10-00-00_inmp_s"])
    (run / "eval.json").unlink()  # no closed loop of its own: nothing to compare with
    assert baseline_metrics(run) == {}
