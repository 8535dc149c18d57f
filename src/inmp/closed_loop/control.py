"""Tracking a planned trajectory tau_0* in the world at the simulation rate (paper §4.3).

A planner outputs tau_0* every replanning step (2 Hz): F waypoints (x, y, yaw) at ``dt`` (0.5 s)
in the ego frame of its t0. The tracker holds that plan, in world coordinates, until the next
one and turns it into the World's controls (acceleration [m/s^2], front-wheel angle [rad]) at
10 Hz:

- lateral: pure pursuit (``inmp.world.expert.pure_pursuit``, the expert's own, with its
  bicycle-model inversion) on the polyline ego-position-at-t0 -> waypoints, extrapolated along
  its last segment; lookahead = clip(lookahead_time * v, lookahead_min, lookahead_max);
- longitudinal: a P-controller toward the plan's speed ``speed_horizon`` s ahead,
  acc = (v_plan(t + h) - v) / h, i.e. gain 1/h: it reproduces a constant planned acceleration
  exactly and absorbs the actuation lag of one sim step;
- kinematic limits: acceleration clipped to ``inmp.world.sim.ACC_RANGE`` (-8, 4) m/s^2 and a
  comfort jerk limit (``max_jerk``), steering to +-``inmp.world.sim.MAX_STEER`` (the World
  clamps again, and never reverses).

A plan whose waypoints barely move (a stop) has no usable direction: the tracker then steers
along the plan's final heading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inmp.world.expert import pure_pursuit
from inmp.world.geometry import Polyline
from inmp.world.sim import ACC_RANGE, MAX_STEER

MIN_SEGMENT = 0.05  # [m] waypoints closer than this to the previous one are dropped


@dataclass(frozen=True)
class TrackerConfig:
    """Gains of the plan tracker (see the module docstring); times in s, lengths in m."""

    lookahead_time: float = 0.9
    lookahead_min: float = 5.0
    lookahead_max: float = 30.0
    speed_horizon: float = 0.5
    max_jerk: float = 20.0  # [m/s^3]

    def __post_init__(self) -> None:
        for name in (
            "lookahead_time",
            "lookahead_min",
            "lookahead_max",
            "speed_horizon",
            "max_jerk",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"closed_loop.tracker.{name} must be > 0, got {getattr(self, name)}"
                )


def plan_to_world(plan: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Waypoints (x, y, yaw) [F, 3] in the ego frame of pose (x, y, yaw) [3] -> world [F, 3]."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    x = pose[0] + c * plan[:, 0] - s * plan[:, 1]
    y = pose[1] + s * plan[:, 0] + c * plan[:, 1]
    return np.stack([x, y, plan[:, 2] + pose[2]], -1)


class PlanTracker:
    """Holds the latest plan (world frame) and returns (acc, steer) for the current state."""

    def __init__(self, cfg: TrackerConfig | None = None, dt: float = 0.1):
        self.cfg = cfg or TrackerConfig()
        self.dt = dt
        self.path: Polyline | None = None
        self._last_acc = 0.0

    def set_plan(self, plan: np.ndarray, pose: np.ndarray, t0: float, plan_dt: float) -> None:
        """plan: [F, 3] (x, y, yaw) in the ego frame of ``pose`` [3] (world), made at time t0;
        waypoint f is at t0 + (f + 1) * plan_dt."""
        w = plan_to_world(np.asarray(plan, np.float64), np.asarray(pose[:3], np.float64))
        pts = np.concatenate([np.asarray(pose[None, :2], np.float64), w[:, :2]])
        step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        # The plan's speed profile: v at the middle of each interval, held at both ends.
        self._times = t0 + plan_dt * (np.arange(len(step)) + 0.5)
        self._speeds = step / plan_dt
        keep = np.r_[True, step > MIN_SEGMENT]
        pts = pts[keep]
        if len(pts) < 2:  # a stop: point along the plan's final heading
            pts = np.stack([pts[0], pts[0] + 10.0 * np.array([np.cos(w[-1, 2]), np.sin(w[-1, 2])])])
        self.path = Polyline(pts)

    def target_speed(self, t: float) -> float:
        return float(np.interp(t, self._times, self._speeds))

    def control(self, ego: np.ndarray, t: float) -> tuple[float, float]:
        """(acceleration, steering) for ego state [5] (x, y, yaw, vx, vy) at time t."""
        if self.path is None:
            raise RuntimeError("PlanTracker.control called before the first set_plan")
        c = self.cfg
        v = float(np.hypot(ego[3], ego[4]))
        acc = (self.target_speed(t + c.speed_horizon) - v) / c.speed_horizon
        jerk = c.max_jerk * self.dt
        acc = float(
            np.clip(
                acc,
                max(ACC_RANGE[0], self._last_acc - jerk),
                min(ACC_RANGE[1], self._last_acc + jerk),
            )
        )
        self._last_acc = acc
        lookahead = float(np.clip(c.lookahead_time * v, c.lookahead_min, c.lookahead_max))
        steer = float(
            np.clip(
                pure_pursuit(np.asarray(ego, np.float64), self.path, lookahead),
                -MAX_STEER,
                MAX_STEER,
            )
        )
        return acc, steer
