"""inmp.report.results: run dirs -> runs / failures DataFrames -> the paper's Tables 1-4.

On the fake results tree of ``tests.helpers.results_dir.make_results_dir`` (also used by
test_notebooks.py): records as ``inmp.jobs.record.write_record`` and ``inmp.evaluate`` write them.
"""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from inmp.report.results import ResultsWarning, collect, find_run_dirs, variant_of
from inmp.report.stats import mean_ci, t_quantile_975
from inmp.report.tables import (
    CHECK,
    DASH,
    table1_detection,
    table2_prediction,
    table2b_prediction_floors,
    table3_closed_loop,
    table4_ablation,
    table_planning,
    to_markdown,
)
from tests.helpers.results_dir import (
    EPISODES,
    SR,
    SR_ABL,
    data_config,
    eval_record,
    make_results_dir,
    run_record,
    train_metrics,
    write_json,
)

T2 = 4.302653  # t_{0.975, 2}


@pytest.fixture
def results(tmp_path):
    make_results_dir(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = collect(tmp_path)
    return res, caught, tmp_path


def _hw(values) -> float:
    v = np.asarray(values, float)
    return T2 * v.std(ddof=1) / math.sqrt(len(v))


def test_t_quantile_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 5, 29, 30, 31, 45, 100, 1000):
        assert t_quantile_975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=2e-5)


def test_mean_ci_by_hand():
    mean, half, n = mean_ci([0.8, 0.9, 1.0])
    assert (mean, n) == (pytest.approx(0.9), 3)
    assert half == pytest.approx(T2 * 0.1 / math.sqrt(3))
    mean, half, n = mean_ci([0.7, float("nan")])
    assert (mean, n) == (0.7, 1) and math.isnan(half)
    assert all(math.isnan(x) for x in mean_ci([])[:2])


def test_collect_rows_failures_and_warnings(results):
    res, caught, root = results
    runs, fails = res.runs, res.failures
    assert len(runs) == 12 + 10 + 3 + 1
    assert len(fails) == 3
    by_file = {Path(r).name: (f, e) for r, f, e in zip(fails.run_dir, fails.file, fails.error)}
    assert "non-finite loss" in by_file["10"][1]
    assert "truncated" in by_file["11"][1]
    assert "missing" in by_file["12"][1]
    assert {
        str(w.message).split(":")[0] for w in caught if issubclass(w.category, ResultsWarning)
    } == set(fails.run_dir)
    assert set(runs.loc[runs.run_dir.isin(fails.run_dir), "status"]) == {"failed"}
    ok = runs[runs.status == "completed"]
    assert len(ok) == 23
    job0 = ok[ok.run_dir.str.endswith("2024-01-01_00-00-00/0")].iloc[0]
    # eval wins over train-time validation, train-only metrics stay, the val/ prefix is gone
    assert job0["mAP@1.0"] == pytest.approx(0.5) and job0["L2"] == pytest.approx(2.0)
    assert job0["source"] == "eval+train" and job0["experiment"] == "ninmp_s" and job0["seed"] == 0
    cil = ok[ok.experiment == "cil"].iloc[0]
    assert cil["source"] == "eval" and cil["SR"] == pytest.approx(0.55)
    assert sorted(ok.variant.dropna().unique()) == list("abcde")


def test_variant_of_overrides():
    assert variant_of(["seed=1", "+ablation=d"]) == "d"
    assert variant_of(["ablation=b"]) == "b"
    assert variant_of(["experiment=inmp_s"]) is None and variant_of(None) is None


def _wilson_pct(srs) -> tuple[float, float, float]:
    """(pooled SR, Wilson lo, hi) in % of runs with EPISODES episodes each, by hand:
    centre (p + z^2/2N) / (1 + z^2/N), half z sqrt(p(1-p)/N + z^2/4N^2) / (1 + z^2/N)."""
    k, n, z = sum(round(sr * EPISODES) for sr in srs), EPISODES * len(srs), 1.96
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100 * p, 100 * max(0.0, centre - half), 100 * min(1.0, centre + half)


