"""Lightning glue: the only package that joins network, losses, metrics and logging."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf


def build_module(cfg: DictConfig):
    """The LightningModule for ``cfg.stage`` (teacher | student | baseline)."""
    from inmp.lit.modules import StudentModule, TeacherModule

    plain = OmegaConf.to_container(cfg, resolve=True)
    if cfg.stage == "teacher":
        return TeacherModule(plain)
    if cfg.stage == "student":
        return StudentModule(plain)
    if cfg.stage == "baseline":
        from inmp.lit.baselines import build_baseline_module

        return build_baseline_module(plain)
    raise ValueError(f"stage={cfg.stage!r} is unknown; use teacher, student or baseline")
