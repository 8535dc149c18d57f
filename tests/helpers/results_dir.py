"""A fake results tree, as ``inmp.jobs.record.write_record`` and ``inmp.evaluate`` write records: a
closed-loop sweep over four experiments x 3 seeds, a Table 4 ablation sweep, one CIL run with an
eval.json only, a failed job, a truncated metrics.json and a killed job (a .hydra/ without its
record). Used by tests/test_results.py and tests/test_notebooks.py."""

from __future__ import annotations

import json
from pathlib import Path

from inmp.report.results import variant_of
from inmp.report.tables import VARIANT_TOGGLES
from tests.helpers.tiny_data import GRID, IMAGE_SIZE, WINDOW

# SR per seed 0, 1, 2 of each experiment of the closed-loop sweep.
SR = {
    "ninmp_s": (0.6, 0.7, 0.8),
    "inmp_s_nd": (0.7, 0.7, 0.7),
    "inmp_s": (0.8, 0.9, 1.0),
    "inmp_t": (0.9, 1.0, 1.0),
}
# SR per seed 0, 1 of the ablation variants (b)-(d); (a) and (e) pool with inmp_s_nd / inmp_s.
SR_ABL = {"a": (0.5, 0.6), "b": (0.8, 0.85), "c": (0.6, 0.65), "d": (0.7, 0.75), "e": (0.95, 1.0)}


def data_config(cache_dir: Path) -> dict:
    """The resolved synthetic_tiny data config (one short val episode) the records carry."""
    return {
        "_target_": "inmp.data.InmpDataModule",
        "source": "synthetic",
        "cache_dir": str(cache_dir),
        "image_size": IMAGE_SIZE,
        "grid": GRID,
        "window": WINDOW,
        "flow": False,
        "batch_size": 2,
        "num_workers": 0,
        "persistent_workers": False,
        "seed": 0,
        "synthetic": {
            "worlds": [{"scenario": "merge", "duration_s": 8.0, "vehicles": 6, "pedestrians": 2}],
            "weathers": ["clear_day"],
            "codec": "jpg",
            "jpeg_quality": 90,
            "splits": {"train": [0, 3], "val": [10000, 2]},
            "gen_workers": 1,
            "cache_size": 2,
        },
    }


def _config(exp: str, seed: int, data: dict, variant: str | None) -> dict:
    """What tells the runs apart in a real record: experiment, seed, loss toggles, planner."""
    on = VARIANT_TOGGLES[variant] if variant else (exp in ("inmp_s", "ninmp_s"),) * 3
    return {
        "seed": seed,
        "experiment_name": exp,
        "data": data,
        "paths": {"output_dir": f"/out/{exp}/{seed}"},
        "loss": dict(zip(("do", "dp", "df"), on)),
        "planner": {"mode": "non_interactive" if exp == "ninmp_s" else "interactive"},
    }


def run_record(
    exp: str,
    seed: int,
    overrides: list[str],
    sweep: str | None,
    job: int,
    data: dict,
    status: str = "completed",
    error: str | None = None,
    metrics: dict | None = None,
) -> dict:
    return {
        "status": status,
        "error": error,
        "metrics": metrics or {},
        "world_size": 1,
        "seed": seed,
        "experiment": exp,
        "stage": "student" if exp != "inmp_t" else "teacher",
        "overrides": overrides,
        "sweep": sweep,
        "job_num": job,
        "config": _config(exp, seed, data, variant_of(overrides)),
        "git_commit": "0" * 40,
        "git_dirty": False,
        "versions": {"python": "3.11"},
    }


EPISODES = 20  # closed-loop episodes per evaluated run


def _episodes(sr: float, rl: float) -> list[dict]:
    """EPISODES episode records with round(sr * EPISODES) successes and pooled RL = rl (10 s
    drives, time on the route alternating 1 s below / above 10 rl)."""
    k = round(sr * EPISODES)
    return [
        {
            "success": i < k,
            "on_route_time": 10 * rl + (-1.0 if i % 2 else 1.0) * min(1.0, 10 - 10 * rl),
            "drive_time": 10.0,
        }
        for i in range(EPISODES)
    ]


def eval_record(
    exp: str,
    metrics: dict,
    status: str = "completed",
    error: str | None = None,
    per_episode: bool = True,
) -> dict:
    """An eval.json; ``per_episode=False``: only the episode count (as older records)."""
    eps = _episodes(metrics["SR"], metrics["RL"]) if per_episode and "SR" in metrics else EPISODES
    return {
        "status": status,
        "error": error,
        "kind": "all",
        "ckpt": "checkpoints/last.ckpt",
        "experiment": exp,
        "metrics": metrics,
        "episodes": eps,
        "seeds": list(range(EPISODES)),
        "config": {},
    }


