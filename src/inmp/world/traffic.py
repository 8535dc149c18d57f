"""Reactive traffic: highway-env's IDM + MOBIL cars, plus a cooperative variant that yields.

Everything here lives in highway-env's frame (x along the road, y to the RIGHT of travel);
``inmp.world.sim`` converts to our frame at the boundary.

The cooperative model: highway-env's MOBIL with politeness 0 never yields, so a dense merge is
unsolvable by anything but forcing. A ``CooperativeVehicle`` with ``cooperative=True`` driving on
the lane next to the ramp yields to a merging car (inside the merge window, ahead of it) that
*commits*: one that noses in, i.e. has moved at least ``COMMIT_OFFSET`` from the ramp centre
towards the main lane. Once it has seen that for ``COOP_REACTION_TIME`` it treats the merger as
its IDM leader, i.e. it slows down and opens a gap in front of itself, and keeps doing so while
the merger stays at least ``COMMIT_RELEASE`` off the ramp centre (hysteresis). Yielding therefore
responds to the merger's action, not its position: a car that waits on the ramp is never let in,
and in dense traffic it times out (Bench4Merge's critique of position-triggered yielding).

The others are inattentive to cut-ins: highway-env's IDM would brake at up to 6 m/s^2 for
anyone who cuts in, which makes a careless merge as safe as a careful one. A non-cooperative
car whose leader becomes a merger first keeps its previous acceleration for ``REACTION_TIME``,
then brakes for it at most ``CUTIN_DECEL_MAX`` for ``CUTIN_BRAKE_TIME``, and only then falls
back to plain IDM. A merge into a short gap ahead of such a car therefore ends in a collision.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

# Jam distance between bumpers (highway-env's DISTANCE_WANTED is 5 m plus one 5 m car length).
BUMPER_GAP = 5.0


class MergeRoad(Road):
    """A highway-env Road that knows who is merging and where (for cooperative cars).

    mergers: vehicles that want to enter ``yield_lane`` from its right side (the ego on the ramp).
    merge_zone: (x_from, x_to) highway-env x range in which a merger is yielded to.
    yield_lane: the main-lane id next to the ramp (None: no merge in this scenario).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.mergers: list[Vehicle] = []
        self.merge_zone: tuple[float, float] = (0.0, 0.0)
        self.yield_lane: int | None = None
        self._snapshot: np.ndarray | None = None

    # highway-env's neighbour search and collision broad phase are O(N^2) Python loops; the
    # two overrides below give the same answers with the distance tests vectorised.
    def act(self) -> None:
        self._snapshot = np.array([o.position for o in self.vehicles + self.objects])
        try:
            super().act()
        finally:
            self._snapshot = None

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        if (
            self._snapshot is None
            or self.neighbour_vehicles_connected_lanes
            or type(lane) is not StraightLane
            or len(self._snapshot) == 0
        ):
            return super().neighbour_vehicles(vehicle, lane_index)
        others = self.vehicles + self.objects
        rel = self._snapshot - lane.start
        s_all, lat = rel @ lane.direction, rel @ lane.direction_lateral
        s = float((vehicle.position - lane.start) @ lane.direction)
        ok = (
            (np.abs(lat) <= lane.width / 2 + 1.0)
            & (s_all >= -lane.VEHICLE_LENGTH)
            & (s_all < lane.length + lane.VEHICLE_LENGTH)
        )
        ok &= np.array([o is not vehicle for o in others])
        front = np.flatnonzero(ok & (s_all >= s))
        rear = np.flatnonzero(ok & (s_all < s))
        v_front = others[front[np.argmin(s_all[front])]] if len(front) else None
        v_rear = others[rear[np.argmax(s_all[rear])]] if len(rear) else None
        return v_front, v_rear

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        objs = self.vehicles + self.objects
        if len(objs) < 2:
            return
        pos = np.array([o.position for o in objs])
        diag = np.array([o.diagonal for o in objs])
        speed = np.array([v.speed for v in self.vehicles])
        dist = np.linalg.norm(pos[:, None] - pos[None], axis=2)[: len(self.vehicles)]
        near = dist <= (diag[: len(self.vehicles), None] + diag[None]) / 2 + speed[:, None] * dt
        for i, j in zip(*np.nonzero(np.triu(near, k=1))):
            self.vehicles[i].handle_collisions(objs[j], dt)


