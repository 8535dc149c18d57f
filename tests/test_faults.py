"""Faults a user meets overnight, one test per class (issue 11): every failure leaves a record,
a failure never replaces a completed run, a changed config is refused against its checkpoint,
one bad sweep job does not stop the evaluation of the others, NaN leaves a finite crash.ckpt.

Runs ``python -m inmp.train`` / ``inmp.evaluate`` as subprocesses on the tiny configs; faults
mid-training come from ``tests/helpers/fault_inject.py``.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.env import pythonpath

pytestmark = pytest.mark.slow

TINY = [
    "data=synthetic_tiny",
    "model=tiny",
    "logger=csv",
    "trainer.limit_val_batches=2",
    "trainer.log_every_n_steps=1",
]
TEACHER = ["experiment=inmp_t", *TINY]
# written by every job, also a refused one: the log and the failure records are meant to grow
_GROWS = ("train.log", "failures/")


@pytest.fixture(scope="module")
def env(env) -> dict:
    """conftest's env, with the fault injector importable, no final closed loop, wandb offline."""
    return {
        **env,
        "INMP_FINAL_EVAL_EPISODES": "0",
        "PYTHONPATH": pythonpath(),
        "WANDB_MODE": "offline",
    }


def run(env: dict, module: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, "-m", module, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=env["INMP_OUTPUT_ROOT"].rsplit("/", 1)[0],
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"{module} {' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-4000:]}"
        )
    return proc


