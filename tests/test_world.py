"""The embedded world: reactive traffic, cooperation, determinism, frames, walkers, expert."""

import numpy as np
import pytest

import inmp
from inmp.core.boxes import box_corners, boxes_overlap, footprint
from inmp.world.expert import LaneKeepingPolicy, NonInteractiveExpert, pure_pursuit
from inmp.world.geometry import Polyline
from inmp.world.rollout import run_episode
from inmp.world.sim import World, WorldConfig
from inmp.world.traffic import CooperativeVehicle
from inmp.world.types import LINE_DASHED, LINE_SOLID

EMPTY = dict(vehicles=0, inflow=False, pedestrians=0, truck_prob=0.0)


def _speed_of(world: World, agent_id: int) -> float:
    a = world.agents()
    st = a["states"][list(a["ids"]).index(agent_id)]
    return float(np.hypot(st[3], st[4]))


def _x_of(world: World, agent_id: int) -> float:
    a = world.agents()
    return float(a["states"][list(a["ids"]).index(agent_id), 0])


def test_follower_reacts_to_ego_braking():
    speeds = {}
    for brake in (0.0, -6.0):
        w = World(
            WorldConfig(scenario="highway", lanes=1, ego_speed=25.0, ego_start_x=100.0, **EMPTY),
            seed=0,
        )
        car = w.add_vehicle(0, x=40.0, speed=25.0)
        for _ in range(30):
            w.step(brake, 0.0)
        speeds[brake] = _speed_of(w, car)
        assert not w.status()["collision"]
    assert speeds[0.0] > 21.0  # IDM settles to its time gap, no more
    assert speeds[-6.0] < speeds[0.0] - 4.0  # follower brakes behind the braking ego


def _nudge(offset: float, cooperative: bool) -> tuple[float, float]:
    """Ego on the merge lane beside-ahead of a main-lane car, holding ``offset`` m off the ramp
    centre towards the main lane (0: it waits; 0.9: it noses in) for 3 s; (car speed, gap)."""
    cfg = WorldConfig(ego_start_x=130.0, ego_speed=22.0, **EMPTY)
    w = World(cfg, seed=1)
    car = w.add_vehicle(cfg.lanes - 1, x=122.0, speed=22.0, cooperative=cooperative)
    path = Polyline(w.layout.paths["ramp"].points + np.array([0.0, offset]))
    for _ in range(30):
        w.step(0.0, pure_pursuit(w.ego_state(), path, 15.0))
    assert not w.status()["collision"]
    return _speed_of(w, car), w.ego_state()[0] - _x_of(w, car)


def test_cooperative_car_yields_to_an_ego_that_commits_not_to_one_that_waits():
    wait_speed, wait_gap = _nudge(0.0, cooperative=True)
    commit_speed, commit_gap = _nudge(0.9, cooperative=True)
    plain_speed, _ = _nudge(0.9, cooperative=False)
    assert wait_speed > 21.5  # waiting on the ramp earns nothing
    assert plain_speed > 21.5  # a non-cooperative car ignores the nudge
    assert commit_speed < wait_speed - 3.0  # cooperative + committed: it slows ...
    assert commit_gap > wait_gap + 3.0  # ... and opens a gap in front of itself


def test_commitment_needs_the_offset_and_the_reaction_time():
    cfg = WorldConfig(ego_start_x=130.0, ego_speed=22.0, **EMPTY)
    w = World(cfg, seed=1)
    w.add_vehicle(cfg.lanes - 1, x=122.0, speed=22.0, cooperative=True)
    car = w.hw.vehicles[1]
    ramp_y = -w.layout.paths["ramp"].points[-1, 1]  # highway-env y of the merge lane
    off = CooperativeVehicle.COMMIT_OFFSET
    w.ego.position[1] = ramp_y - (off - 0.05)  # just short of committing
    car._update_commitments(1.0)
    assert not car.committed(w.ego)
    w.ego.position[1] = ramp_y - (off + 0.05)
    car._update_commitments(CooperativeVehicle.COOP_REACTION_TIME / 2)
    assert not car.committed(w.ego)  # seen, not yet reacted to
    car._update_commitments(CooperativeVehicle.COOP_REACTION_TIME / 2 + 1e-6)
    assert car.committed(w.ego)
    w.ego.position[1] = ramp_y - (CooperativeVehicle.COMMIT_RELEASE + 0.05)
    car._update_commitments(0.1)
    assert car.committed(w.ego)  # hysteresis: still committed
    w.ego.position[1] = ramp_y - (CooperativeVehicle.COMMIT_RELEASE - 0.05)
    car._update_commitments(0.1)
    assert not car.committed(w.ego)  # backed off: released


