"""Pictures and videos for the experiment loggers (wandb) during validation and evaluation.

``BevMediaCallback`` draws a BEV picture (``inmp.report.figures.bev_image``: map, ground truth
and, for modules with ``plan()``, detections, predictions and tau_0*) of one validation sample
every N validation steps on rank 0, and hands it to every logger that takes images
(``WandbLogger.log_image``); when some logger cannot take images (CSVLogger) or there is none,
the picture is also written as a PNG under ``<output_dir>/media/``.

``log_video`` writes a closed-loop episode (frames from ``inmp.report.figures.episode_frames``)
as MP4 and logs that file to a logger that takes videos (``WandbLogger.log_video``).

Enable with ``callbacks=media`` overrides or the lines in ``conf/callbacks/media.yaml``.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import lightning as L
import numpy as np

from inmp.core.grid import BevGrid
from inmp.report.figures import bev_image

MEDIA_DIR = "media"


def _slug(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", key).strip("_")


def _write_png(path: Path, rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path


class BevMediaCallback(L.Callback):
    """Log a BEV picture of sample ``sample_index`` of every ``every_n_val_steps``-th validation
    batch (counted over the whole run, sanity check excluded), rank 0 only, under ``key``."""

    def __init__(
        self,
        every_n_val_steps: int = 50,
        sample_index: int = 0,
        key: str = "val/bev",
        size: float = 5.0,
    ) -> None:
        if every_n_val_steps < 1:
            raise ValueError(
                f"BevMediaCallback: every_n_val_steps={every_n_val_steps} must be >= 1"
            )
        self.every = int(every_n_val_steps)
        self.sample_index = int(sample_index)
        self.key = key
        self.size = float(size)
        self.val_steps = 0

    def on_validation_batch_end(
        self, trainer, pl_module, outputs, batch, batch_idx: int, dataloader_idx: int = 0
    ) -> None:
        if trainer.sanity_checking:
            return
        self.val_steps += 1
        if (self.val_steps - 1) % self.every or not trainer.is_global_zero:
            return
        b = min(self.sample_index, batch.batch_size - 1)
        plan = pl_module.plan(batch) if hasattr(pl_module, "plan") else None
        step = int(trainer.global_step)
        meta = batch.meta[b] if isinstance(batch.meta, list) else {}
        caption = f"step {step} ep {meta.get('episode', '')} t0={meta.get('t0', '')}"
        img = bev_image(
            batch, self.grid(trainer, pl_module), b, plan, title=caption, size=self.size
        )
        self.log_picture(trainer, img, step, caption)

    @staticmethod
    def grid(trainer, pl_module) -> BevGrid:
        """The BEV grid of the data (the datamodule's, else the module config's data.grid)."""
        dm = getattr(trainer, "datamodule", None)
        g = getattr(dm, "grid", None)
        if g is None:
            g = (getattr(pl_module, "cfg", None) or {}).get("data", {}).get("grid")
        if g is None:
            raise ValueError(
                "BevMediaCallback needs the BEV grid: a datamodule with .grid or a "
                "module with cfg['data']['grid']"
            )
        return BevGrid(**g)

    def log_picture(self, trainer, img: np.ndarray, step: int, caption: str) -> None:
        loggers = list(getattr(trainer, "loggers", None) or [])
        for lg in loggers:
            if hasattr(lg, "log_image"):
                lg.log_image(key=self.key, images=[img], step=step, caption=[caption])
        if not loggers or any(not hasattr(lg, "log_image") for lg in loggers):
            name = f"{_slug(self.key)}_step{step:07d}_v{self.val_steps:05d}.png"
            _write_png(Path(trainer.default_root_dir) / MEDIA_DIR / name, img)


def log_video(
    logger,
    frames: np.ndarray,
    key: str,
    fps: float = 5.0,
    step: int | None = None,
    out_dir: str | Path | None = None,
) -> Path:
    """Write frames [T, H, W, 3] uint8 RGB as ``<out_dir>/media/<key>.mp4`` (out_dir: the
    logger's save_dir, else ".") and log the file to ``logger`` when it takes videos. Returns
    the MP4's path."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(
            f"log_video: frames must be a non-empty [T, H, W, 3] uint8 RGB array, got "
            f"{frames.dtype} {frames.shape} (use inmp.report.figures.episode_frames)"
        )
    base = Path(out_dir if out_dir is not None else getattr(logger, "save_dir", None) or ".")
    path = base / MEDIA_DIR / f"{_slug(key)}.mp4"
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"log_video: OpenCV cannot write {path} (mp4v codec)")
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    if logger is not None and hasattr(logger, "log_video"):
        logger.log_video(key=key, videos=[str(path)], step=step)
    return path
