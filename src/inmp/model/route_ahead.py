"""E_m, a learned energy of the SDV's candidates given the route ahead (beyond the paper).

E_a reads F_b, whose raster ends 32 m ahead, and the SDV's speed; E_g's fixed form charges the
distance to the nearest lane and a linear dead-end cost. Neither can say *how* the expert's speed
and lane depend on where its lane ends: it slows to the main lane's speed by x = 180 m and merges
between 205 and 228 m of a ramp that ends at 230 m (docs/results.md). Fitted on exact state, the
route ahead carries ~0.9 m of plan L2 @4 s that the ego status lacks (status 3.72 m, status +
route 2.82 m; benchmarks/bench_plan_ceiling.py). Unlike the SDV's past (E_h, ``ego_history``),
the route is a cause of the expert's motion, not a correlate of it.

E_m(tau_0) = MLP([phi(tau_0), rho(tau_0), rho(0), v0]) is added to E_a of the SDV (node 0), with
per future step phi the candidate's lead over the constant-velocity extrapolation, its lateral
offset and heading change (``inmp.model.energy.cv_offsets``), and rho of a point three route
features: its distance to the nearest lane and to the nearest lane that goes on (/ ``lat_scale``,
clipped at ``CLIP``), and how far the nearest dead-end lane (``inmp.model.goal``'s rule) runs on
past its projection (/ ``length_scale``, ``CLIP`` where no lane ends in view); rho(0) is the
SDV's own place at t0, v0 its speed (/ ``speed_scale``). The MLP's last layer starts at zero, so
an untrained E_m is the paper's E_a.

``stream`` adds what the main lane's traffic does (``stream_features``: its mean speed against
v0, how many actor nodes drive in it, the x of the one nearest to the SDV): the expert slows to
the stream's speed before it merges, and the route and the SDV's past alone cannot tell that
speed (a prior on them kept the ramp's speed into the merge and collided there,
docs/results.md). ``gaps`` adds, per candidate and future step, where it sits between the
stream's leader and follower extrapolated at constant velocity (``gap_features``): what the
expert's gap acceptance reads.
"""

from __future__ import annotations

import torch
from torch import nn

from inmp import VEHICLE
from inmp.model.energy import cv_offsets
from inmp.model.goal import dead_end_lanes, lane_projections
from inmp.model.interaction import zero_energy_mlp

CLIP = 3.0
STREAM_LANE = 2.0  # m: an actor this close to a lane that goes on drives in the stream
STREAM_REACH = 40.0  # m: ... and this far ahead of or behind the SDV at most
# the actor nodes E_m's ``stream`` reads: state [B, N, 4], valid [B, N], cls [B, N]; or None
Actors = tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None


def route_features(
    pts: torch.Tensor, route: torch.Tensor, lat_scale: float, length_scale: float
) -> torch.Tensor:
    """rho of the module docstring: pts [B, N, 2], route [B, P, 2] or [B, R, P, 2] -> [B, N, 3]
    (distance to the nearest lane, to the nearest lane that goes on, the nearest dead end's
    remaining length), each scaled and clipped to [0, CLIP]."""
    d, s, S = lane_projections(pts, route, where="route_features")  # [B, R, N] x2, [B, R]
    dead = dead_end_lanes(S)[..., None]  # [B, R, 1]
    inf = torch.full_like(d, float("inf"))
    d_on = torch.where(dead, inf, d).amin(1)
    # the dead-end lane nearest to each point, and what is left of it ahead of the projection
    d_dead, r = torch.where(dead, d, inf).min(1, keepdim=True)
    rem = (S[..., None] - s).gather(1, r)[:, 0] / length_scale
    rem = torch.where(torch.isfinite(d_dead[:, 0]), rem, torch.full_like(rem, CLIP))
    lat = torch.stack([d.amin(1), d_on], -1) / lat_scale  # inf (no such lane) clamps to CLIP
    return torch.cat([lat, rem[..., None]], -1).clamp(0.0, CLIP)