class CooperativeVehicle(IDMVehicle):
    """IDM + MOBIL car with per-vehicle size, politeness and an optional yielding behaviour.

    cooperative: whether this car yields to mergers (drawn per car with cooperative_prob).
    yield_window: a merger between ``YIELD_MIN_AHEAD`` and ``yield_window`` metres ahead (centre
        to centre, along x) is treated as the leader. One already alongside is not: braking then
        would only park the car next to it and block the gap it needs.
    """

    YIELD_MIN_AHEAD = 2.0  # [m]
    COMMIT_OFFSET = 0.6  # [m] a merger this far off the ramp centre towards us commits
    COMMIT_RELEASE = 0.3  # [m] ... and stays committed until back within this
    COOP_REACTION_TIME = 0.3  # [s] a commitment is noticed after this long
    YIELD_DECEL_MAX = 3.5  # [m/s^2] yielding never brakes harder than this
    REACTION_TIME = 0.8  # [s] a cut-in merger is ignored this long (non-cooperative cars)
    CUTIN_DECEL_MAX = 3.5  # [m/s^2] ... then braked for at most this hard ...
    CUTIN_BRAKE_TIME = 2.5  # [s] ... for this long

    def __init__(
        self,
        road,
        position,
        heading=0.0,
        speed=0.0,
        length=5.0,
        width=2.0,
        cooperative=False,
        politeness=0.0,
        yield_window=45.0,
        **kwargs,
    ):
        # Size must be set before the parent init: it derives the collision diagonal from it.
        self.LENGTH, self.WIDTH = float(length), float(width)
        super().__init__(road, position, heading, speed, **kwargs)
        self.POLITENESS = float(politeness)
        self.cooperative = bool(cooperative)
        self.yield_window = float(yield_window)
        self.yielding = False
        self.commit_age: dict[int, float] = {}  # id(merger) -> [s] how long it has committed
        self.merger_leader: Vehicle | None = None  # the merger we follow now, if any
        self.cutin_age = 0.0  # [s] how long merger_leader has been our leader
        self._held_acc = 0.0  # acceleration before the cut-in, kept over the reaction time

    def desired_gap(
        self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True
    ) -> float:
        """IDM desired centre distance; jam distance counts both real lengths (trucks)."""
        d_star = super().desired_gap(ego_vehicle, front_vehicle, projected)
        return (
            d_star
            - self.DISTANCE_WANTED
            + BUMPER_GAP
            + 0.5 * (ego_vehicle.LENGTH + front_vehicle.LENGTH)
        )

    def act(self, action=None) -> None:
        previous = float(self.action.get("acceleration", 0.0))
        super().act(action)
        self.yielding = False
        if self.crashed:
            return
        leader = self._leading_merger()
        if leader is not self.merger_leader:
            self.merger_leader, self.cutin_age, self._held_acc = leader, 0.0, previous
        if not self.cooperative:
            if leader is not None:
                self._react_to_cutin()
            return
        acc = self.yield_acceleration()
        if acc is not None and acc < self.action["acceleration"]:
            self.action["acceleration"] = acc
            self.yielding = True

    def change_lane_policy(self) -> None:
        # MOBIL would move a yielding car to the faster lane, away from the merger it yields to.
        if not (self.cooperative and self.yield_acceleration() is not None):
            super().change_lane_policy()

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.merger_leader is not None:
            self.cutin_age += dt
        if self.cooperative:
            self._update_commitments(dt)

    def _commit_offset(self, merger: Vehicle) -> float | None:
        """[m] how far ``merger`` is off the ramp centre towards the yield lane (None if there is
        no ramp beside our lane). The ramp's merge lane lies one lane width right of ours."""
        road = self.road
        if (
            not isinstance(road, MergeRoad)
            or road.yield_lane is None
            or self.lane_index[2] != road.yield_lane
        ):
            return None
        ramp_y = self.lane.position(0.0, 0.0)[1] + self.lane.width
        return float(ramp_y - merger.position[1])

    def _update_commitments(self, dt: float) -> None:
        mergers = getattr(self.road, "mergers", ())
        for m in mergers:
            off = self._commit_offset(m)
            age = self.commit_age.get(id(m))
            if off is None or off < (
                self.COMMIT_RELEASE if age is not None else self.COMMIT_OFFSET
            ):
                self.commit_age.pop(id(m), None)
            else:
                self.commit_age[id(m)] = (age or 0.0) + dt

    def committed(self, merger: Vehicle) -> bool:
        """Whether we have noticed ``merger`` committing to the merge (see the module doc)."""
        return self.commit_age.get(id(merger), -1.0) >= self.COOP_REACTION_TIME

    def required_decel(self) -> float:
        """[m/s^2] constant braking that stops our closing on merger_leader ``BUMPER_GAP / 2``
        behind it (0 if not closing or no merger ahead): what a cut-in forces on us."""
        m = self.merger_leader
        if m is None:
            return 0.0
        gap = self.lane_distance_to(m) - 0.5 * (self.LENGTH + m.LENGTH) - 0.5 * BUMPER_GAP
        closing = self.speed - m.speed * np.cos(m.heading - self.heading)
        return 0.0 if closing <= 0.0 else float(closing**2 / (2.0 * max(gap, 0.1)))

    def _leading_merger(self) -> Vehicle | None:
        """The merger that is our IDM leader on our lane now, or None."""
        road = self.road
        mergers = getattr(road, "mergers", ())
        lane = self.lane
        near = [
            m
            for m in mergers
            if 0.0 < m.position[0] - self.position[0] < 100.0
            and abs(lane.local_coordinates(m.position)[1]) <= lane.width / 2 + 1.0
        ]
        if not near:
            return None
        front, _ = road.neighbour_vehicles(self, self.lane_index)
        return front if any(front is m for m in near) else None

    def _react_to_cutin(self) -> None:
        """Delayed, bounded braking for a merger that just became our leader."""
        if self.cutin_age < self.REACTION_TIME:
            self.action["acceleration"] = self._held_acc
        elif self.cutin_age < self.REACTION_TIME + self.CUTIN_BRAKE_TIME:
            self.action["acceleration"] = max(self.action["acceleration"], -self.CUTIN_DECEL_MAX)

    def yield_acceleration(self) -> float | None:
        """IDM acceleration with the nearest committed merger as leader, or None if nobody to
        yield to."""
        road = self.road
        if not isinstance(road, MergeRoad) or road.yield_lane is None:
            return None
        if self.lane_index[2] != road.yield_lane or self.target_lane_index[2] != road.yield_lane:
            return None
        lane_y = self.lane.position(0.0, 0.0)[1]
        best = None
        for m in road.mergers:
            ahead = m.position[0] - self.position[0]
            in_zone = road.merge_zone[0] <= m.position[0] <= road.merge_zone[1]
            # Right of our lane centre (hw y grows to the right) = still on / coming from the ramp.
            if (
                in_zone
                and m.position[1] > lane_y + 1.0
                and self.committed(m)
                and self.YIELD_MIN_AHEAD <= ahead <= self.yield_window
            ):
                if best is None or ahead < best[0]:
                    best = (ahead, m)
        if best is None:
            return None
        ahead, merger = best
        # IDM interaction term with the merger projected onto our lane at distance `ahead`.
        acc = (
            self.acceleration(ego_vehicle=self)
            - self.COMFORT_ACC_MAX * (self.desired_gap(self, merger) / max(ahead, 0.1)) ** 2
        )
        return float(np.clip(acc, -self.YIELD_DECEL_MAX, self.ACC_MAX))
