"""The embedded reactive driving world: highway-env traffic + our walkers, seen in our frame.

highway-env's y axis points to the right of travel; here, and only here, states are converted
to our right-handed frame (y left): y = -y_hw, yaw = -yaw_hw, vy = -vy_hw, steering = -steer_hw.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

import inmp
from inmp.core.boxes import boxes_overlap, footprint
from inmp.world.geometry import Polyline, stack_polylines
from inmp.world.pedestrians import Pedestrians
from inmp.world.scenarios import build_layout, make_vehicle, spawn_traffic
from inmp.world.traffic import MergeRoad

SCENARIOS = ("merge", "highway")
EGO_SIZE = np.array([4.6, 1.9, 1.5])
EGO_COLOR = np.array([230, 230, 235], dtype=np.uint8)
MAX_STEER = 0.6  # [rad] front-wheel angle
ACC_RANGE = (-8.0, 4.0)  # [m/s^2]
UNSAFE_BRAKE = 4.5  # [m/s^2] a follower forced to brake harder for the ego: unsafe merge


@dataclass
class WorldConfig:
    """One scenario family; a World is this config plus a seed. Lengths in m, speeds in m/s."""

    scenario: str = "merge"  # "merge" | "highway"
    duration_s: float = 20.0  # episode time limit
    sim_hz: int = 10  # agent state rate (episodes record at this rate)
    substeps: int = 1  # highway-env integration steps per agent step
    lanes: int = 2  # main-road lanes
    lane_width: float = 4.0
    vehicles: int = 28  # initial traffic cars (density)
    spawn_fraction: float = 0.8  # they are spread over this fraction of the road
    inflow: bool = True  # new cars enter at x = 0 to keep the density
    speed_range: tuple = (20.0, 28.0)  # initial / desired speeds of traffic
    truck_prob: float = 0.05
    road_length: float = 450.0  # main road length (x from 0)
    merge_start: float = 120.0  # merge: x where the ramp meets the main road
    converge_length: float = 50.0  # merge: length of the ramp's bend before merge_start
    ramp_length: float = 110.0  # merge: length of the section where merging is possible
    route_blend: float = 40.0  # merge: the route changes lanes over this many m after merge_start
    goal_margin: float = 20.0  # goal: this far past the ramp end (merge) or target_x
    ego_start_x: float = 30.0
    ego_speed: float = 20.0
    ego_lane: int | None = None  # highway: start lane (None: rightmost)
    cooperative_prob: float = 0.5  # chance a main-road car yields to a merging car
    max_noncoop_run: int = 3  # ... but at most this many non-yielding cars in a row
    politeness: float = 0.0  # MOBIL politeness of all cars
    time_headway: float = 1.0  # IDM time gap of traffic [s] (with vehicles: the density)
    pedestrians: int = 6  # walkers on sidewalks
    crossing_prob: float = 0.0  # chance a walker crosses the road
    target_lane: int = 0  # highway: lane index (from the left) to reach ...
    target_x: float = 300.0  # ... before this x
    # what the planner gets as its route (Episode.route): false, the path that changes lanes at
    # a fixed place (Layout.route); true, every lane the route allows (Layout.route_lanes)
    route_lanes: bool = False
    # highway with route_lanes: each lane of the plan before the target lane ends route_stagger
    # m before the next one's end (the last before it at target_x), as lane-level navigation
    # says "be in lane 1 by x". 0: all end at target_x, where E_g's dead-end cost then asks for
    # every remaining change at once: U timed out in 22 of 40 three-lane episodes (37.5 % SR),
    # with 80 m on the same weights and seeds 92.5 % (docs/results.md)
    route_stagger: float = 80.0

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise ValueError(
                f"WorldConfig.scenario={self.scenario!r} is unknown; "
                f"valid choices: {', '.join(map(repr, SCENARIOS))}"
            )
        if self.lanes < 1:
            raise ValueError(f"WorldConfig.lanes={self.lanes} must be >= 1")
        if self.route_stagger < 0:
            raise ValueError(
                f"WorldConfig.route_stagger={self.route_stagger} must be >= 0 (m; 0: none)"
            )
        if self.scenario == "highway":
            for name in ("target_lane", "ego_lane"):
                val = getattr(self, name)
                if val is not None and not 0 <= val < self.lanes:
                    raise ValueError(
                        f"WorldConfig.{name}={val} must be in [0, {self.lanes - 1}]"
                        f" (lanes={self.lanes})"
                    )
            self._check_route_stagger()
        elif self.merge_start + self.ramp_length + self.goal_margin >= self.road_length:
            raise ValueError(
                "WorldConfig.road_length must exceed merge_start + ramp_length + "
                f"goal_margin ({self.merge_start + self.ramp_length + self.goal_margin})"
            )
        elif not 0 < self.route_blend <= self.ramp_length:
            raise ValueError(
                f"WorldConfig.route_blend={self.route_blend} must be in (0, ramp_length="
                f"{self.ramp_length}]: the route's lane change has to end on the ramp"
            )

    def start_lane(self) -> int:
        """highway: the ego's start lane (``ego_lane``; None: the rightmost)."""
        return self.lanes - 1 if self.ego_lane is None else self.ego_lane

    def route_lane_ends(self) -> list[float]:
        """highway: x where each lane of the plan before the target lane ends (from the start
        lane on), ``route_stagger`` m apart, the last at ``target_x``."""
        changes = abs(self.target_lane - self.start_lane())
        return [self.target_x - (changes - 1 - k) * self.route_stagger for k in range(changes)]

    def _check_route_stagger(self) -> None:
        """The first lane of a staggered highway route must end ahead of the ego's start."""
        ends = self.route_lane_ends() if self.route_lanes else []
        if len(ends) > 1 and ends[0] <= self.ego_start_x:
            raise ValueError(
                f"WorldConfig.route_stagger={self.route_stagger} puts the end of the route's "
                f"first lane at x={ends[0]:g}, behind ego_start_x={self.ego_start_x:g} "
                f"({len(ends)} lane changes): lower route_stagger below "
                f"{(self.target_x - self.ego_start_x) / (len(ends) - 1):g} or raise target_x"
            )

    @classmethod
    def from_dict(cls, d: dict) -> "WorldConfig":
        """Build from a (Hydra) mapping; unknown keys raise naming the valid ones."""
        names = {f.name for f in fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"WorldConfig: unknown field(s) {bad}; valid: {sorted(names)}")
        d = dict(d)
        if "speed_range" in d:
            d["speed_range"] = tuple(d["speed_range"])
        return cls(**d)