def test_table3_rates_pool_episodes_with_wilson_and_bootstrap(results):
    runs = results[0].runs
    t3 = table3_closed_loop(runs)
    assert list(t3.index) == ["CIL", "VTP", "NINMP-S", "INMP-S-ND", "INMP-S", "INMP-T"]
    # INMP-S pools its 3 sweep runs and the 2 (e) ablation runs (same config): 5 x 20 episodes
    s = list(SR["inmp_s"]) + list(SR_ABL["e"])
    assert t3.loc["INMP-S", "n"] == 5 and t3.loc["INMP-S", "n (seeds x episodes)"] == "5 x 20"
    sr, lo, hi = _wilson_pct(s)
    assert [
        t3.loc["INMP-S", c] for c in ("SR (%)", "SR (%) 95% lo", "SR (%) 95% hi")
    ] == pytest.approx([sr, lo, hi])
    assert "SR (%) ±95%" not in t3  # no t-interval over seed means of a rate
    assert [
        t3.loc["INMP-T", c] for c in ("SR (%)", "SR (%) 95% lo", "SR (%) 95% hi")
    ] == pytest.approx(_wilson_pct(SR["inmp_t"]))
    assert 0.0 <= t3.loc["INMP-T", "SR (%) 95% lo"] < t3.loc["INMP-T", "SR (%) 95% hi"] <= 100.0
    assert t3.loc["NINMP-S", "SR (%)"] == pytest.approx(70.0)
    assert t3.loc["NINMP-S", "Time (s)"] == pytest.approx(0.06)
    # one seed still has an interval: over its 20 episodes
    assert t3.loc["CIL", "n"] == 1 and t3.loc["CIL", "n (seeds x episodes)"] == "1 x 20"
    assert t3.loc["CIL", "SR (%) 95% lo"] == pytest.approx(_wilson_pct([0.55])[1])
    assert t3.loc["VTP", "n"] == 0 and math.isnan(t3.loc["VTP", "SR (%)"])
    assert t3.loc["VTP", "SR (%) [paper, CARLA]"] == 76.11
    assert t3.loc["INMP-T", "Time (s) [paper, CARLA]"] == 0.21
    # RL (%): route time / driving time pooled over episodes (0.9 each), bootstrap over episodes
    rl, rl_lo, rl_hi = (t3.loc["INMP-T", c] for c in ("RL (%)", "RL (%) 95% lo", "RL (%) 95% hi"))
    assert rl == pytest.approx(90.0) and 85.0 < rl_lo < rl < rl_hi < 95.0
    # INMP-S: the (e) runs' eval.json lack per-episode records -> the mean, and no interval
    assert t3.loc["INMP-S", "RL (%)"] == pytest.approx(
        100 * np.mean([0.9] * 3 + [0.8] * len(SR_ABL["e"]))
    )
    assert math.isnan(t3.loc["INMP-S", "RL (%) 95% lo"])


def test_table3_only_sweep_runs_exact_numbers(results):
    """Seeds with SR 0.8, 0.9, 1.0 over 20 episodes each: 54 of 60 -> 90 %, Wilson [79.9, 95.3]
    (the t-interval over the 3 seed means it replaces was 90 +- 24.8)."""
    runs = results[0].runs
    t3 = table3_closed_loop(runs[runs.variant.isna()])
    assert t3.loc["INMP-S", "SR (%)"] == pytest.approx(90.0)
    assert t3.loc["INMP-S", "SR (%) 95% lo"] == pytest.approx(79.85, abs=0.01)
    assert t3.loc["INMP-S", "SR (%) 95% hi"] == pytest.approx(95.34, abs=0.01)


def test_table4_variants(results):
    t4 = table4_ablation(results[0].runs)
    assert list(t4.index) == [f"({v}) INMP-S" for v in "abcde"]
    assert list(t4.loc["(b) INMP-S", ["L_DO", "L_DP", "L_DF"]]) == [CHECK, CHECK, DASH]
    assert list(t4.loc["(a) INMP-S", ["L_DO", "L_DP", "L_DF"]]) == [DASH] * 3
    # (b): its 2 runs only (the failed and truncated (b)/(c) jobs are left out): 33 of 40
    assert (
        t4.loc["(b) INMP-S", "n"] == 2 and t4.loc["(b) INMP-S", "n (seeds x episodes)"] == "2 x 20"
    )
    assert t4.loc["(b) INMP-S", "SR (%)"] == pytest.approx(82.5)
    assert t4.loc["(b) INMP-S", "SR (%) 95% hi"] == pytest.approx(_wilson_pct([0.8, 0.85])[2])
    # (a) pools the INMP-S-ND sweep runs (same config)
    a = list(SR_ABL["a"]) + list(SR["inmp_s_nd"])
    assert t4.loc["(a) INMP-S", "SR (%)"] == pytest.approx(_wilson_pct(a)[0])
    assert t4.loc["(e) INMP-S", "SR (%) [paper, CARLA]"] == 91.28


