"""One training job, from a composed config to a run record (used by ``inmp.train``).

Rank 0 resolves everything that must be decided once per job (output dir, teacher checkpoint,
wandb mode, tags) into a resolved config saved in the job dir; DDP children re-run exactly that
file (``inmp.lit.ddp``), so every rank of job i runs job i's config.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict

from inmp.jobguard import (
    RunDirGuard,
    check_config_values,
    check_resume,
    describe_interrupt,
    failure_info,
    failure_path,
    interrupt_signal,
)
from inmp.lit.ddp import JobScopedDDPStrategy, finish_job, is_ddp_child
from inmp.lit.guards import CRASH_FLAG
from inmp.record import RECORD_FILE, write_record

log = logging.getLogger(__name__)

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"
STAGES = ("teacher", "student", "baseline")
DISTILL_TOGGLES = ("do", "dp", "df")


class ConfigError(ValueError):
    """A config value that cannot work; the message names the key and the fix."""


def run_from_hydra(cfg: DictConfig) -> float | None:
    """Hydra entry: pin the job's output dir and overrides, then run the job."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    cfg = cfg.copy()
    with open_dict(cfg):
        cfg.paths.output_dir = hc.runtime.output_dir
        cfg.paths.root_dir = hc.runtime.cwd
        for key in ("output_root", "cache_dir"):
            cfg.paths[key] = str(Path(hc.runtime.cwd, str(cfg.paths[key])).resolve())
        multirun = str(hc.mode) == "RunMode.MULTIRUN"
        cfg.run_info = {
            "overrides": list(hc.overrides.task),
            "sweep": Path(hc.sweep.dir).name if multirun else None,
            "job_num": int(hc.job.num) if multirun else 0,
        }
    # Left unresolved on purpose: a teacher trained from inside this job re-points
    # paths.output_dir, and its checkpoint / logger dirs must follow.
    metrics = run_job(cfg)
    if not multirun and metrics:
        final_report(cfg, Path(hc.runtime.output_dir), metrics)
    value = metrics.get(str(cfg.monitor)) if metrics else None
    return float(value) if value is not None else None


def final_report(cfg: DictConfig, out: Path, metrics: dict) -> None:
    """A single run (e.g. the main job) ends with a closed-loop evaluation of its checkpoint on
    held-out seeds (``final_eval``; ``inmp.evaluate`` writes ``eval.json``) and the targets
    report of ``inmp.targets``. Sweeps skip both: evaluate a sweep dir with ``inmp.evaluate``."""
    import subprocess
    import sys

    from inmp.targets import merge_metrics, report

    fe = cfg.get("final_eval") or {}
    episodes = int(fe.get("closed_loop_episodes", 0) or 0)
    closed = None
    if episodes > 0 and cfg.stage in ("student", "teacher", "baseline"):
        # the final weights (last.ckpt), not the best-by-monitor checkpoint of the run dir
        cmd = [
            sys.executable,
            "-m",
            "inmp.evaluate",
            f"ckpt={out / 'checkpoints' / 'last.ckpt'}",
            "eval=closed_loop",
            f"closed_loop.episodes={episodes}",
            f"closed_loop.seed_start={int(fe.seed_start)}",
            "wandb=off",
            f"hydra.run.dir={out / 'final_eval'}",
        ]
        print(f"[inmp] final closed-loop evaluation: {' '.join(cmd[1:])}", flush=True)
        if subprocess.run(cmd).returncode == 0:
            rec = json.loads((out / "eval.json").read_text())
            closed = rec.get("metrics") or {}
        else:
            print(
                "[inmp] the final closed-loop evaluation failed; the run itself is complete "
                "(rerun the command above)",
                flush=True,
            )
    lines = [
        f"[inmp] targets ({cfg.experiment_name}; open loop: val split"
        + (
            f", closed loop: {episodes} held-out episodes from seed {int(fe.seed_start)})"
            if closed is not None
            else ")"
        )
    ]
    lines += ["[inmp]   " + line for line in report(merge_metrics(metrics, closed))]
    print("\n".join(lines), flush=True)


def run_child(config_path: str) -> None:
    """A DDP rank > 0: run the job's saved, fully resolved config."""
    run_job(OmegaConf.load(config_path))


