"""A training job's wandb run: identity (group / name / tags), offline mode without a key,
one run per job, and its end."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from omegaconf import DictConfig

from inmp.jobs.config import DISTILL_TOGGLES


def configure_wandb(cfg: DictConfig, out: Path, resumed: bool) -> None:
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


def finish_wandb(failed: bool) -> None:
    """End this job's wandb run, so the next job in the process (the student after an
    auto-trained teacher, job i+1 of a sweep) starts its own instead of logging into it."""
    wandb = sys.modules.get("wandb")
    if wandb is not None and getattr(wandb, "run", None) is not None:
        wandb.finish(exit_code=1 if failed else 0)