def test_tables_1_2_rows_and_values(results):
    runs = results[0].runs
    t1 = table1_detection(runs)
    assert list(t1.index) == ["MonoDIS", "CenterNet", "FCOS3D", "INMP-S-ND", "INMP-S", "INMP-T"]
    assert t1.loc["INMP-T", "mAP (%)"] == pytest.approx(60.0)  # eval's 0.5, 0.6, 0.7
    assert t1.loc["INMP-T", "mAP (%) ±95%"] == pytest.approx(100 * _hw([0.5, 0.6, 0.7]))
    assert t1.loc["INMP-T", "AP_vehicle (%)"] == pytest.approx(41.0)  # train's 0.40, 0.41, 0.42
    assert t1.loc["FCOS3D", "mAP (%) [paper, nuScenes]"] == 45.28 and t1.loc["FCOS3D", "n"] == 0
    # looser thresholds are ours only: no paper column, and they do not shift the paper's values
    assert "AP_vehicle@4m (%)" in t1 and not [
        c for c in t1 if c.startswith("AP_vehicle@4m") and "paper" in c
    ]
    assert t1.loc["FCOS3D", "AP_pedestrian (%) [paper, nuScenes]"] == 39.21
    t2 = table2_prediction(runs)
    assert list(t2.index) == [
        "NMP",
        "ESP",
        "DSDNet",
        "INMP-S-ND",
        "INMP-S",
        "INMP-T",
        "Constant velocity (floor)",
        "Constant velocity from GT (floor)",
    ]
    assert t2.loc["INMP-S", "L2 (m)"] == pytest.approx(2.01)
    assert t2.loc["Constant velocity (floor)", "L2 (m)"] == pytest.approx(
        3.01
    )  # 9 runs, 3.00..3.02
    assert t2.loc["Constant velocity (floor)", "n"] == 9
    assert math.isnan(t2.loc["Constant velocity (floor)", "minMSD (m)"])
    assert t2.loc["Constant velocity from GT (floor)", "L2 (m)"] == pytest.approx(3.51)
    assert t2.loc["Constant velocity from GT (floor)", "n"] == 9
    assert "detections" in t2.loc["Constant velocity (floor)", "Type"]
    assert "GT state" in t2.loc["Constant velocity from GT (floor)", "Type"]
    assert (
        t2.loc["DSDNet", "Type"] == "LiDAR-based"
        and t2.loc["DSDNet", "L2 (m) [paper, nuScenes]"] == 2.04
    )


def test_table2b_floors_per_model_and_set(results):
    t = table2b_prediction_floors(results[0].runs)
    assert list(t.index) == [
        f"{m} ({s})"
        for m in ("INMP-S-ND", "INMP-S", "INMP-T")
        for s in ("matched detections", "GT actors")
    ]
    det, gt = t.loc["INMP-S (matched detections)"], t.loc["INMP-S (GT actors)"]
    assert det["n"] == 3 and det["Actors"] == "matched detections" and gt["Actors"] == "GT actors"
    # seeds 0-2 add 0, 0.01, 0.02: every mean is the seed-0 value + 0.01, agents excepted
    assert [
        det[c]
        for c in (
            "Model L2 (m)",
            "CV from detections (m)",
            "CV from GT (m)",
            "Best candidate (m)",
            "Random candidate (m)",
        )
    ] == pytest.approx([2.01, 3.01, 3.51, 1.01, 6.01])
    assert [
        gt[c]
        for c in ("Model L2 (m)", "CV from GT (m)", "Best candidate (m)", "Random candidate (m)")
    ] == pytest.approx([1.81, 3.21, 0.91, 5.51])
    assert math.isnan(gt["CV from detections (m)"])  # no detections with GT actors
    assert (
        det["Agents"] == 10
        and gt["Agents"] == 12
        and det["Best candidate (m) ±95%"] == pytest.approx(_hw([1.0, 1.01, 1.02]))
    )
    assert not [c for c in t if "paper" in c]


def test_planning_table_plan_beside_its_floors(results):
    t = table_planning(results[0].runs)
    assert list(t.index) == [
        "NINMP-S",
        "INMP-S-ND",
        "INMP-S",
        "INMP-T",
        "CIL",
    ]  # CIL: eval-only run
    row = t.loc["INMP-T"]
    assert [
        row[c]
        for c in (
            "Plan L2 (m)",
            "Plan L2, GT actors (m)",
            "Ego CV (m)",
            "Best ego candidate (m)",
            "Random ego candidate (m)",
        )
    ] == pytest.approx([1.61, 1.41, 2.21, 0.71, 7.01])
    assert row["n"] == 3 and t.loc["CIL", "n"] == 0 and math.isnan(t.loc["CIL", "Plan L2 (m)"])
    assert not [c for c in t if "paper" in c]


