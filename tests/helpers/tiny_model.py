"""A tiny closed-loop setting for tests: the world, the data config and an untrained
StudentModule of the tiny preset (used by test_streaming and test_tracking)."""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from tests.helpers.tiny_data import GRID, IMAGE_SIZE, WINDOW

CONF = Path(__file__).resolve().parents[2] / "conf"
WORLD = {"scenario": "merge", "duration_s": 8.0, "vehicles": 6, "pedestrians": 2}
DATA = {  # conf/data/synthetic_tiny.yaml's image size, grid and window
    "image_size": IMAGE_SIZE,
    "grid": GRID,
    "window": WINDOW,
    "synthetic": {"weathers": ["rain_day"], "codec": "jpg", "jpeg_quality": 90},
}
PLANNER = {"mode": "interactive", "lbp_iters": 5, "lbp_damping": 0.5}


def tiny_student():
    """An untrained StudentModule of the tiny preset (no teacher), its F_b scaled as tiny_net's."""
    from inmp.lit.modules import StudentModule

    loss = yaml.safe_load((CONF / "loss" / "default.yaml").read_text())
    cfg = {
        "model": {**yaml.safe_load((CONF / "model" / "tiny.yaml").read_text()), "use_flow": False},
        "planner": PLANNER,
        "seed": 0,
        "loss": {**loss, "do": False, "dp": False, "df": False},
        "optim": {"lr": 1e-4, "weight_decay": 0.0, "scheduler": "none"},
        "trainer": {"max_steps": 1},
    }
    torch.manual_seed(0)
    module = StudentModule(cfg).eval()
    module.net.encoder.temporal.net[-1].weight.data.mul_(50.0)
    return module
