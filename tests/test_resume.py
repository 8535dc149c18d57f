"""Exact resume (issue 11): a run killed with ``kill -9`` mid-epoch and resumed with
``ckpt_path=last`` ends with the same final metrics as an uninterrupted run, to the last digit,
and the same CSV history (rows before the restart kept, none twice)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.env import clean_env, pythonpath

pytestmark = pytest.mark.slow

# 7 training batches per epoch: the kill at step 10 falls in epoch 1, after the
# validation (and last.ckpt) at step 9
ARGS = [
    "experiment=inmp_s_nd",
    "data=synthetic_tiny",
    "model=tiny",
    "logger=csv",
    "trainer.limit_val_batches=2",
    "trainer.log_every_n_steps=1",
    "trainer.max_steps=12",
    "trainer.val_check_interval=3",
]


def train(env: dict, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "inmp.train", *ARGS, *args],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def test_kill_9_then_resume_equals_an_uninterrupted_run_exactly(tmp_path):
    import torch

    env = clean_env(tmp_path, INMP_FINAL_EVAL_EPISODES="0", PYTHONPATH=pythonpath())
    ref, run = tmp_path / "uninterrupted", tmp_path / "killed"
    assert train(env, tmp_path, f"hydra.run.dir={ref}").returncode == 0
    killed = train(
        env,
        tmp_path,
        "+callbacks.fault._target_=tests.helpers.fault_inject.RaiseAt",
        "+callbacks.fault.step=10",
        "+callbacks.fault.kill=true",
        f"hydra.run.dir={run}",
    )
    assert killed.returncode == -9
    last = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["global_step"] == 9 and last["epoch"] == 1  # mid-epoch
    resumed = train(env, tmp_path, "ckpt_path=last", f"hydra.run.dir={run}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "not resumable" not in resumed.stdout + resumed.stderr
    m_ref = json.loads((ref / "metrics.json").read_text())["metrics"]
    m_run = json.loads((run / "metrics.json").read_text())["metrics"]
    assert m_ref.keys() == m_run.keys() and "val/loss" in m_ref
    differ = {k: (m_ref[k], m_run[k]) for k in m_ref if not same(m_ref[k], m_run[k])}
    assert differ == {}
    rows = [list(csv.DictReader((d / "csv" / "metrics.csv").open())) for d in (ref, run)]
    assert [r["step"] for r in rows[1]] == [r["step"] for r in rows[0]]  # history kept, once
    assert rows[1] == rows[0]
