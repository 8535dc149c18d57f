"""Pedestrians: our own walkers on the sidewalks (highway-env has none).

Walkers stroll along a sidewalk (turning back at its ends). A crossing walker (chance
``crossing_prob``) leaves its sidewalk at a random time, walks straight across the road to the
other sidewalk and strolls on there. While on the road it is mirrored into highway-env as a
non-colliding road object, so IDM cars brake for it like for a stopped car.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.objects import RoadObject

from inmp.world.scenarios import SIDEWALK_WIDTH, Layout

WALK, CROSS = 0, 1
CLOTHES = np.array(
    [
        [40, 40, 60],
        [160, 30, 30],
        [30, 90, 160],
        [220, 200, 60],
        [70, 120, 60],
        [200, 200, 200],
        [110, 70, 50],
    ],
    dtype=np.float64,
)


class WalkerMarker(RoadObject):
    """A crossing walker as highway-env sees it (highway-env frame): an obstacle, no physics."""

    LENGTH = 0.6
    WIDTH = 0.6

    def __init__(self, road, position):
        super().__init__(road, position, heading=0.0, speed=0.0)
        self.collidable = False


class Pedestrians:
    """All walkers of one episode, as arrays (N walkers). Our frame.

    size: [N, 3] (length, width, height); color: [N, 3] uint8.
    """

    def __init__(
        self,
        layout: Layout,
        count: int,
        crossing_prob: float,
        duration_s: float,
        rng: np.random.Generator,
        road=None,
    ):
        self.layout, self.road = layout, road
        n = count
        walks = layout.sidewalks
        self.side = rng.integers(len(walks), size=n) if walks else np.zeros(n, dtype=np.int64)
        self.x = rng.uniform(0.0, layout.end_x, n)
        self.depth = rng.uniform(0.4, SIDEWALK_WIDTH - 0.4, n)
        self.direction = rng.choice([-1.0, 1.0], n)
        self.speed = rng.uniform(1.0, 1.6, n)
        crossing = rng.random(n) < crossing_prob
        self.t_cross = np.where(crossing, rng.uniform(0.0, 0.6 * duration_s, n), np.inf)
        self.phase = np.full(n, WALK)
        self.y = self._sidewalk_y()
        self.target_y = self.y.copy()
        self.size = np.stack(
            [rng.uniform(0.5, 0.7, n), rng.uniform(0.5, 0.7, n), rng.uniform(1.6, 1.9, n)], 1
        )
        base = CLOTHES[rng.integers(len(CLOTHES), size=n)]
        self.color = np.clip(base + rng.normal(0.0, 15.0, (n, 3)), 0, 255).astype(np.uint8)
        self.vel = np.stack([self.direction * self.speed, np.zeros(n)], 1)
        self.markers: dict[int, WalkerMarker] = {}

    def __len__(self) -> int:
        return len(self.x)

    def _sidewalk_y(self) -> np.ndarray:
        y = np.zeros(len(self.x))
        for k, walk in enumerate(self.layout.sidewalks):
            sel = self.side == k
            y[sel] = walk.y_at(self.x[sel], self.depth[sel])
        return y

    def on_sidewalk(self) -> np.ndarray:
        """[N] bool: walker is on a sidewalk (not crossing)."""
        return self.phase == WALK

    def step(self, dt: float, t: float) -> None:
        """Advance all walkers by dt seconds; t is the time at the start of the step."""
        if len(self) == 0:
            return
        old = np.stack([self.x, self.y], 1)
        start = (self.phase == WALK) & (t >= self.t_cross) & (len(self.layout.sidewalks) > 1)
        if start.any():
            self.t_cross[start] = np.inf
            self.phase[start] = CROSS
            self.side[start] = 1 - self.side[start]
            self.target_y[start] = self._sidewalk_y()[start]
        walking = self.phase == WALK
        self.x[walking] += self.direction[walking] * self.speed[walking] * dt
        turn = walking & ((self.x < 0.0) | (self.x > self.layout.end_x))
        self.direction[turn] *= -1.0
        self.x = np.clip(self.x, 0.0, self.layout.end_x)
        crossing = self.phase == CROSS
        dy = self.target_y - self.y
        move = np.clip(dy, -self.speed * dt, self.speed * dt)
        self.y[crossing] += move[crossing]
        arrived = crossing & (np.abs(self.target_y - self.y) < 1e-6)
        self.phase[arrived] = WALK
        self.y[walking | arrived] = self._sidewalk_y()[walking | arrived]
        self.vel = (np.stack([self.x, self.y], 1) - old) / dt
        self._sync_markers()

    def _sync_markers(self) -> None:
        if self.road is None:
            return
        for i in np.flatnonzero(self.phase == CROSS):
            pos = np.array([self.x[i], -self.y[i]])
            if i not in self.markers:
                self.markers[i] = WalkerMarker(self.road, pos)
                self.road.objects.append(self.markers[i])
            self.markers[i].position = pos
        for i in [i for i in self.markers if self.phase[i] != CROSS]:
            self.road.objects.remove(self.markers.pop(i))

    def states(self) -> np.ndarray:
        """[N, 5] (x, y, yaw, vx, vy), yaw along the walking direction."""
        speed = np.linalg.norm(self.vel, axis=1)
        yaw = np.where(
            speed > 1e-6,
            np.arctan2(self.vel[:, 1], self.vel[:, 0]),
            np.where(self.direction > 0, 0.0, np.pi),
        )
        return np.stack([self.x, self.y, yaw, self.vel[:, 0], self.vel[:, 1]], 1)
