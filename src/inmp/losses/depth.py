"""Depth supervision of the lift (BEVDepth, arXiv 2206.10092) — beyond the paper.

The paper's lift (§3.1, eq. 1) learns the depth distribution ``pi`` only through the losses
downstream of F_b. From scratch on a CPU budget that is slow: detection AP stays near zero for
hundreds of steps. BEVDepth supervises ``pi`` directly with LiDAR depth. We have no LiDAR, but
the world is known: the depth of every feature cell's ray is where it first hits the ground
plane (z = 0) or a GT agent box. ``L_DEPTH`` is the cross-entropy of the t0 frame's depth
logits against that bin (rays that hit nothing inside D are ignored).

Box heights are not in the Sample contract; each class gets a typical height (a truck is a
vehicle longer than 6.5 m), which is within a depth bin for rays that hit a box side.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from inmp import PEDESTRIAN

VEHICLE_HEIGHT, TRUCK_HEIGHT, PEDESTRIAN_HEIGHT = 1.5, 3.5, 1.75  # m
TRUCK_LENGTH = 6.5  # m


def camera_rays(
    frustum_uv: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray of every feature cell in the ego frame, scaled so that the ray parameter is camera z.

    frustum_uv [h, w, 2] pixel centres; intrinsics [B, C, 3, 3]; cam_to_ego [B, C, 4, 4] ->
    origin [B, C, 1, 1, 3], direction [B, C, h, w, 3] (point = origin + d * direction).
    """
    uv1 = torch.cat([frustum_uv, torch.ones_like(frustum_uv[..., :1])], -1).to(intrinsics)
    cam = torch.einsum("bcij,hwj->bchwi", torch.linalg.inv(intrinsics), uv1)
    direction = torch.einsum("bcij,bchwj->bchwi", cam_to_ego[..., :3, :3], cam)
    return cam_to_ego[..., None, None, :3, 3], direction


def agent_heights(boxes: torch.Tensor, cls: torch.Tensor) -> torch.Tensor:
    """Typical height [B, N] of each agent box (x, y, w, l, yaw, vx, vy) [B, N, 7]."""
    vehicle = torch.where(boxes[..., 3] > TRUCK_LENGTH, TRUCK_HEIGHT, VEHICLE_HEIGHT)
    return torch.where(cls == PEDESTRIAN, torch.full_like(vehicle, PEDESTRIAN_HEIGHT), vehicle)


def ray_depth(
    origin: torch.Tensor,
    direction: torch.Tensor,
    boxes: torch.Tensor,
    cls: torch.Tensor,
    valid: torch.Tensor,
) -> torch.Tensor:
    """Camera-z depth of the first hit of each ray with the ground or an agent box.

    origin [B, C, 1, 1, 3], direction [B, C, h, w, 3], boxes [B, N, 7], cls / valid [B, N]
    -> depth [B, C, h, w], +inf where the ray hits nothing (sky). Boxes stand on z = 0 with
    ``agent_heights``; the hit is the slab-method entry point in each box's own frame.
    """
    inf = torch.tensor(float("inf"), dtype=direction.dtype, device=direction.device)
    dz = direction[..., 2]
    ground = torch.where(dz < -1e-9, -origin[..., 2] / dz.clamp(max=-1e-9), inf)
    if boxes.shape[1] == 0:
        return ground
    # every ray against every box: [B, C, h, w, N]
    c, s = torch.cos(boxes[..., 4]), torch.sin(boxes[..., 4])
    view = (boxes.shape[0], 1, 1, 1, boxes.shape[1])
    c, s = c.view(view), s.view(view)
    ox = origin[..., 0:1] - boxes[..., 0].view(view)
    oy = origin[..., 1:2] - boxes[..., 1].view(view)
    o = torch.stack([c * ox + s * oy, -s * ox + c * oy, origin[..., 2:3].expand_as(ox)], -1)
    dx, dy = direction[..., 0:1], direction[..., 1:2]
    d = torch.stack([c * dx + s * dy, -s * dx + c * dy, direction[..., 2:3].expand_as(c * dx)], -1)
    half = torch.stack([boxes[..., 3] / 2, boxes[..., 2] / 2], -1)  # (l/2, w/2) [B, N, 2]
    lo = torch.cat([-half, torch.zeros_like(half[..., :1])], -1).view(*view, 3)
    hi = torch.cat([half, agent_heights(boxes, cls)[..., None]], -1).view(*view, 3)
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    t_near = torch.minimum(t0, t1).amax(-1)
    t_far = torch.maximum(t0, t1).amin(-1)
    hit = (t_near <= t_far) & (t_near > 0) & valid.view(view)
    boxes_t = torch.where(hit, t_near, inf).amin(-1)
    return torch.minimum(ground, boxes_t)


def depth_bin_targets(depth: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Nearest bin of D [D] (evenly spaced) for each depth [...] -> int64 [...], -1 outside D."""
    d_min, step = float(bins[0]), float(bins[1] - bins[0]) if len(bins) > 1 else 1.0
    k = torch.round((depth - d_min) / step)
    ok = torch.isfinite(depth) & (k >= 0) & (k <= len(bins) - 1)
    return torch.where(ok, k, torch.full_like(k, -1)).long()


def l_depth(depth_logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_DEPTH: mean cross-entropy over the cells with a target.

    depth_logits [B, C, D, h, w]; target [B, C, h, w] int64 (-1 ignored) -> scalar (0 when no
    cell has a target).
    """
    if depth_logits.dim() != 5 or depth_logits.shape[:2] + depth_logits.shape[3:] != target.shape:
        raise ValueError(
            f"depth_logits must be [B, C, D, h, w] matching target [B, C, h, w], got "
            f"{tuple(depth_logits.shape)} and {tuple(target.shape)}"
        )
    B, C, D, h, w = depth_logits.shape
    logits = depth_logits.float().reshape(B * C, D, h, w)
    tgt = target.reshape(B * C, h, w)
    if not (tgt >= 0).any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits, tgt, ignore_index=-1)