def _hw_to_ours(vehicles: list) -> np.ndarray:
    """highway-env vehicles -> [N, 5] (x, y, yaw, vx, vy) in our frame."""
    if not vehicles:
        return np.zeros((0, 5))
    pos = np.array([v.position for v in vehicles])
    yaw = np.array([v.heading for v in vehicles])
    spd = np.array([v.speed for v in vehicles])
    # "+ 0.0" turns the -0.0 of negated zeros into 0.0.
    return np.stack([pos[:, 0], -pos[:, 1], -yaw, spd * np.cos(yaw), -spd * np.sin(yaw)], 1) + 0.0


class World:
    """One live scenario on highway-env; deterministic for (cfg, seed). Ego is agent 0.

    Other vehicles get ids 1.. in order of appearance, walkers ids after the initial cars.
    """

    def __init__(self, cfg: WorldConfig, seed: int):
        self.cfg, self.seed = cfg, int(seed)
        self.dt = 1.0 / cfg.sim_hz
        self.t = 0.0
        traffic_ss, ped_ss, inflow_ss = np.random.SeedSequence(self.seed).spawn(3)
        self.layout = build_layout(cfg)
        self.road = self.layout.road
        self.route = self.layout.route
        self.planner_route = (
            stack_polylines(self.layout.route_lanes) if cfg.route_lanes else self.route
        )
        self._inflow_rng = np.random.default_rng(inflow_ss)
        rng = np.random.default_rng(traffic_ss)
        self.hw = MergeRoad(network=self.layout.network, np_random=rng)
        x, y, yaw = self.layout.ego_start
        self.ego = Vehicle(self.hw, np.array([x, -y]), -yaw, cfg.ego_speed)
        self.ego.LENGTH, self.ego.WIDTH = float(EGO_SIZE[0]), float(EGO_SIZE[1])
        self.ego.diagonal = float(np.hypot(*EGO_SIZE[:2]))
        self.ego.size, self.ego.color, self.ego.agent_id = EGO_SIZE, EGO_COLOR, 0
        self.hw.vehicles.append(self.ego)
        if self.layout.merge_zone is not None:
            self.hw.mergers = [self.ego]
            self.hw.merge_zone = self.layout.merge_zone
            self.hw.yield_lane = cfg.lanes - 1
        self._next_id = 1
        for car in spawn_traffic(self.hw, self.layout, cfg, rng):
            self._add(car)
        self.walkers = Pedestrians(
            self.layout,
            cfg.pedestrians,
            cfg.crossing_prob,
            cfg.duration_s,
            np.random.default_rng(ped_ss),
            self.hw,
        )
        self._walker_ids = np.arange(self._next_id, self._next_id + len(self.walkers))
        self._next_id += len(self.walkers)
        self._inflow_gap = self._draw_inflow_gaps()
        self._lane_lines = [Polyline(lane.centreline) for lane in self.road.lanes]
        self._reached_target = False
        self._unsafe = False
        self._status = self._compute_status()

    # -- simulation -----------------------------------------------------------------------
    def _add(self, car) -> None:
        car.agent_id = self._next_id
        self._next_id += 1
        self.hw.vehicles.append(car)

    def add_vehicle(
        self, lane: int, x: float, speed: float, cooperative: bool | None = None
    ) -> int:
        """Put a traffic car on main lane ``lane`` (from the left) at x; returns its id.

        For scripted situations; cooperative=None draws it with cfg.cooperative_prob.
        """
        if not 0 <= lane < self.cfg.lanes:
            raise ValueError(f"add_vehicle: lane={lane} must be in [0, {self.cfg.lanes - 1}]")
        car = make_vehicle(self.hw, self._inflow_rng, self.cfg, lane, float(x), float(speed))
        if cooperative is not None:
            car.cooperative = bool(cooperative)
        self._add(car)
        self._status = self._compute_status()
        return car.agent_id

    def _draw_inflow_gaps(self) -> np.ndarray:
        mean = (
            self.cfg.road_length
            * self.cfg.spawn_fraction
            * self.cfg.lanes
            / max(self.cfg.vehicles, 1)
        )
        return mean * self._inflow_rng.uniform(0.7, 1.3, self.cfg.lanes)

    def _inflow(self) -> None:
        """Keep the density: a new car enters a lane once its last car is far enough in."""
        if not self.cfg.inflow or self.cfg.vehicles == 0:
            return
        for lane_id in range(self.cfg.lanes):
            on_lane = [v for v in self.hw.vehicles[1:] if v.lane_index[2] == lane_id]
            last = min(on_lane, key=lambda v: v.position[0], default=None)
            if last is None or last.position[0] - 0.5 * last.LENGTH > self._inflow_gap[lane_id]:
                speed = (
                    None
                    if last is None
                    else float(
                        min(last.speed + 1.0, self._inflow_rng.uniform(*self.cfg.speed_range))
                    )
                )
                run = 0
                for v in sorted(on_lane, key=lambda v: v.position[0]):
                    if v.cooperative:
                        break
                    run += 1
                self._add(
                    make_vehicle(
                        self.hw, self._inflow_rng, self.cfg, lane_id, 0.0, speed, noncoop_run=run
                    )
                )
                self._inflow_gap[lane_id] = self._draw_inflow_gaps()[lane_id]

    def step(self, acceleration: float, steering: float) -> None:
        """Advance 1/sim_hz s. acceleration [m/s^2], steering front-wheel angle [rad, + left]."""
        acc = float(np.clip(acceleration, *ACC_RANGE))
        # Never reverse: braking at most to a standstill within this step.
        acc = max(acc, -self.ego.speed / self.dt)
        self.ego.action = {
            "acceleration": acc,
            "steering": -float(np.clip(steering, -MAX_STEER, MAX_STEER)),
        }
        self.walkers.step(self.dt, self.t)
        h = self.dt / self.cfg.substeps
        for _ in range(self.cfg.substeps):
            self.hw.act()
            self.ego.action["acceleration"] = max(acc, -self.ego.speed / h)
            self.hw.step(h)
            self.ego.speed = max(self.ego.speed, 0.0)
            self._unsafe = self._unsafe or any(
                getattr(v, "merger_leader", None) is self.ego and v.required_decel() > UNSAFE_BRAKE
                for v in self.hw.vehicles[1:]
            )
        self.hw.vehicles = [self.ego] + [
            v for v in self.hw.vehicles[1:] if v.position[0] < self.cfg.road_length
        ]
        self._inflow()
        self.t = round(self.t + self.dt, 9)
        self._status = self._compute_status()

    # -- observation ----------------------------------------------------------------------
    def agents(self) -> dict:
        """Every agent alive now: ids [A] int64 (ego 0 first), cls [A], states [A, 5] (x, y, yaw,
        vx, vy), size [A, 3] (length, width, height), color [A, 3] uint8. Our frame."""
        cars = self.hw.vehicles
        n_w = len(self.walkers)
        return {
            "ids": np.concatenate([[v.agent_id for v in cars], self._walker_ids]).astype(np.int64),
            "cls": np.array([inmp.VEHICLE] * len(cars) + [inmp.PEDESTRIAN] * n_w, dtype=np.int64),
            "states": np.concatenate([_hw_to_ours(cars), self.walkers.states()]),
            "size": np.concatenate([np.array([v.size for v in cars]), self.walkers.size]),
            "color": np.concatenate([np.array([v.color for v in cars]), self.walkers.color]).astype(
                np.uint8
            ),
        }

    def ego_state(self) -> np.ndarray:
        """[5] (x, y, yaw, vx, vy) of the ego, our frame."""
        return _hw_to_ours([self.ego])[0]

    def traffic(self) -> dict:
        """Privileged view for the expert: other vehicles + crossing walkers (obstacles).

        ids [N] (-1 for walkers), states [N, 5], length [N], width [N], cooperative [N] bool.
        """
        cars = self.hw.vehicles[1:]
        crossing = ~self.walkers.on_sidewalk()
        ped = self.walkers.states()[crossing]
        return {
            "ids": np.array([v.agent_id for v in cars] + [-1] * len(ped), dtype=np.int64),
            "states": np.concatenate([_hw_to_ours(cars), ped]),
            "length": np.array([v.LENGTH for v in cars] + list(self.walkers.size[crossing, 0])),
            "width": np.array([v.WIDTH for v in cars] + list(self.walkers.size[crossing, 1])),
            "cooperative": np.array([v.cooperative for v in cars] + [False] * len(ped), dtype=bool),
        }

    def lane_name(self, xy) -> str | None:
        """Name of the exported lane containing point xy (our frame), or None if off-road."""
        best, name = np.inf, None
        for lane, line in zip(self.road.lanes, self._lane_lines):
            s, d = line.project(np.asarray(xy, dtype=np.float64)[None])
            if 0.0 <= s[0] <= line.length and abs(d[0]) <= lane.width / 2 and abs(d[0]) < best:
                best, name = abs(d[0]), lane.name
        return name

    def _main_lane_of(self, xy) -> str | None:
        """Drivable path ("main/i" or "ramp") containing xy, from the exported lane name."""
        name = self.lane_name(xy)
        if name is None:
            return None
        return "ramp" if name.startswith("ramp") else "/".join(name.split("/")[:2])

    def on_route(self) -> bool:
        """Ego centre lies on one of the route's lanes (merge: the ramp, then the target lane)."""
        return self._main_lane_of(self.ego_state()[:2]) in self.layout.plan

    def command(self) -> int:
        """High-level command from the route: 0 follow, 1 change left, 2 change right."""
        plan = self.layout.plan
        here = self._main_lane_of(self.ego_state()[:2])
        if here is None or here == plan[-1] or here not in plan:
            return 0
        y_here = self.layout.paths[here].points[:, 1].mean()
        y_goal = self.layout.paths[plan[-1]].points[:, 1].mean()
        return 1 if y_goal > y_here else 2

    def _compute_status(self) -> dict:
        ego = self.ego_state()
        box = footprint(ego[0], ego[1], EGO_SIZE[1], EGO_SIZE[0], ego[2])
        others = self.traffic()
        walk = self.walkers.states()
        st, size = others["states"], self.walkers.size
        boxes = np.concatenate(
            [
                footprint(st[:, 0], st[:, 1], others["width"], others["length"], st[:, 2]),
                footprint(walk[:, 0], walk[:, 1], size[:, 1], size[:, 0], walk[:, 2]),
            ]
        )
        collision = bool(boxes_overlap(box, boxes).any())
        here = self._main_lane_of(ego[:2])
        offroad = here is None
        if self.cfg.scenario == "merge":
            goal = here is not None and here.startswith("main") and ego[0] >= self.layout.goal_x
        else:
            if not self._reached_target:
                self._reached_target = here == self.layout.plan[-1] and ego[0] <= self.cfg.target_x
            goal = (
                self._reached_target
                and here == self.layout.plan[-1]
                and ego[0] >= self.layout.goal_x
            )
        timeout = self.t >= self.cfg.duration_s - 1e-9
        return {
            "collision": collision,
            "offroad": offroad,
            "goal": bool(goal),
            "timeout": bool(timeout),
            "unsafe": self._unsafe,
            "done": bool(collision or offroad or goal or timeout),
        }

    def status(self) -> dict:
        """Outcome flags after the last step: collision, offroad, goal, timeout, done, and
        unsafe (not part of done): some car has had to brake harder than UNSAFE_BRAKE to avoid
        the ego after it cut in (see inmp.world.traffic)."""
        return dict(self._status)
