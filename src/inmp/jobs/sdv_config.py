"""The ``sdv_prior`` stage's config (``conf/sdv_prior``): what its fit is (``FitConfig``) and
what an enabled stage cannot do (``check_sdv_prior``, run by ``inmp.jobs.config.check_config``
before any training). No inmp import: the config checks read it."""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import DictConfig, OmegaConf


@dataclass(frozen=True)
class FitConfig:
    """What is fitted and how (``conf/sdv_prior``'s ``fit``)."""

    hidden: int = 128
    history: bool = True  # also E_h on the speed history
    stream: bool = True  # E_m reads the main lane's traffic
    gaps: bool = True  # E_m reads each candidate's gap
    actors: str = "det"  # the actor nodes E_m reads: "det" (the SDV's detections) | "gt"
    follow_route: bool = True  # the SDV's candidates along its route (model.sampler.ego)
    steps: int = 6000
    batch: int = 256
    lr: float = 1e-3
    T: float = 0.5  # loss.p_temperature (m)
    draws: int = 8  # candidate sets per train window
    seed: int = 0
    log_every: int = 1000

    def __post_init__(self):
        if self.actors not in ("det", "gt"):
            raise ValueError(f"fit.actors={self.actors!r}: use 'det' or 'gt'")
        if self.hidden <= 0 or self.steps <= 0 or self.batch <= 0 or self.draws <= 0:
            raise ValueError("fit.hidden / steps / batch / draws must be positive")


def embedded(cfg: DictConfig) -> bool:
    """Whether the run's data is the embedded world, whose closed loop the rollouts drive."""
    return cfg.data.get("source", "synthetic") == "synthetic"


def check_sdv_prior(cfg: DictConfig, error: type[Exception]) -> None:
    """What an enabled stage cannot do, before any training starts."""
    sp = cfg.get("sdv_prior") or {}
    if not sp.get("enabled") or not embedded(cfg):
        return
    if "rollout" not in sp or "fit" not in sp:
        raise error(
            "sdv_prior.enabled=true on a config without the stage's settings: choose the stage "
            "with sdv_prior=dagger (conf/sdv_prior/dagger.yaml)"
        )
    if cfg.stage != "student":
        raise error(
            f"sdv_prior=dagger fits the SDV's energies of an INMP student, but experiment="
            f"{cfg.experiment_name} trains a {cfg.stage}: set sdv_prior=none"
        )
    fe = cfg.get("final_eval") or {}
    first, n = int(sp.rollout.seed_start), int(sp.rollout.episodes)
    start, m = int(fe.get("seed_start", 0)), int(fe.get("closed_loop_episodes", 0) or 0)
    if n < 1 or (m and first < start + m and start < first + n):
        raise error(
            f"sdv_prior.rollout seeds {first}..{first + n - 1} must be >= 1 episode and held "
            f"out of final_eval's {start}..{start + m - 1}: e.g. sdv_prior.rollout.seed_start=54100"
        )
    try:
        FitConfig(**OmegaConf.to_container(sp.fit, resolve=True))
    except (TypeError, ValueError) as err:
        raise error(f"sdv_prior.fit: {err}") from None
