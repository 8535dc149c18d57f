"""One training job, from a composed config to a run record (used by ``inmp.train``).

Rank 0 resolves everything that must be decided once per job (output dir, teacher checkpoint,
wandb mode, tags) into a resolved config saved in the job dir; DDP children re-run exactly that
file (``inmp.jobs.ddp``), so every rank of job i runs job i's config.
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

from inmp.jobs.config import ConfigError, check_config, check_resume, distills, num_devices
from inmp.jobs.ddp import JobScopedDDPStrategy, finish_job, is_ddp_child
from inmp.jobs.guard import (
    RunDirGuard,
    describe_interrupt,
    failure_info,
    failure_path,
    interrupt_signal,
)
from inmp.jobs.record import RECORD_FILE, write_record
from inmp.jobs.wandb_run import configure_wandb, finish_wandb
from inmp.lit.guards import CRASH_FLAG

log = logging.getLogger(__name__)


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
        from inmp.jobs.sdv_prior import run_sdv_prior

        out = Path(hc.runtime.output_dir)
        final_report(cfg, out, metrics, run_sdv_prior(cfg, out))
    value = metrics.get(str(cfg.monitor)) if metrics else None
    return float(value) if value is not None else None


def final_report(cfg: DictConfig, out: Path, metrics: dict, ckpt: Path | None = None) -> None:
    """A single run (e.g. the main job) ends with an evaluation of its checkpoint (``ckpt``: the
    ``sdv_prior`` stage's, else ``last.ckpt``; ``final_eval``;
    ``inmp.evaluate`` writes ``eval.json``): open loop on the whole val split (an INMP network;
    training's validation sees only ``trainer.limit_val_batches`` batches of it) and closed
    loop on held-out seeds, then the targets
    report of ``inmp.targets``. Sweeps skip both: evaluate a sweep dir with ``inmp.evaluate``."""
    import subprocess

    from inmp.targets import baseline_metrics, merge_metrics, report

    fe = cfg.get("final_eval") or {}
    episodes = int(fe.get("closed_loop_episodes", 0) or 0)
    closed = None
    if episodes > 0 and cfg.stage in ("student", "teacher", "baseline"):
        # the final weights (last.ckpt), not the best-by-monitor checkpoint of the run dir
        cmd = [
            sys.executable,
            "-m",
            "inmp.evaluate",
            f"ckpt={ckpt or out / 'checkpoints' / 'last.ckpt'}",
            "eval=closed_loop" if cfg.stage == "baseline" else "eval=all",
            f"closed_loop.episodes={episodes}",
            f"closed_loop.seed_start={int(fe.seed_start)}",
            "wandb=off",
            f"hydra.run.dir={out / 'final_eval'}",
        ]
        print(f"[inmp] final evaluation: {' '.join(cmd[1:])}", flush=True)
        if subprocess.run(cmd).returncode == 0:
            rec = json.loads((out / "eval.json").read_text())
            closed = rec.get("metrics") or {}
        else:
            print(
                "[inmp] the final evaluation failed; the run itself is complete "
                "(rerun the command above)",
                flush=True,
            )
    lines = [
        f"[inmp] targets ({cfg.experiment_name}; "
        + (
            f"open loop: the whole val split, closed loop: {episodes} held-out episodes from "
            f"seed {int(fe.seed_start)})"
            if closed is not None
            else f"open loop: validation, {cfg.trainer.get('limit_val_batches')} val batches)"
        )
    ]
    merged = merge_metrics(metrics, closed) | (baseline_metrics(out) if closed is not None else {})
    lines += ["[inmp]   " + line for line in report(merged)]
    print("\n".join(lines), flush=True)


def run_child(config_path: str) -> None:
    """A DDP rank > 0: run the job's saved, fully resolved config."""
    run_job(OmegaConf.load(config_path))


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
    that run as it was and records itself under ``failures/`` (``inmp.jobs.guard``)."""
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


def _prepare_rank0(cfg: DictConfig, out: Path, resumed: bool = False) -> DictConfig:
    """Decide once per job what every rank must share, and save it for the DDP children."""
    from inmp.jobs.teacher import resolve_teacher

    cfg = cfg.copy()
    with open_dict(cfg):
        if "run_info" not in cfg:
            cfg.run_info = {"overrides": [], "sweep": None, "job_num": 0}
        if distills(cfg):
            cfg.teacher.ckpt = str(resolve_teacher(cfg, train=run_job))
        if "wandb" in cfg.get("logger", {}):
            configure_wandb(cfg, out, resumed)
    path = out / ".ddp" / "config.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, path, resolve=True)
    return cfg


def _build_trainer(cfg: DictConfig, child_config: Path) -> L.Trainer:
    tcfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    loggers = [instantiate(c) for c in (cfg.get("logger") or {}).values()]
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values()]
    if tcfg.get("strategy") == "ddp" and num_devices(tcfg) > 1:
        tcfg["strategy"] = JobScopedDDPStrategy(
            child_config=child_config, find_unused_parameters=True
        )
    tcfg.pop("_target_", None)
    if tcfg.get("accelerator") == "cpu":
        tcfg["sync_batchnorm"] = False  # torch's SyncBatchNorm is GPU-only; gloo runs plain BN
    tcfg["default_root_dir"] = cfg.paths.output_dir
    return L.Trainer(**tcfg, logger=loggers or False, callbacks=callbacks)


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
