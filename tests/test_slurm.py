"""SLURM: the submitit launcher configs, and teacher.ckpt=auto when ranks come from outside.

Under ``hydra/launcher=slurm`` every SLURM task runs the Hydra job, so ``resolve_teacher`` must
never train a teacher there (one rank would train while the others wait on its lock and
rank 0's DDP waits for them). It reuses a finished one, or fails naming the command that trains
it into the keyed dir; the finished run of that command is then adopted.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf, open_dict

from inmp.jobs import teacher as T
from inmp.jobs.config import conf_dir

_RANK_VARS = ("SLURM_NTASKS", "SLURM_JOB_NAME", "LOCAL_RANK", "WORLD_SIZE", "TORCHELASTIC_RUN_ID")
STUDENT = [
    "experiment=inmp_s",
    "data=synthetic_tiny",
    "model=tiny",
    "trainer.max_steps=3",
    "seed=5",
    "loss.dp=false",
    "data.batch_size=2",
]


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    for var in _RANK_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("INMP_OUTPUT_ROOT", str(tmp_path / "outputs"))
    monkeypatch.setenv("INMP_CACHE_DIR", str(tmp_path / "cache"))
    return monkeypatch


@pytest.fixture
def slurm_tasks(clean_env):
    """This process looks like one of 2 srun tasks. The tests call resolve_teacher without
    ``train``, so a teacher it would train here fails with its own error."""
    clean_env.setenv("SLURM_NTASKS", "2")
    clean_env.setenv("SLURM_JOB_NAME", "inmp")
    return clean_env


def minimal_cfg(tmp_path: Path) -> DictConfig:
    """What resolve_teacher / teacher_config read of a student config."""
    return OmegaConf.create(
        {
            "stage": "student",
            "seed": 5,
            "monitor": "val/mAP@1.0",
            "teacher": {"ckpt": "auto", "seed": 0},
            "data": {"name": "tiny-world", "flow": True, "batch_size": 2},
            "model": {"bev": {"image_size": [32, 88], "use_flow": False}},
            "planner": {"mode": "interactive", "iters": 5},
            "loss": {"lambda_o": 1.0, "lambda_p": 1.0, "dp": False},
            "optim": {"lr": 1e-4},
            "trainer": {"max_steps": 3},
            "paths": {
                "teachers_dir": str(tmp_path / "teachers"),
                "output_dir": str(tmp_path / "job"),
            },
            "run_info": {"overrides": list(STUDENT), "sweep": None, "job_num": 0},
        }
    )


def composed(overrides: list[str]) -> DictConfig:
    """The job config ``python -m inmp.train <overrides>`` runs (paths pinned as the runner
    does)."""
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    with open_dict(cfg):
        cfg.paths.root_dir = cfg.paths.output_dir = "/unused"
        cfg.run_info = {"overrides": list(overrides), "sweep": None, "job_num": 0}
    return cfg


def test_external_world_size_reads_slurm_and_torchrun(clean_env):
    assert T.external_world_size() == 1
    clean_env.setenv("SLURM_NTASKS", "4")
    clean_env.setenv("SLURM_JOB_NAME", "inmp")
    assert T.external_world_size() == 4
    clean_env.setenv("SLURM_JOB_NAME", "interactive")  # salloc shell: Lightning launches itself
    assert T.external_world_size() == 1
    clean_env.setenv("LOCAL_RANK", "0")
    clean_env.setenv("WORLD_SIZE", "3")
    assert T.external_world_size() == 3


def test_unfinished_teacher_under_slurm_fails_with_the_command(slurm_tasks, tmp_path):
    cfg = minimal_cfg(tmp_path)
    with pytest.raises(T.TeacherError) as err:
        T.resolve_teacher(cfg)
    msg = str(err.value)
    tdir = Path(cfg.paths.teachers_dir) / T.teacher_key(cfg)
    assert "deadlock" in msg and str(tdir) in msg
    assert msg.splitlines()[-1].strip() == (
        "python -m inmp.train -m experiment=inmp_t data=synthetic_tiny model=tiny "
        f"trainer.max_steps=3 data.batch_size=2 seed=0 hydra/launcher=slurm hydra.sweep.dir={tdir} "
        "hydra.sweep.subdir=."
    )
    assert not (tdir / T.DONE_FILE).exists()


def test_finished_teacher_is_reused_under_slurm(slurm_tasks, tmp_path):
    cfg = minimal_cfg(tmp_path)
    tdir = Path(cfg.paths.teachers_dir) / T.teacher_key(cfg)
    ckpt = tdir / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"weights")
    (tdir / T.DONE_FILE).write_text(json.dumps({"ckpt": str(ckpt), "key": tdir.name}))
    assert T.resolve_teacher(cfg) == ckpt
    ckpt.unlink()  # a record pointing nowhere is not a finished teacher
    with pytest.raises(T.TeacherError, match="not trained yet"):
        T.resolve_teacher(cfg)


def _fake_teacher_run(command: str) -> tuple[Path, Path]:
    """What running ``command`` leaves in its sweep dir: the run record and a checkpoint."""
    args = shlex.split(command)[4:]  # after "python -m inmp.train -m"
    tdir = Path(next(a.split("=", 1)[1] for a in args if a.startswith("hydra.sweep.dir=")))
    job = [a for a in args if not a.startswith(("hydra.", "hydra/"))]
    cfg = composed(job)
    ckpt = tdir / "checkpoints" / "best-step=3.ckpt"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    ckpt.write_bytes(b"weights")
    rec = {
        "status": "completed",
        "stage": cfg.stage,
        "seed": int(cfg.seed),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    (tdir / "metrics.json").write_text(json.dumps(rec))
    return tdir, ckpt


def test_the_commands_teacher_run_is_adopted(slurm_tasks):
    student = composed(STUDENT)
    with pytest.raises(T.TeacherError) as err:
        T.resolve_teacher(student)
    tdir, ckpt = _fake_teacher_run(str(err.value).splitlines()[-1].strip())
    assert tdir.name == T.teacher_key(student)
    assert T.resolve_teacher(student) == ckpt
    assert json.loads((tdir / T.DONE_FILE).read_text())["ckpt"] == str(ckpt)


def test_a_teacher_run_of_another_config_is_not_adopted(slurm_tasks):
    student = composed(STUDENT)
    with pytest.raises(T.TeacherError) as err:
        T.resolve_teacher(student)
    command = (
        str(err.value)
        .splitlines()[-1]
        .strip()
        .replace("trainer.max_steps=3", "trainer.max_steps=4")
    )
    _fake_teacher_run(command)
    with pytest.raises(T.TeacherError, match="another config"):
        T.resolve_teacher(student)


def test_slurm_launcher_gives_each_job_one_node_two_gpus_two_tasks(clean_env, tmp_path):
    """The sbatch script submitit would submit (a stub srun stands in for the cluster)."""
    import submitit
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")
    (bin_dir / "srun").chmod(0o755)
    clean_env.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")

    def sbatch(partition: str | None) -> str:
        if partition:
            clean_env.setenv("SLURM_PARTITION", partition)
        else:
            clean_env.delenv("SLURM_PARTITION", raising=False)
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            cfg = compose(
                "train",
                overrides=["hydra/launcher=slurm", f"hydra.sweep.dir={tmp_path}/sw"],
                return_hydra_config=True,
            )
        p = OmegaConf.to_container(cfg.hydra.launcher, resolve=True)
        assert p.pop("_target_").endswith("SlurmLauncher")
        ex = submitit.AutoExecutor(folder=p.pop("submitit_folder"), cluster="slurm")
        base = set(OmegaConf.structured(BaseQueueConf).keys())
        ex.update_parameters(
            **{k if k in base else f"slurm_{k}": v for k, v in p.items() if k != "max_num_timeout"}
        )
        return ex._executor._make_submission_file_text("python -m inmp.train", "uid")

    text = sbatch("gpu-long")
    for line in (
        "--nodes=1",
        "--gpus-per-node=2",
        "--ntasks-per-node=2",
        "--partition=gpu-long",
        f"--output={tmp_path}/sw/.submitit/%j/",
    ):
        assert f"#SBATCH {line}" in text
    assert "srun" in text.split("# command")[1]  # srun starts one process per task
    assert "--partition" not in sbatch(None)


@pytest.mark.slow
def test_local_launcher_runs_a_seed_sweep(tmp_path):
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("WANDB", *_RANK_VARS, "MASTER_"))
    }
    env.update(
        INMP_OUTPUT_ROOT=str(tmp_path / "outputs"),
        INMP_CACHE_DIR=str(tmp_path / "cache"),
        OMP_NUM_THREADS="1",
        HYDRA_FULL_ERROR="1",
        HOME=str(tmp_path),
    )
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable,
        "-m",
        "inmp.train",
        "-m",
        "hydra/launcher=local",
        "experiment=inmp_s_nd",
        "data=synthetic_tiny",
        "model=tiny",
        "logger=csv",
        "trainer.max_steps=2",
        "trainer.val_check_interval=2",
        "data.batch_size=2",
        "data.num_workers=0",
        "trainer.limit_val_batches=2",
        "seed=0,1",
        f"hydra.sweep.dir={sweep}",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    for job, seed in (("0", 0), ("1", 1)):
        rec = json.loads((sweep / job / "metrics.json").read_text())
        assert rec["status"] == "completed" and rec["seed"] == seed
        assert rec["job_num"] == int(job) and f"seed={seed}" in rec["overrides"]
        assert rec["metrics"]["val/loss"] > 0
    logs = list((sweep / ".submitit").glob("*/*_0_log.out"))
    assert len(logs) == 2  # each job went through its own submitit job


def test_a_bad_teacher_checkpoint_gets_one_teacher_error(tmp_path):
    cfg = minimal_cfg(tmp_path)
    with pytest.raises(T.TeacherError, match=r"teacher.ckpt=.*missing.ckpt does not exist; use"):
        T.check_teacher_checkpoint(tmp_path / "missing.ckpt", cfg)
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(T.TeacherError, match=r"teacher.ckpt=.*bad.ckpt cannot be read"):
        T.check_teacher_checkpoint(bad, cfg)


def test_the_teacher_key_follows_the_teachers_loss_not_the_students(tmp_path):
    """Every loss field the teacher trains with changes its key; distillation fields do not."""
    base = minimal_cfg(tmp_path)
    key = T.teacher_key(base)
    for field, value, changes in (
        ("cls_loss", "hard_negative", True),
        ("lambda_depth", 0.0, True),
        ("lambda_p", 2.0, True),
        ("dp", True, False),
        ("lambda_dp", 3.0, False),
        ("distill_temperature", 2.0, False),
    ):
        cfg = base.copy()
        with open_dict(cfg):
            cfg.loss[field] = value
        assert (T.teacher_key(cfg) != key) is changes, field
    # the eval-mode knobs change no weight: the teacher is the same; a trained field is not
    with open_dict(base):
        base.model.safety = {"d_safe": 1.0}
    key = T.teacher_key(base)
    for field, value, changes in (
        ("drivable_weight", 10.0, False),
        ("eval_goal_weight", 3.0, False),
        ("safety", {"d_safe": 1.0, "eval_d_safe": 2.0, "eval_d_actors": 2.0}, False),
        ("safety", {"d_safe": 2.0}, True),
    ):
        cfg = base.copy()
        with open_dict(cfg):
            cfg.model[field] = value
        assert (T.teacher_key(cfg) != key) is changes, field
