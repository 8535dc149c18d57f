"""Finding the frozen teacher INMP-T for a student run (``teacher.ckpt``).

``auto`` keys the teacher by everything that shapes it — the data, the network preset, the
planner, the teacher's loss terms and weights, optimiser, steps and seed — and keeps it under
``paths.teachers_dir/<key>``. The first job that needs it trains it while holding a file lock;
jobs that ask at the same time wait and then reuse it. A teacher dir killed mid-training is
resumed from its last checkpoint. An explicit path is checked for kind and compatibility.

When the ranks come from outside Lightning (SLURM tasks, torchrun), every rank runs the job
and cannot train the teacher in it: ``auto`` then only reuses a finished teacher, and otherwise
fails naming the command (``train_first_command``) that trains it into its keyed dir first.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shlex
from collections.abc import Callable
from pathlib import Path

from filelock import FileLock
from omegaconf import DictConfig, OmegaConf, open_dict

from inmp.jobs.checkpoint import CheckpointError, last_or_best, read_checkpoint
from inmp.jobs.config import EVAL_ONLY_KEYS, conf_dir, config_diff, without_keys
from inmp.jobs.legacy import upgrade
from inmp.jobs.record import RECORD_FILE, read_record
from inmp.model.transfer import STUDENT_TERMS

log = logging.getLogger(__name__)

DONE_FILE = "TEACHER_DONE.json"
# keys of the data config that change how batches are served, not what the teacher learns
_DATA_SERVING_KEYS = (
    "batch_size",
    "num_workers",
    "cache_dir",
    "pin_memory",
    "persistent_workers",
    "flow",
)
# student overrides that the teacher run must not get (distillation, its own seed, the experiment)
_STUDENT_ONLY = (
    "experiment",
    "seed",
    "ckpt_path",
    "teacher",
    "model.bev.use_flow",
    "data.flow",
    "loss.do",
    "loss.dp",
    "loss.df",
    "loss.lambda_d",
    "loss.lambda_do",
    "loss.lambda_dp",
    "loss.lambda_df",
    "loss.distill_temperature",
)


# model terms only a student has (E_x: inmp.model.interaction, E_h: inmp.model.ego_history,
# E_m: inmp.model.route_ahead)
STUDENT_ONLY_MODEL = tuple(STUDENT_TERMS)


class TeacherError(ValueError):
    """The teacher checkpoint is missing, of the wrong kind or incompatible with the student."""


def _group_node(group: str, name: str) -> DictConfig:
    """conf/<group>/<name>.yaml where Hydra puts it: at the root (``# @package _global_``) or
    under its group's key."""
    text = (conf_dir() / group / f"{name}.yaml").read_text()
    node = OmegaConf.create(text)
    if text.lstrip().startswith("# @package _global_"):
        return node
    return OmegaConf.create({group: node})


def teacher_config(cfg: DictConfig) -> DictConfig:
    """The INMP-T config matching a student config: the student's, plus experiment/inmp_t."""
    # experiment/inmp_t.yaml as Hydra would apply it on top of this config: its defaults list
    # (override /distill: no_teacher) first, then its own keys
    exp = OmegaConf.load(conf_dir() / "experiment" / "inmp_t.yaml")
    with open_dict(exp):
        defaults = exp.pop("defaults", [])
    groups = [
        _group_node(k.removeprefix("override /"), v) for d in defaults for k, v in dict(d).items()
    ]
    tcfg = OmegaConf.merge(cfg, *groups, exp)
    with open_dict(tcfg):
        # E_x, E_h and E_m are the student's (STUDENT_ONLY_MODEL): a teacher serves students with
        # and without them, whose E_x / E_h / E_m start at zero energy (inmp.model.transfer)
        for key in STUDENT_ONLY_MODEL:
            if key in tcfg.model:
                tcfg.model[key].hidden = 0
        tcfg.seed = int(cfg.teacher.seed)
        tcfg.ckpt_path = "last"
        tcfg.monitor = cfg.monitor
        tcfg.run_info = {
            "overrides": ["(teacher for)"] + list(cfg.run_info.get("overrides", [])),
            "sweep": "teachers",
            "job_num": 0,
        }
        tcfg.paths.output_dir = str(Path(cfg.paths.teachers_dir) / teacher_key(cfg))
    return tcfg


def _model_sans_flow(model: dict) -> dict:
    """The model config less ``bev.use_flow`` and ``STUDENT_ONLY_MODEL`` (the fields teacher and
    student differ in) and the eval-only keys (``EVAL_ONLY_KEYS``: no weight depends on them)."""
    eval_only = tuple(k.removeprefix("model.") for k in EVAL_ONLY_KEYS)
    return without_keys(model, ("bev.use_flow", *STUDENT_ONLY_MODEL, *eval_only))


def teacher_key(cfg: DictConfig) -> str:
    """Hash of what determines the teacher (student-only knobs excluded)."""
    data = {
        k: v
        for k, v in OmegaConf.to_container(cfg.data, resolve=True).items()
        if k not in _DATA_SERVING_KEYS
    }
    model = _model_sans_flow(OmegaConf.to_container(cfg.model, resolve=True))
    # every term the teacher trains with (L_O, L_P, L_DEPTH and their settings)
    loss = {
        k: v
        for k, v in OmegaConf.to_container(cfg.loss, resolve=True).items()
        if f"loss.{k}" not in _STUDENT_ONLY
    }
    blob = {
        "data": data,
        "model": model,
        "planner": OmegaConf.to_container(cfg.planner, resolve=True),
        "loss": loss,
        "optim": OmegaConf.to_container(cfg.optim, resolve=True),
        "max_steps": cfg.trainer.get("max_steps"),
        "seed": int(cfg.teacher.seed),
    }
    return hashlib.sha1(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:12]


def resolve_teacher(cfg: DictConfig, train: Callable[[DictConfig], dict] | None = None) -> Path:
    """Path of a usable teacher checkpoint for this student config, training it with
    ``train(teacher_cfg)`` (``inmp.jobs.run.run_job``) if none is finished; without ``train`` a
    missing teacher is an error."""
    spec = cfg.teacher.ckpt
    if spec is None:
        raise TeacherError("teacher.ckpt is null but this student distils; set auto or a path")
    if str(spec) != "auto":
        path = Path(str(spec))
        check_teacher_checkpoint(path, cfg)
        return path
    tcfg = teacher_config(cfg)
    tdir = Path(tcfg.paths.output_dir)
    tdir.mkdir(parents=True, exist_ok=True)
    with FileLock(str(tdir) + ".lock"):
        path = _finished_teacher(tdir)
        if path is not None:
            return path
        ranks = external_world_size()
        if ranks > 1:
            raise TeacherError(
                f"teacher.ckpt=auto: the teacher for this data + model config is not trained yet "
                f"({tdir}), and this job's {ranks} ranks were started outside Lightning (SLURM "
                "tasks / torchrun), so every rank runs it: one would train the teacher while the "
                "others wait on its lock and rank 0's DDP waits for them (deadlock). Train the "
                f"teacher first, then rerun this job unchanged:\n  {train_first_command(cfg, tdir)}"
            )
        if train is None:
            raise TeacherError(f"teacher.ckpt=auto: no finished teacher in {tdir}, and no train")
        log.info("training the teacher once into %s", tdir)
        train(tcfg)
        path = _teacher_checkpoint(tdir)
        (tdir / DONE_FILE).write_text(json.dumps({"ckpt": str(path), "key": tdir.name}))
        return path


def external_world_size() -> int:
    """Ranks started outside Lightning: SLURM_NTASKS under srun, WORLD_SIZE under a launcher
    that sets LOCAL_RANK (torchrun); 1 otherwise. ``inmp.jobs.ddp`` clears its own LOCAL_RANK
    after every job, so one seen here was set from outside."""
    from lightning.fabric.plugins.environments import SLURMEnvironment

    if SLURMEnvironment.detect():
        return int(os.environ.get("SLURM_NTASKS", "1"))
    if "LOCAL_RANK" in os.environ:
        return int(os.environ.get("WORLD_SIZE", "1"))
    return 1


def train_first_command(cfg: DictConfig, tdir: Path) -> str:
    """The SLURM command that trains this student's teacher into ``tdir``, where ``auto`` finds
    it."""
    keep = [o for o in cfg.run_info.get("overrides", []) if not _student_only(o)]
    args = [
        "experiment=inmp_t",
        *keep,
        f"seed={int(cfg.teacher.seed)}",
        "hydra/launcher=slurm",
        f"hydra.sweep.dir={tdir}",
        "hydra.sweep.subdir=.",
    ]
    return "python -m inmp.train -m " + " ".join(shlex.quote(a) for a in args)


def _student_only(override: str) -> bool:
    key = override.split("=", 1)[0].lstrip("+~")
    return key in _STUDENT_ONLY or key.startswith(("teacher.", "hydra.", "hydra/"))


def _finished_teacher(tdir: Path) -> Path | None:
    """The checkpoint of a finished teacher in ``tdir``: its TEACHER_DONE.json, else the
    completed run record of ``train_first_command`` (adopted once its config proves to give
    this key); None when there is none."""
    done = tdir / DONE_FILE
    if done.is_file():
        path = Path(json.loads(done.read_text())["ckpt"])
        if path.is_file():
            log.info("reusing teacher %s", path)
            return path
        log.warning("teacher record %s points at a missing checkpoint: retraining", done)
        return None
    record = tdir / RECORD_FILE
    rec = read_record(tdir)
    if rec.get("status") != "completed" or rec.get("stage") != "teacher":
        return None
    run_cfg = OmegaConf.create(rec["config"])
    with open_dict(run_cfg):
        run_cfg.teacher.seed = int(rec["seed"])  # a teacher run trains with its own seed
    if teacher_key(run_cfg) != tdir.name:
        raise TeacherError(
            f"{record} is a teacher trained with another config than this student needs (its "
            f"key is {teacher_key(run_cfg)}, not {tdir.name}); move {tdir} away and train it "
            "again with the same data / model / planner / optim / trainer.max_steps overrides"
        )
    path = _teacher_checkpoint(tdir)
    done.write_text(json.dumps({"ckpt": str(path), "key": tdir.name}))
    log.info("adopting the finished teacher run %s", tdir)
    return path


def _teacher_checkpoint(tdir: Path) -> Path:
    """The final (else best) checkpoint a teacher run left in ``tdir`` (``last_or_best``)."""
    try:
        return last_or_best(tdir / "checkpoints")
    except CheckpointError:
        raise TeacherError(
            f"teacher training wrote no checkpoint under {tdir}/checkpoints"
        ) from None


def check_teacher_checkpoint(path: Path, cfg: DictConfig) -> None:
    """One clear error if ``path`` is not a TeacherModule checkpoint fitting this student."""
    try:
        ckpt = read_checkpoint(path)
    except CheckpointError as exc:  # missing, corrupt, or not from python -m inmp.train
        raise TeacherError(
            f"teacher.{str(exc).split(';')[0]}; use teacher.ckpt=auto to train one, or the path "
            "of a checkpoints/*.ckpt written by experiment=inmp_t"
        ) from None
    hp = ckpt["hyper_parameters"]["cfg"]
    if hp.get("stage") != "teacher":
        raise TeacherError(
            f"teacher.ckpt={path} is a {hp.get('stage', 'unknown')!r} checkpoint, not a teacher "
            "(experiment=inmp_t)"
        )
    mine = _model_sans_flow(OmegaConf.to_container(cfg.model, resolve=True))
    diff = list(config_diff(_model_sans_flow(upgrade(hp).get("model", {})), mine))
    if diff:
        raise TeacherError(
            f"teacher.ckpt={path} was trained with a different model config (differs in "
            f"model.{', model.'.join(diff)}); L_DF and L_DP need the same BEV grid and candidates: "
            "use teacher.ckpt=auto or a teacher trained with the same model preset"
        )
