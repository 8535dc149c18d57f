"""E_g, the goal term of the SDV's energy (paper §3.3, eq. 9), and its dead-end cost.

E_g(tau_0) = w_g * mean over the F waypoints of the projected (point-to-polyline) distance to
the route. A route of lanes (``WorldConfig.route_lanes``: every lane the route allows, [R, P, 2])
takes each waypoint to its nearest lane, so E_g no longer says *when* to change lanes; but then
a lane that ends is a place where stopping costs nothing, and the SDV waits at the ramp's end
until it times out (docs/results.md). The dead-end cost (beyond the paper) closes that: on a
lane that ends while another goes on, a waypoint within ``L`` metres of the end pays up to ``c``
metres more, linearly in how far into those L metres it projects:

    d_r(p) = dist(p, lane_r) + c * clamp((s_r(p) - (S_r - L)) / L, 0, 1)   (dead-end lanes)

with s_r(p) the arc length of p's projection on lane r and S_r the lane's length in view. A
lane counts as a dead end when it is more than ``DEAD_END_TOL`` shorter than the longest lane of
its route (a lane that runs out of the window's P points is not one). One polyline, or c = 0,
is the paper's E_g.

A cost on position alone leaves the start of those L metres free to wait at: beyond the paper,
an eval-mode progress reward ``w_p`` (metres of E_g per metre) subtracts w_p * x_F, x_F how far
the candidate's last waypoint lies ahead of the SDV (along its heading at t0), so that waiting
costs what driving on would earn (0: none; never in training, so no weight depends on it).
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

DEAD_END_TOL = 1.0  # m: lanes this much shorter than the route's longest are dead ends


def inv_softplus(x: float) -> float:
    """The raw parameter whose softplus is ``x`` (the energies' learnable weights start there)."""
    return float(torch.log(torch.expm1(torch.tensor(float(x)))))


def dead_end_lanes(S: torch.Tensor) -> torch.Tensor:
    """The module docstring's dead ends: lane lengths S [B, R] -> [B, R] bool, the lanes more
    than DEAD_END_TOL shorter than the longest of their route (none where R = 1)."""
    return S < S.amax(1, keepdim=True) - DEAD_END_TOL


def _has_valid_neighbour(valid: torch.Tensor) -> torch.Tensor:
    prev = torch.zeros_like(valid)
    nxt = torch.zeros_like(valid)
    prev[:, 1:] = valid[:, :-1]
    nxt[:, :-1] = valid[:, 1:]
    return prev | nxt


def polyline_projection(
    pts: torch.Tensor, route: torch.Tensor, route_valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each point's distance to a polyline and the arc length of its projection on it.

    pts [B, N, 2], route [B, P, 2], route_valid [B, P] bool -> distance [B, N] (inf where the
    route has no valid point), arc length s [B, N] and the polyline's length S [B] (over its
    valid segments). Lone valid points (no valid neighbour) act as zero-length segments."""
    B, P = route_valid.shape
    pts = pts[:, :, None]  # [B, N, 1, 2]
    if P >= 2:
        a, b = route[:, None, :-1], route[:, None, 1:]  # [B, 1, P-1, 2]
        seg_ok = route_valid[:, :-1] & route_valid[:, 1:]
    else:
        a = b = route[:, None]
        seg_ok = route_valid
    ab = b - a
    seg_len = torch.linalg.vector_norm(ab, dim=-1)[:, 0] * seg_ok  # [B, S]
    s0 = torch.cumsum(seg_len, -1) - seg_len  # arc length at each segment's start
    t = (((pts - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    d_seg = torch.linalg.vector_norm(pts - (a + t[..., None] * ab), dim=-1)
    d_seg = d_seg.masked_fill(~seg_ok[:, None], float("inf"))  # [B, N, S]
    s_seg = s0[:, None] + t * seg_len[:, None]
    lone = route_valid & ~_has_valid_neighbour(route_valid)
    d_pt = torch.linalg.vector_norm(pts - route[:, None], dim=-1).masked_fill(
        ~lone[:, None], float("inf")
    )  # [B, N, P]
    s_pt = torch.cat([s0, seg_len.sum(-1, keepdim=True)], -1)[:, :P] if P >= 2 else s0
    d_s, k_s = d_seg.min(-1)
    d_p, k_p = d_pt.min(-1)
    s_s = s_seg.gather(-1, k_s[..., None])[..., 0]
    s_p = s_pt[:, None].expand_as(d_pt).gather(-1, k_p[..., None])[..., 0]
    return torch.minimum(d_s, d_p), torch.where(d_s <= d_p, s_s, s_p), seg_len.sum(-1)


def lane_projections(
    pts: torch.Tensor,
    route: torch.Tensor,
    route_valid: torch.Tensor | None = None,
    where: str = "lane_projections",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``polyline_projection`` of pts [B, N, 2] on each lane of a route [B, P, 2] or [B, R, P, 2]
    (route_valid [B, P] / [B, R, P] bool, default all valid) -> distance [B, R, N], arc length s
    [B, R, N] and each lane's length S [B, R]. One ValueError naming ``where`` for a bad shape."""
    B = pts.shape[0]
    if route.dim() not in (3, 4) or route.shape[0] != B or route.shape[-1] != 2:
        raise ValueError(
            f"{where}: route must be [B, P, 2] or [B, R, P, 2] with B={B}, got {tuple(route.shape)}"
        )
    lanes = route if route.dim() == 4 else route[:, None]
    R, P = lanes.shape[1:3]
    if route_valid is None:
        route_valid = torch.ones(B, R, P, dtype=torch.bool, device=route.device)
    valid = route_valid if route_valid.dim() == 3 else route_valid[:, None]
    if valid.shape != (B, R, P):
        raise ValueError(
            f"{where}: route_valid must be {tuple(route.shape[:-1])}, got "
            f"{tuple(route_valid.shape)}"
        )
    lanes = lanes.to(pts.dtype)
    proj = [polyline_projection(pts, lanes[:, r], valid[:, r]) for r in range(R)]
    d, s, S = (torch.stack([p[i] for p in proj], 1) for i in range(3))
    return d, s, S


def goal_energy(
    ego_cand: torch.Tensor,
    route: torch.Tensor,
    route_valid: torch.Tensor | None = None,
    dead_end: tuple[float, float] | None = None,
) -> torch.Tensor:
    """E_g / w_g: mean over the F steps of the distance from each waypoint to the route.

    ego_cand [B, K, F, 3 or 2], route [B, P, 2] or [B, R, P, 2] (R lanes: each waypoint's
    distance is to the nearest), route_valid [B, P] / [B, R, P] bool (default: all points
    valid; repeated points, e.g. padding with the last point, are zero-length segments and
    harmless), dead_end (L, c): the module docstring's dead-end cost on a route of lanes
    (None or c = 0: none) -> [B, K]. A route with one valid point is that point; with none,
    E_g = 0.
    """
    B, K, F = ego_cand.shape[:3]
    pts = ego_cand[..., :2].reshape(B, K * F, 2)
    d, s, S = lane_projections(pts, route, route_valid, "goal_energy")
    R = d.shape[1]
    if dead_end is not None and dead_end[1] > 0 and R > 1:
        L, c = dead_end
        dead = dead_end_lanes(S)
        into = ((s - (S - L)[..., None]) / L).clamp(0.0, 1.0)
        d = d + c * into * dead[..., None]
    d = d.amin(1)
    d = torch.where(torch.isfinite(d), d, torch.zeros_like(d))
    return d.view(B, K, F).mean(-1)


class GoalEnergy(nn.Module):
    """E_g with a learnable (softplus) scale: w_g * goal_energy(ego_cand, route, route_valid).

    ``eval_weight``: the fixed w_g used whenever the module is in eval mode (validation, open and
    closed loop); None uses the learned one there too. Training always uses the learned w_g, so
    E_a learns the expert's preferences next to a weak route prior and inference adds a strong
    one (trained against a strong prior, E_a learns to crawl; the numbers are in
    conf/model/cpu.yaml). ``dead_end_length`` / ``dead_end_cost``: L and c of the module
    docstring, in training and eval (c = 0: none; only a route of lanes has dead ends).
    ``eval_progress_weight``: w_p of the module docstring, eval mode only."""

    def __init__(
        self,
        w_goal: float = 1.0,
        eval_weight: float | None = None,
        dead_end_length: float = 60.0,
        dead_end_cost: float = 0.0,
        eval_progress_weight: float = 0.0,
    ) -> None:
        super().__init__()
        self.raw_w_g = nn.Parameter(torch.tensor(inv_softplus(w_goal)))
        self.eval_weight = None if eval_weight is None else float(eval_weight)
        self.dead_end = (1.0, 0.0)
        self.set_dead_end(dead_end_length, dead_end_cost)
        self.set_progress(eval_progress_weight)

    def set_weight(self, w_goal: float | None) -> None:
        """Set the inference w_g (e.g. to probe a trained planner at another goal weight); None
        falls back to the learned one. The learned parameter is left as trained."""
        self.eval_weight = None if w_goal is None else float(w_goal)

    def set_dead_end(self, length: float | None = None, cost: float | None = None) -> None:
        """Set the dead-end cost's L (m, > 0) and c (m, >= 0); None leaves one as it is."""
        L = self.dead_end[0] if length is None else float(length)
        c = self.dead_end[1] if cost is None else float(cost)
        if not L > 0 or not c >= 0:
            raise ValueError(
                f"E_g's dead end: model.goal.dead_end_length must be > 0 and dead_end_cost "
                f">= 0, got {L} and {c}"
            )
        self.dead_end = (L, c)

    def set_progress(self, weight: float) -> None:
        """Set the eval-mode progress reward w_p (>= 0; 0: none)."""
        if not weight >= 0:
            raise ValueError(f"E_g: model.goal.eval_progress_weight must be >= 0, got {weight}")
        self.progress_weight = float(weight)

    def weight(self) -> torch.Tensor:
        """The w_g in effect: the learned one in training mode, ``eval_weight`` (if set) in eval."""
        if self.eval_weight is not None and not self.training:
            return self.raw_w_g.new_tensor(self.eval_weight)
        return Fn.softplus(self.raw_w_g)

    def forward(
        self, ego_cand: torch.Tensor, route: torch.Tensor, route_valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        """ego_cand [B, K, F, 3] in the SDV's frame at t0 -> E_g [B, K]."""
        E = self.weight() * goal_energy(ego_cand, route, route_valid, self.dead_end)
        if self.progress_weight > 0 and not self.training:
            E = E - self.progress_weight * ego_cand[..., -1, 0].to(E.dtype)
        return E