def hashes(run_dir: Path) -> dict[str, str]:
    """sha1 of every file of a run dir, except the ones every job appends to."""
    return {
        str(p.relative_to(run_dir)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file() and not str(p.relative_to(run_dir)).startswith(_GROWS)
    }


def record(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.fixture(scope="module")
def completed(env, tmp_path_factory) -> Path:
    """A completed teacher run: 6 steps, validations at 3 and 6."""
    r = tmp_path_factory.mktemp("completed") / "R"
    run(
        env,
        "inmp.train",
        *TEACHER,
        "trainer.max_steps=6",
        "trainer.val_check_interval=3",
        f"hydra.run.dir={r}",
    )
    assert record(r)["status"] == "completed"
    return r


def test_failure_before_the_trainer_leaves_a_record_naming_the_key(env, tmp_path):
    r = tmp_path / "abc"
    proc = run(
        env,
        "inmp.train",
        *TINY,
        "experiment=inmp_s_nd",
        "trainer.max_steps=abc",
        f"hydra.run.dir={r}",
        check=False,
    )
    assert proc.returncode != 0
    assert "trainer.max_steps='abc' must be an integer" in proc.stderr
    rec = record(r)
    assert rec["status"] == "failed" and "trainer.max_steps='abc'" in rec["error"]
    assert "Traceback" in rec["traceback"] and "check_config" in rec["traceback"]
    log = (r / "train.log").read_text()
    assert "job failed: ConfigError: trainer.max_steps='abc'" in log
    from inmp.report.results import collect

    res = collect(r, warn=False)
    assert "trainer.max_steps='abc'" in res.failures.iloc[0]["error"]
    assert "killed, or is still running" not in res.failures.iloc[0]["error"]


def test_changed_config_against_a_checkpoint_is_refused_and_the_run_kept(env, completed):
    before = hashes(completed)
    assert ".hydra/overrides.yaml" in before and "csv/metrics.csv" in before
    proc = run(
        env,
        "inmp.train",
        *TEACHER,
        "trainer.max_steps=6",
        "trainer.val_check_interval=3",
        "model.head_hidden=8",
        "ckpt_path=last",
        f"hydra.run.dir={completed}",
        check=False,
    )
    assert proc.returncode != 0
    assert "Differing keys:\n  model.head_hidden: 16 in the checkpoint, 8 now" in proc.stderr
    assert "size mismatch" not in proc.stderr
    assert hashes(completed) == before  # metrics.json, csv/, .hydra/, checkpoints/
    fails = sorted((completed / "failures").glob("*.json"))
    assert fails and json.loads(fails[-1].read_text())["status"] == "failed"
    assert "model.head_hidden" in json.loads(fails[-1].read_text())["error"]
    assert record(completed)["status"] == "completed"


def test_a_rerun_failing_mid_training_leaves_the_completed_run_as_it_was(env, completed):
    before = hashes(completed)
    # continues the run past its end, validates at 9 (new last.ckpt, new CSV rows), fails at 10
    proc = run(
        env,
        "inmp.train",
        *TEACHER,
        "trainer.max_steps=12",
        "trainer.val_check_interval=3",
        "ckpt_path=last",
        "+callbacks.fault._target_=tests.helpers.fault_inject.RaiseAt",
        "+callbacks.fault.step=10",
        f"hydra.run.dir={completed}",
        check=False,
    )
    assert proc.returncode != 0 and "injected fault at step 10" in proc.stderr
    after = hashes(completed)
    assert {k: after.get(k) for k in before} == before
    new = set(after) - set(before)  # the failed job's own evidence is kept beside the run
    assert "checkpoints/crash.ckpt" in new and all(
        k.startswith("media/") for k in new - {"checkpoints/crash.ckpt"}
    )
    assert not (completed / ".inmp_guard").exists()


def test_sweep_with_a_failed_job_records_it_and_evaluate_does_the_others(env, tmp_path):
    sweep = tmp_path / "sweep"
    proc = run(
        env,
        "inmp.train",
        "-m",
        *TEACHER,
        "trainer.max_steps=4,abc",
        "trainer.val_check_interval=2",
        f"hydra.sweep.dir={sweep}",
        check=False,
    )
    assert proc.returncode != 0  # Hydra reports the failed job after running all of them
    assert record(sweep / "0")["status"] == "completed"
    rec1 = record(sweep / "1")
    assert rec1["status"] == "failed" and "trainer.max_steps='abc'" in rec1["error"]
    assert (sweep / "1" / "train.log").read_text().strip()
    ev = run(
        env,
        "inmp.evaluate",
        f"ckpt={sweep}",
        "eval=open_loop",
        "wandb=off",
        f"hydra.run.dir={tmp_path / 'ev'}",
        check=False,
    )
    assert ev.returncode != 0  # the failure is listed, not hidden
    assert json.loads((sweep / "0" / "eval.json").read_text())["status"] == "completed"
    assert "1 of 2" in ev.stderr and "trainer.max_steps='abc'" in ev.stderr


def test_failed_evaluation_keeps_a_good_eval_json(env, completed, tmp_path):
    run(
        env,
        "inmp.evaluate",
        f"ckpt={completed}",
        "eval=open_loop",
        "wandb=off",
        f"hydra.run.dir={tmp_path / 'ev1'}",
    )
    good = (completed / "eval.json").read_bytes()
    bad = run(
        env,
        "inmp.evaluate",
        f"ckpt={completed}",
        "eval=open_loop",
        "open_loop.split=tset",
        "wandb=off",
        f"hydra.run.dir={tmp_path / 'ev2'}",
        check=False,
    )
    assert bad.returncode != 0 and "open_loop.split='tset' must be one of" in bad.stderr
    assert (completed / "eval.json").read_bytes() == good
    failed = json.loads((completed / "eval.failed.json").read_text())
    assert failed["status"] == "failed" and "tset" in failed["error"]


def _non_finite(ckpt: dict) -> list[str]:
    import torch

    tensors = dict(ckpt["state_dict"])
    for i, opt in enumerate(ckpt["optimizer_states"]):
        for p, state in opt["state"].items():
            tensors.update({f"opt{i}.{p}.{k}": v for k, v in state.items() if torch.is_tensor(v)})
    return [
        k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]


def test_nan_leaves_the_last_finite_state_and_a_true_message_then_resumes(env, tmp_path):
    import torch

    n = tmp_path / "N"
    args = [
        "experiment=inmp_s_nd",
        *TINY,
        "optim.warmup_steps=0",
        "trainer.max_steps=8",
        f"hydra.run.dir={n}",
    ]
    proc = run(env, "inmp.train", *args, "optim.lr=1e6", check=False)
    assert proc.returncode != 0 and "FloatingPointError: non-finite" in proc.stderr
    crash = n / "checkpoints" / "crash.ckpt"
    assert f"{crash} holds the state from the start of step" in proc.stderr
    assert not (n / "checkpoints" / "last.ckpt").exists()
    assert "the run dir keeps checkpoints/last.ckpt" not in proc.stderr  # it does not exist
    assert "there is no checkpoints/last.ckpt yet" in proc.stderr
    ckpt = torch.load(crash, map_location="cpu", weights_only=False)
    assert _non_finite(ckpt) == []
    assert record(n)["status"] == "failed" and "FloatingPointError" in record(n)["error"]
    # a sane lr from the crash checkpoint: the config's lr is used, not the checkpoint's 1e6
    proc = run(env, "inmp.train", *args, "optim.lr=1e-3", f"ckpt_path={crash}")
    assert "optim.lr changed: 1000000.0 -> 0.001" in proc.stdout + proc.stderr
    assert record(n)["status"] == "completed"
    last = torch.load(n / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["global_step"] == 8 and _non_finite(last) == []
    assert max(g["lr"] for g in last["optimizer_states"][0]["param_groups"]) <= 1e-3


def test_last_ckpt_follows_every_validation_whatever_the_monitor(env, tmp_path):
    import torch

    r = tmp_path / "stuck"
    # mAP@1.0 stays 0 on this budget: no top-k checkpoint after the first validation
    proc = run(
        env,
        "inmp.train",
        *TEACHER,
        "trainer.max_steps=30",
        "trainer.val_check_interval=3",
        "monitor=val/mAP@1.0",
        "monitor_mode=max",
        "+callbacks.fault._target_=tests.helpers.fault_inject.RaiseAt",
        "+callbacks.fault.step=7",
        "+callbacks.fault.kill=true",
        f"hydra.run.dir={r}",
        check=False,
    )
    assert proc.returncode == -9  # killed like kill -9: no Python cleanup ran
    assert [p.name for p in (r / "checkpoints").glob("best-*.ckpt")] == ["best-3.ckpt"]
    last = torch.load(r / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["global_step"] == 6


@pytest.mark.parametrize("sig, rc, how", [("SIGTERM", 143, "preempted"), ("SIGINT", 1, "Ctrl-C")])
def test_a_signal_is_recorded_as_an_interruption_and_sigterm_does_not_exit_0(
    env, tmp_path, sig, rc, how
):
    r = tmp_path / sig
    proc = run(
        env,
        "inmp.train",
        *TEACHER,
        "trainer.max_steps=8",
        "trainer.val_check_interval=3",
        "+callbacks.fault._target_=tests.helpers.fault_inject.RaiseAt",
        "+callbacks.fault.step=4",
        f"+callbacks.fault.signal={sig}",
        f"hydra.run.dir={r}",
        check=False,
    )
    assert proc.returncode == rc  # Lightning's SIGTERMException alone exits 0: "success"
    rec = record(r)
    assert rec["status"] == "failed" and rec["error"].startswith(f"Interrupted: {sig} at step")
    assert how in rec["error"] and "resume with ckpt_path=last" in rec["error"]


def test_a_truncated_last_ckpt_is_named_and_the_run_kept(env, completed, tmp_path):
    import shutil

    r = tmp_path / "R"
    shutil.copytree(completed, r, ignore=shutil.ignore_patterns("failures", "eval*.json"))
    last = r / "checkpoints" / "last.ckpt"
    last.write_bytes(last.read_bytes()[:5000])  # e.g. a copy cut short
    before = hashes(r)
    proc = run(
        env,
        "inmp.train",
        *TEACHER,
        "trainer.max_steps=6",
        "trainer.val_check_interval=3",
        "ckpt_path=last",
        f"hydra.run.dir={r}",
        check=False,
    )
    assert proc.returncode != 0
    assert (
        f"ckpt_path={last} cannot be read" in proc.stderr and "the file is damaged" in proc.stderr
    )
    assert hashes(r) == before


def test_resume_check_names_what_changes_the_model_and_allows_the_rest(tmp_path):
    import torch

    from inmp.jobs.config import check_resume

    old = {
        "stage": "teacher",
        "seed": 0,
        "model": {"head_hidden": 16},
        "optim": {"lr": 1e6},
        "data": {"batch_size": 2, "synthetic": {"gen_workers": 1, "splits": {"train": [0, 3]}}},
    }
    ckpt = tmp_path / "last.ckpt"
    torch.save({"hyper_parameters": {"cfg": old}}, ckpt)
    serving = {
        **old,
        "optim": {"lr": 1e-3},
        "data": {"batch_size": 4, "synthetic": {"gen_workers": 2, "splits": {"train": [0, 3]}}},
        # eval-mode knobs: no weight depends on them
        "model": {"head_hidden": 16, "drivable_weight": 10.0, "safety": {"eval_d_safe": 2.0}},
    }
    assert set(check_resume(ckpt, serving)) == {
        "optim.lr",
        "data.batch_size",
        "data.synthetic.gen_workers",
        "model.drivable_weight",
        "model.safety.eval_d_safe",
    }
    changed = {
        **old,
        "seed": 1,
        "data": {**old["data"], "synthetic": {"gen_workers": 1, "splits": {"train": [0, 5]}}},
    }
    with pytest.raises(ValueError) as err:
        check_resume(ckpt, changed)
    assert "  seed: 0 in the checkpoint, 1 now\n" in str(err.value)
    assert "  data.synthetic.splits.train: [0, 3] in the checkpoint, [0, 5] now" in str(err.value)


def test_a_backup_left_by_a_killed_rerun_is_not_read_as_a_run(tmp_path):
    from inmp.jobs.guard import GUARD_DIR
    from inmp.report.results import find_run_dirs

    (tmp_path / "R" / GUARD_DIR).mkdir(parents=True)
    for d in (tmp_path / "R", tmp_path / "R" / GUARD_DIR):
        (d / "metrics.json").write_text(json.dumps({"status": "completed"}))
    assert find_run_dirs(tmp_path) == [tmp_path / "R"]
