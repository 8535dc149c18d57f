"""Trajectory sampler (paper §3.3): K candidate trajectories per agent from its current state.

Prediction and planning become classification over a discrete set: each agent (node 0 the SDV
tau_0, nodes 1..N the actors) gets K candidates made of straight lines, circular arcs (constant
curvature) and Euler spirals (curvature linear in arc length), each with a sampled longitudinal
acceleration (NMP / ST-P3 practice: the speed is kept with probability ``keep_speed_prob``, else
a ~ U(accel_range)). Heading and position are integrated numerically in torch on fine sub-steps.

With ``ego.follow_route`` the SDV's curvatures are sampled around its route's own curvature
(``path_curvature``): kappa(s) = kappa_route(s) + the sampled line / arc / spiral, s the arc
length travelled (a Frenet-style prior, Werling et al. 2010). The lateral-acceleration bound
then limits only the deviation from the route, so a fast SDV keeps candidates that follow a bend
its bound alone could not (the ramp's S-bend needs up to v^2 * 0.0128 m/s^2; docs/results.md,
"The SDV's candidates along its route").

For training the ground truth is inserted as candidate 0 (``insert_ground_truth``) and
U(tau_hat), the candidates close to it, is returned so the planning loss can skip them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from inmp import PEDESTRIAN

STRAIGHT, ARC, SPIRAL = 0, 1, 2


@dataclass
class CandidateParams:
    """Per-candidate parameters, each [B, V, K]: kind (STRAIGHT/ARC/SPIRAL, int64), accel
    (m/s^2), kappa0 (1/m, curvature at the start) and dkappa (1/m^2, curvature change per
    metre of arc length; non-zero only for spirals)."""

    kind: torch.Tensor
    accel: torch.Tensor
    kappa0: torch.Tensor
    dkappa: torch.Tensor


class TrajectorySampler:
    """Samples K candidates for every node.

    Curvature is bounded by ``max_curvature`` and by the lateral acceleration
    ``max_lat_accel / v0^2`` so fast agents get gentle arcs. Pedestrians (``cls == PEDESTRIAN``)
    use their own acceleration range, curvature bound and speed cap. ``stratified`` draws the
    acceleration and curvatures of a node's K candidates by Latin hypercube. The last candidate of
    every node is the constant-velocity straight line (index K-1, so inserting the ground truth
    at index 0 keeps it). ``ego``: overrides of these parameters for node 0, the SDV (whose
    motion, e.g. braking on the ramp and accelerating into a gap, differs from the traffic's);
    None samples the SDV like every actor. ``num_candidates`` is K, ``future`` F (steps of
    ``dt`` seconds); both are kept as ``self.K`` / ``self.F``. ``eval_keep_speed_prob``: the
    actors' ``keep_speed_prob`` when ``sample(..., training=False)`` (None: the same as in
    training; the SDV's own prior ``ego`` never changes, without one it is sampled as an
    actor): a detected velocity is off by ~1.7 m/s, so the actors' set can spread its speeds
    wider than training needed without retraining E_a, which scores any candidate
    (docs/results.md, "The actors' candidates at inference").
    """

    def __init__(
        self,
        num_candidates: int,
        future: int = 8,
        dt: float = 0.5,
        accel_range: tuple[float, float] = (-5.0, 5.0),
        keep_speed_prob: float = 0.8,
        max_curvature: float = 0.3,
        max_lat_accel: float = 4.0,
        max_speed: float = 40.0,
        kind_probs: tuple[float, float, float] = (0.2, 0.4, 0.4),
        ped_accel_range: tuple[float, float] = (-1.0, 1.0),
        ped_max_curvature: float = 1.0,
        ped_max_speed: float = 3.0,
        substeps: int = 10,
        stratified: bool = False,
        ego: dict | None = None,
        eval_keep_speed_prob: float | None = None,
    ) -> None:
        K, F = num_candidates, future
        if K < 1:
            raise ValueError(f"TrajectorySampler.num_candidates (K) must be >= 1, got {K}")
        if F < 1 or dt <= 0 or substeps < 1:
            raise ValueError(
                "TrajectorySampler: need future (F) >= 1, dt > 0, substeps >= 1; "
                f"got {F}, {dt}, {substeps}"
            )
        keeps = (
            ("keep_speed_prob", keep_speed_prob),
            ("eval_keep_speed_prob", eval_keep_speed_prob),
        )
        for key, p in keeps:
            if p is not None and not 0.0 <= p <= 1.0:
                raise ValueError(f"TrajectorySampler.{key} must be in [0, 1], got {p}")
        if len(kind_probs) != 3 or min(kind_probs) < 0 or sum(kind_probs) <= 0:
            raise ValueError(
                f"TrajectorySampler.kind_probs must be 3 non-negative weights, got {kind_probs}"
            )
        self.K, self.F, self.dt, self.substeps = K, F, dt, substeps
        self.accel_range, self.keep_speed_prob = accel_range, keep_speed_prob
        self.eval_keep_speed_prob = eval_keep_speed_prob
        self.max_curvature, self.max_lat_accel, self.max_speed = (
            max_curvature,
            max_lat_accel,
            max_speed,
        )
        self.kind_probs = torch.tensor(kind_probs, dtype=torch.float64) / sum(kind_probs)
        self.ped_accel_range, self.ped_max_curvature = ped_accel_range, ped_max_curvature
        self.ped_max_speed = ped_max_speed
        self.stratified = bool(stratified)
        self.follow_route = False  # only node 0's sampler (``ego``) may follow the route
        self.ego = None
        if ego:
            own = dict(
                accel_range=accel_range,
                keep_speed_prob=keep_speed_prob,
                max_curvature=max_curvature,
                max_lat_accel=max_lat_accel,
                max_speed=max_speed,
                kind_probs=kind_probs,
                stratified=stratified,
            )
            ego = dict(ego)
            follow = bool(ego.pop("follow_route", False))
            bad = sorted(set(ego) - set(own))
            if bad:
                valid = sorted([*own, "follow_route"])
                raise ValueError(f"model.sampler.ego: unknown key(s) {bad}; valid: {valid}")
            self.ego = TrajectorySampler(K, F, dt, substeps=substeps, **{**own, **ego})
            self.ego.follow_route = follow

    def sample_params(
        self,
        state: torch.Tensor,
        generator: torch.Generator | None = None,
        cls: torch.Tensor | None = None,
        training: bool = True,
    ) -> CandidateParams:
        """Draw candidate parameters. state [B, V, 4] (x, y, yaw, speed); cls [B, V] optional;
        ``training=False`` keeps the speed with ``eval_keep_speed_prob`` (if set)."""
        _check_state(state)
        B, V, _ = state.shape
        shape, dev, dt = (B, V, self.K), state.device, state.dtype
        ped = _is_ped(cls, B, V, dev)[..., None]

        def u(lo, hi):
            r = torch.rand(shape, generator=generator, device=dev, dtype=dt)
            if self.stratified:
                # Latin hypercube over the K candidates: one draw per 1/K stratum, shuffled, so
                # a node's K values cover the range evenly (fewer near-duplicates, smaller gaps).
                perm = torch.rand(shape, generator=generator, device=dev, dtype=dt).argsort(-1)
                r = (perm.to(dt) + r) / self.K
            return lo + (hi - lo) * r

        kind = torch.multinomial(
            self.kind_probs.to(dev), B * V * self.K, replacement=True, generator=generator
        )
        kind = kind.view(shape)
        p_keep = self.keep_speed_prob
        if not training and self.eval_keep_speed_prob is not None:
            p_keep = self.eval_keep_speed_prob
        keep = torch.rand(shape, generator=generator, device=dev, dtype=dt) < p_keep
        a_veh = u(*self.accel_range)
        a_ped = u(*self.ped_accel_range)
        accel = torch.where(keep, torch.zeros_like(a_veh), torch.where(ped, a_ped, a_veh))

        v0 = state[..., 3:4].clamp_min(0.0)
        # Lateral acceleration bound at the fastest speed the candidate reaches.
        v_top = torch.maximum(v0, v0 + accel * self.F * self.dt)
        kmax_static = torch.where(
            ped,
            torch.full_like(v0, self.ped_max_curvature),
            torch.full_like(v0, self.max_curvature),
        )
        kmax = torch.minimum(kmax_static, self.max_lat_accel / v_top.clamp_min(1e-3) ** 2)
        k0 = u(-1.0, 1.0) * kmax
        k_end = u(-1.0, 1.0) * kmax
        # Spirals sweep from k0 to k_end over the nominal (constant-speed) path length.
        length = (v0 * self.F * self.dt).clamp_min(1.0)
        kappa0 = torch.where(kind == STRAIGHT, torch.zeros_like(k0), k0)
        dkappa = torch.where(kind == SPIRAL, (k_end - k0) / length, torch.zeros_like(k0))
        # The last slot is always the constant-velocity straight line.
        last = torch.zeros_like(kappa0, dtype=torch.bool)
        last[..., -1] = True
        return CandidateParams(
            kind=torch.where(last, torch.full_like(kind, STRAIGHT), kind),
            accel=torch.where(last, torch.zeros_like(accel), accel),
            kappa0=torch.where(last, torch.zeros_like(kappa0), kappa0),
            dkappa=torch.where(last, torch.zeros_like(dkappa), dkappa),
        )

    def rollout(
        self,
        state: torch.Tensor,
        params: CandidateParams,
        cls: torch.Tensor | None = None,
        path: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Integrate the candidates. state [B, V, 4] -> cand [B, V, K, F, 3] (x, y, yaw).

        Speed v(t) = clamp(v0 + a t, 0, v_max) (pedestrians: their own cap); on each sub-step
        the arc length ds is the trapezoid of the speeds, the curvature is evaluated at the
        sub-step's mid arc length, yaw advances by dyaw = kappa ds and the position by the
        chord ds * sinc(dyaw / 2) along the mid-step heading (exact for lines and arcs).
        ``path``: (s, kappa), each [B, V, Q], a reference curvature by arc length
        (``path_curvature``) added to every candidate's own; the total is clipped to
        +-``max_curvature``.
        """
        _check_state(state)
        B, V, _ = state.shape
        n = self.F * self.substeps
        h = self.dt / self.substeps
        t = torch.arange(n + 1, device=state.device, dtype=state.dtype) * h  # [n+1]
        v0 = state[..., 3].clamp_min(0.0)[..., None, None]  # [B, V, 1, 1]
        vmax = torch.where(_is_ped(cls, B, V, state.device), self.ped_max_speed, self.max_speed)
        vmax = vmax.to(state.dtype)[..., None, None]
        v = torch.minimum((v0 + params.accel[..., None] * t).clamp_min(0.0), vmax)  # [B, V, K, n+1]
        ds = 0.5 * (v[..., 1:] + v[..., :-1]) * h  # [B, V, K, n]
        s = torch.cumsum(ds, -1)
        s_mid = s - 0.5 * ds
        kappa = params.kappa0[..., None] + params.dkappa[..., None] * s_mid
        if path is not None:
            kappa = (kappa + curvature_at(*path, s_mid)).clamp(
                -self.max_curvature, self.max_curvature
            )
        dyaw = kappa * ds
        yaw = state[..., 2][..., None, None] + torch.cumsum(dyaw, -1)
        yaw_mid = yaw - 0.5 * dyaw
        chord = ds * torch.sinc(dyaw / (2 * torch.pi))  # torch.sinc(x) = sin(pi x) / (pi x)
        x = state[..., 0][..., None, None] + torch.cumsum(chord * torch.cos(yaw_mid), -1)
        y = state[..., 1][..., None, None] + torch.cumsum(chord * torch.sin(yaw_mid), -1)
        idx = torch.arange(1, self.F + 1, device=state.device) * self.substeps - 1
        return torch.stack([x[..., idx], y[..., idx], yaw[..., idx]], -1)

    @property
    def follows_route(self) -> bool:
        """Whether ``sample`` needs the SDV's route (``ego.follow_route``)."""
        return self.ego is not None and self.ego.follow_route

    def sample(
        self,
        state: torch.Tensor,
        generator: torch.Generator | None = None,
        cls: torch.Tensor | None = None,
        training: bool = True,
        route: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """state [B, V, 4] (x, y, yaw, speed), cls [B, V] optional -> cand [B, V, K, F, 3];
        ``training``: False in eval mode (``eval_keep_speed_prob``); ``route`` [B, P, 2]: the
        SDV's route from its projection on, ego frame (``Batch.route[:, 0]``), needed and used
        only with ``ego.follow_route``."""
        cand = self.rollout(state, self.sample_params(state, generator, cls, training), cls)
        if self.ego is None:
            return cand
        path = None
        if self.ego.follow_route:
            if route is None:
                raise ValueError(
                    "model.sampler.ego.follow_route=true samples the SDV along its route: pass "
                    "route= (Batch.route[:, 0]) to TrajectorySampler.sample"
                )
            path = tuple(t[:, None] for t in path_curvature(route.to(state.dtype)))
        ego_cls = None if cls is None else cls[:, :1]
        e = self.ego
        ego = e.rollout(
            state[:, :1], e.sample_params(state[:, :1], generator, ego_cls), ego_cls, path
        )
        return torch.cat([ego, cand[:, 1:]], 1)


def path_curvature(path: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """A polyline's curvature by arc length. path [B, P, 2] (e.g. a resampled route, which may
    repeat its last point where the route ends) -> (s, kappa), each [B, P - 2]: at every inner
    point its arc length from point 0 and the heading change of its two segments over their mean
    length; 0 where either segment is shorter than ``eps`` m (the route's end)."""
    seg = path[:, 1:] - path[:, :-1]
    length = seg.norm(dim=-1)  # [B, P-1]
    heading = torch.atan2(seg[..., 1], seg[..., 0])
    turn = torch.remainder(heading[:, 1:] - heading[:, :-1] + torch.pi, 2 * torch.pi) - torch.pi
    mean = 0.5 * (length[:, 1:] + length[:, :-1])
    ok = (length[:, 1:] > eps) & (length[:, :-1] > eps)
    kappa = torch.where(ok, turn / mean.clamp_min(eps), torch.zeros_like(turn))
    return torch.cumsum(length, -1)[:, :-1], kappa


def curvature_at(s_tab: torch.Tensor, k_tab: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of a curvature table: s_tab, k_tab [B, V, Q] (s non-decreasing),
    s [B, V, K, n] arc lengths -> kappa [B, V, K, n]; the first value before the table, 0 past
    its end (beyond a route nothing is known, so a straight line)."""
    B, V, K, n = s.shape
    # the first entry repeated in front: one interpolation for any Q >= 1, the first value before
    flat_tab = s_tab.reshape(B * V, -1)
    flat_tab = torch.cat([flat_tab[:, :1], flat_tab], 1)
    k = k_tab.reshape(B * V, -1)
    k = torch.cat([k[:, :1], k], 1)
    flat_s = s.reshape(B * V, K * n).contiguous()
    i = torch.searchsorted(flat_tab, flat_s).clamp(1, flat_tab.shape[1] - 1)
    s0, s1 = flat_tab.gather(1, i - 1), flat_tab.gather(1, i)
    k0, k1 = k.gather(1, i - 1), k.gather(1, i)
    w = ((flat_s - s0) / (s1 - s0).clamp_min(1e-9)).clamp(0.0, 1.0)
    out = k0 + w * (k1 - k0)
    out = torch.where(flat_s > flat_tab[:, -1:], torch.zeros_like(out), out)
    return out.reshape(B, V, K, n)


def insert_ground_truth(
    cand: torch.Tensor, gt: torch.Tensor, gt_valid: torch.Tensor, threshold: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Put the ground truth at candidate index 0 and return U(tau_hat).

    cand [B, V, K, F, 3], gt [B, V, F, 3], gt_valid [B, V] bool (nodes whose whole future is
    known; reduce per-step validity before calling). Returns (cand with gt at index 0 where
    valid, U_mask [B, V, K] bool): U = candidates whose mean L2 waypoint distance to the GT is
    <= ``threshold`` metres, GT (index 0) included; all False for nodes without a GT.
    """
    if gt.shape != cand.shape[:2] + cand.shape[3:]:
        raise ValueError(
            f"insert_ground_truth: gt has shape {tuple(gt.shape)}, "
            f"expected {tuple(cand.shape[:2] + cand.shape[3:])}"
        )
    if gt_valid.shape != cand.shape[:2] or gt_valid.dtype != torch.bool:
        raise ValueError(
            f"insert_ground_truth: gt_valid must be bool {tuple(cand.shape[:2])}, "
            f"got {gt_valid.dtype} {tuple(gt_valid.shape)}"
        )
    first = torch.zeros(cand.shape[:3], dtype=torch.bool, device=cand.device)
    first[..., 0] = True
    put = (first & gt_valid[..., None])[..., None, None]
    out = torch.where(put, gt[:, :, None].to(cand.dtype), cand)
    U = trajectory_distance(out, gt[:, :, None]) <= threshold
    return out, (U | first) & gt_valid[..., None]


def trajectory_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """D(a, b): mean over the F steps of the L2 distance of the (x, y) waypoints.

    a, b [..., F, 3 or 2] (broadcastable) -> [...].
    """
    return torch.linalg.vector_norm(a[..., :2] - b[..., :2], dim=-1).mean(-1)


def _is_ped(cls: torch.Tensor | None, B: int, V: int, dev: torch.device) -> torch.Tensor:
    if cls is None:
        return torch.zeros(B, V, dtype=torch.bool, device=dev)
    if cls.shape != (B, V):
        raise ValueError(f"TrajectorySampler: cls must have shape {(B, V)}, got {tuple(cls.shape)}")
    return cls == PEDESTRIAN


def _check_state(state: torch.Tensor) -> None:
    if state.dim() != 3 or state.shape[-1] != 4 or not state.is_floating_point():
        raise ValueError(
            "TrajectorySampler: state must be float [B, V, 4] (x, y, yaw, speed), "
            f"got {state.dtype} {tuple(state.shape)}"
        )