def stream_mask(
    route: torch.Tensor, state: torch.Tensor, valid: torch.Tensor, cls: torch.Tensor
) -> torch.Tensor:
    """[B, N] bool: the vehicles of actor nodes state [B, N, 4] (valid, cls [B, N]) within
    STREAM_LANE of a lane of route [B, (R,) P, 2] that goes on (extended STREAM_REACH behind the
    SDV) and within STREAM_REACH of the SDV along x."""
    # a route's lanes start at the SDV: extended backwards, they also hold the cars behind it
    lanes = route if route.dim() == 4 else route[:, None]
    ahead = lanes[:, :, 1:2] - lanes[:, :, :1]
    unit = ahead / torch.linalg.vector_norm(ahead, dim=-1, keepdim=True).clamp_min(1e-6)
    lanes = torch.cat([lanes[:, :, :1] - STREAM_REACH * unit, lanes], 2)
    rho = route_features(state[..., :2], lanes, 1.0, 1.0)  # [B, N, 3]; rho[..., 1]: d_on in m
    ins = valid & (cls == VEHICLE) & (rho[..., 1] < STREAM_LANE)
    return ins & (state[..., 0].abs() < STREAM_REACH)


def stream_features(
    route: torch.Tensor,
    state: torch.Tensor,
    valid: torch.Tensor,
    cls: torch.Tensor,
    v0: torch.Tensor,
    speed_scale: float,
) -> torch.Tensor:
    """The main lane's traffic: route [B, (R,) P, 2], the actors' state [B, N, 4] (x, y, yaw,
    speed in the SDV's t0 frame), valid [B, N] bool, cls [B, N], the SDV's speed v0 [B] ->
    [B, 3]: the mean speed of the stream's vehicles (``stream_mask``) minus v0 (/ speed_scale;
    0 without one), their count (/ 4, at most 1) and the x of the one nearest to the SDV (/ 20 m,
    clipped to +-CLIP; CLIP without one)."""
    ins = stream_mask(route, state, valid, cls)
    n = ins.sum(-1)
    mean_v = (state[..., 3] * ins).sum(-1) / n.clamp_min(1)
    dv = torch.where(n > 0, (mean_v - v0) / speed_scale, torch.zeros_like(v0))
    x = torch.where(ins, state[..., 0], torch.full_like(state[..., 0], 1e6))
    near = x.gather(-1, x.abs().argmin(-1, keepdim=True))[:, 0] / 20.0
    return torch.stack([dv, (n / 4.0).clamp(max=1.0), near.clamp(-CLIP, CLIP)], -1)


def gap_features(
    route: torch.Tensor,
    state: torch.Tensor,
    valid: torch.Tensor,
    cls: torch.Tensor,
    cand: torch.Tensor,
    t: torch.Tensor,
) -> torch.Tensor:
    """Where each candidate sits in the stream's gap: cand [B, K, F, 3] (SDV t0 frame), t [F]
    (s) and the actors as in ``stream_features`` -> [B, K, 2 F]: per future step the lead of
    the stream's leader (the nearest stream vehicle with x > 0, ``stream_mask``) over the
    candidate, then the candidate's over the follower (x <= 0), both along x with the two at
    constant velocity (speed x cos yaw), / 20 m and clipped to +-CLIP (CLIP without one)."""
    ins = stream_mask(route, state, valid, cls)
    x, vx = state[..., 0], state[..., 3] * torch.cos(state[..., 2])
    big = torch.full_like(x, 1e6)
    ahead, behind = ins & (x > 0), ins & (x <= 0)
    f = torch.where(ahead, x, big).argmin(-1, keepdim=True)  # [B, 1]
    r = torch.where(behind, -x, big).argmin(-1, keepdim=True)
    has_f, has_r = ahead.any(-1), behind.any(-1)
    ext = {k: x.gather(-1, i) + vx.gather(-1, i) * t for k, i in (("f", f), ("r", r))}  # [B, F]
    lead_f = (ext["f"][:, None] - cand[..., 0]) / 20.0  # [B, K, F]
    lead_r = (cand[..., 0] - ext["r"][:, None]) / 20.0
    lead_f = torch.where(has_f[:, None, None], lead_f, torch.full_like(lead_f, CLIP))
    lead_r = torch.where(has_r[:, None, None], lead_r, torch.full_like(lead_r, CLIP))
    return torch.cat([lead_f, lead_r], -1).clamp(-CLIP, CLIP)


