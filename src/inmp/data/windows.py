"""Sample windows over an episode, and the world -> t0-ego-frame geometry of one window.

A window is anchored at a 2 Hz frame t0: ``past`` frames t0 - (past-1)*0.5 s .. t0 (2 s for
the paper's 5) and ``future`` steps t0 + 0.5 s .. t0 + future*0.5 s (4 s for 8). Every output
is in the ego frame at t0 (x forward, y left, yaw counter-clockwise), as the contract
``inmp.core.sample`` requires; the agents kept are those inside the BEV grid (+ margin) at t0,
nearest first, padded to ``max_agents``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inmp.core.grid import BevGrid
from inmp.world.geometry import route_lanes
from inmp.world.types import Episode


@dataclass(frozen=True)
class WindowConfig:
    """past: frames (T); future: steps (F); stride: 2 Hz frames between successive t0;
    max_agents: N; route_points / route_spacing: P route samples every ``route_spacing`` m;
    route_branches: R, the route's lanes per window (a route of fewer repeats its first);
    agent_margin: metres beyond the BEV grid within which agents are still kept."""

    past: int = 5
    future: int = 8
    stride: int = 1
    max_agents: int = 32
    route_points: int = 20
    route_spacing: float = 3.0
    route_branches: int = 3
    agent_margin: float = 2.0
    frame_dt: float = 0.5

    def __post_init__(self) -> None:
        for name in ("past", "future", "stride", "max_agents", "route_points", "route_branches"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"data.window.{name} must be >= 1, got {getattr(self, name)}")


def step_ratio(dt: float, frame_dt: float) -> int:
    """10 Hz steps per 2 Hz frame (5), checked to be an integer."""
    r = frame_dt / dt
    if abs(r - round(r)) > 1e-6:
        raise ValueError(f"frame period {frame_dt} s is not a multiple of the episode dt {dt} s")
    return int(round(r))


def window_t0_frames(
    frame_steps: np.ndarray, num_steps: int, dt: float, cfg: WindowConfig
) -> list[int]:
    """2 Hz frame indices k usable as t0: ``past`` frames before and the full future recorded."""
    r = step_ratio(dt, cfg.frame_dt)
    ks = range(cfg.past - 1, len(frame_steps), cfg.stride)
    return [k for k in ks if int(frame_steps[k]) + cfg.future * r <= num_steps - 1]


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    """4x4 pose of a frame at (x, y) with heading yaw (z = 0)."""
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = [x, y]
    return t


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def to_frame(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """World points [..., 2] -> the frame of ``pose`` (x, y, yaw) [3]."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = xy - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def to_frame_xyyaw(pose: np.ndarray, xyyaw: np.ndarray) -> np.ndarray:
    """World (x, y, yaw) [..., 3] -> the frame of ``pose`` [3]."""
    return np.concatenate([to_frame(pose, xyyaw[..., :2]), wrap(xyyaw[..., 2:3] - pose[2])], -1)


def resample_route(route: np.ndarray, n: int, spacing: float) -> np.ndarray:
    """Route polyline [Q, 2] (ego frame) -> n points every ``spacing`` m from the point nearest
    the ego (the origin) onwards, clamped at the route's end. Returns [n, 2]."""
    pts = np.asarray(route, np.float64)
    if len(pts) == 0:
        return np.zeros((n, 2))
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
    pts = pts[keep]
    if len(pts) == 1:
        return np.repeat(pts, n, 0)
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    s_cum = np.r_[0.0, np.cumsum(seg_len)]
    # projection of the origin onto every segment, keep the nearest
    u = np.clip(np.einsum("qi,qi->q", -pts[:-1], seg) / seg_len**2, 0.0, 1.0)
    d = np.linalg.norm(pts[:-1] + u[:, None] * seg, axis=1)
    q = int(np.argmin(d))
    s0 = s_cum[q] + u[q] * seg_len[q]
    s = s0 + spacing * np.arange(n)
    return np.stack([np.interp(s, s_cum, pts[:, 0]), np.interp(s, s_cum, pts[:, 1])], -1)


def resample_routes(route: np.ndarray, n: int, spacing: float, branches: int) -> np.ndarray:
    """A route of one polyline [Q, 2] or of several lanes [R, Q, 2] (ego frame) -> [branches,
    n, 2]: each lane resampled as ``resample_route``; fewer lanes than ``branches`` repeat the
    first (E_g takes the nearest lane, so a repeated one changes nothing), more are an error."""
    lanes = route_lanes(route)
    if lanes.ndim != 3 or not 1 <= len(lanes) <= branches:
        raise ValueError(
            f"route must be [Q, 2] or [R, Q, 2] with 1 <= R <= data.window.route_branches = "
            f"{branches}, got {tuple(np.shape(route))}: raise data.window.route_branches"
        )
    out = [resample_route(lane, n, spacing) for lane in lanes]
    return np.stack(out + [out[0]] * (branches - len(out)))


