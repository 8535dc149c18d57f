"""Road networks and traffic of the two scenarios, in our frame and in highway-env's.

Layout (our frame, x along travel, y left; lane width w, n main lanes):
- main lane i (counted from the left) has its centre at y = -i * w, from x = 0 to road_length;
- merge: the ramp runs right of the main road: a straight approach at y = -(n*w + 2*RAMP_AMPLITUDE)
  from x = 0, a half-sine converge section of ``converge_length`` ending at ``merge_start``,
  then the merge lane at y = -n*w from merge_start to merge_end = merge_start + ramp_length,
  where it simply ends (driving on = offroad);
- highway: n straight lanes, the ego starts on the rightmost lane (or ``ego_lane``).
Only the main lanes exist in highway-env's network (traffic never enters the ramp).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork

from inmp.world.geometry import Polyline
from inmp.world.traffic import CooperativeVehicle
from inmp.world.types import LINE_DASHED, LINE_SOLID, Lane, RoadGeometry

RAMP_AMPLITUDE = 3.25  # [m] half the lateral offset of the ramp approach (as highway-env)
SAMPLE_STEP = 2.0  # [m] centreline sampling of the exported lanes
CURB = 0.5  # [m] between the road edge and a sidewalk
SIDEWALK_WIDTH = 3.0  # [m]
CAR_COLOURS = np.array(
    [
        [200, 200, 205],
        [30, 30, 35],
        [240, 240, 240],
        [150, 20, 25],
        [25, 60, 140],
        [90, 95, 100],
        [20, 90, 50],
        [210, 160, 30],
        [120, 70, 40],
        [180, 80, 20],
    ],
    dtype=np.float64,
)


@dataclass
class Sidewalk:
    """A walkway beside the road: its inner edge y_edge(x) and the side (+1 left, -1 right)."""

    xs: np.ndarray
    y_edge: np.ndarray
    side: int

    def y_at(self, x: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """y of a point ``depth`` metres from the road edge into the sidewalk."""
        return np.interp(x, self.xs, self.y_edge) + self.side * (CURB + depth)

    def polygon(self) -> np.ndarray:
        inner = np.stack([self.xs, self.y_edge + self.side * CURB], 1)
        outer = np.stack([self.xs, self.y_edge + self.side * (CURB + SIDEWALK_WIDTH)], 1)
        return np.concatenate([inner, outer[::-1]], 0)


@dataclass
class Layout:
    """Static scenario description shared by World, ExpertDriver and the pedestrians.

    paths: drivable lanes as full centrelines ("main/i", and "ramp" for the whole ramp).
    plan: the lane sequence the ego must take, from its start lane to the route lane.
    change_window: (x_from, x_to) where the ego may change lanes along ``plan``.
    route: the ego's intended path, one polyline that changes lanes at a fixed place.
    route_lanes: the lanes the route allows, one centreline each (merge: the ramp to its end and
        the target lane from the change window on; highway: each lane of ``plan``, the last in
        full, the others up to the change window's end, or ``route_stagger`` m apart before it):
        when to change lanes is left open.
    """

    road: RoadGeometry
    network: RoadNetwork
    paths: dict[str, Polyline]
    lane_width: float
    plan: list[str]
    change_window: tuple[float, float]
    goal_x: float
    end_x: float
    route: np.ndarray
    ego_start: tuple[float, float, float]  # (x, y, yaw) our frame
    merge_zone: tuple[float, float] | None = None
    sidewalks: list[Sidewalk] = field(default_factory=list)
    route_lanes: list[np.ndarray] = field(default_factory=list)


def _xs(x0: float, x1: float) -> np.ndarray:
    return np.linspace(x0, x1, max(2, int(round((x1 - x0) / SAMPLE_STEP)) + 1))


def _straight(x0: float, x1: float, y: float) -> np.ndarray:
    xs = _xs(x0, x1)
    return np.stack([xs, np.full_like(xs, y)], 1)


def _main_network(lanes: int, length: float, w: float) -> RoadNetwork:
    """highway-env network (its y = -ours): one edge, lane id i = i-th lane from the left."""
    net = RoadNetwork()
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    for i in range(lanes):
        net.add_lane(
            "a",
            "b",
            StraightLane(
                [0.0, i * w],
                [length, i * w],
                width=w,
                speed_limit=None,
                line_types=[c if i == 0 else s, c if i == lanes - 1 else n],
            ),
        )
    return net


def build_layout(cfg) -> Layout:
    """Static layout of ``cfg.scenario`` (cfg: inmp.world.sim.WorldConfig, already validated)."""
    n, w, length = cfg.lanes, cfg.lane_width, cfg.road_length
    net = _main_network(n, length, w)
    paths = {f"main/{i}": Polyline(_straight(0.0, length, -i * w)) for i in range(n)}
    left_edge = np.array([[0.0, w / 2], [length, w / 2]])
    right_main = -(n - 0.5) * w
    if cfg.scenario == "highway":
        lanes = [
            Lane(
                paths[f"main/{i}"].points,
                w,
                LINE_SOLID if i == 0 else LINE_DASHED,
                LINE_SOLID if i == n - 1 else LINE_DASHED,
                "main",
                f"main/{i}",
            )
            for i in range(n)
        ]
        ego_lane = cfg.start_lane()
        step = 1 if cfg.target_lane > ego_lane else -1
        plan = [f"main/{i}" for i in range(ego_lane, cfg.target_lane + step, step)]
        right = np.array([[0.0, right_main], [length, right_main]])
        sidewalks = [
            Sidewalk(left_edge[:, 0], left_edge[:, 1], +1),
            Sidewalk(right[:, 0], right[:, 1], -1),
        ]
        return Layout(
            RoadGeometry(lanes, [], [s.polygon() for s in sidewalks]),
            net,
            paths,
            w,
            plan,
            (0.0, cfg.target_x),
            cfg.target_x + cfg.goal_margin,
            cfg.road_length,
            paths[plan[-1]].points.astype(np.float32),
            (cfg.ego_start_x, -ego_lane * w, 0.0),
            None,
            sidewalks,
            [_upto(paths[p].points, x) for p, x in zip(plan[:-1], cfg.route_lane_ends())]
            + [paths[plan[-1]].points],
        )

    m0 = cfg.merge_start
    m1 = m0 + cfg.ramp_length
    c0 = m0 - cfg.converge_length
    y_ramp = -n * w
    y_app = y_ramp - 2 * RAMP_AMPLITUDE
    xs_conv = _xs(c0, m0)[1:]
    y_conv = y_ramp - RAMP_AMPLITUDE * (1 + np.cos(np.pi * (xs_conv - c0) / cfg.converge_length))
    approach = np.concatenate([_straight(0.0, c0, y_app), np.stack([xs_conv, y_conv], 1)])
    merge_lane = _straight(m0, m1, y_ramp)
    paths["ramp"] = Polyline(np.concatenate([approach, merge_lane[1:]]))
    lanes = [
        Lane(
            paths[f"main/{i}"].points,
            w,
            LINE_SOLID if i == 0 else LINE_DASHED,
            LINE_DASHED,
            "main",
            f"main/{i}",
        )
        for i in range(n - 1)
    ]
    left_style = LINE_SOLID if n == 1 else LINE_DASHED
    for part, (x0, x1), right_style in (
        ("pre", (0.0, m0), LINE_SOLID),
        ("merge", (m0, m1), LINE_DASHED),
        ("post", (m1, length), LINE_SOLID),
    ):
        lanes.append(
            Lane(
                _straight(x0, x1, -(n - 1) * w),
                w,
                left_style,
                right_style,
                "main",
                f"main/{n - 1}/{part}",
            )
        )
    lanes.append(Lane(approach, w, LINE_SOLID, LINE_SOLID, "ramp", "ramp/approach"))
    lanes.append(Lane(merge_lane, w, LINE_DASHED, LINE_SOLID, "merge", "ramp/merge"))
    merge_area = np.array(
        [[m0, y_ramp - w / 2], [m1, y_ramp - w / 2], [m1, right_main + w], [m0, right_main + w]]
    )
    # Right sidewalk follows the ramp's outer edge, then steps in to the main road's edge.
    ramp_edge = paths["ramp"].points + np.array([0.0, -w / 2])
    right = np.concatenate([ramp_edge, [[m1 + 4.0, right_main], [length, right_main]]])
    sidewalks = [
        Sidewalk(left_edge[:, 0], left_edge[:, 1], +1),
        Sidewalk(right[:, 0], right[:, 1], -1),
    ]
    # The route is the ego's intended path: along the ramp until merging is allowed, then over
    # route_blend metres into the rightmost main lane (E_g measures distance to it).
    y_main = -(n - 1) * w
    join = _straight(m0 + cfg.route_blend, length, y_main)
    route = np.concatenate([approach[approach[:, 0] < m0], [[m0, y_ramp]], join]).astype(np.float32)
    x_e = cfg.ego_start_x
    s_e, _ = paths["ramp"].project(np.array([[x_e, y_app]]))
    ego_xy = paths["ramp"].point_at(s_e[0])
    ego_yaw = float(paths["ramp"].heading_at(s_e[0]))
    return Layout(
        RoadGeometry(lanes, [merge_area], [s.polygon() for s in sidewalks]),
        net,
        paths,
        w,
        ["ramp", f"main/{n - 1}"],
        (m0, m1),
        m1 + cfg.goal_margin,
        length,
        route,
        (float(ego_xy[0]), float(ego_xy[1]), ego_yaw),
        (m0 - 30.0, m1),
        sidewalks,
        [paths["ramp"].points, _from(paths[f"main/{n - 1}"].points, m0)],
    )


def _upto(pts: np.ndarray, x: float) -> np.ndarray:
    """The points of a centreline [Q, 2] with x <= ``x`` (at least two)."""
    return pts[: max(2, int(np.searchsorted(pts[:, 0], x, side="right")))]


def _from(pts: np.ndarray, x: float) -> np.ndarray:
    """The points of a centreline [Q, 2] with x >= ``x`` (at least two)."""
    return pts[min(len(pts) - 2, int(np.searchsorted(pts[:, 0], x, side="left"))) :]


def vehicle_appearance(
    rng: np.random.Generator, truck_prob: float
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Random body: size (length, width, height) [3], colour RGB [3] uint8, is_truck."""
    truck = bool(rng.random() < truck_prob)
    if truck:
        size = np.array([rng.uniform(8.0, 11.0), rng.uniform(2.4, 2.55), rng.uniform(3.2, 3.8)])
    else:
        size = np.array([rng.uniform(4.0, 5.0), rng.uniform(1.8, 2.0), rng.uniform(1.4, 1.65)])
    base = CAR_COLOURS[rng.integers(len(CAR_COLOURS))]
    colour = np.clip(base + rng.normal(0.0, 12.0, 3), 0, 255).astype(np.uint8)
    return size, colour, truck


def make_vehicle(
    road,
    rng: np.random.Generator,
    cfg,
    lane_id: int,
    x: float,
    speed: float | None = None,
    noncoop_run: int = 0,
) -> CooperativeVehicle:
    """One traffic car on main lane ``lane_id`` at x (highway-env frame), with its looks attached.

    noncoop_run: how many non-cooperative cars directly precede it on its lane; at
    ``cfg.max_noncoop_run`` it is made cooperative (unless cooperative_prob is 0): long
    non-yielding runs would leave even a patient merger without a way in.

    Attributes added for the World: size [3], color [3] uint8 (``agent_id`` is set by the World).
    """
    size, colour, truck = vehicle_appearance(rng, cfg.truck_prob)
    lane = road.network.get_lane(("a", "b", lane_id))
    lo, hi = cfg.speed_range
    v = float(rng.uniform(lo, hi)) if speed is None else speed
    target = v * (0.8 if truck else 1.0)
    car = CooperativeVehicle(
        road,
        lane.position(x, 0.0),
        lane.heading_at(x),
        min(v, target),
        length=size[0],
        width=size[1],
        cooperative=bool(rng.random() < cfg.cooperative_prob)
        or (cfg.cooperative_prob > 0 and noncoop_run >= cfg.max_noncoop_run),
        politeness=cfg.politeness,
        target_speed=target,
    )
    car.DELTA = float(rng.uniform(*CooperativeVehicle.DELTA_RANGE))
    car.TIME_WANTED = float(cfg.time_headway)
    car.size, car.color = size, colour
    return car


def spawn_traffic(road, layout: Layout, cfg, rng: np.random.Generator) -> list[CooperativeVehicle]:
    """Initial traffic: ``cfg.vehicles`` cars spread over the main lanes with jittered spacing."""
    n = cfg.lanes
    span = cfg.road_length * cfg.spawn_fraction
    per_lane = np.full(n, cfg.vehicles // n)
    per_lane[: cfg.vehicles % n] += 1
    ego_x, ego_y, _ = layout.ego_start
    cars = []
    for lane_id in range(n):
        k = int(per_lane[lane_id])
        if k == 0:
            continue
        spacing = span / k
        xs = (np.arange(k) + 0.5) * spacing + rng.uniform(-0.2, 0.2, k) * spacing
        run = 0
        for x in xs:
            # Keep the highway ego's own spot free (the merge ego is on the ramp).
            if abs(-lane_id * cfg.lane_width - ego_y) < 1.0 and abs(x - ego_x) < 15.0:
                continue
            cars.append(make_vehicle(road, rng, cfg, lane_id, float(x), noncoop_run=run))
            run = 0 if cars[-1].cooperative else run + 1
    return cars