def test_interactive_and_non_interactive_experts_differ():
    """On the default dense merge only the expert that counts on cooperative cars yielding
    (shorter rear headway, committing in front of them) gets in; the other waits and times out."""
    cfg = WorldConfig()
    seeds = range(30000, 30006)
    inter = [run_episode(cfg, s).info for s in seeds]
    non = [run_episode(cfg, s, policy=NonInteractiveExpert).info for s in seeds]
    assert sum(i["success"] for i in inter) >= 5
    assert sum(i["success"] for i in non) <= 2
    assert not any(i["collision"] for i in inter + non)
    assert sum(i["timeout"] for i in non) >= 4


def _cut_in(behind: float, cooperative: bool) -> dict:
    """Ego on the merge lane at 14 m/s steers straight into a one-lane 21 m/s stream with a car
    ``behind`` m (centre to centre) behind it: the careless merge; status after 4 s."""
    w = World(WorldConfig(lanes=1, ego_start_x=125.0, ego_speed=14.0, **EMPTY), seed=0)
    w.add_vehicle(0, x=125.0 - behind, speed=21.0, cooperative=cooperative)
    path = w.layout.paths[w.layout.plan[-1]]
    for _ in range(40):
        w.step(0.0, pure_pursuit(w.ego_state(), path, 15.0))
        if w.status()["done"]:
            break
    return w.status()


def test_careless_cut_in_collides_unless_the_car_behind_cooperates(monkeypatch):
    for behind in (17.0, 20.0):
        assert _cut_in(behind, cooperative=False)["collision"]  # late, capped braking
        coop = _cut_in(behind, cooperative=True)  # it yields in advance
        assert not coop["collision"] and not coop["unsafe"]
    near = _cut_in(24.0, cooperative=False)
    assert near["unsafe"] and not near["collision"] and not near["done"]  # a forced hard brake
    far = _cut_in(40.0, cooperative=False)
    assert not far["collision"] and not far["unsafe"]  # a real gap is fine
    # The cause is the reaction model: highway-env's instant 6 m/s^2 IDM braking would cope.
    monkeypatch.setattr(CooperativeVehicle, "REACTION_TIME", 0.0)
    monkeypatch.setattr(CooperativeVehicle, "CUTIN_DECEL_MAX", 6.0)
    assert not _cut_in(17.0, cooperative=False)["collision"]


def test_same_seed_same_episode_different_seed_differs():
    cfg = WorldConfig(duration_s=3.0, pedestrians=3)
    a, b, c = run_episode(cfg, 3), run_episode(cfg, 3), run_episode(cfg, 4)
    assert a.states.shape == b.states.shape and a.num_steps == 31
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.color, b.color)
    assert a.states.shape != c.states.shape or not np.array_equal(a.states, c.states)
    assert a.cls[0] == inmp.VEHICLE and a.valid[:, 0].all()
    assert set(np.unique(a.cls)) == {inmp.VEHICLE, inmp.PEDESTRIAN}
    assert a.command.shape == (a.num_steps,) and a.command[0] == 1  # on the ramp: go left


def test_frames_left_is_positive_y():
    w = World(WorldConfig(scenario="highway", lanes=3, **EMPTY), seed=0)
    left, right = w.add_vehicle(0, 60.0, 20.0), w.add_vehicle(2, 60.0, 20.0)
    w.step(0.0, 0.0)
    a = w.agents()
    y = dict(zip(a["ids"].tolist(), a["states"][:, 1]))
    assert y[left] == pytest.approx(0.0) and y[right] == pytest.approx(-8.0)
    assert w.lane_name([60.0, 0.0]) == "main/0" and w.lane_name([60.0, -8.0]) == "main/2"
    m = World(WorldConfig(**EMPTY), seed=0)
    mains = [ln for ln in m.road.lanes if ln.kind == "main"]
    ramps = [ln for ln in m.road.lanes if ln.kind in ("ramp", "merge")]
    assert max(ln.centreline[:, 1].max() for ln in ramps) < min(
        ln.centreline[:, 1].min() for ln in mains
    )  # ramp on the right
    y0 = m.ego_state()[1]
    for _ in range(10):
        m.step(0.0, 0.2)  # steer left
    e = m.ego_state()
    assert e[2] > 0.1 and e[4] > 0.5 and e[1] > y0  # yaw, vy, y all grow


def test_unknown_scenario_names_field_and_choices():
    with pytest.raises(ValueError, match=r"scenario.*'merge'.*'highway'"):
        WorldConfig(scenario="roundabout")
    with pytest.raises(ValueError, match="target_lane"):
        WorldConfig(scenario="highway", lanes=2, target_lane=5)


