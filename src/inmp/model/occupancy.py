"""A dense BEV occupancy and motion head on F_b (beyond the paper; FIERY, arXiv 2104.10490).

The paper supervises F_b only through its anchors (§3.2): a car gives ~2 positive anchors, so
the detector's velocity is regressed from ~2 samples per car and frame. Measured on the main
job's weights, that velocity is biased toward the SDV's own speed (slope ~1 against the speed
difference) and velocity errors are the largest single share of the closed loop's collisions.
FIERY-style dense targets give every BEV cell that a GT agent covers a label: per class an
occupancy logit and, on the occupied cells, the agent's velocity (vx, vy) / vel_scale.
``inmp.losses.occupancy`` trains it (L_OCC); the head itself feeds nothing downstream, so it
shapes F_b only through its gradient.

    OccupancyHead(in_ch, hidden)(F_b [B, C, X, Y]) -> (occ_logits [B, 2, X, Y], vel [B, 2, X, Y])

occupancy channels: (vehicle, pedestrian); vel channels: (vx, vy) / vel_scale, ego frame at t0.
"""

from __future__ import annotations

import math

import torch
from torch import nn

OCC_CLASSES = 2  # vehicle, pedestrian (class ids 1, 2 of inmp)


class OccupancyHead(nn.Module):
    """conv3x3 -> ReLU -> conv1x1 to 2 occupancy logits + 2 velocity channels per cell.

    The occupancy bias starts at probability ``prior`` (most cells are empty, as the focal
    loss expects), the velocity output at zero.
    """

    def __init__(self, in_ch: int, hidden: int, prior: float = 0.01) -> None:
        super().__init__()
        if hidden <= 0:
            raise ValueError(
                f"model.occupancy_hidden must be > 0 here (0 builds no head), got {hidden}"
            )
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, OCC_CLASSES + 2, 1),
        )
        last = self.net[-1]
        nn.init.normal_(last.weight, std=0.01)
        with torch.no_grad():
            last.bias.zero_()
            last.bias[:OCC_CLASSES] = math.log(prior / (1 - prior))

    def forward(self, f_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if f_b.dim() != 4:
            raise ValueError(f"OccupancyHead expects F_b [B, C, X, Y], got {tuple(f_b.shape)}")
        out = self.net(f_b)
        return out[:, :OCC_CLASSES], out[:, OCC_CLASSES:]


__all__ = ["OCC_CLASSES", "OccupancyHead"]
