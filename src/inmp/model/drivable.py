"""E_r, the SDV's off-road energy (beyond the paper; NMP's cost volume and ST-P3's planner also
score candidates against the map): the share of a candidate's waypoints that lie off the
drivable area of the HD-map raster,

    E_r(tau_0) = w_r * sum_t m_t (1 - D(x_t, y_t)) / max(1, sum_t m_t),

with D the raster's drivable channel sampled bilinearly at the waypoints and m_t = 1 for the
waypoints inside the raster (beyond it the map says nothing). It joins E_g on node 0 in eval
mode only (``w_r`` 0, the default, is the paper's cost): the learned E_a sees the map through
F_b but does not keep the SDV on the road when the route prior is weak.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

from inmp.core.grid import BevGrid


def offroad_fraction(ego_cand: torch.Tensor, drivable: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """ego_cand [B, K, F, 3] (x, y, yaw; t0 ego frame) and drivable [B, X, Y] in [0, 1] (the
    layout of ``inmp.core.grid``) -> [B, K]: the share of each candidate's waypoints inside
    the grid that are off the drivable area (0 where none is inside)."""
    B, K, F, _ = ego_cand.shape
    xy = ego_cand[..., :2].reshape(B, K * F, 1, 2)
    uv = grid.to_normalised(xy).to(drivable.dtype)
    d = Fn.grid_sample(
        drivable[:, None], uv, mode="bilinear", padding_mode="border", align_corners=False
    )
    d = d.reshape(B, K, F)
    inside = (uv.abs() <= 1).all(-1).reshape(B, K, F).to(d.dtype)
    return ((1 - d) * inside).sum(-1) / inside.sum(-1).clamp_min(1)


class DrivableEnergy(nn.Module):
    """E_r of the module docstring; ``weight`` w_r (0: off), ``channel`` the drivable channel of
    the HD map (``inmp.world.hdmap.MAP_CHANNELS``: 0)."""

    def __init__(self, grid: BevGrid, weight: float = 0.0, channel: int = 0) -> None:
        super().__init__()
        self.grid, self.channel = grid, int(channel)
        self.set_weight(weight)

    def set_weight(self, weight: float) -> None:
        """w_r (>= 0; 0 switches E_r off)."""
        if weight < 0:
            raise ValueError(f"E_r: inference.drivable_weight must be >= 0, got {weight}")
        self.weight = float(weight)

    def forward(self, ego_cand: torch.Tensor, hd_map: torch.Tensor) -> torch.Tensor | None:
        """ego_cand [B, K, F, 3], hd_map [B, M, X, Y] -> E_r [B, K], or None when off or in
        training mode."""
        if self.training or self.weight == 0:
            return None
        drivable = hd_map[:, self.channel].float().clamp(0, 1)
        return self.weight * offroad_fraction(ego_cand.float(), drivable, self.grid)