def test_road_geometry_merge():
    w = World(WorldConfig(**EMPTY), seed=0)
    by_name = {ln.name: ln for ln in w.road.lanes}
    assert by_name["main/1/pre"].right_line == LINE_SOLID
    assert by_name["main/1/merge"].right_line == LINE_DASHED
    assert by_name["ramp/merge"].kind == "merge" and by_name["ramp/merge"].left_line == LINE_DASHED
    assert (
        by_name["ramp/approach"].left_line == LINE_SOLID
        and by_name["main/0"].left_line == LINE_SOLID
    )
    step = np.linalg.norm(np.diff(by_name["main/0"].centreline, axis=0), axis=1)
    assert np.allclose(step, 2.0, atol=0.05)
    # the route starts at the ego on the ramp, follows it to the merge start (x = 120), then
    # blends over 40 m into the rightmost main lane (y = -4) and stays there
    assert w.route[0, 0] <= w.ego_state()[0] and w.route[0, 1] < -8.0
    on_main = w.route[:, 0] >= 160.0
    assert np.allclose(w.route[on_main, 1], -4.0) and w.route[-1, 0] == pytest.approx(450.0)
    assert np.all(np.diff(w.route[:, 0]) > 0)
    assert len(w.road.merge_areas) == 1 and len(w.road.sidewalks) == 2


def test_route_blend_sets_where_the_route_reaches_the_target_lane():
    m0 = WorldConfig().merge_start
    for blend in (40.0, 80.0):
        r = World(WorldConfig(route_blend=blend, **EMPTY), seed=0).route
        on_ramp, joined = r[r[:, 0] <= m0], r[r[:, 0] >= m0 + blend]
        assert on_ramp[-1].tolist() == pytest.approx([m0, -8.0])  # the ramp's merge lane
        assert joined[0, 0] == pytest.approx(m0 + blend) and np.allclose(joined[:, 1], -4.0)
        assert not np.any((r[:, 0] > m0) & (r[:, 0] < m0 + blend))  # one straight segment
    with pytest.raises(ValueError, match="route_blend"):
        WorldConfig(route_blend=0.0)


def test_route_lanes_leave_the_lane_change_open():
    """WorldConfig.route_lanes: the planner's route is every lane the route allows (merge: the
    ramp to its end and the target lane from the merge start on), not the fixed path."""
    path = World(WorldConfig(**EMPTY), seed=0)
    assert path.planner_route is path.route and path.route.ndim == 2
    w = World(WorldConfig(route_lanes=True, **EMPTY), seed=0)
    ramp, main = w.planner_route
    assert w.planner_route.shape[0] == 2 and w.planner_route.shape[2] == 2
    m0, m1 = w.cfg.merge_start, w.cfg.merge_start + w.cfg.ramp_length
    # the ramp: from the ego's start along the approach to its end at y = -8 (padded there)
    assert ramp[0, 0] <= w.ego_state()[0] and ramp[-1].tolist() == pytest.approx([m1, -8.0])
    assert np.all(np.diff(ramp[:, 0]) >= 0)
    # the target lane: y = -4 from m0 to the road's end
    assert main[0, 0] == pytest.approx(m0) and np.allclose(main[:, 1], -4.0)
    assert main[:, 0].max() == pytest.approx(450.0)
    # highway: each lane of the plan, the last in full; lane 2 (two changes to go) ends
    # route_stagger m before lane 1, which ends at target_x
    h = World(WorldConfig(scenario="highway", lanes=3, route_lanes=True, **EMPTY), seed=0)
    assert len(h.planner_route) == 3
    assert np.allclose(h.planner_route[:, 0, 1], [-8.0, -4.0, 0.0])
    ends = [lane[:, 0].max() for lane in h.planner_route]
    assert ends == pytest.approx([h.cfg.target_x - h.cfg.route_stagger, h.cfg.target_x, 450.0])
    assert h.cfg.route_stagger == 80.0
    cfg = WorldConfig(scenario="highway", lanes=3, route_lanes=True, route_stagger=0.0, **EMPTY)
    ends = [lane[:, 0].max() for lane in World(cfg, seed=0).planner_route]
    assert ends == pytest.approx([cfg.target_x, cfg.target_x, 450.0])
    with pytest.raises(ValueError, match="route_stagger"):
        WorldConfig(route_stagger=-1.0)
    # five lanes: four changes, lane ends 80 m apart from x = 60 (ahead of the start at 30);
    # at 100 m the first would end at x = 0, behind the ego: one error naming the fix
    cfg = WorldConfig(scenario="highway", lanes=5, route_lanes=True, **EMPTY)
    ends = [lane[:, 0].max() for lane in World(cfg, seed=0).planner_route]
    assert ends == pytest.approx([60.0, 140.0, 220.0, 300.0, 450.0])
    with pytest.raises(ValueError, match="stagger=100.0 .* x=0.*below 90"):
        WorldConfig(scenario="highway", lanes=5, route_lanes=True, route_stagger=100.0)
    WorldConfig(scenario="highway", lanes=5, route_stagger=100.0)  # no route lanes, no check
    ep = run_episode(WorldConfig(route_lanes=True, duration_s=0.3, **EMPTY), 0, LaneKeepingPolicy)
    assert ep.route.shape == w.planner_route.shape


