"""Finding the frozen teacher INMP-T for a student run (``teacher.ckpt``).

``auto`` keys the teacher by everything that shapes it — the data, the network preset, the
planner, the teacher's loss weights, optimiser, steps and seed — and keeps it under
``paths.teachers_dir/<key>``. The first job that needs it trains it while holding a file lock;
jobs that ask at the same time wait and then reuse it. A teacher dir killed mid-training is
resumed from its last checkpoint. An explicit path is checked for kind and compatibility.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import torch
from filelock import FileLock
from omegaconf import DictConfig, OmegaConf, open_dict

log = logging.getLogger(__name__)

DONE_FILE = "TEACHER_DONE.json"
# keys of the data config that change how batches are served, not what the teacher learns
_DATA_SERVING_KEYS = ("batch_size", "num_workers", "cache_dir", "pin_memory", "persistent_workers",
                      "flow")


class TeacherError(ValueError):
    """The teacher checkpoint is missing, of the wrong kind or incompatible with the student."""


def teacher_config(cfg: DictConfig) -> DictConfig:
    """The INMP-T config matching a student config: the student's, plus experiment/inmp_t."""
    from inmp.runner import CONF_DIR

    tcfg = OmegaConf.merge(cfg, OmegaConf.load(CONF_DIR / "experiment" / "inmp_t.yaml"))
    with open_dict(tcfg):
        tcfg.seed = int(cfg.teacher.seed)
        tcfg.ckpt_path = "last"
        tcfg.monitor = cfg.monitor
        tcfg.run_info = {"overrides": ["(teacher for)"] + list(cfg.run_info.get("overrides", [])),
                         "sweep": "teachers", "job_num": 0}
        tcfg.paths.output_dir = str(Path(cfg.paths.teachers_dir) / teacher_key(cfg))
    return tcfg


def teacher_key(cfg: DictConfig) -> str:
    """Hash of what determines the teacher (student-only knobs excluded)."""
    data = {k: v for k, v in OmegaConf.to_container(cfg.data, resolve=True).items()
            if k not in _DATA_SERVING_KEYS}
    model = {k: v for k, v in OmegaConf.to_container(cfg.model, resolve=True).items()
             if k != "use_flow"}
    loss = {k: cfg.loss[k] for k in ("lambda_o", "lambda_p") if k in cfg.loss}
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


def resolve_teacher(cfg: DictConfig) -> Path:
    """Path of a usable teacher checkpoint for this student config (training it if needed)."""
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
        done = tdir / DONE_FILE
        if done.is_file():
            path = Path(json.loads(done.read_text())["ckpt"])
            if path.is_file():
                log.info("reusing teacher %s", path)
                return path
            log.warning("teacher record %s points at a missing checkpoint: retraining", done)
        log.info("training the teacher once into %s", tdir)
        from inmp.runner import run_job

        run_job(tcfg)
        path = best_or_last(tdir / "checkpoints")
        done.write_text(json.dumps({"ckpt": str(path), "key": tdir.name}))
        return path


def best_or_last(ckpt_dir: Path) -> Path:
    best = sorted(ckpt_dir.glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    if best:
        return best[-1]
    last = ckpt_dir / "last.ckpt"
    if last.is_file():
        return last
    raise TeacherError(f"teacher training wrote no checkpoint under {ckpt_dir}")


def check_teacher_checkpoint(path: Path, cfg: DictConfig) -> None:
    """One clear error if ``path`` is not a TeacherModule checkpoint fitting this student."""
    if not path.is_file():
        raise TeacherError(
            f"teacher.ckpt={path} does not exist; use teacher.ckpt=auto to train one, or the "
            "path of a checkpoints/*.ckpt written by experiment=inmp_t"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # corrupt or not a torch file
        raise TeacherError(f"teacher.ckpt={path} cannot be read ({exc}); retrain with teacher.ckpt=auto")
    hp = ckpt.get("hyper_parameters", {}).get("cfg", {})
    if hp.get("stage") != "teacher":
        raise TeacherError(
            f"teacher.ckpt={path} is a {hp.get('stage', 'unknown')!r} checkpoint, not a teacher "
            "(experiment=inmp_t)"
        )
    mine = {k: v for k, v in OmegaConf.to_container(cfg.model, resolve=True).items() if k != "use_flow"}
    theirs = {k: v for k, v in hp.get("model", {}).items() if k != "use_flow"}
    diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if diff:
        raise TeacherError(
            f"teacher.ckpt={path} was trained with a different model config (differs in "
            f"model.{', model.'.join(diff)}); L_DF and L_DP need the same BEV grid and candidates: "
            "use teacher.ckpt=auto or a teacher trained with the same model preset"
        )