def select_agents(
    xy: np.ndarray, valid: np.ndarray, grid: BevGrid, margin: float, n: int
) -> np.ndarray:
    """Indices (ego excluded) of agents valid at t0 inside the grid + margin, nearest first, <= n.

    xy: [A, 2] ego-frame positions at t0, valid: [A] bool (index 0 is the ego)."""
    inside = (
        valid
        & (xy[:, 0] >= grid.x_min - margin)
        & (xy[:, 0] < grid.x_max + margin)
        & (xy[:, 1] >= grid.y_min - margin)
        & (xy[:, 1] < grid.y_max + margin)
    )
    inside[0] = False
    idx = np.flatnonzero(inside)
    return idx[np.argsort(np.linalg.norm(xy[idx], axis=1), kind="stable")][:n]


def window_geometry(
    ep: Episode, t0_step: int, cfg: WindowConfig, grid: BevGrid
) -> dict[str, np.ndarray]:
    """Every non-sensor field of a Sample for the window at 10 Hz step ``t0_step``.

    Returns numpy arrays named as in ``inmp.core.sample.Sample``: ego_past_poses [T, 4, 4],
    agent_boxes [N, 7], agent_cls [N], agent_valid [N], agent_past [N, T, 3] + valid,
    agent_future [N, F, 3] + valid, ego_past [T, 3], ego_future [F, 3], ego_speed [],
    ego_size [2], route [R, P, 2], command [].
    """
    r = step_ratio(ep.dt, cfg.frame_dt)
    past_steps = t0_step + r * (np.arange(cfg.past) - (cfg.past - 1))
    fut_steps = t0_step + r * (np.arange(cfg.future) + 1)
    if past_steps[0] < 0 or fut_steps[-1] >= ep.num_steps:
        raise ValueError(
            f"window at step {t0_step} does not fit an episode of {ep.num_steps} steps"
        )
    if not (ep.valid[past_steps, 0].all() and ep.valid[fut_steps, 0].all()):
        raise ValueError(f"the ego (agent 0) is not valid over the window at step {t0_step}")
    pose = ep.states[t0_step, 0, :3].astype(np.float64)
    st = ep.states.astype(np.float64)

    xy_t0 = to_frame(pose, st[t0_step, :, :2])
    sel = select_agents(xy_t0, ep.valid[t0_step], grid, cfg.agent_margin, cfg.max_agents)
    n, k = cfg.max_agents, len(sel)

    boxes = np.zeros((n, 7))
    boxes[:k, :2] = xy_t0[sel]
    boxes[:k, 2] = ep.size[sel, 1]  # width across
    boxes[:k, 3] = ep.size[sel, 0]  # length along the heading
    boxes[:k, 4] = wrap(st[t0_step, sel, 2] - pose[2])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    v = st[t0_step, sel, 3:5]
    boxes[:k, 5], boxes[:k, 6] = c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]

    def track(steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = np.zeros((n, len(steps), 3))
        val = np.zeros((n, len(steps)), bool)
        val[:k] = ep.valid[steps][:, sel].T
        out[:k] = np.where(
            val[:k, :, None], to_frame_xyyaw(pose, st[steps][:, sel, :3].transpose(1, 0, 2)), 0.0
        )
        return out, val

    agent_past, agent_past_valid = track(past_steps)
    agent_future, agent_future_valid = track(fut_steps)
    cls = np.zeros(n, np.int64)
    cls[:k] = ep.cls[sel]
    agent_valid = np.zeros(n, bool)
    agent_valid[:k] = True

    t0_inv = np.linalg.inv(se2(*pose))
    ego_past_poses = np.stack([t0_inv @ se2(*st[i, 0, :3]) for i in past_steps])
    ego_past_poses[-1] = np.eye(4)  # exact identity, not inv(T) @ T
    route = resample_routes(
        to_frame(pose, np.asarray(ep.route, np.float64)),
        cfg.route_points,
        cfg.route_spacing,
        cfg.route_branches,
    )
    return {
        "ego_past_poses": ego_past_poses,
        "agent_boxes": boxes,
        "agent_cls": cls,
        "agent_valid": agent_valid,
        "agent_past": agent_past,
        "agent_past_valid": agent_past_valid,
        "agent_future": agent_future,
        "agent_future_valid": agent_future_valid,
        "ego_past": to_frame_xyyaw(pose, st[past_steps, 0, :3]),
        "ego_future": to_frame_xyyaw(pose, st[fut_steps, 0, :3]),
        "ego_speed": np.array(np.hypot(*st[t0_step, 0, 3:5])),
        "ego_size": np.array([ep.size[0, 1], ep.size[0, 0]]),
        "route": route,
        "command": np.array(int(ep.command[t0_step])),
    }
