"""``python -m inmp.train`` as users run it: subprocesses on the tiny configs.

Covers the run record, teacher reuse, DDP inside a multirun (the upstream Lightning bug this
framework fixes), wandb offline without a key and without network, and resuming a killed run.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.helpers.cli import TINY, train

pytestmark = pytest.mark.slow


def record(job_dir: Path) -> dict:
    return json.loads((job_dir / "metrics.json").read_text())


def test_teacher_run_writes_a_complete_record(env, tmp_path):
    run = tmp_path / "teacher"
    train(
        env,
        "experiment=inmp_t",
        *TINY,
        "logger=csv",
        "trainer.max_steps=20",
        "trainer.val_check_interval=10",
        f"hydra.run.dir={run}",
    )
    rec = record(run)
    for key in ("metrics", "world_size", "seed", "overrides", "config", "git_commit", "versions"):
        assert key in rec
    assert rec["status"] == "completed" and rec["world_size"] == 1 and rec["stage"] == "teacher"
    assert "trainer.max_steps=20" in rec["overrides"]
    assert rec["config"]["model"]["bev"]["use_flow"] is True
    assert rec["versions"]["torch"] and rec["versions"]["lightning"]
    # the run's CPU kernels (AVX2 / AVX512 ...) are this machine's: the job ran here
    assert rec["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    assert rec["machine"]["cpu"] and rec["machine"]["gpu"] == gpu
    assert "val/loss" in rec["metrics"] and "val/mAP@1.0" in rec["metrics"]
    assert (run / "csv" / "metrics.csv").is_file()
    assert (run / "checkpoints" / "last.ckpt").is_file()
    marker = json.loads((run / ".ddp" / "rank0.json").read_text())
    assert marker["global_step"] == 20


def test_student_auto_teacher_is_trained_once_then_reused(env, tmp_path):
    args = [
        "experiment=inmp_s",
        *TINY,
        "logger=csv",
        "trainer.max_steps=3",
        "trainer.val_check_interval=3",
        "teacher.ckpt=auto",
    ]
    first = train(env, *args, f"hydra.run.dir={tmp_path / 's1'}")
    teachers = Path(env["INMP_OUTPUT_ROOT"]) / "teachers"
    done = list(teachers.glob("*/TEACHER_DONE.json"))
    assert len(done) == 1, first.stderr[-2000:]
    ckpt = json.loads(done[0].read_text())["ckpt"]
    mtime = Path(ckpt).stat().st_mtime
    train(env, *args, f"hydra.run.dir={tmp_path / 's2'}")
    assert list(teachers.glob("*/TEACHER_DONE.json")) == done
    assert Path(ckpt).stat().st_mtime == mtime  # not retrained
    for s in ("s1", "s2"):
        rec = record(tmp_path / s)
        assert rec["config"]["teacher"]["ckpt"] == ckpt
        assert {"val/L_DF", "val/L_DOC", "val/L_DP"} <= set(rec["metrics"])


def test_ddp_inside_multirun_runs_each_job_on_its_own_ranks(env, tmp_path):
    sweep = tmp_path / "sweep"
    train(
        env,
        "-m",
        "experiment=inmp_s",
        *TINY,
        "trainer=ddp2",
        "trainer.accelerator=cpu",
        "trainer.max_steps=4",
        "trainer.val_check_interval=4",
        "logger=csv",
        "loss.dp=true,false",
        f"hydra.sweep.dir={sweep}",
        timeout=900,
    )
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir()) == ["0", "1"]
    assert [p.name for p in sweep.iterdir() if not p.is_dir()] == ["multirun.yaml"]
    for job, dp in (("0", True), ("1", False)):
        rec = record(sweep / job)
        assert rec["world_size"] == 2 and rec["config"]["loss"]["dp"] is dp
        assert f"loss.dp={dp}".lower() in [o.lower() for o in rec["overrides"]]
        ranks = [json.loads((sweep / job / ".ddp" / f"rank{r}.json").read_text()) for r in (0, 1)]
        assert ranks[0]["pid"] != ranks[1]["pid"]  # two real processes
        assert all(r["loss"]["dp"] is dp and r["world_size"] == 2 for r in ranks)
        assert ("L_DP" in " ".join(rec["metrics"])) is dp
        # rank 0 alone writes logs and checkpoints
        assert len(list((sweep / job / "csv").glob("metrics*.csv"))) == 1
    pids = {json.loads((sweep / j / ".ddp" / "rank1.json").read_text())["pid"] for j in "01"}
    assert len(pids) == 2  # a fresh child (and process group) per job


def test_devices_sweep_really_changes_the_process_count(env, tmp_path):
    sweep = tmp_path / "devsweep"
    train(
        env,
        "-m",
        "experiment=inmp_s_nd",
        *TINY,
        "trainer=ddp2",
        "trainer.accelerator=cpu",
        "trainer.max_steps=2",
        "trainer.val_check_interval=2",
        "logger=csv",
        "trainer.devices=1,2",
        f"hydra.sweep.dir={sweep}",
        timeout=900,
    )
    sizes = [record(sweep / j)["world_size"] for j in ("0", "1")]
    assert sizes == [1, 2]
    assert not (sweep / "0" / ".ddp" / "rank1.json").exists()
    assert (sweep / "1" / ".ddp" / "rank1.json").exists()


def test_wandb_without_key_goes_offline_and_offline_means_no_network(env, tmp_path):
    run = tmp_path / "wb"
    prefix = None
    if shutil.which("unshare") and subprocess.run(["unshare", "-n", "true"]).returncode == 0:
        # a fresh network namespace has no route anywhere: any connection attempt fails
        prefix = ["unshare", "-n", "sh", "-c", 'ip link set lo up 2>/dev/null; exec "$0" "$@"']
    train(
        env,
        "experiment=inmp_s_nd",
        *TINY,
        "logger=wandb",
        "trainer.max_steps=2",
        "trainer.val_check_interval=2",
        f"hydra.run.dir={run}",
        prefix=prefix,
    )
    offline = list((run / "wandb").glob("offline-run-*"))
    assert len(offline) == 1
    assert record(run)["status"] == "completed"


def test_killed_run_resumes_from_last_checkpoint(env, tmp_path):
    run = tmp_path / "resume"
    args = [
        sys.executable,
        "-m",
        "inmp.train",
        "experiment=inmp_s_nd",
        *TINY,
        "logger=csv",
        "trainer.max_steps=12",
        "trainer.val_check_interval=2",
        f"hydra.run.dir={run}",
    ]
    proc = subprocess.Popen(
        args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    last = run / "checkpoints" / "last.ckpt"
    deadline = time.time() + 400
    while not last.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert last.exists() and not (run / ".ddp" / "rank0.json").exists()
    import torch

    step_at_kill = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    assert 0 < step_at_kill < 12
    out = train(env, *args[3:], "ckpt_path=last")
    assert "Restoring states from the checkpoint" in out.stdout + out.stderr
    marker = json.loads((run / ".ddp" / "rank0.json").read_text())
    assert marker["global_step"] == 12


def test_bad_inputs_fail_with_one_clear_error(env, tmp_path):
    bad = train(
        env,
        "experiment=inmp_t",
        *TINY,
        "loss.dp=true",
        f"hydra.run.dir={tmp_path / 'b1'}",
        check=False,
    )
    assert bad.returncode != 0 and "loss.dp=true is a distillation term" in bad.stderr
    bad = train(
        env,
        "experiment=inmp_s",
        *TINY,
        f"teacher.ckpt={tmp_path / 'missing.ckpt'}",
        f"hydra.run.dir={tmp_path / 'b2'}",
        check=False,
    )
    assert bad.returncode != 0 and "does not exist" in bad.stderr
    bad = train(
        env,
        "experiment=inmp_s_nd",
        *TINY,
        "trainer=ddp2",
        "trainer.accelerator=cpu",
        "data.batch_size=3",
        f"hydra.run.dir={tmp_path / 'b3'}",
        check=False,
    )
    assert bad.returncode != 0 and "batch_size" in bad.stderr
    bad = train(env, "experiment=inmp_s_nd", *TINY, "loss.not_a_key=1", check=False)
    assert bad.returncode != 0 and "not_a_key" in bad.stderr
