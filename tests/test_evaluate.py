"""``python -m inmp.evaluate``: a tiny trained INMP-S end to end, the references, bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

from inmp.evaluate import EvaluationError, evaluate
from inmp.jobs.checkpoint import CheckpointError, resolve_targets
from inmp.jobs.config import conf_dir

OPEN_LOOP_KEYS = (
    "AP_vehicle@1.0",
    "mAP@1.0",
    "L2",
    "cv_L2",
    "minMSD",
    "plan_L2@4.0s",
    "plan_collision_rate",
)
CLOSED_LOOP_KEYS = (
    "SR",
    "RL",
    "collision_rate",
    "time_median",
    "time_p90",
    "net_time_median",
    "flow_time_median",
    "episodes",
)


def run(env: dict, module: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=str(Path(env["INMP_OUTPUT_ROOT"]).parent),
    )


@pytest.fixture(scope="module")
def trained(env) -> Path:
    """A tiny INMP-S-ND after 3 steps: bad at driving, but every code path runs."""
    run_dir = Path(env["INMP_OUTPUT_ROOT"]) / "tiny_run"
    proc = run(
        env,
        "inmp.train",
        "experiment=inmp_s_nd",
        "data=synthetic_tiny",
        "model=tiny",
        "logger=csv",
        "trainer.max_steps=3",
        "trainer.val_check_interval=3",
        "data.batch_size=2",
        "data.num_workers=0",
        "trainer.limit_val_batches=2",
        f"hydra.run.dir={run_dir}",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


def compose_eval(*overrides: str):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose("evaluate", overrides=list(overrides))


@pytest.mark.slow
def test_evaluate_all_on_a_run_dir_writes_eval_json(env, trained):
    proc = run(
        env,
        "inmp.evaluate",
        f"ckpt={trained}",
        "eval=all",
        "closed_loop.episodes=2",
        "closed_loop.duration_s=6",
        "closed_loop.workers=1",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rec = json.loads((trained / "eval.json").read_text())
    assert rec["status"] == "completed" and rec["error"] is None
    assert rec["kind"] == "student" and rec["experiment"] == "inmp_s_nd"
    assert Path(rec["ckpt"]).parent == trained / "checkpoints" and rec["ckpt"].endswith(".ckpt")
    m = rec["metrics"]
    assert set(OPEN_LOOP_KEYS + CLOSED_LOOP_KEYS) <= set(m) and not any(
        k.startswith("val/") for k in m
    )
    assert m["episodes"] == 2 and rec["seeds"] == [30000, 30001]
    assert 0.0 <= m["SR"] <= 1.0 and 0.0 <= m["RL"] <= 1.0 and m["plan_L2@4.0s"] > 0
    assert m["flow_time_median"] is None and m["net_time_median"] > 0  # a student has no flow
    assert m["time_median"] >= m["net_time_median"]
    for ep in rec["episodes"]:
        assert ep["steps"] <= 60 and ep["scenario"] == "merge"
        # 2 Hz replanning at 10 Hz simulation: steps 0, 5, 10, ...
        assert len(ep["plan_times"]) == len(ep["net_times"]) == math.ceil(ep["steps"] / 5)
        assert ep["success"] == (not (ep["collision"] or ep["offroad"] or ep["timeout"]))
    assert "SR" in proc.stdout and "inmp_s_nd" in proc.stdout  # the printed table


@pytest.mark.slow
def test_references_as_a_multirun_get_their_own_eval_json(env):
    proc = run(
        env,
        "inmp.evaluate",
        "-m",
        "ckpt=expert,lane_keep",
        "eval=closed_loop",
        "closed_loop.episodes=1",
        "closed_loop.workers=1",
        "closed_loop.seed_start=30003",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    sweeps = list((Path(env["INMP_OUTPUT_ROOT"]) / "evaluate" / "multiruns").iterdir())
    assert len(sweeps) == 1
    recs = {
        r["kind"]: r for r in (json.loads((sweeps[0] / j / "eval.json").read_text()) for j in "01")
    }
    assert recs["expert"]["metrics"]["SR"] == 1.0 and recs["lane_keep"]["metrics"]["SR"] == 0.0
    assert recs["lane_keep"]["metrics"]["offroad_rate"] == 1.0
    assert recs["expert"]["metrics"]["net_time_median"] is None
    assert recs["expert"]["seeds"] == [30003]


@pytest.mark.slow
def test_planner_modes_of_one_checkpoint_paired_on_identical_seeds(trained, tmp_path):
    """eval=paired perception=gt on the tiny INMP-S-ND: f_I and f_NI drive identical seeds with
    GT actors; a single-mode run of f_NI reproduces its arm episode for episode, in its own file."""
    short = (
        "closed_loop.episodes=2",
        "closed_loop.max_steps=6",
        "closed_loop.workers=1",
        "closed_loop.paired.n_boot=200",
        "wandb=off",
    )
    (rec,) = evaluate(
        compose_eval(f"ckpt={trained}", "eval=paired", "perception=gt", *short), tmp_path / "hydra"
    )
    saved = json.loads((trained / "eval_gt_paired.json").read_text())
    assert saved["status"] == "completed" and saved["perception"] == "gt"
    assert saved["config"]["perception"] == "gt" and saved["planner_mode"] is None
    arms = saved["arms"]
    assert list(arms) == ["interactive", "non_interactive"]
    eps = {a: [e for e in saved["episodes"] if e["arm"] == a] for a in arms}
    assert (
        [e["seed"] for e in eps["interactive"]]
        == [e["seed"] for e in eps["non_interactive"]]
        == saved["paired"]["seeds"]
        == [30000, 30001]
    )
    for a in arms:
        assert arms[a]["planner_mode"] == a and arms[a]["perception"] == "gt"
        assert {(e["planner_mode"], e["perception"]) for e in eps[a]} == {(a, "gt")}
        assert all(len(e["net_times"]) == 2 for e in eps[a])  # replans at steps 0 and 5
        assert {"SR", "SR_lo", "SR_hi", "collision_rate"} <= set(arms[a]["metrics"])
    p = saved["paired"]
    assert p["success_A"] == [int(e["success"]) for e in eps["interactive"]]
    assert p["b"] == sum(x and not y for x, y in zip(p["success_A"], p["success_B"]))
    assert 0.0 <= p["p_value"] <= 1.0 and p["SR_diff_lo"] <= p["SR_diff"] <= p["SR_diff_hi"]

    (single,) = evaluate(
        compose_eval(
            f"ckpt={trained}",
            "eval=closed_loop",
            "perception=gt",
            "planner_mode=non_interactive",
            *short,
        ),
        tmp_path / "hydra",
    )
    saved1 = json.loads((trained / "eval_gt_non_interactive.json").read_text())
    assert saved1["planner_mode"] == "non_interactive" and saved1["perception"] == "gt"
    for e1, e2 in zip(saved1["episodes"], eps["non_interactive"]):
        assert (e1["seed"], e1["steps"], e1["final_x"], e1["success"]) == (
            e2["seed"],
            e2["steps"],
            e2["final_x"],
            e2["success"],
        )
    assert "arms" not in single and single["metrics"]["episodes"] == 2
    # f_I hedged all the way (inference.yield_prob=0) has f_NI's cost: the same episodes
    evaluate(
        compose_eval(
            f"ckpt={trained}",
            "eval=closed_loop",
            "perception=gt",
            "planner_mode=interactive",
            "inference.yield_prob=0",
            *short,
        ),
        tmp_path / "hydra",
    )
    hedged = json.loads((trained / "eval_gt_interactive_yield_prob0.json").read_text())
    assert hedged["config"]["inference"] == {"yield_prob": 0.0}
    for e1, e2 in zip(hedged["episodes"], eps["non_interactive"]):
        assert (e1["seed"], e1["steps"], e1["final_x"]) == (e2["seed"], e2["steps"], e2["final_x"])


@pytest.mark.slow
def test_open_loop_on_a_sweep_dir_evaluates_every_job(env, trained, tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "0").symlink_to(trained, target_is_directory=True)
    cfg = compose_eval(
        f"ckpt={sweep}",
        "eval=open_loop",
        "output_name=eval_open.json",
        "open_loop.limit_batches=1",
        "open_loop.split=test",
    )
    (rec,) = evaluate(cfg, tmp_path / "hydra_out")
    assert rec["status"] == "completed" and rec["episodes"] == []
    assert set(OPEN_LOOP_KEYS) <= set(rec["metrics"]) and "SR" not in rec["metrics"]
    assert (
        json.loads((trained / "eval_open.json").read_text())["config"]["open_loop"]["split"]
        == "test"
    )


def test_expert_ni_and_the_paired_experts_on_the_same_seeds(tmp_path):
    """ckpt=expert_ni runs; eval=paired on ckpt=expert drives expert and expert_ni on identical
    seeds and writes eval_paired.json with per-arm metrics and the paired statistics."""
    short = (
        "eval=closed_loop",
        "closed_loop.episodes=1",
        "closed_loop.max_steps=20",
        "closed_loop.workers=1",
        "closed_loop.seed_start=30004",
        "wandb=off",
    )
    (ni,) = evaluate(
        compose_eval("ckpt=expert_ni", *short, "closed_loop.warmup_s=1"), tmp_path / "ni"
    )
    saved = json.loads((tmp_path / "ni" / "eval.json").read_text())
    assert saved["kind"] == saved["experiment"] == "expert_ni" and saved["status"] == "completed"
    assert saved["planner_mode"] == "non_interactive" and saved["perception"] == "privileged"
    ep = saved["episodes"][0]
    assert ep["policy"] == "expert_ni" and ep["steps"] == 20 and ep["timeout"]
    assert ep["warmup_s"] == 1.0 and len(ep["plan_times"]) == 10  # the expert drove 10 of them
    m = saved["metrics"]
    assert m["SR"] == 0.0 and m["SR_lo"] == 0.0 and m["SR_hi"] == pytest.approx(3.8416 / 4.8416)

    (rec,) = evaluate(
        compose_eval(
            "ckpt=expert",
            "eval=paired",
            "closed_loop.episodes=2",
            "closed_loop.max_steps=20",
            "closed_loop.workers=1",
            "closed_loop.paired.n_boot=300",
            "wandb=off",
        ),
        tmp_path / "pair",
    )
    saved = json.loads((tmp_path / "pair" / "eval_paired.json").read_text())
    assert not (tmp_path / "pair" / "eval.json").exists()
    assert saved["config"]["closed_loop"]["compare_modes"] is True
    p = saved["paired"]
    assert (p["A"], p["B"], p["seeds"], saved["seeds"]) == (
        "expert",
        "expert_ni",
        [30000, 30001],
        [30000, 30001],
    )
    by_arm = {a: [e for e in saved["episodes"] if e["arm"] == a] for a in ("expert", "expert_ni")}
    for arm, mode in (("expert", "interactive"), ("expert_ni", "non_interactive")):
        assert [e["seed"] for e in by_arm[arm]] == [30000, 30001]
        assert {e["policy"] for e in by_arm[arm]} == {arm} and saved["arms"][arm][
            "planner_mode"
        ] == mode
        assert p[f"success_{'A' if arm == 'expert' else 'B'}"] == [
            int(e["success"]) for e in by_arm[arm]
        ]
        assert saved["metrics"][f"{arm}/SR"] == saved["arms"][arm]["metrics"]["SR"]
    assert p["b"] + p["c"] + p["both"] + p["neither"] == 2 and p["n_boot"] == 300
    assert saved["metrics"]["paired/p_value"] == p["p_value"]
    assert rec["paired"]["SR_diff"] == pytest.approx(p["SR_A"] - p["SR_B"])


def test_resolve_targets_picks_last_then_best_and_walks_sweeps(tmp_path):
    for job, names in (
        ("0", ["last.ckpt", "best-7.ckpt"]),
        ("1", ["best-3.ckpt"]),
        ("10", ["last.ckpt"]),
    ):
        (tmp_path / job / "checkpoints").mkdir(parents=True)
        for n in names:
            (tmp_path / job / "checkpoints" / n).write_bytes(b"")
    (tmp_path / "notes").mkdir()
    got = resolve_targets(tmp_path)
    assert [(c.name, d.name) for c, d in got] == [
        ("last.ckpt", "0"),  # the final weights, which the run's own report is on
        ("best-3.ckpt", "1"),
        ("last.ckpt", "10"),
    ]
    assert resolve_targets(tmp_path / "1") == [
        (tmp_path / "1/checkpoints/best-3.ckpt", tmp_path / "1")
    ]
    f = tmp_path / "0/checkpoints/best-7.ckpt"
    assert resolve_targets(f) == [(f, tmp_path / "0")]
    with pytest.raises(CheckpointError, match="neither checkpoints/"):
        resolve_targets(tmp_path / "notes")


def test_bad_inputs_raise_one_clear_error(tmp_path):
    junk = tmp_path / "random.ckpt"
    torch.save({"weights": torch.zeros(3)}, junk)
    baseline = tmp_path / "cil.ckpt"  # rejected before its (absent) weights are ever loaded
    torch.save(
        {
            "hyper_parameters": {"cfg": {"stage": "baseline", "experiment_name": "cil"}},
            "state_dict": {},
        },
        baseline,
    )
    cases = [
        (f"ckpt={junk}", "lacks hyper_parameters.cfg.stage"),
        (f"ckpt={tmp_path / 'missing.ckpt'}", "does not exist"),
        (
            "ckpt=expert closed_loop.scenarios=[{scenario:foo}]",
            r"closed_loop.scenarios\[0\].*'foo' is unknown",
        ),
        (
            "ckpt=expert closed_loop.scenarios=[{scenario:merge,lanez:2}]",
            r"unknown field\(s\) \['lanez'\]",
        ),
        ("ckpt=expert eval=open_loop", "use eval=closed_loop"),
        ("ckpt=expert closed_loop.replan_hz=3", "replan_hz=3 must divide"),
        ("ckpt=expert closed_loop.episodes=0", "episodes=0 must be >= 1"),
        (
            "ckpt=expert perception=lidar",
            r"perception='lidar' must be one of \('learned', 'gt', 'tracked'\)",
        ),
        (
            "ckpt=expert planner_mode=greedy",
            r"planner_mode='greedy' must be null .* \('interactive', "
            r"'non_interactive'\)",
        ),
        ("ckpt=expert_ni perception=gt", "privileged reference driver"),
        ("ckpt=expert planner_mode=non_interactive", "privileged reference driver"),
        ("ckpt=lane_keep eval=paired", "lane_keep has no non-interactive counterpart"),
        ("ckpt=expert closed_loop.compare_modes=true", "use eval=closed_loop"),  # eval=all
        (
            "ckpt=expert eval=paired planner_mode=interactive",
            "conflicts with closed_loop.compare_modes",
        ),
        ("ckpt=expert eval=closed_loop closed_loop.compare_modes=yes", "must be true or false"),
        ("ckpt=expert eval=paired closed_loop.paired.level=95", "0 < level < 1"),
        (f"ckpt={baseline} planner_mode=interactive", "is a baseline .* use planner_mode=null"),
        (f"ckpt={baseline} eval=paired", "closed_loop.compare_modes=true needs an INMP checkpoint"),
        ("ckpt=expert inference.yield_prob=0.5", "privileged reference driver"),
        (
            "ckpt=expert inference.score_thresh=abc",
            r"inference.score_thresh='abc' must be a number",
        ),
        ("ckpt=expert inference.yield_prob=2", r"inference.yield_prob=2.0 is out of range"),
        (f"ckpt={baseline} inference.score_thresh=0.3", "is a baseline with no planner"),
    ]
    for overrides, message in cases:
        with pytest.raises((CheckpointError, EvaluationError), match=message):
            evaluate(compose_eval(*overrides.split()), tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing written for rejected input
    with pytest.raises(
        ConfigCompositionException, match="yeld_prob"
    ):  # a typo fails at composition
        compose_eval("ckpt=expert", "inference.yeld_prob=0.5")


@pytest.mark.slow
def test_bad_input_exits_nonzero_with_the_message(env, trained):
    proc = run(env, "inmp.evaluate", f"ckpt={trained}", "closed_loop.seed_start=1")
    assert proc.returncode != 0
    assert "overlap the checkpoint's data.synthetic.splits.train" in proc.stderr
    assert "closed_loop.seed_start=30000" in proc.stderr


@pytest.mark.slow
def test_wandb_gets_the_metrics_the_episodes_and_the_video(env, trained, tmp_path):
    """wandb=on (offline without a key): a run ``<train name>-eval`` in the training run's group
    with eval/* in its summary, the episode table and the video_seed episode's mp4."""
    proc = run(
        env,
        "inmp.evaluate",
        f"ckpt={trained}",
        "eval=closed_loop",
        "closed_loop.episodes=1",
        "closed_loop.duration_s=3",
        "closed_loop.workers=1",
        "closed_loop.video_seed=30000",
        "output_name=eval_wandb.json",
        "wandb=on",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (trained / "wandb").glob("offline-run-*")
    rec = json.loads((trained / "eval_wandb.json").read_text())
    # offline runs keep their records in the run's .wandb log (protobuf; no summary json until
    # `wandb sync`): the keys and strings are stored verbatim
    (log,) = run_dir.glob("run-*.wandb")
    raw = log.read_bytes()
    for key in (
        "eval/SR",
        "eval/RL",
        "eval/time_median",
        "eval/episodes",
        "eval/closed_loop_video",
    ):
        assert key.encode() in raw, key
    assert b"inmp_s_nd-0-eval" in raw and b"video-file" in raw  # <experiment>-<job num>-eval
    files = run_dir / "files"
    (video,) = (files / "media" / "videos").rglob("*.mp4")
    assert video.read_bytes() == (trained / "episode_30000.mp4").read_bytes()
    (table,) = (files / "media" / "table").rglob("*.table.json")
    t = json.loads(table.read_text())
    assert t["columns"][:2] == ["seed", "scenario"] and t["data"][0][0] == 30000
    assert t["data"][0][2] == rec["episodes"][0]["success"]
    assert f"wandb run: {run_dir}" in proc.stdout


@pytest.mark.slow
def test_wandb_auto_follows_the_training_logger(env, trained):
    """The tiny run trained with logger=csv: auto logs nothing; a bad value is one clear error."""
    before = set((trained / "wandb").glob("*")) if (trained / "wandb").exists() else set()
    proc = run(
        env,
        "inmp.evaluate",
        f"ckpt={trained}",
        "eval=open_loop",
        "open_loop.limit_batches=1",
        "output_name=eval_auto.json",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    after = set((trained / "wandb").glob("*")) if (trained / "wandb").exists() else set()
    assert after == before and "wandb run" not in proc.stdout
    bad = run(env, "inmp.evaluate", f"ckpt={trained}", "wandb=maybe")
    assert bad.returncode != 0 and "wandb=maybe must be one of" in bad.stderr


def test_wandb_mode_follows_the_training_logger_and_reads_yaml_bools():
    from omegaconf import OmegaConf

    from inmp.jobs.eval_config import wandb_mode
    from inmp.jobs.eval_logging import wants_wandb

    wandb_run = {"logger": {"wandb": {"project": "inmp"}, "csv": {}}}
    assert wants_wandb("auto", wandb_run) and not wants_wandb("auto", {"logger": {"csv": {}}})
    assert not wants_wandb("auto", None) and not wants_wandb("auto", {"logger": None})  # references
    assert wants_wandb("on", None) and not wants_wandb("off", wandb_run)
    assert wandb_mode(OmegaConf.create("wandb: on")) == "on"  # YAML 1.1 reads a bare on as true
    assert wandb_mode(OmegaConf.create({"wandb": False})) == "off"
    assert wandb_mode(OmegaConf.create({})) == "auto"
    with pytest.raises(EvaluationError, match="wandb=maybe must be one of"):
        wandb_mode(OmegaConf.create({"wandb": "maybe"}))


def test_a_result_of_other_seeds_is_kept_not_overwritten(tmp_path):
    from inmp.evaluate import keep_other_seeds

    path = tmp_path / "eval_yield_prob0.5.json"
    path.write_text(json.dumps({"status": "completed", "seeds": [31000, 31001, 31002]}))
    assert keep_other_seeds(path, [31000, 31001, 31002]) is None and path.is_file()  # same seeds
    aside = keep_other_seeds(path, [32000, 32001])
    assert aside == tmp_path / "eval_yield_prob0.5.seeds31000-31002.json" and not path.exists()
    assert json.loads(aside.read_text())["seeds"] == [31000, 31001, 31002]
    path.write_text(json.dumps({"status": "failed", "seeds": [1, 2]}))
    assert keep_other_seeds(path, [3, 4]) is None  # a failed record is not a result to keep


def test_closed_loop_route_follows_the_checkpoints_training_worlds():
    """closed_loop.route_lanes null: a net trained on routes of lanes drives on them (and one
    trained on the fixed route on it); true / false force every scenario but its own key."""
    from omegaconf import OmegaConf

    from inmp.jobs.eval_config import trained_route_lanes, world_configs

    def train_cfg(*flags):
        worlds = [{"scenario": "merge", **({} if f is None else {"route_lanes": f})} for f in flags]
        return {"data": {"source": "synthetic", "synthetic": {"worlds": worlds}}}

    assert trained_route_lanes(train_cfg(True, True))
    assert not trained_route_lanes(train_cfg(True, None))
    assert not trained_route_lanes(None)  # the references
    assert not trained_route_lanes({"data": {"source": "nuscenes"}})

    def lanes(route_lanes, train, scenarios=({"scenario": "merge"},)):
        cl = OmegaConf.create(
            {
                "scenarios": list(scenarios),
                "route_lanes": route_lanes,
                "duration_s": None,
                "replan_hz": 2.0,
            }
        )
        return [w.route_lanes for w in world_configs(cl, train)]

    assert lanes(None, train_cfg(True, True)) == [True]
    assert lanes(None, train_cfg(False)) == [False]
    assert lanes(False, train_cfg(True)) == [False]
    assert lanes(True, None) == [True]
    own = ({"scenario": "merge", "route_lanes": False}, {"scenario": "highway"})
    assert lanes(None, train_cfg(True), own) == [False, True]