class RouteAheadEnergy(nn.Module):
    """E_m: SDV candidates [B, K, F, 3] in its t0 frame, route [B, P, 2] or [B, R, P, 2], speed
    [B] -> [B, K].

    ``F``: future steps, ``dt`` apart; ``hidden``: the MLP's width (``model.route_ahead.hidden``;
    the net builds no E_m at 0); ``lat_scale`` / ``length_scale`` (m): rho's units;
    ``lon_scale`` / ``yaw_scale`` (m, rad): phi's, lateral offsets in ``lat_scale``;
    ``speed_scale`` (m/s): v0's; ``stream``: also read the main lane's traffic (the actor
    nodes, ``stream_features``)."""

    def __init__(
        self,
        F: int,
        dt: float,
        hidden: int = 0,
        lat_scale: float = 2.0,
        length_scale: float = 50.0,
        lon_scale: float = 5.0,
        yaw_scale: float = 0.2,
        speed_scale: float = 20.0,
        stream: bool = False,
        gaps: bool = False,
    ) -> None:
        super().__init__()
        if hidden < 1 or min(lat_scale, length_scale, lon_scale, yaw_scale, speed_scale) <= 0:
            raise ValueError(
                "RouteAheadEnergy: model.route_ahead needs hidden >= 1 (0 turns E_m off) and "
                f"positive scales; got hidden={hidden}, lat_scale={lat_scale}, length_scale="
                f"{length_scale}, lon_scale={lon_scale}, yaw_scale={yaw_scale}, speed_scale="
                f"{speed_scale}"
            )
        self.F = F
        self.scales = (lon_scale, lat_scale, yaw_scale)
        self.lat_scale, self.length_scale, self.speed_scale = lat_scale, length_scale, speed_scale
        self.register_buffer("t_future", torch.arange(1, F + 1) * float(dt), persistent=False)
        self.stream, self.gaps = bool(stream), bool(gaps)
        self.mlp = zero_energy_mlp(6 * F + 4 + 3 * self.stream + 2 * F * self.gaps, hidden)

    def forward(
        self, cand: torch.Tensor, route: torch.Tensor, speed: torch.Tensor, actors: Actors = None
    ) -> torch.Tensor:
        return self.mlp(self.inputs(cand, route, speed, actors))[..., 0]

    def inputs(
        self, cand: torch.Tensor, route: torch.Tensor, speed: torch.Tensor, actors: Actors
    ) -> torch.Tensor:
        """The MLP's input [B, K, 6 F + 4 (+ 3) (+ 2 F)] (the module docstring's phi, rho,
        rho(0), v0; with ``stream`` the actors' (state, valid, cls) give ``stream_features``,
        with ``gaps`` ``gap_features``)."""
        B, K, F, _ = cand.shape
        if F != self.F or speed.shape != (B,):
            raise ValueError(
                f"RouteAheadEnergy: built for F = {self.F}; got cand {tuple(cand.shape)}, "
                f"ego_speed {tuple(speed.shape)}"
            )
        dtype = self.mlp[0].weight.dtype
        cand, v0 = cand.to(dtype), speed.to(dtype)
        phi = cv_offsets(cand, v0[:, None], self.t_future, self.scales)  # [B, K, F, 3]
        pts = torch.cat([cand.new_zeros(B, 1, 2), cand[..., :2].reshape(B, K * F, 2)], 1)
        rho = route_features(pts, route.to(dtype), self.lat_scale, self.length_scale)
        here = [rho[:, 0], (v0 / self.speed_scale)[:, None]]
        per = [torch.cat([phi, rho[:, 1:].view(B, K, F, 3)], -1).flatten(-2)]
        if self.stream or self.gaps:
            if actors is None:
                raise ValueError(
                    "RouteAheadEnergy: model.route_ahead.stream / gaps need the actor nodes"
                )
            st, ok, cls = actors
            st, rt = st.to(dtype), route.to(dtype)
            if self.stream:
                here.append(stream_features(rt, st, ok, cls, v0, self.speed_scale))
            if self.gaps:
                per.append(gap_features(rt, st, ok, cls, cand, self.t_future.to(dtype)))
        here = torch.cat(here, -1)  # [B, 4 (+ 3)]
        return torch.cat([*per, here[:, None].expand(B, K, -1)], -1)
