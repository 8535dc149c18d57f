"""``python -m inmp.train``: train INMP-T / INMP-S (and baselines) with Hydra + Lightning.

With no arguments this is the main job on the embedded default world: the distilled student
(``experiment=inmp_s``), whose teacher is found or trained first (``teacher.ckpt=auto``).
``-m`` sweeps work, also with ``trainer=ddp2`` per job (see ``inmp.jobs.ddp``).
"""

from __future__ import annotations

import os

import hydra
from omegaconf import DictConfig

from inmp.jobs.config import conf_dir
from inmp.jobs.ddp import CHILD_ENV
from inmp.jobs.run import run_child, run_from_hydra


@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="train")
def main(cfg: DictConfig) -> float | None:
    """Hydra entry of ``python -m inmp.train``; returns the monitored metric (for sweepers)."""
    return run_from_hydra(cfg)


if __name__ == "__main__":
    if CHILD_ENV in os.environ:
        run_child(os.environ[CHILD_ENV])
    else:
        main()