def test_empty_dir_gives_paper_rows(tmp_path):
    res = collect(tmp_path)
    assert res.runs.empty and res.failures.empty
    t3 = table3_closed_loop(res.runs)
    assert list(t3.index) == ["CIL", "VTP", "NINMP-S", "INMP-S-ND", "INMP-S", "INMP-T"]
    assert t3["n"].eq(0).all() and t3["SR (%)"].isna().all()
    assert len(table4_ablation(res.runs)) == 5 and len(table1_detection(res.runs)) == 6
    assert (
        len(table2b_prediction_floors(res.runs)) == 6 and table_planning(res.runs)["n"].eq(0).all()
    )
    with pytest.raises(FileNotFoundError, match="does not exist"):
        find_run_dirs(tmp_path / "nope")


def test_markdown_and_cli(results):
    _, _, root = results
    md = to_markdown(table4_ablation(collect(root, warn=False).runs))
    assert md.splitlines()[0].startswith(
        "| Approach | L_DO | L_DP | L_DF | n | n (seeds x episodes) | SR (%) "
        "| SR (%) 95% lo | SR (%) 95% hi |"
    )
    assert "| (b) INMP-S | ✓ | ✓ | – | 2 | 2 x 20 | 82.50 |" in md
    save = root.parent / "saved"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "inmp.report.results",
            str(root),
            "--table",
            "3",
            "--markdown",
            "--save",
            str(save),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    assert "Table 3: closed-loop driving" in out and "Table 1" not in out
    assert "| INMP-S | 5 | 5 x 20 | 93.00 |" in out
    assert "26 run dirs, 3 failures" in out
    assert sorted(p.name for p in save.iterdir()) == [
        "failures.csv",
        "runs.csv",
        "table3.csv",
        "table3.md",
    ]
    t3 = pd.read_csv(save / "table3.csv", index_col="Approach")
    assert t3.loc["INMP-S", "n"] == 5 and t3.loc["INMP-S", "SR (%)"] == pytest.approx(93.0)
    assert "| INMP-S | 5 | 5 x 20 | 93.00 |" in (save / "table3.md").read_text()
    assert (
        len(pd.read_csv(save / "runs.csv")) == 26 and len(pd.read_csv(save / "failures.csv")) == 3
    )


def test_failed_eval_keeps_training_metrics_and_ego_mlp_row_appears(tmp_path):
    data = data_config(tmp_path / "cache")
    run = tmp_path / "runs" / "inmp_t"
    write_json(
        run,
        "metrics.json",
        run_record(
            "inmp_t",
            0,
            ["(teacher for)", "+ablation=b"],
            "teachers",
            0,
            data,
            metrics=train_metrics(0.0),
        ),
    )
    write_json(
        run,
        "eval.json",
        eval_record("inmp_t", {}, status="failed", error="RuntimeError: simulator crashed"),
    )
    write_json(
        tmp_path / "runs" / "ego",
        "eval.json",
        eval_record("ego_mlp", {"SR": 0.4, "RL": 0.5, "time_median": 0.002}),
    )
    with pytest.warns(ResultsWarning, match="simulator crashed"):
        res = collect(tmp_path)
    row = res.runs[res.runs.experiment == "inmp_t"].iloc[0]
    assert (
        row["status"] == "completed"
        and row["source"] == "train"
        and row["mAP@1.0"] == pytest.approx(0.3)
    )
    assert row["variant"] is None  # an auto-trained teacher carries its student's overrides
    assert table1_detection(res.runs).loc["INMP-T", "n"] == 1
    assert list(res.failures.file) == ["eval.json"]
    t3 = table3_closed_loop(res.runs)
    assert t3.index[-1] == "Ego-MLP" and t3.loc["Ego-MLP", "SR (%)"] == pytest.approx(40.0)
    assert math.isnan(t3.loc["Ego-MLP", "SR (%) [paper, CARLA]"])
    assert t3.loc["INMP-T", "n"] == 0  # no closed-loop numbers from the failed evaluation


