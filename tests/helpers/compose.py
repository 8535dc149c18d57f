"""The training config as ``python -m inmp.train`` composes it, in-process (no training)."""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, open_dict

from inmp.jobs.config import conf_dir


def compose(overrides: list[str], tmp_path: Path) -> DictConfig:
    """``conf/train.yaml`` with ``overrides``, its paths under ``tmp_path``, the hydra node
    dropped (unresolved: resolve with ``OmegaConf.resolve`` / ``to_container``)."""
    with hydra.initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = hydra.compose(config_name="train", overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.root_dir = str(tmp_path)
        cfg.paths.output_root = str(tmp_path / "outputs")
        cfg.paths.cache_dir = str(tmp_path / "cache")
        cfg.paths.output_dir = str(tmp_path / "run")
        del cfg["hydra"]
    return cfg
