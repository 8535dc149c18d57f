"""E_r, the SDV's off-road energy (beyond the paper; NMP's cost volume and ST-P3's planner also
score candidates against the map): the share of a candidate's waypoints that lie off the
drivable area,

    E_r(tau_0) = w_r * sum_t m_t o_t / max(1, sum_t m_t),

with o_t = 1 - D(x_t, y_t) inside the HD-map raster (D its drivable channel, sampled
bilinearly) and m_t = 1 there. The raster covers the grid only (32 m ahead in the cpu preset),
less than half of a 4 s candidate at speed, so a candidate that runs past the ramp's end
beyond the grid looked drivable. With a lane width W > 0 (``lane_width``) the route's lanes
stand in beyond the raster: o_t = 1 where the waypoint lies more than W / 2 from every lane of
the route (the world's own off-road test is the same: the centre in no lane), and m_t = 1 for
every waypoint; W = 0 leaves the waypoints beyond the raster out (the map says nothing).

A margin h > 0 (``margin``, e.g. the SDV's half width) asks the road to go on h to either side
of the waypoint's heading: D is the least of the centre's and those two points' values, and
beyond the raster each of the three points must lie within W / 2 of some lane (so that a
candidate between two adjacent lanes stays on the road); h = 0 tests the centre only.

E_r joins E_g on node 0 in eval mode only (``w_r`` 0, the default, is the paper's cost): the
learned E_a sees the map through F_b but does not keep the SDV on the road when the route
prior is weak.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

from inmp.core.grid import BevGrid
from inmp.model.goal import lane_projections


def route_distance(xy: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """xy [B, N, 2], route [B, P, 2] or [B, R, P, 2] (every point valid; padding repeats the
    last one) -> [B, N]: each point's distance to the nearest lane of the route."""
    return lane_projections(xy, route, where="E_r")[0].amin(1)


def offroad_fraction(
    ego_cand: torch.Tensor,
    drivable: torch.Tensor,
    grid: BevGrid,
    margin: float = 0.0,
    route: torch.Tensor | None = None,
    lane_width: float = 0.0,
) -> torch.Tensor:
    """ego_cand [B, K, F, 3] (x, y, yaw; t0 ego frame) and drivable [B, X, Y] in [0, 1] (the
    layout of ``inmp.core.grid``) -> [B, K]: the share of each candidate's waypoints that are
    off the drivable area (0 where none is judged). ``margin`` h, ``route`` [B, (R,) P, 2] and
    ``lane_width`` W of the module docstring (W = 0 or no route: the raster only)."""
    B, K, F, _ = ego_cand.shape
    xy = ego_cand[..., :2].reshape(B, K * F, 1, 2)
    if margin > 0:
        yaw = ego_cand[..., 2].reshape(B, K * F, 1)
        side = margin * torch.stack([-torch.sin(yaw), torch.cos(yaw)], -1)  # [B, K*F, 1, 2]
        xy = torch.cat([xy, xy + side, xy - side], 2)
    uv = grid.to_normalised(xy).to(drivable.dtype)
    d = Fn.grid_sample(
        drivable[:, None], uv, mode="bilinear", padding_mode="border", align_corners=False
    )[:, 0]  # [B, K*F, S]
    off = 1 - d.amin(-1).reshape(B, K, F)
    inside = (uv[:, :, 0].abs() <= 1).all(-1).reshape(B, K, F)
    if route is None or lane_width <= 0:
        judged = inside.to(off.dtype)
        return (off * judged).sum(-1) / judged.sum(-1).clamp_min(1)
    S = xy.shape[2]
    far = route_distance(xy.reshape(B, K * F * S, 2), route) > lane_width / 2
    far = far.reshape(B, K, F, S).any(-1)
    off = torch.where(inside, off, far.to(off.dtype))
    return off.mean(-1)


class DrivableEnergy(nn.Module):
    """E_r of the module docstring; ``weight`` w_r (0: off), ``margin`` h (m), ``lane_width`` W
    (m; 0: nothing beyond the raster), ``channel`` the drivable channel of the HD map
    (``inmp.world.hdmap.MAP_CHANNELS``: 0)."""

    def __init__(
        self,
        grid: BevGrid,
        weight: float = 0.0,
        margin: float = 0.0,
        lane_width: float = 0.0,
        channel: int = 0,
    ) -> None:
        super().__init__()
        self.grid, self.channel = grid, int(channel)
        self.set_weight(weight)
        self.set_margin(margin)
        self.set_lane_width(lane_width)

    def set_weight(self, weight: float) -> None:
        """w_r (>= 0; 0 switches E_r off)."""
        if weight < 0:
            raise ValueError(f"E_r: inference.drivable_weight must be >= 0, got {weight}")
        self.weight = float(weight)

    def set_margin(self, margin: float) -> None:
        """h (m, >= 0; 0: the waypoints' centres only)."""
        if not margin >= 0:
            raise ValueError(f"E_r: inference.drivable_margin must be >= 0, got {margin}")
        self.margin = float(margin)

    def set_lane_width(self, width: float) -> None:
        """W (m, >= 0; 0: the waypoints beyond the raster are not judged)."""
        if not width >= 0:
            raise ValueError(f"E_r: inference.drivable_lane_width must be >= 0, got {width}")
        self.lane_width = float(width)

    def forward(
        self, ego_cand: torch.Tensor, hd_map: torch.Tensor, route: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """ego_cand [B, K, F, 3], hd_map [B, M, X, Y], route [B, (R,) P, 2] (the lanes beyond
        the raster; None: none) -> E_r [B, K], or None when off or in training mode."""
        if self.training or self.weight == 0:
            return None
        drivable = hd_map[:, self.channel].float().clamp(0, 1)
        off = offroad_fraction(
            ego_cand.float(), drivable, self.grid, self.margin, route, self.lane_width
        )
        return self.weight * off