def check_config(cfg: DictConfig) -> None:
    """Reject configs that cannot mean anything, before any work starts."""
    check_config_values(cfg, ConfigError)
    if cfg.stage not in STAGES:
        raise ConfigError(
            f"stage={cfg.stage!r} is unknown; use one of {STAGES} (set by experiment=...)"
        )
    if cfg.stage == "teacher":
        on = [t for t in DISTILL_TOGGLES if cfg.loss.get(t)]
        if on:
            raise ConfigError(
                f"loss.{on[0]}=true is a distillation term, but experiment={cfg.experiment_name} "
                "trains the teacher (INMP-T), which has no teacher to distil from. Drop the "
                f"override, or use experiment=inmp_s to train a distilled student."
            )
        if not cfg.model.get("use_flow", False) or not cfg.data.get("flow", False):
            raise ConfigError(
                "the teacher needs optical flow: set model.use_flow=true and data.flow=true"
            )
    if cfg.stage == "student" and distills(cfg) and cfg.teacher.ckpt is None:
        raise ConfigError(
            "this student has distillation terms on (loss.do/dp/df) but teacher.ckpt=null; set "
            "teacher.ckpt=auto (train or reuse one) or a TeacherModule checkpoint path, or use "
            "experiment=inmp_s_nd for a student without distillation"
        )
    devices = _num_devices(OmegaConf.to_container(cfg.trainer, resolve=True))
    world = devices * int(cfg.trainer.get("num_nodes", 1) or 1)
    if int(cfg.data.batch_size) % world:
        raise ConfigError(
            f"data.batch_size={cfg.data.batch_size} is the global batch size and must divide by "
            f"the world size {world} (trainer.devices x trainer.num_nodes); "
            f"use a multiple of {world}"
        )
    if distills(cfg) and not cfg.data.get("flow", False):
        raise ConfigError("distillation runs the teacher, which needs flow: set data.flow=true")


def distills(cfg: DictConfig) -> bool:
    return cfg.stage == "student" and any(bool(cfg.loss.get(t)) for t in DISTILL_TOGGLES)


@dataclass
class _Job:
    """What a job has built so far (a failure is recorded with whatever exists)."""

    cfg: DictConfig
    trainer: L.Trainer | None = None
    metrics: dict = field(default_factory=dict)


def run_job(cfg: DictConfig) -> dict:
    """Train, validate and record one job; returns the final validation metrics.

    Every failure, also one before the trainer exists, leaves a record (error + traceback in
    ``metrics.json`` and ``train.log``); a failure in a dir that holds a completed run leaves
    that run as it was and records itself under ``failures/`` (``inmp.jobguard``)."""
    out = Path(str(cfg.paths.output_dir))
    out.mkdir(parents=True, exist_ok=True)
    child = is_ddp_child()
    writes = not child and _launch_rank() == 0  # the process that owns the run dir's files
    guard = RunDirGuard(out)
    if writes:
        guard.protect()
    job = _Job(cfg)
    failed = True
    try:
        _train(job, out, child)
        failed = False
    except BaseException as exc:
        _record_failure(job, out, guard, exc, writes)
        if (
            interrupt_signal(exc) == "SIGTERM"
        ):  # exit 143, not Lightning's 0: the job did not finish
            raise SystemExit(143) from exc
        raise
    finally:
        if job.trainer is not None:
            finish_job(job.trainer.strategy)
        finish_wandb(failed)
    world_size = job.trainer.world_size if job.trainer is not None else 1
    if writes and job.trainer.global_rank == 0:
        write_record(out, job.cfg, metrics=job.metrics, world_size=world_size, status="completed")
        guard.discard()
    if not child:
        _print_summary(job.cfg, out, job.metrics, world_size)
    return job.metrics