def test_the_same_config_and_seed_counts_once(results):
    """A teacher that a student sweep trained (teacher.ckpt=auto) is the inmp_t job of the same
    sweep with another run dir; an ablation (a) job is an INMP-S-ND job. Each pair is averaged once
    (the evaluated run kept), and a bookkeeping-only difference does not make a new config."""
    _, _, root = results
    data = data_config(root / "cache")
    teacher = run_record(
        "inmp_t",
        0,
        ["(teacher for)", "experiment=inmp_s"],
        "teachers",
        0,
        data,
        metrics=train_metrics(0.5),
    )
    teacher["config"]["paths"] = {"output_dir": "/elsewhere"}
    write_json(root / "teachers" / "abc123", "metrics.json", teacher)
    abl = root / "ablation_distill" / "multiruns" / "2024-01-03_00-00-00" / "0"
    write_json(
        abl,
        "metrics.json",
        run_record("inmp_s_nd", 1, ["+ablation=a", "seed=1"], abl.parent.name, 0, data),
    )
    res = collect(root, warn=False)
    runs = res.runs.set_index("run_dir")
    main = root / "closed_loop_main" / "multiruns" / "2024-01-01_00-00-00"
    assert runs.loc[str(root / "teachers" / "abc123"), "duplicate_of"] == str(
        main / "9"
    )  # inmp_t seed 0
    assert runs.loc[str(abl), "duplicate_of"] == str(main / "4")  # inmp_s_nd seed 1, evaluated
    assert runs["duplicate_of"].notna().sum() == 2
    t1 = table1_detection(res.runs)
    assert t1.loc["INMP-T", "n"] == 3 and t1.loc["INMP-T", "AP_vehicle (%)"] == pytest.approx(41.0)
    assert (
        table4_ablation(res.runs).loc["(a) INMP-S", "n"] == 3 + 2
    )  # 3 sweep seeds + (a) at seeds 3, 4
    # another seed is another run
    other = run_record(
        "inmp_t", 7, ["(teacher for)"], "teachers", 0, data, metrics=train_metrics(0.5)
    )
    write_json(root / "teachers" / "def456", "metrics.json", other)
    assert table1_detection(collect(root, warn=False).runs).loc["INMP-T", "n"] == 4
    # the teacher of NINMP-S students plans with f_NI: not the paper's INMP-T
    ni = run_record(
        "inmp_t",
        8,
        ["(teacher for)", "experiment=ninmp_s"],
        "teachers",
        0,
        data,
        metrics=train_metrics(0.5),
    )
    ni["config"]["planner"]["mode"] = "non_interactive"
    write_json(root / "teachers" / "ghi789", "metrics.json", ni)
    res = collect(root, warn=False)
    assert (
        res.runs.set_index("run_dir").loc[str(root / "teachers" / "ghi789"), "experiment"]
        == "ninmp_t"
    )
    assert table1_detection(res.runs).loc["INMP-T", "n"] == 4


def test_fingerprints_of_real_configs(tmp_path):
    """On composed configs (no training): the teacher ``teacher.ckpt=auto`` trains for INMP-S is
    the ``inmp_t`` job with the same seed; NINMP-S's teacher (f_NI) is not; ablation (a) / (e) are
    INMP-S-ND / INMP-S; a resumed foreign checkpoint or an explicit teacher is another run."""
    from omegaconf import OmegaConf, open_dict

    from inmp.jobs.teacher import teacher_config
    from inmp.report.results import run_fingerprint
    from tests.helpers.compose import compose

    def record_config(*overrides: str, teacher_for: bool = False) -> dict:
        cfg = compose([*overrides, "trainer.max_steps=300"], tmp_path)
        with open_dict(cfg):
            cfg.run_info = {"overrides": list(overrides), "sweep": "s", "job_num": 3}
        return OmegaConf.to_container(teacher_config(cfg) if teacher_for else cfg, resolve=True)

    fp = lambda *o, **kw: run_fingerprint(record_config(*o, **kw))  # noqa: E731
    job = fp("experiment=inmp_t", "seed=0")
    assert (
        fp("experiment=inmp_s", "seed=4", teacher_for=True) == job
    )  # the student's seed is not the teacher's
    assert fp("experiment=ninmp_s", teacher_for=True) != job
    assert fp("experiment=inmp_s", "teacher.seed=1", teacher_for=True) == fp(
        "experiment=inmp_t", "seed=1"
    )
    assert fp("experiment=inmp_t", "seed=1") != job
    assert fp("experiment=inmp_s", "+ablation=a") == fp("experiment=inmp_s_nd")
    assert fp("experiment=inmp_s", "+ablation=e") == fp("experiment=inmp_s")
    assert fp("experiment=inmp_s", "+ablation=b") != fp("experiment=inmp_s")
    assert fp("experiment=inmp_t", "ckpt_path=last") == job
    assert fp("experiment=inmp_t", "ckpt_path=/other/run/last.ckpt") != job
    assert fp("experiment=inmp_s", "teacher.ckpt=/mine/teacher.ckpt") != fp("experiment=inmp_s")
    assert fp("experiment=inmp_t", "logger=csv", "data.num_workers=0", "tags=[x]") == job
