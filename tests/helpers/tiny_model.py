"""A tiny closed-loop setting for tests: the world, the data config, an untrained
StudentModule of the tiny preset (used by test_streaming and test_tracking), and the BevConfig
of a model preset."""

from __future__ import annotations

from pathlib import Path

import torch

from inmp.jobs.config import group_config
from inmp.jobs.schema import build
from inmp.model.bev import BevConfig
from tests.helpers.tiny_data import GRID, IMAGE_SIZE, WINDOW

CONF = Path(__file__).resolve().parents[2] / "conf"
WORLD = {"scenario": "merge", "duration_s": 8.0, "vehicles": 6, "pedestrians": 2}
DATA = {  # conf/data/synthetic_tiny.yaml's image size, grid and window
    "image_size": IMAGE_SIZE,
    "grid": GRID,
    "window": WINDOW,
    "synthetic": {"weathers": ["rain_day"], "codec": "jpg", "jpeg_quality": 90},
}
PLANNER = group_config("planner", "interactive", {"yield_prob": 1.0})


def bev_config(name: str = "tiny", **overrides) -> BevConfig:
    """The BevConfig of ``conf/model/<name>.yaml`` with field overrides, built as the job does."""
    return build({**group_config("model", name)["bev"], **overrides})


def tiny_student():
    """An untrained StudentModule of the tiny preset (no teacher), its F_b scaled as tiny_net's."""
    from inmp.lit.modules import StudentModule

    cfg = {
        "model": group_config("model", "tiny"),
        "planner": PLANNER,
        "seed": 0,
        "loss": group_config("loss", "default", {"do": False, "dp": False, "df": False}),
        "optim": group_config("optim", "adam", {"lr": 1e-4, "scheduler": "none"}),
        "trainer": {"max_steps": 1},
    }
    torch.manual_seed(0)
    module = StudentModule(cfg).eval()
    module.net.encoder.temporal.net[-1].weight.data.mul_(50.0)
    return module