def _train(job: _Job, out: Path, child: bool) -> None:
    cfg = job.cfg
    check_config(cfg)
    resume = _resume_path(cfg, out)
    if resume and not child:
        check_resume(resume, OmegaConf.to_container(cfg, resolve=True), ConfigError)
    if not child:
        cfg = job.cfg = _prepare_rank0(cfg, out, resumed=resume is not None)
    L.seed_everything(int(cfg.seed), workers=True)
    torch.set_float32_matmul_precision("high")

    from inmp.lit import build_module

    datamodule = instantiate(cfg.data, _convert_="all")
    module = build_module(cfg)
    trainer = job.trainer = _build_trainer(cfg, out / ".ddp" / "config.yaml")
    trainer.fit(module, datamodule=datamodule, ckpt_path=resume)
    # the final weights always go to disk, also when the last step is not a validation step
    trainer.save_checkpoint(out / "checkpoints" / "last.ckpt")
    val = trainer.validate(module, datamodule=datamodule, verbose=False)
    job.metrics = {k: float(v) for k, v in (val[0] if val else {}).items()}
    _write_rank_marker(out, trainer, cfg)


def _record_failure(
    job: _Job, out: Path, guard: RunDirGuard, exc: BaseException, writes: bool
) -> None:
    """Keep what can be kept (crash.ckpt, the completed run) and write the failure record."""
    trainer = job.trainer
    if (
        trainer is not None
        and trainer.global_rank == 0
        and trainer.lightning_module is not None
        and trainer.global_step
        and not getattr(exc, CRASH_FLAG, False)
    ):
        try:
            trainer.save_checkpoint(out / "checkpoints" / "crash.ckpt")
        except Exception as save_exc:  # noqa: BLE001 -- the record below matters more
            log.error("could not write crash.ckpt: %s", save_exc)
    info = failure_info(exc)
    if sig := interrupt_signal(exc):
        info["error"] = describe_interrupt(sig, trainer.global_step if trainer else None, out)
    log.error("job failed: %s\n%s", info["error"], info["traceback"])
    if not writes or (trainer is not None and trainer.global_rank != 0):
        return
    name = failure_path(out).relative_to(out) if guard.active else RECORD_FILE
    world_size = trainer.world_size if trainer is not None else 1
    path = write_record(
        out,
        job.cfg,
        metrics={},
        world_size=world_size,
        status="failed",
        error=info["error"],
        extra={"traceback": info["traceback"]},
        name=name,
    )
    if guard.active:
        guard.restore()
        log.error(
            "%s keeps its completed run (metrics.json, csv/, .hydra/, checkpoints/); "
            "this failure is recorded in %s",
            out,
            path,
        )


def _launch_rank() -> int:
    """This process's rank when ranks were started outside Lightning (SLURM, torchrun)."""
    for var in ("RANK", "SLURM_PROCID"):
        if os.environ.get(var, "").isdigit():
            return int(os.environ[var])
    return 0


def finish_wandb(failed: bool) -> None:
    """End this job's wandb run, so the next job in the process (the student after an
    auto-trained teacher, job i+1 of a sweep) starts its own instead of logging into it."""
    wandb = sys.modules.get("wandb")
    if wandb is not None and getattr(wandb, "run", None) is not None:
        wandb.finish(exit_code=1 if failed else 0)


def _prepare_rank0(cfg: DictConfig, out: Path, resumed: bool = False) -> DictConfig:
    """Decide once per job what every rank must share, and save it for the DDP children."""
    from inmp.lit.teacher import resolve_teacher

    cfg = cfg.copy()
    with open_dict(cfg):
        if "run_info" not in cfg:
            cfg.run_info = {"overrides": [], "sweep": None, "job_num": 0}
        if distills(cfg):
            cfg.teacher.ckpt = str(resolve_teacher(cfg))
        if "wandb" in cfg.get("logger", {}):
            _configure_wandb(cfg, out, resumed)
    path = out / ".ddp" / "config.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, path, resolve=True)
    return cfg


def _configure_wandb(cfg: DictConfig, out: Path, resumed: bool) -> None:
    """Offline under the job dir unless an API key is available; group = sweep, tags = toggles;
    a resumed job continues its run (the id kept in ``<job>/wandb/run_id``), a fresh one gets
    a new id."""
    wandb_offline_without_key()
    w = cfg.logger.wandb
    w.group, w.name, w.tags = wandb_identity(cfg)
    id_file = out / "wandb" / "run_id"
    if not (resumed and id_file.is_file()):
        import secrets

        id_file.parent.mkdir(parents=True, exist_ok=True)
        id_file.write_text(secrets.token_hex(6))  # wandb ids: [a-z0-9]
    w.id = id_file.read_text().strip()
    w.resume = "allow"


