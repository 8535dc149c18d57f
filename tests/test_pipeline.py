"""The users' whole path on a real (tiny) sweep: train -m -> evaluate the sweep dir ->
inmp.report.results -> both notebooks, as README "Reproduce the paper" gives it. Subprocesses,
tiny configs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.cli import TINY, train
from tests.helpers.notebooks import execute_notebook, notebook_outputs

pytestmark = pytest.mark.slow

EXPERIMENTS = ("inmp_s_nd", "cil")  # the baseline trains last: its checkpoint is the newest
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def sweep(env) -> Path:
    """A 2 x 2 sweep (INMP-S-ND, CIL over seeds 0, 1), 2 steps each, then evaluated in full."""
    train(
        env,
        "-m",
        f"experiment={','.join(EXPERIMENTS)}",
        f"seed={','.join(map(str, SEEDS))}",
        *TINY,
        "logger=csv",
        "trainer.max_steps=2",
        "trainer.val_check_interval=2",
        "task_name=tiny_sweep",
    )
    (sweep_dir,) = (Path(env["INMP_OUTPUT_ROOT"]) / "tiny_sweep" / "multiruns").iterdir()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "inmp.evaluate",
            f"ckpt={sweep_dir}",
            "eval=all",
            "open_loop.limit_batches=1",
            "closed_loop.episodes=1",
            "closed_loop.duration_s=3",
            "closed_loop.workers=1",
            "closed_loop.video_seed=30000",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=str(sweep_dir.parents[2]),
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return sweep_dir


def test_every_job_of_the_sweep_has_its_record_and_evaluation(sweep):
    jobs = sorted((p for p in sweep.iterdir() if p.is_dir()), key=lambda p: int(p.name))
    assert len(jobs) == len(EXPERIMENTS) * len(SEEDS)
    seen = set()
    for job in jobs:
        rec = json.loads((job / "metrics.json").read_text())
        ev = json.loads((job / "eval.json").read_text())
        assert rec["status"] == ev["status"] == "completed"
        assert ev["experiment"] == rec["experiment"] and ev["metrics"]["episodes"] == 1
        assert 0.0 <= ev["metrics"]["SR"] <= 1.0 and ev["metrics"]["plan_L2@4.0s"] > 0
        seen.add((rec["experiment"], rec["seed"]))
        assert (job / f"episode_{30000}.mp4").stat().st_size > 0  # the closed-loop video
    assert seen == {(e, s) for e in EXPERIMENTS for s in SEEDS}


def test_results_cli_pools_the_seeds_of_each_row(sweep):
    proc = subprocess.run(
        [sys.executable, "-m", "inmp.report.results", str(sweep), "--table", "3", "--markdown"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[1:-1]]
        for line in proc.stdout.splitlines()
        if line.startswith("| ")
    }
    header = rows.pop("Approach")
    n = header.index("n")
    # two seeds each, so a 95% interval exists; rows never trained stay at n = 0
    assert rows["CIL"][n] == "2" and rows["INMP-S-ND"][n] == "2" and rows["INMP-S"][n] == "0"
    # SR pooled over the 2 seeds' episodes with its Wilson interval (a rate in [0, 100] %)
    lo, sr, hi = (
        float(rows["CIL"][header.index(k)]) for k in ("SR (%) 95% lo", "SR (%)", "SR (%) 95% hi")
    )
    assert 0.0 <= lo <= sr <= hi <= 100.0 and hi - lo > 10.0  # n = 2 episodes: a wide interval
    assert rows["CIL"][header.index("n (seeds x episodes)")] == "2 x 1"


def test_notebooks_run_on_the_sweep(sweep, env, monkeypatch):
    nb = execute_notebook("tables.ipynb", sweep, monkeypatch)
    outs = notebook_outputs(nb)
    assert not [o for o in outs if o.output_type == "error"]
    assert f"{len(EXPERIMENTS) * len(SEEDS)} run dirs" in "".join(o.get("text", "") for o in outs)
    assert len([o for o in outs if "image/png" in o.get("data", {})]) == 2

    monkeypatch.setenv("INMP_COMPARE", ",".join(EXPERIMENTS))  # both drove seed 30000 on video
    nb = execute_notebook(
        "qualitative.ipynb", sweep, monkeypatch, cache_dir=Path(env["INMP_CACHE_DIR"])
    )
    outs = notebook_outputs(nb)
    text = "".join(o.get("text", "") for o in outs)
    assert not [o for o in outs if o.output_type == "error"]
    # the INMP-S-ND checkpoint, not a baseline's: its detections and plan are drawn
    assert "checkpoint: " + str(sweep) in text and "cannot load" not in text
    # 2 BEV, the cameras, the newest episode's strip, then one strip per COMPARE experiment
    assert len([o for o in outs if "image/png" in o.get("data", {})]) == 2 + 1 + 1 + len(
        EXPERIMENTS
    )
    assert "no closed-loop episode" not in text
