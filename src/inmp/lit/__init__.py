"""Lightning glue: the only package that joins network, losses, metrics and logging.

``STAGES`` -> LightningModule is the one stage dispatch: training builds a stage's module
here, ``inmp.jobs.checkpoint`` rebuilds it from a checkpoint.
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

STAGES = ("teacher", "student", "baseline")


def module_class(stage: str) -> type:
    """The LightningModule class of a training ``stage`` (teacher | student | baseline)."""
    if stage == "baseline":
        from inmp.lit.baselines import BaselineModule

        return BaselineModule
    if stage in ("teacher", "student"):
        from inmp.lit.modules import StudentModule, TeacherModule

        return TeacherModule if stage == "teacher" else StudentModule
    raise ValueError(f"stage={stage!r} is unknown; use one of {STAGES}")


def build_module(cfg: DictConfig):
    """The LightningModule for ``cfg.stage``, built from the resolved config."""
    return module_class(cfg.stage)(OmegaConf.to_container(cfg, resolve=True))
