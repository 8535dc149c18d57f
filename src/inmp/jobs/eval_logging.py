"""An evaluation on the wandb dashboard: ``inmp.evaluate`` results as a run beside the training run.

The eval run joins the training run's project and group (the sweep), named ``<train name>-eval``
with job_type ``eval``, so a sweep's dashboard shows training curves and evaluation results side
by side. It holds the eval config, every scalar of ``eval.json`` as ``eval/<metric>`` (summary),
the closed-loop episodes as a table and the episode video (``closed_loop.video_seed``) as
``eval/closed_loop_video``. A separate run rather than resuming the training run, because
offline runs (no API key: the default here) cannot be resumed and are merged only by
``wandb sync``.
"""

from __future__ import annotations

from pathlib import Path

from inmp.jobs.wandb_run import wandb_identity, wandb_offline_without_key

MODES = ("auto", "on", "off")
EPISODE_COLUMNS = (
    "seed",
    "scenario",
    "success",
    "collision",
    "offroad",
    "timeout",
    "on_route_time",
    "steps",
    "mean_speed",
    "wall_time",
)


def wants_wandb(mode: str, train_cfg: dict | None) -> bool:
    """``auto`` (of ``MODES``, checked by ``inmp.jobs.eval_config.wandb_mode``): when the
    checkpoint's training run logged to wandb; ``on`` / ``off``: always / never."""
    if mode != "auto":
        return mode == "on"
    return "wandb" in ((train_cfg or {}).get("logger") or {})


def _outcome(ep: dict) -> str:
    return next(
        (k for k in ("collision", "offroad", "timeout") if ep.get(k)),
        "success" if ep.get("success") else "?",
    )


def log_evaluation(
    rec: dict, train_cfg: dict | None, out_dir: Path, project: str | None = None
) -> Path:
    """Log one ``eval.json`` record as a wandb run under ``out_dir/wandb``; returns that run's dir.

    ``train_cfg``: the checkpoint's training config (None for the expert / lane-keeping
    references, which go to group ``references``)."""
    from lightning.pytorch.loggers import WandbLogger

    wandb_offline_without_key()
    if train_cfg is None:
        group, name, tags = "references", str(rec.get("experiment")), []
    else:
        group, name, tags = wandb_identity(train_cfg)
    w = ((train_cfg or {}).get("logger") or {}).get("wandb") or {}
    logger = WandbLogger(
        project=project or w.get("project") or "inmp",
        save_dir=str(out_dir),
        group=group,
        name=f"{name}-eval",
        job_type="eval",
        tags=tags + ["eval"],
        log_model=False,
    )
    try:
        logger.log_hyperparams(
            {
                "eval": rec.get("config") or {},
                "ckpt": rec.get("ckpt"),
                "kind": rec.get("kind"),
                "experiment": rec.get("experiment"),
            }
        )
        scalars = {
            f"eval/{k}": float(v)
            for k, v in rec.get("metrics", {}).items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)
        }
        logger.experiment.summary.update(scalars)
        episodes = rec.get("episodes") or []
        if episodes:
            logger.log_table(
                "eval/episodes",
                columns=list(EPISODE_COLUMNS),
                data=[[ep.get(c) for c in EPISODE_COLUMNS] for ep in episodes],
            )
        for ep in episodes:
            if ep.get("video") and Path(ep["video"]).is_file():
                logger.log_video(
                    "eval/closed_loop_video",
                    videos=[ep["video"]],
                    caption=[f"seed {ep['seed']}: {_outcome(ep)}"],
                    format=["mp4"],
                )
        return Path(logger.experiment.dir).parent
    finally:
        logger.experiment.finish()
