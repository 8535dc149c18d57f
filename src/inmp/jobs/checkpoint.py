"""Checkpoints to evaluate: reading one, rebuilding its module, finding them in run / sweep dirs.

A run dir is the job dir of ``python -m inmp.train`` (``metrics.json`` + ``checkpoints/``); a
sweep dir holds run dirs (``0/``, ``1/``, ...). The module kind is the training stage saved in
``ckpt["hyper_parameters"]["cfg"]["stage"]``.
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch

from inmp.jobs.record import RECORD_FILE, read_record
from inmp.lit import STAGES, module_class

# the sdv_prior stage's attached checkpoint (inmp.jobs.sdv_prior), the run's final model
SDV_PRIOR_CKPT = "sdv_prior.ckpt"


class CheckpointError(ValueError):
    """A checkpoint argument that cannot be evaluated; the message names the fix."""


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict of ``path``, checked to come from ``python -m inmp.train``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"ckpt={path} does not exist; give a .ckpt file, a run dir, a sweep "
            "dir, or a reference: expert / expert_ni / lane_keep"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # corrupt, truncated or not a torch file at all
        raise CheckpointError(f"ckpt={path} cannot be read as a torch checkpoint ({exc})") from exc
    cfg = (ckpt.get("hyper_parameters") or {}).get("cfg") if isinstance(ckpt, dict) else None
    stage = cfg.get("stage") if isinstance(cfg, dict) else None
    if stage not in STAGES or "state_dict" not in ckpt:
        raise CheckpointError(
            f"ckpt={path} is not an inmp training checkpoint: it lacks hyper_parameters.cfg.stage "
            f"(one of {STAGES}) or a state_dict; use a checkpoints/*.ckpt written by python -m "
            "inmp.train"
        )
    return ckpt


def module_from_checkpoint(ckpt: dict, device: str = "cpu"):
    """The LightningModule of a checkpoint dict, weights loaded, eval mode, on ``device``.

    A distilled student is rebuilt without its teacher (loss.do/dp/df off): inference and the
    open-loop metrics never use it, and its checkpoint path need not exist here.
    """
    cfg = copy.deepcopy(ckpt["hyper_parameters"]["cfg"])
    if cfg["stage"] == "student":
        cfg["loss"] = {**cfg["loss"], "do": False, "dp": False, "df": False}
    module = module_class(cfg["stage"])(cfg)
    module.load_state_dict(ckpt["state_dict"])
    return module.to(device).eval()


def load_module(path: str | Path, device: str = "cpu"):
    """(module, training cfg) of the checkpoint at ``path``."""
    ckpt = read_checkpoint(path)
    return module_from_checkpoint(ckpt, device), ckpt["hyper_parameters"]["cfg"]


def run_dir_of(ckpt: Path) -> Path:
    """The run dir holding a checkpoint (``<run>/checkpoints/x.ckpt`` -> ``<run>``)."""
    return ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent


def last_or_best(ckpt_dir: Path) -> Path:
    """``sdv_prior.ckpt`` in ``ckpt_dir`` where it is newer than ``last.ckpt`` (the student with
    the SDV energies its ``sdv_prior`` stage fitted: the job's final model), else ``last.ckpt``
    (the run's final weights, which its final evaluation and targets report on), else the
    newest ``best-*.ckpt``; CheckpointError if none exists
    (never ``crash.ckpt``). Not best-by-monitor first: the main job validates twice, on 48
    windows, and its monitor (the plan L2) picked a half-trained step-250 checkpoint whose AP
    was half the final one's (docs/results.md)."""
    last, prior = ckpt_dir / "last.ckpt", ckpt_dir / SDV_PRIOR_CKPT
    if prior.is_file() and (not last.is_file() or prior.stat().st_mtime >= last.stat().st_mtime):
        return prior
    if last.is_file():
        return last
    best = sorted(ckpt_dir.glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    if best:
        return best[-1]
    raise CheckpointError(f"no last.ckpt or best-*.ckpt under {ckpt_dir}")


def run_checkpoint(run_dir: Path) -> Path:
    """The checkpoint a run dir stands for: ``last_or_best`` of its ``checkpoints/``."""
    try:
        return last_or_best(run_dir / "checkpoints")
    except CheckpointError:
        raise CheckpointError(
            f"ckpt={run_dir} is a run dir without checkpoints/last.ckpt or "
            "checkpoints/best-*.ckpt; did its training finish?"
        ) from None


def _is_run_dir(d: Path) -> bool:
    return (d / RECORD_FILE).is_file() or (d / "checkpoints").is_dir()


def resolve_targets(spec: str | Path, skipped: list[str] | None = None) -> list[tuple[Path, Path]]:
    """(checkpoint, run dir) pairs for a .ckpt file, a run dir or a sweep dir of run dirs.

    In a sweep dir, a job without a checkpoint (it failed, or is still running) raises, or,
    when ``skipped`` is a list, is appended to it ("<dir>: <why>") and the others are kept."""
    p = Path(spec).expanduser()
    if p.is_file():
        return [(p, run_dir_of(p))]
    if not p.is_dir():
        raise CheckpointError(
            f"ckpt={p} does not exist; give a .ckpt file, a run dir, a sweep "
            "dir, or a reference: expert / expert_ni / lane_keep"
        )
    if _is_run_dir(p):
        return [(run_checkpoint(p), p)]
    runs = sorted(
        (d for d in p.iterdir() if d.is_dir() and _is_run_dir(d)),
        key=lambda d: (not d.name.isdigit(), int(d.name) if d.name.isdigit() else 0, d.name),
    )
    if not runs:
        raise CheckpointError(
            f"ckpt={p} is a directory with neither checkpoints/ (a run dir) nor "
            "run dirs inside (a sweep dir)"
        )
    targets = []
    for d in runs:
        try:
            targets.append((run_checkpoint(d), d))
        except CheckpointError as exc:
            if skipped is None:
                raise
            skipped.append(f"{d}: {exc}{_recorded_error(d)}")
    return targets


def _recorded_error(run_dir: Path) -> str:
    """`` (the job failed: <error>)`` from the run's record, or ""."""
    rec = read_record(run_dir)
    return f" (the job failed: {rec.get('error')})" if rec.get("status") == "failed" else ""