def write_json(d: Path, name: str, obj: dict) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_text(json.dumps(obj))


# The open-loop floors of inmp.lit.evaluation (value at seed 0; seed s adds 0.01 * s, agents
# excepted).
FLOORS = {
    "cv_gt_L2@4.0s": 3.5,
    "best_cand_L2@4.0s": 1.0,
    "random_cand_L2@4.0s": 6.0,
    "L2_agents": 10.0,
    "gt_actor_L2@4.0s": 1.8,
    "gt_actor_cv_gt_L2@4.0s": 3.2,
    "gt_actor_best_cand_L2@4.0s": 0.9,
    "gt_actor_random_cand_L2@4.0s": 5.5,
    "gt_actor_L2_agents": 12.0,
    "plan_L2@4.0s": 1.6,
    "gt_actor_plan_L2@4.0s": 1.4,
    "ego_cv_L2@4.0s": 2.2,
    "ego_best_cand_L2@4.0s": 0.7,
    "ego_random_cand_L2@4.0s": 7.0,
}


def train_metrics(k: float) -> dict:
    floors = {
        f"val/{key}": v + (0.0 if key.endswith("_agents") else k) for key, v in FLOORS.items()
    }
    return {
        "val/mAP@1.0": 0.30 + k,
        "val/AP_vehicle@1.0": 0.40 + k,
        "val/AP_pedestrian@1.0": 0.20 + k,
        "val/L2": 2.0 + k,
        "val/cv_L2": 3.0 + k,
        "val/minMSD": 2.5 + k,
        "val/loss": 1.0,
        **floors,
    }


def make_results_dir(root: Path) -> Path:
    """Write the fake results tree under ``root`` (see the module docstring); returns root."""
    data = data_config(root / "cache")
    main = root / "closed_loop_main" / "multiruns" / "2024-01-01_00-00-00"
    job = 0
    for exp, srs in SR.items():
        for seed, sr in enumerate(srs):
            d = main / str(job)
            write_json(
                d,
                "metrics.json",
                run_record(
                    exp,
                    seed,
                    [f"experiment={exp}", f"seed={seed}"],
                    main.name,
                    job,
                    data,
                    metrics=train_metrics(0.01 * seed),
                ),
            )
            # eval.json's open-loop numbers win over metrics.json's val/ ones (mAP 0.5 + 0.1 seed)
            write_json(
                d,
                "eval.json",
                eval_record(
                    exp,
                    {
                        "SR": sr,
                        "RL": 0.9,
                        "time_median": 0.05 + 0.01 * seed,
                        "mAP@1.0": 0.5 + 0.1 * seed,
                    },
                ),
            )
            job += 1
    abl = root / "ablation_distill" / "multiruns" / "2024-01-02_00-00-00"
    job = 0
    for v, srs in SR_ABL.items():
        for seed, sr in enumerate(srs, start=3):  # seeds the main sweep has not: no duplicates
            exp = "inmp_s_nd" if v == "a" else "inmp_s"
            d = abl / str(job)
            write_json(
                d,
                "metrics.json",
                run_record(exp, seed, [f"+ablation={v}", f"seed={seed}"], abl.name, job, data),
            )
            write_json(
                d,
                "eval.json",
                eval_record(exp, {"SR": sr, "RL": 0.8, "time_median": 0.06}, per_episode=False),
            )
            job += 1
    # a failed job, a truncated record, a job killed before writing its record
    write_json(
        abl / str(job),
        "metrics.json",
        run_record(
            "inmp_s",
            2,
            ["+ablation=b", "seed=2"],
            abl.name,
            job,
            data,
            status="failed",
            error="FloatingPointError: non-finite loss",
        ),
    )
    trunc = abl / str(job + 1)
    trunc.mkdir()
    (trunc / "metrics.json").write_text(
        json.dumps(run_record("inmp_s", 2, ["+ablation=c"], abl.name, job + 1, data))[:120]
    )
    killed = abl / str(job + 2) / ".hydra"
    killed.mkdir(parents=True)
    (killed / "hydra.yaml").write_text("hydra:\n  job:\n    name: train\n    num: 12\n")
    # a baseline evaluated from a checkpoint outside a training run (eval.json only)
    write_json(
        root / "evaluate" / "cil_ckpt",
        "eval.json",
        eval_record("cil", {"SR": 0.55, "RL": 0.7, "time_median": 0.01}),
    )
    return root
