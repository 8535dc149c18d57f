"""What the simulator hands to the renderer and the episode store (the world's boundary).

Everything here is already in *our* world frame: right-handed, metres, x along the road's
direction of travel, y to the left, yaw counter-clockwise from +x (highway-env's y points right;
the conversion happens once, in ``inmp.world.sim``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Line styles of lane borders, as drawn by the renderer and the HD map.
LINE_NONE, LINE_DASHED, LINE_SOLID = 0, 1, 2


@dataclass
class Lane:
    """One lane: a centreline polyline with a constant width.

    centreline: [P, 2] float64, world frame, ordered along the direction of travel.
    left_line / right_line: LINE_* style of the border on each side (left = +y side of travel).
    kind: "main" | "ramp" | "merge" (the part of a ramp where merging is allowed) | "junction".
    name: stable id, e.g. "main/1" or "ramp/0".
    """

    centreline: np.ndarray
    width: float
    left_line: int
    right_line: int
    kind: str
    name: str


@dataclass
class RoadGeometry:
    """Static scene: lanes, merge / junction areas and sidewalks (polygons [Q, 2], world frame)."""

    lanes: list[Lane]
    merge_areas: list[np.ndarray] = field(default_factory=list)
    sidewalks: list[np.ndarray] = field(default_factory=list)


@dataclass
class Episode:
    """One simulated episode, agents at ``dt`` (10 Hz), agent 0 is the ego.

    S steps, A agents (every agent that existed at some step).
    states: [S, A, 5] float32 (x, y, yaw, vx, vy), world frame; rows where ``valid`` is False
        are undefined.
    valid: [S, A] bool.
    cls: [A] int64, inmp.VEHICLE / inmp.PEDESTRIAN (ego is a VEHICLE).
    size: [A, 3] float32 (length, width, height) in metres.
    color: [A, 3] uint8 RGB body colour.
    route: [P, 2] float32 high-level route polyline (the target lane's centreline ahead).
    command: [S] int64 high-level command per step (0 follow, 1 left, 2 right), for CIL / VTP.
    road: the static geometry.
    info: scenario name, seed, outcome flags ("success", "collision", "offroad", ...).
    """

    dt: float
    states: np.ndarray
    valid: np.ndarray
    cls: np.ndarray
    size: np.ndarray
    color: np.ndarray
    route: np.ndarray
    command: np.ndarray
    road: RoadGeometry
    info: dict = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.states.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.states.shape[1])
