"""L_OCC: dense BEV occupancy + velocity targets for ``inmp.model.occupancy`` (beyond the paper).

``agent_raster`` paints the GT agents of t0 onto the BEV grid: a cell is occupied by an agent
when its centre lies inside the agent's rotated box (half extents at least res / 2) or when the
cell holds the agent's centre, so that a pedestrian (0.7 m) on a 1 m grid is never lost. Where
boxes overlap, the nearest box centre gives the cell its velocity.

L_OCC = sigmoid focal loss of the occupancy logits over every cell and class
      + smooth-L1 of the velocity channels on the occupied cells,
both divided by the number of occupied cells in the batch (at least 1), as L_O is by its
positive anchors.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torchvision.ops import sigmoid_focal_loss

from inmp import PEDESTRIAN, VEHICLE
from inmp.core.grid import BevGrid
from inmp.losses.detection import SL1_BETA


def agent_raster(
    boxes: torch.Tensor, cls: torch.Tensor, valid: torch.Tensor, grid: BevGrid
) -> tuple[torch.Tensor, torch.Tensor]:
    """Occupancy and velocity rasters of the agents.

    boxes [B, N, 7] (x, y, w, l, yaw, vx, vy), cls [B, N], valid [B, N] ->
    occ [B, 2, X, Y] float (1: a vehicle / a pedestrian covers the cell centre),
    vel [B, 2, X, Y] (vx, vy) of the covering agent (0 where none).
    """
    xs, ys = (
        torch.as_tensor(c, dtype=boxes.dtype, device=boxes.device) for c in grid.cell_centres()
    )
    B, N, _ = boxes.shape
    X, Y = len(xs), len(ys)
    if N == 0:
        z = boxes.new_zeros(B, 2, X, Y)
        return z, z.clone()
    dx = xs.view(1, 1, X, 1) - boxes[..., 0, None, None]  # [B, N, X, Y] after broadcast
    dy = ys.view(1, 1, 1, Y) - boxes[..., 1, None, None]
    c, s = torch.cos(boxes[..., 4])[..., None, None], torch.sin(boxes[..., 4])[..., None, None]
    lon, lat = c * dx + s * dy, -s * dx + c * dy
    half_w = (boxes[..., 2] / 2).clamp(min=grid.res / 2)[..., None, None]
    half_l = (boxes[..., 3] / 2).clamp(min=grid.res / 2)[..., None, None]
    in_box = (lon.abs() <= half_l) & (lat.abs() <= half_w)
    centre_cell = (dx.abs() <= grid.res / 2) & (dy.abs() <= grid.res / 2)
    inside = (in_box | centre_cell) & valid[..., None, None]
    d2 = torch.where(inside, dx * dx + dy * dy, torch.full_like(dx, float("inf")))
    nearest = d2.argmin(1)  # [B, X, Y]
    any_in = inside.any(1)
    v = boxes[..., 5:7].gather(1, nearest.view(B, X * Y, 1).expand(-1, -1, 2)).view(B, X, Y, 2)
    vel = torch.where(any_in[..., None], v, torch.zeros_like(v)).permute(0, 3, 1, 2)
    occ = torch.stack(
        [(inside & (cls == k)[..., None, None]).any(1) for k in (VEHICLE, PEDESTRIAN)], 1
    ).to(boxes.dtype)
    return occ, vel.contiguous()


def l_occ(
    occ_logits: torch.Tensor,
    vel: torch.Tensor,
    occ_target: torch.Tensor,
    vel_target: torch.Tensor,
    vel_scale: float,
    gamma: float = 2.0,
    alpha: float = 0.25,
) -> torch.Tensor:
    """L_OCC of the head's outputs against ``agent_raster``'s targets.

    occ_logits, occ_target [B, 2, X, Y]; vel, vel_target [B, 2, X, Y] (the head's vel is in
    units of vel_scale m/s). Returns a scalar: (focal sum + SL1 sum on occupied cells) /
    occupied cells (>= 1).
    """
    if occ_logits.shape != occ_target.shape or vel.shape != vel_target.shape:
        raise ValueError(
            f"L_OCC: occupancy {tuple(occ_logits.shape)} vs target {tuple(occ_target.shape)}, "
            f"velocity {tuple(vel.shape)} vs target {tuple(vel_target.shape)} must match"
        )
    occupied = occ_target.amax(1) > 0  # [B, X, Y]
    n = occupied.sum().clamp(min=1).to(torch.float32)
    focal = sigmoid_focal_loss(
        occ_logits.float(), occ_target.float(), alpha=alpha, gamma=gamma, reduction="sum"
    )
    sl1 = F.smooth_l1_loss(
        vel.float().permute(0, 2, 3, 1)[occupied],
        (vel_target.float() / vel_scale).permute(0, 2, 3, 1)[occupied],
        reduction="sum",
        beta=SL1_BETA,
    )
    return (focal + sl1) / n


__all__ = ["agent_raster", "l_occ"]