def wandb_identity(cfg) -> tuple[str, str, list[str]]:
    """(group, name, tags) of a training job's wandb run: group = the sweep (else the experiment),
    name = ``<experiment>-<job num>``, tags = stage, planner mode and distillation toggles. ``cfg``
    is a job config, as a DictConfig or the plain dict a checkpoint keeps."""
    w = (cfg.get("logger") or {}).get("wandb") or {}
    info = cfg.get("run_info") or {}
    group = w.get("group") or info.get("sweep") or cfg["experiment_name"]
    loss = cfg["loss"]
    toggles = [f"{'' if loss.get(t) else 'no-'}L_{t.upper()}" for t in DISTILL_TOGGLES]
    tags = (
        [t for t in (w.get("tags") or []) if t not in toggles]
        + [cfg["stage"], str(cfg["planner"]["mode"])]
        + (toggles if cfg["stage"] == "student" else [])
    )
    return group, f"{cfg['experiment_name']}-{info.get('job_num', 0)}", list(dict.fromkeys(tags))


def wandb_offline_without_key() -> None:
    """wandb offline (under the job dir; ``wandb sync`` later) unless WANDB_MODE is set or an API
    key is available, so a machine without an account never waits on the network."""
    if "WANDB_MODE" not in os.environ and not _wandb_key_available():
        os.environ["WANDB_MODE"] = "offline"


def _wandb_key_available() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    return netrc.is_file() and "api.wandb.ai" in netrc.read_text(errors="ignore")


def _build_trainer(cfg: DictConfig, child_config: Path) -> L.Trainer:
    tcfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    loggers = [instantiate(c) for c in (cfg.get("logger") or {}).values()]
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values()]
    if tcfg.get("strategy") == "ddp" and _num_devices(tcfg) > 1:
        tcfg["strategy"] = JobScopedDDPStrategy(
            child_config=child_config, find_unused_parameters=True
        )
    tcfg.pop("_target_", None)
    if tcfg.get("accelerator") == "cpu":
        tcfg["sync_batchnorm"] = False  # torch's SyncBatchNorm is GPU-only; gloo runs plain BN
    tcfg["default_root_dir"] = cfg.paths.output_dir
    return L.Trainer(**tcfg, logger=loggers or False, callbacks=callbacks)


def _num_devices(tcfg: dict) -> int:
    d = tcfg.get("devices", 1)
    if isinstance(d, int):
        return d if d > 0 else max(torch.cuda.device_count(), 1)
    if isinstance(d, (list, tuple)):
        return len(d)
    return 2 if str(d) == "auto" and torch.cuda.device_count() > 1 else 1


def _resume_path(cfg: DictConfig, out: Path) -> str | None:
    ckpt = cfg.get("ckpt_path")
    if ckpt is None:
        return None
    if str(ckpt) == "last":
        last = out / "checkpoints" / "last.ckpt"
        if not last.is_file():
            log.warning("ckpt_path=last but %s does not exist yet: starting from scratch", last)
            return None
        return str(last)
    if not Path(ckpt).is_file():
        raise ConfigError(f"ckpt_path={ckpt} does not exist; give a .ckpt file, 'last' or null")
    return str(ckpt)


def _write_rank_marker(out: Path, trainer: L.Trainer, cfg: DictConfig) -> None:
    """``.ddp/rank<r>.json``: which process ran which job config (the DDP proof in the tests)."""
    marker = {
        "rank": trainer.global_rank,
        "world_size": trainer.world_size,
        "pid": os.getpid(),
        "seed": int(cfg.seed),
        "loss": OmegaConf.to_container(cfg.loss, resolve=True),
        "global_step": trainer.global_step,
    }
    path = out / ".ddp" / f"rank{trainer.global_rank}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(marker))


def _print_summary(cfg: DictConfig, out: Path, metrics: dict, world_size: int) -> None:
    keys = [k for k in metrics if k.startswith("val/")]
    lines = [f"[inmp] {cfg.experiment_name} finished (world size {world_size}); outputs: {out}"]
    lines += [f"[inmp]   {k} = {metrics[k]:.4f}" for k in sorted(keys)]
    print("\n".join(lines), flush=True)
