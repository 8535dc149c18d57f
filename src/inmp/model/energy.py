"""Energies of the joint prediction-planning distribution (paper §3.3, eq. 7-9).

p(T | X; w) = exp(-E(T, X; w)) / Z with
E = sum_i E_a(tau_i) + sum_{i<j} E_s(tau_i, tau_j) + E_g(tau_0)
(each unordered pair counted once; node 0 is the SDV, nodes 1..N the actors).

- E_a, the agent-specific term: an MLP over the BEV feature map F_b sampled bilinearly at each
  candidate waypoint, concatenated with the waypoints -> one score per candidate.
- E_s, the safety term (Sadat et al. 2019): a collision indicator (footprints, approximated by
  circles, overlap at some step) plus a squared safety-distance violation, scaled by the SDV's
  speed for pairs with the SDV; weighted by learnable costs.
- E_g, the goal term: mean projected (point-to-polyline) distance of tau_0 to the route
  (``inmp.model.goal``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

from inmp import PEDESTRIAN
from inmp.core.grid import BevGrid
from inmp.model.goal import inv_softplus


class UnaryEnergy(nn.Module):
    """E_a: cand [B, V, K, F, 3] + F_b [B, C, X, Y] + node state [B, V, 4] -> [B, V, K].

    Per waypoint the MLP sees the C bilinear F_b features (zero outside the grid), the waypoint
    normalised to the grid ([-1, 1]), cos/sin of its yaw and its displacement from the first
    waypoint (in units of ``rel_scale`` metres); plus one flag telling the SDV (node 0) from
    the actors, whose energies mean different things (a cost vs a likelihood).

    ``kinematic`` adds the candidate's motion in its node's own t0 frame, normalised to O(1):
    the longitudinal lead over the constant-velocity extrapolation (/ ``lon_scale``), the
    lateral offset (/ ``lat_scale``), the heading change (/ ``yaw_scale``), and the node's speed
    (/ ``speed_scale``). Candidates of one node differ by a few metres, i.e. by ~0.05 in grid
    units, so without these features the MLP must grow large weights before it can rank them
    at all (measured: L_P barely left its uniform value in 130 steps).

    ``context`` > 0 (beyond the paper) adds a scene vector to every candidate's input: F_b
    average-pooled to ``context_pool`` x ``context_pool`` cells, then a linear layer to
    ``context`` features (ReLU). The waypoint samples only see F_b under a candidate's own path,
    so E_a cannot tell a merge into a gap from one into a car beside the ramp's end unless the
    path crosses it; the pooled map is what the expert's brake-or-go decision depends on
    (0: the paper's E_a).

    ``node_feature`` (beyond the paper) adds the C features of F_b at the node's own present
    position to each of its candidates: the first waypoint lies 0.5 s ahead (~10 m at highway
    speed), so without them E_a never sees the cells whose features carry the actor's motion,
    and cannot correct a detection's state (``inmp.model.node_noise``). Off in every preset:
    with the node noise it flattened the marginals (docs/results.md).
    """

    def __init__(
        self,
        bev_ch: int,
        grid: BevGrid,
        F: int = 8,
        hidden: int = 128,
        rel_scale: float = 20.0,
        kinematic: bool = True,
        dt: float = 0.5,
        lon_scale: float = 5.0,
        lat_scale: float = 2.0,
        yaw_scale: float = 0.2,
        speed_scale: float = 20.0,
        context: int = 0,
        context_pool: int = 4,
        node_feature: bool = False,
    ) -> None:
        super().__init__()
        if context < 0 or context_pool < 1:
            raise ValueError(
                f"UnaryEnergy: model.unary.context must be >= 0 and context_pool >= 1, "
                f"got {context} / {context_pool}"
            )
        self.grid, self.F, self.bev_ch, self.rel_scale = grid, F, bev_ch, rel_scale
        self.context = (
            nn.Sequential(
                nn.AdaptiveAvgPool2d(context_pool),
                nn.Flatten(),
                nn.Linear(bev_ch * context_pool * context_pool, context),
                nn.ReLU(inplace=True),
            )
            if context
            else None
        )
        self.kinematic, self.dt = bool(kinematic), float(dt)
        self.scales = (lon_scale, lat_scale, yaw_scale, speed_scale)
        self.node_feature = bool(node_feature)
        per_wp = bev_ch + 6 + (3 if self.kinematic else 0)
        extra = (1 if self.kinematic else 0) + context + (bev_ch if self.node_feature else 0)
        self.mlp = nn.Sequential(
            nn.Linear(F * per_wp + 1 + extra, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, 1),
        )

    def forward(
        self, F_b: torch.Tensor, cand: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        B, V, K, F, _ = cand.shape
        if F != self.F or F_b.shape[:2] != (B, self.bev_ch) or F_b.dim() != 4:
            raise ValueError(
                f"UnaryEnergy: F_b {tuple(F_b.shape)} / cand {tuple(cand.shape)} do not match "
                f"[B, {self.bev_ch}, X, Y] / [B, V, K, {self.F}, 3]"
            )
        g = self.grid.to_normalised(cand[..., :2].to(F_b.dtype))  # [B, V, K, F, 2] (y_n, x_n)
        feat = sample_bev(F_b, self.grid, cand[..., :2])
        yaw = cand[..., 2:3].to(F_b.dtype)
        rel = (cand[..., :2] - cand[..., :1, :2]).to(F_b.dtype) / self.rel_scale
        parts = [feat, g, torch.cos(yaw), torch.sin(yaw), rel]
        extra = []
        if self.kinematic:
            if state is None or state.shape != (B, V, 4):
                raise ValueError(
                    f"UnaryEnergy(kinematic=True) needs the node state [B, V, 4] = "
                    f"{(B, V, 4)}, got {None if state is None else tuple(state.shape)}"
                )
            kin, speed = self._kinematic(cand.to(F_b.dtype), state.to(F_b.dtype))
            parts.append(kin)
            extra.append(speed)
        x = torch.cat(parts, -1).reshape(B, V, K, -1)
        ego = torch.zeros(B, V, K, 1, dtype=x.dtype, device=x.device)
        ego[:, 0] = 1.0
        if self.context is not None:
            extra.append(self.context(F_b)[:, None, None].expand(B, V, K, -1))
        if self.node_feature:
            if state is None or state.shape != (B, V, 4):
                raise ValueError("UnaryEnergy(node_feature=True) needs the node state [B, V, 4]")
            here = sample_bev(F_b, self.grid, state[..., :2])  # [B, V, C]
            extra.append(here[:, :, None].expand(B, V, K, -1))
        return self.mlp(torch.cat([x, ego, *extra], -1)).squeeze(-1)

    def _kinematic(
        self, cand: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """cand [B, V, K, F, 3], state [B, V, 4] -> per-waypoint (lon lead, lat, dyaw) [B, V, K,
        F, 3] and the node speed [B, V, K, 1], both normalised (see the class docstring)."""
        lon_s, lat_s, yaw_s, v_s = self.scales
        t = torch.arange(1, self.F + 1, dtype=cand.dtype, device=cand.device) * self.dt
        kin = cv_offsets(cand, state[..., 3, None], t, (lon_s, lat_s, yaw_s), state[..., None, :3])
        speed = (state[..., 3:4, None] / v_s).expand(-1, -1, cand.shape[2], 1)
        return kin, speed


def cv_offsets(
    xyyaw: torch.Tensor,
    v0: torch.Tensor,
    t: torch.Tensor,
    scales: tuple[float, float, float],
    origin: torch.Tensor | None = None,
) -> torch.Tensor:
    """Poses xyyaw [..., S, 3] at times t [S] (s; negative in the past) against the constant-
    velocity motion at speed v0 [...] from ``origin`` [..., 3] (x0, y0, yaw0; None: the frame's
    own origin) -> [..., S, 3]: the lead along yaw0 over v0 t, the offset across it and the
    heading change wrapped to [-pi, pi), each divided by its scale (lon, lat, yaw)."""
    lon_s, lat_s, yaw_s = scales
    if origin is None:
        origin = xyyaw.new_zeros(*xyyaw.shape[:-2], 3)
    x0, y0, yaw0 = (origin[..., i, None] for i in range(3))
    dx, dy = xyyaw[..., 0] - x0, xyyaw[..., 1] - y0
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    lon = (c * dx + s * dy - v0[..., None] * t) / lon_s
    lat = (-s * dx + c * dy) / lat_s
    dyaw = torch.remainder(xyyaw[..., 2] - yaw0 + torch.pi, 2 * torch.pi) - torch.pi
    return torch.stack([lon, lat, dyaw / yaw_s], -1)


def sample_bev(F_b: torch.Tensor, grid: BevGrid, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear F_b [B, C, X, Y] at metric points xy [B, ..., 2] -> [B, ..., C] (zero outside)."""
    B, C = F_b.shape[:2]
    g = grid.to_normalised(xy.to(F_b.dtype)).reshape(B, -1, 1, 2)
    feat = Fn.grid_sample(
        F_b, g, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # [B, C, P, 1]
    return feat[..., 0].transpose(1, 2).reshape(*xy.shape[:-1], C)


def waypoint_speed(traj: torch.Tensor, dt: float) -> torch.Tensor:
    """Speed along a trajectory [..., F, 3] -> [..., F] from consecutive waypoints (the first
    step repeats the second's, as the start point is not part of the candidate)."""
    v = torch.linalg.vector_norm(traj[..., 1:, :2] - traj[..., :-1, :2], dim=-1) / dt
    if v.shape[-1] == 0:
        return torch.zeros(traj.shape[:-1], dtype=traj.dtype, device=traj.device)
    return torch.cat([v[..., :1], v], -1)


def footprint_circles(
    traj: torch.Tensor, size: torch.Tensor, cls: torch.Tensor | None, n_circles: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cover each box (w, l) by circles along its heading.

    traj [B, V, K, F, 3], size [B, V, 2] (w, l), cls [B, V] -> centres [B, V, K, F, n, 2],
    radius [B, V]. Vehicles: ``n_circles`` equal circles of radius sqrt((l/2n)^2 + (w/2)^2)
    centred on the n equal slices of the box (they cover it); pedestrians: one circle (the
    n slots repeat it, which leaves minimum distances unchanged).
    """
    w, l = size[..., 0], size[..., 1]
    n = torch.full_like(w, float(n_circles))
    if cls is not None:
        n = torch.where(cls == PEDESTRIAN, torch.ones_like(n), n)
    m = torch.arange(n_circles, device=traj.device, dtype=traj.dtype)
    m = torch.minimum(m, n[..., None] - 1)  # pedestrians: every slot is slice 0
    off = -l[..., None] / 2 + l[..., None] / (2 * n[..., None]) * (2 * m + 1)  # [B, V, n]
    radius = torch.sqrt((l / (2 * n)) ** 2 + (w / 2) ** 2)
    yaw = traj[..., 2:3]  # [B, V, K, F, 1]
    off = off[:, :, None, None, :]
    cx = traj[..., 0:1] + off * torch.cos(yaw)
    cy = traj[..., 1:2] + off * torch.sin(yaw)
    return torch.stack([cx, cy], -1), radius


class SafetyEnergy(nn.Module):
    """E_s(tau_i, tau_j) = w_c * collision + w_d * violation, pairwise [B, V, V, K, K].

    collision = 1 if the circle footprints overlap at some step (clearance < 0), else 0;
    violation = sum_f s_f * max(0, d_safe - clearance_f)^2 with clearance_f the smallest gap
    between the two footprints at step f and s_f the SDV candidate's speed (m/s) at step f for
    pairs with the SDV (node 0), 1 for actor-actor pairs. w_c, w_d are learnable (softplus).
    The result is symmetric (E[i, j, a, b] = E[j, i, b, a]), zero on the diagonal and for
    pairs with an invalid node. The geometric terms do not depend on learnable parameters, so
    they are computed without autograd, coarse to fine: node pairs whose candidate sets never
    come within reach are skipped, then box-centre distances (one matrix product) select the
    (candidate pair, step) entries that can matter, and only those get the exact
    circle-by-circle distances; node pairs go in chunks of at most ``max_elems`` entries.

    Beyond the paper, margins in eval mode (validation, open and closed loop), which absorb the
    detector's position and velocity errors that the trained margin does not (None: d_safe):
    ``eval_d_safe`` is the SDV's margin across its heading, ``eval_d_lon`` (None: the same) the
    one along it, d(phi) = d_lat + (d_lon - d_lat) cos^2 phi for a pair with the SDV, phi the
    angle between the SDV's heading and the line to the other box's centre at that step (a
    headway ahead and behind without pushing the SDV away from a car in the next lane);
    ``eval_d_actors`` is the margin of the pairs of actors (their marginals' spacing).
    """

    def __init__(
        self,
        d_safe: float = 1.0,
        w_collision: float = 1.0,
        w_distance: float = 0.1,
        n_circles: int = 3,
        dt: float = 0.5,
        max_elems: int = 1 << 24,
        eval_d_safe: float | None = None,
        eval_d_lon: float | None = None,
        eval_d_actors: float | None = None,
    ) -> None:
        super().__init__()
        if d_safe < 0 or n_circles < 1 or dt <= 0:
            raise ValueError(
                "SafetyEnergy: need d_safe >= 0, n_circles >= 1, dt > 0; "
                f"got {d_safe}, {n_circles}, {dt}"
            )
        self.d_safe, self.n_circles, self.dt, self.max_elems = d_safe, n_circles, dt, max_elems
        self.raw_w_c = nn.Parameter(torch.tensor(inv_softplus(w_collision)))
        self.raw_w_d = nn.Parameter(torch.tensor(inv_softplus(w_distance)))
        self.eval_d_safe = self.eval_d_lon = self.eval_d_actors = None
        self.set_eval_margin(eval_d_safe, eval_d_lon, eval_d_actors)

    def set_eval_margin(
        self,
        eval_d_safe: float | None = None,
        eval_d_lon: float | None = None,
        eval_d_actors: float | None = None,
    ) -> None:
        """The eval-mode margins of the class docstring (None leaves one as it is); what
        ``inference.d_safe`` / ``d_lon`` / ``d_actors`` set."""
        for key, value in (
            ("eval_d_safe", eval_d_safe),
            ("eval_d_lon", eval_d_lon),
            ("eval_d_actors", eval_d_actors),
        ):
            if value is not None:
                if value < 0:
                    raise ValueError(f"E_s: model.safety.{key} must be >= 0, got {value}")
                setattr(self, key, float(value))

    def clear_eval_margin(self) -> None:
        """Eval-mode margins back to d_safe (what training uses)."""
        self.eval_d_safe = self.eval_d_lon = self.eval_d_actors = None

    @property
    def margin(self) -> tuple[float, float, float]:
        """The margins in effect, (the SDV's across and along its heading, the actors'): all
        d_safe in training."""
        if self.training:
            return self.d_safe, self.d_safe, self.d_safe
        lat = self.d_safe if self.eval_d_safe is None else self.eval_d_safe
        lon = lat if self.eval_d_lon is None else self.eval_d_lon
        return lat, lon, self.d_safe if self.eval_d_actors is None else self.eval_d_actors

    @property
    def w_c(self) -> torch.Tensor:
        return Fn.softplus(self.raw_w_c)

    @property
    def w_d(self) -> torch.Tensor:
        return Fn.softplus(self.raw_w_d)

    def forward(
        self,
        cand: torch.Tensor,
        size: torch.Tensor,
        valid: torch.Tensor,
        cls: torch.Tensor | None = None,
        ego_speed: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """cand [B, V, K, F, 3], size [B, V, 2] (w, l), valid [B, V] bool, cls [B, V] optional,
        ego_speed [B] or [B, K, F] (default: from the SDV candidates' waypoints) ->
        [B, V, V, K, K]."""
        coll, viol = self.terms(cand, size, valid, cls, ego_speed)
        return self.w_c * coll + self.w_d * viol

    @torch.no_grad()
    def terms(
        self, cand, size, valid, cls=None, ego_speed=None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The unweighted (collision, violation) tensors, each [B, V, V, K, K]."""
        B, V, K, F, _ = cand.shape
        if size.shape != (B, V, 2) or valid.shape != (B, V) or valid.dtype != torch.bool:
            raise ValueError(
                "SafetyEnergy: size must be [B, V, 2] and valid bool [B, V] "
                f"for cand {tuple(cand.shape)}"
            )
        speed = _ego_speed(cand, ego_speed, self.dt)  # [B, K, F]
        cen, rad = footprint_circles(cand, size.to(cand.dtype), cls, self.n_circles)
        pos = cand[..., :2]
        # Circle centres lie within `off` of the box centre, so centre distance >= off_i + off_j
        # + r_i + r_j + d_safe means zero E_s (0.1 m margin for the fp32 matrix-product form).
        off = torch.linalg.vector_norm(cen - pos[..., None, :], dim=-1).amax(
            dim=(2, 3, 4)
        )  # [B, V]
        reach, margins = off + rad, self.margin
        d_max = max(margins)
        pairs = self._candidate_pairs(cen, rad, valid)  # [P, 3] (b, i, j), i < j
        coll = cand.new_zeros(B, V, V, K, K)
        viol = cand.new_zeros(B, V, V, K, K)
        chunk = max(1, self.max_elems // (F * K * K))
        for s in range(0, pairs.shape[0], chunk):
            b, i, j = pairs[s : s + chunk].unbind(-1)
            P = b.shape[0]
            pi, pj = pos[b, i].transpose(1, 2), pos[b, j].transpose(1, 2)  # [P, F, K, 2]
            mid = 0.5 * (pi.mean(2, keepdim=True) + pj.mean(2, keepdim=True))
            lim = (reach[b, i] + reach[b, j] + d_max + 0.1)[:, None, None, None]
            p, f, a, c = (_sq_dist(pi - mid, pj - mid) < lim**2).nonzero(as_tuple=True)
            bp, ip, jp = b[p], i[p], j[p]
            ci, cj = cen[bp, ip, a, f], cen[bp, jp, c, f]  # [M, n, 2]
            d = torch.hypot(
                ci[:, :, None, 0] - cj[:, None, :, 0], ci[:, :, None, 1] - cj[:, None, :, 1]
            )
            clr = d.flatten(1).amin(-1) - rad[bp, ip] - rad[bp, jp]
            scale = torch.where(ip == 0, speed[bp, a, f], torch.ones_like(clr))
            d_safe = self._pair_margin(cand, bp, ip, jp, a, c, f, *margins)
            flat = (p * K + a) * K + c
            col = (
                cand.new_zeros(P * K * K)
                .index_add_(0, flat, (clr < 0).to(cand.dtype))
                .clamp_max_(1.0)
            )
            vio = cand.new_zeros(P * K * K).index_add_(
                0, flat, scale * (d_safe - clr).clamp_min(0.0) ** 2
            )
            col, vio = col.view(P, K, K), vio.view(P, K, K)
            coll[b, i, j], coll[b, j, i] = col, col.transpose(1, 2)
            viol[b, i, j], viol[b, j, i] = vio, vio.transpose(1, 2)
        return coll, viol

    @staticmethod
    def _pair_margin(
        cand, b, i, j, a, c, f, d_lat: float, d_lon: float, d_actors: float
    ) -> torch.Tensor | float:
        """The margin [M] of each entry (b, i, j, a, c, f), j > i: d(phi) of the class docstring
        for pairs with the SDV (i = 0), d_actors for pairs of actors (a float where all agree)."""
        if d_lat == d_lon == d_actors:  # training and the paper's cost: one scalar margin
            return d_lat
        actors = torch.full_like(f, d_actors, dtype=cand.dtype)
        if d_lon == d_lat:
            return torch.where(i == 0, torch.full_like(actors, d_lat), actors)
        ego = cand[b, 0, a, f]  # [M, 3]
        off = cand[b, j, c, f, :2] - ego[:, :2]
        along = off[:, 0] * torch.cos(ego[:, 2]) + off[:, 1] * torch.sin(ego[:, 2])
        cos2 = along**2 / (off**2).sum(-1).clamp_min(1e-12)
        return torch.where(i == 0, d_lat + (d_lon - d_lat) * cos2, actors)

    def _candidate_pairs(
        self, cen: torch.Tensor, rad: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """Valid node pairs (b, i, j), i < j, whose candidate sets come within d_safe at some step
        (per-step bounding boxes of all circle centres); the others have exactly zero E_s."""
        B, V = valid.shape
        lo = cen.amin(dim=(2, 4))  # [B, V, F, 2]
        hi = cen.amax(dim=(2, 4))
        gap = torch.maximum(lo[:, None] - hi[:, :, None], lo[:, :, None] - hi[:, None]).amax(
            -1
        )  # [B, V, V, F]
        reach = (rad[:, :, None] + rad[:, None] + max(self.margin))[..., None]
        near = (gap < reach).any(-1)
        upper = torch.triu(torch.ones(V, V, dtype=torch.bool, device=valid.device), 1)
        keep = near & upper & valid[:, :, None] & valid[:, None]
        return keep.nonzero()


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances [..., Ka, Kb] of points a [..., Ka, 2] and b [..., Kb, 2], as one
    batched matrix product of augmented vectors (|a|^2 + |b|^2 - 2 a.b)."""
    one = torch.ones_like(a[..., :1])
    A = torch.cat([a, (a * a).sum(-1, keepdim=True), one], -1)
    Bm = torch.cat([-2 * b, torch.ones_like(b[..., :1]), (b * b).sum(-1, keepdim=True)], -1)
    return A @ Bm.transpose(-1, -2)


def _ego_speed(cand: torch.Tensor, ego_speed: torch.Tensor | None, dt: float) -> torch.Tensor:
    B, _, K, F, _ = cand.shape
    if ego_speed is None:
        return waypoint_speed(cand[:, 0], dt)
    if ego_speed.shape == (B,):
        return ego_speed[:, None, None].to(cand.dtype).expand(B, K, F)
    if ego_speed.shape == (B, K, F):
        return ego_speed.to(cand.dtype)
    raise ValueError(
        f"SafetyEnergy: ego_speed must be [B] or [B, K, F] = {(B, K, F)}, "
        f"got {tuple(ego_speed.shape)}"
    )