def test_pedestrians_walk_on_sidewalks_unless_crossing():
    def run(prob):
        cfg = WorldConfig(
            scenario="highway", vehicles=0, pedestrians=8, crossing_prob=prob, duration_s=10.0
        )
        w = World(cfg, seed=2)
        on_road = 0
        for _ in range(60):
            w.step(0.0, 0.0)
            a = w.agents()
            ped = a["states"][a["cls"] == inmp.PEDESTRIAN]
            for xy in ped[:, :2]:
                side = [
                    s
                    for s in w.layout.sidewalks
                    if 0.0 <= (xy[1] - np.interp(xy[0], s.xs, s.y_edge)) * s.side - 0.5 <= 3.0
                ]
                on_road += w.lane_name(xy) is not None
                assert side or prob > 0  # walkers stay on a walk
        return a, on_road

    a, on_road = run(0.0)
    assert (a["cls"] == inmp.PEDESTRIAN).sum() == 8 and on_road == 0
    assert np.allclose(a["size"][a["cls"] == inmp.PEDESTRIAN][:, 2], 1.75, atol=0.16)
    _, on_road = run(1.0)
    assert on_road > 0  # crossers enter the road


def test_expert_merges_lane_keeping_does_not():
    cfg = WorldConfig(pedestrians=0)
    ep = run_episode(cfg, seed=6)
    assert ep.info["success"] and not ep.info["collision"] and ep.info["steps"] < 200
    assert ep.states[-1, 0, 0] >= 250.0 and ep.states[-1, 0, 1] > -6.0  # on the main road
    lk = run_episode(cfg, seed=6, policy=LaneKeepingPolicy)
    assert not lk.info["success"] and lk.info["offroad"]


def test_box_overlap_matches_point_sampling():
    rng = np.random.default_rng(0)
    boxes = np.concatenate(
        [
            rng.uniform(-3, 3, (60, 2)),
            rng.uniform(-np.pi, np.pi, (60, 1)),
            rng.uniform(1, 5, (60, 1)),
            rng.uniform(0.5, 2, (60, 1)),
        ],
        1,
    )
    ref = np.array([0.0, 0.0, 0.3, 4.0, 1.8])  # (x, y, yaw, length, width)
    got = boxes_overlap(
        footprint(*ref[:2], ref[4], ref[3], ref[2]), footprint(*boxes[:, [0, 1, 4, 3, 2]].T)
    )
    # Brute force: dense samples of each box tested for containment in the reference box.
    u = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 41)), -1).reshape(
        -1, 2
    )
    for b, g in zip(boxes, got):
        c, s = np.cos(b[2]), np.sin(b[2])
        pts = (u * b[3:5]) @ np.array([[c, s], [-s, c]]) + b[:2]
        rel = (pts - ref[:2]) @ np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
        inside = (np.abs(rel[:, 0]) <= 2.0) & (np.abs(rel[:, 1]) <= 0.9)
        if inside.any():
            assert g
    assert got.sum() > 10 and (~got).sum() > 10
    assert np.allclose(box_corners(footprint(0.0, 0.0, 1.8, 4.0, 0.3)).mean(0), 0.0)


def test_polyline_projection():
    line = Polyline(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 10.0]]))
    s, d = line.project(np.array([[5.0, 2.0], [-3.0, -1.0], [20.0, 0.0]]))
    assert s[:2] == pytest.approx([5.0, -3.0]) and d[:2] == pytest.approx([2.0, -1.0])
    assert s[2] == pytest.approx(10 + 5 * np.sqrt(2)) and d[2] == pytest.approx(-5 * np.sqrt(2))
    assert line.point_at(10 + np.sqrt(2)) == pytest.approx([11.0, 1.0])


def test_windowed_projection_matches_brute_force():
    xs = np.linspace(0.0, 100.0, 51)
    fast = Polyline(np.stack([xs, 3.0 * np.sin(xs / 15.0)], 1))
    slow = Polyline(fast.points)
    slow._x_monotone = False  # all segments searched
    q = np.random.default_rng(0).uniform([-10.0, -8.0], [110.0, 8.0], (300, 2))
    for got, ref in zip(fast.project(q), slow.project(q)):
        np.testing.assert_allclose(got, ref, atol=1e-9)
