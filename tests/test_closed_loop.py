"""inmp.closed_loop: the plan tracker, live Samples vs the dataset's, references, episodes,
video."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from inmp.closed_loop.control import PlanTracker, plan_to_world
from inmp.closed_loop.episodes import run_closed_loop, run_one
from inmp.closed_loop.observation import LiveObserver
from inmp.closed_loop.policies import PolicySpec
from inmp.data.store import EpisodeStore
from inmp.data.synthetic import SyntheticDataset, draw_world, generate_episode
from inmp.data.windows import to_frame_xyyaw
from inmp.jobs.config import group_config
from inmp.metrics.closed_loop import ClosedLoopStats
from inmp.world.expert import ExpertDriver
from inmp.world.sim import World, WorldConfig
from tests.helpers.tiny_data import GRID, IMAGE_SIZE, WINDOW

EMPTY_ROAD = dict(
    scenario="highway",
    lanes=3,
    vehicles=0,
    pedestrians=0,
    inflow=False,
    ego_speed=15.0,
    duration_s=30.0,
)
TINY_DATA = {  # conf/data/synthetic_tiny.yaml, merge only
    "image_size": IMAGE_SIZE,
    "grid": GRID,
    "worlds": [{"scenario": "merge", "duration_s": 8.0, "vehicles": 6, "pedestrians": 2}],
    "world_weights": None,
    "weathers": ["rain_day"],
    "codec": "jpg",
    "jpeg_quality": 90,
}


def _track(reference, steps: int = 60, speed: float = 12.0):
    """Drive an empty road replanning every 0.5 s from ``reference(ego, x0, y0, ts)`` [8, 3];
    returns the world, the start (x0, y0) and the speeds after each step."""
    w = World(WorldConfig(**EMPTY_ROAD), 0)
    x0, y0 = w.ego_state()[:2]
    tracker = PlanTracker(dt=w.dt)
    ts = 0.5 * (np.arange(8) + 1)
    states = []
    for k in range(steps):
        ego = w.ego_state()
        if k % 5 == 0:
            ref = reference(ego, x0, y0, ts, speed)
            tracker.set_plan(to_frame_xyyaw(ego[:3], ref), ego[:3], w.t, 0.5)
        w.step(*tracker.control(ego, w.t))
        states.append(w.ego_state())
    return np.array(states), x0, y0


def test_plan_to_world_inverts_the_ego_frame():
    pose = np.array([12.0, -3.0, 0.7])
    world = np.array([[20.0, 1.0, 0.9], [25.0, 4.0, 1.2]])
    np.testing.assert_allclose(plan_to_world(to_frame_xyyaw(pose, world), pose), world, atol=1e-12)
    # a point 1 m ahead of a car heading +90 deg is 1 m up in y
    np.testing.assert_allclose(
        plan_to_world(np.array([[1.0, 0.0, 0.0]]), np.array([0, 0, np.pi / 2])),
        [[0.0, 1.0, np.pi / 2]],
        atol=1e-12,
    )


def test_tracker_converges_onto_a_straight_plan_2m_to_the_left():
    def line(ego, x0, y0, ts, v):
        return np.stack([ego[0] + v * ts, np.full(8, y0 + 2.0), np.zeros(8)], -1)

    st, _, y0 = _track(line)
    err = st[:, 1] - (y0 + 2.0)
    assert abs(err[0]) > 1.5  # starts 2 m off ...
    assert np.abs(err[40:]).max() < 0.05  # ... on the line after 4 s
    assert np.abs(np.hypot(st[40:, 3], st[40:, 4]) - 12.0).max() < 0.1  # at the planned speed
    assert np.abs(st[40:, 2]).max() < 0.02  # heading along the line


def test_tracker_follows_a_left_circle():
    R = 80.0

    def circle(ego, x0, y0, ts, v):
        t_now = np.arctan2(ego[0] - x0, y0 + R - ego[1]) * R / v
        th = v * (t_now + ts) / R
        return np.stack([x0 + R * np.sin(th), y0 + R * (1 - np.cos(th)), th], -1)

    st, x0, y0 = _track(circle)
    radial = np.hypot(st[:, 0] - x0, st[:, 1] - (y0 + R)) - R
    turned = np.arctan2(st[-1, 0] - x0, y0 + R - st[-1, 1])
    assert turned > 0.45  # it really drove ~30 deg around the circle
    assert np.abs(radial[20:]).max() < 0.35  # within 35 cm of the arc (pure pursuit cuts in)
    assert np.abs(np.hypot(st[30:, 3], st[30:, 4]) - 12.0).max() < 0.1


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("store"), TINY_DATA, generate_episode)
    store.ensure([31], workers=1)
    return store


@pytest.mark.parametrize("flow", [False, True])
def test_live_samples_equal_the_dataset_samples_of_the_same_episode(stored, flow):
    """Driving the expert live reproduces the stored episode, so the observer's Samples must be
    the dataset's, field by field (images bit-exact through the same codec), future blanked."""
    seed = 31
    if flow:
        from inmp.data.flow import FlowStore

        FlowStore(stored).ensure([seed])
    ds = SyntheticDataset(stored, [seed], WINDOW, flow=flow)
    by_step = {step: i for i, (_, _, step) in enumerate(ds.index)}
    world_kw, weather = draw_world(TINY_DATA, seed)
    world = World(WorldConfig.from_dict(world_kw), seed)
    driver = ExpertDriver(world)
    obs = LiveObserver(
        {
            "image_size": TINY_DATA["image_size"],
            "grid": TINY_DATA["grid"],
            "window": WINDOW,
            "synthetic": TINY_DATA,
        },
        weather,
    )
    checked = 0
    for step in range(31):
        obs.record(world)
        if step in (20, 30):
            live, ref = obs.sample(world, flow=flow), ds[by_step[step]]
            for name in (
                "images",
                "hd_map",
                "ego_past_poses",
                "ego_past",
                "ego_speed",
                "ego_size",
                "route",
                "command",
                "intrinsics",
                "cam_to_ego",
            ):
                torch.testing.assert_close(
                    getattr(live, name), getattr(ref, name), atol=1e-5, rtol=0, msg=name
                )
            if flow:
                torch.testing.assert_close(live.flow, ref.flow, atol=1e-6, rtol=0)
                assert float(live.flow.abs().mean()) > 0.01
            assert bool(ref.agent_valid.any()) and not bool(live.agent_valid.any())
            assert (
                not bool(live.agent_future_valid.any()) and float(live.ego_future.abs().sum()) == 0
            )
            checked += 1
        world.step(*driver.act())
    assert checked == 2


def test_episode_start_is_padded_with_the_first_frame(stored):
    world_kw, weather = draw_world(TINY_DATA, 31)
    world = World(WorldConfig.from_dict(world_kw), 31)
    obs = LiveObserver(
        {"image_size": [32, 88], "grid": TINY_DATA["grid"], "window": WINDOW}, weather
    )
    obs.record(world)
    s = obs.sample(world, flow=True)
    assert s.images.shape == (5, 6, 3, 32, 88)
    assert all(torch.equal(s.images[t], s.images[4]) for t in range(4))
    torch.testing.assert_close(s.ego_past_poses, torch.eye(4).expand(5, 4, 4))
    assert float(s.flow.abs().max()) == 0.0
    assert float(s.ego_speed) == pytest.approx(world.cfg.ego_speed, abs=1e-4)


def test_expert_succeeds_and_lane_keeper_fails_in_the_loop():
    cfg = WorldConfig()  # the default merge scenario
    expert = run_closed_loop(PolicySpec("expert"), [cfg], [30000, 30001], workers=2)
    keeper = run_closed_loop(PolicySpec("lane_keep"), [cfg], [30000], workers=1)
    assert [e["seed"] for e in expert] == [30000, 30001]
    for e in expert:
        assert e["success"] and e["goal"] and not (e["collision"] or e["offroad"] or e["timeout"])
        # ramp, then the target lane: on the route all along (a 0.1 s step may be on a lane border)
        assert e["drive_time"] == pytest.approx(e["steps"] * 0.1)
        assert e["on_route_time"] >= e["drive_time"] - 0.5
        assert len(e["plan_times"]) == e["steps"] and e["net_times"] == [] and e["final_x"] > 250
    (k,) = keeper
    # it stays on the ramp (the route's first lane) until the ramp ends under it: off the road
    assert not k["success"] and k["offroad"] and not k["timeout"]
    assert 0 < k["on_route_time"] <= k["drive_time"]
    stats = ClosedLoopStats()
    stats.update(expert + keeper)
    out = stats.compute()
    assert float(out["SR"]) == pytest.approx(2 / 3) and float(out["offroad_rate"]) == pytest.approx(
        1 / 3
    )
    rl = sum(e["on_route_time"] for e in expert + keeper) / sum(
        e["drive_time"] for e in expert + keeper
    )
    assert float(out["RL"]) == pytest.approx(rl)


def test_max_steps_ends_an_episode_as_a_timeout_and_video_is_written(tmp_path):
    path = tmp_path / "ep.mp4"
    rec = run_one(PolicySpec("expert"), WorldConfig(), 30002, max_steps=12, video_path=str(path))
    assert rec["steps"] == 12 and rec["timeout"] and not rec["success"]
    assert rec["drive_time"] == pytest.approx(1.2)
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) == 13 and frames[0].shape == (656, 480, 3)
    assert frames[0][:88].mean() > 100  # sky of the front camera, not black
    assert not np.array_equal(frames[0], frames[-1])


def test_policy_spec_rejects_bad_input():
    with pytest.raises(ValueError, match="policy kind 'fast'"):
        PolicySpec("fast")
    with pytest.raises(ValueError, match="needs ckpt"):
        PolicySpec("network")
    with pytest.raises(ValueError, match="tracker.speed_horizon"):
        PolicySpec("expert", tracker=(("speed_horizon", 0.0),))
    assert math.isclose(PolicySpec("expert").replan_hz, 2.0)


def test_gt_perception_keeps_the_present_ground_truth_and_blanks_every_future(stored):
    """perception=gt: the agents' present-time GT is the dataset's (and the world's own agents,
    re-derived here by hand); agent_future / ego_future stay blank."""
    seed, step = 31, 20
    ds = SyntheticDataset(stored, [seed], WINDOW)
    ref = ds[{s: i for i, (_, _, s) in enumerate(ds.index)}[step]]
    world_kw, weather = draw_world(TINY_DATA, seed)
    world = World(WorldConfig.from_dict(world_kw), seed)
    driver = ExpertDriver(world)
    data_cfg = {"image_size": TINY_DATA["image_size"], "grid": TINY_DATA["grid"], "window": WINDOW}
    obs = LiveObserver(data_cfg, weather, perception="gt")
    blind = LiveObserver(data_cfg, weather)  # the benchmark's learned perception, same history
    for _ in range(step + 1):
        obs.record(world)
        blind.record(world)
        if obs.step < step:
            world.step(*driver.act())
    live = obs.sample(world)
    for name in ("agent_boxes", "agent_cls", "agent_valid", "agent_past", "agent_past_valid"):
        torch.testing.assert_close(
            getattr(live, name), getattr(ref, name), atol=1e-5, rtol=0, msg=name
        )
    assert not bool(live.agent_future_valid.any()) and float(live.agent_future.abs().sum()) == 0
    assert float(live.ego_future.abs().sum()) == 0
    # by hand from world.agents(): every non-ego agent inside the grid (+ margin), each valid box
    # its true position / heading / size / class in the ego frame
    ag, pose = world.agents(), world.ego_state()[:3]
    rel = to_frame_xyyaw(pose, ag["states"][:, :3].astype(np.float64))
    g, m = TINY_DATA["grid"], WINDOW["agent_margin"]
    inside = (
        (rel[:, 0] >= g["x_min"] - m)
        & (rel[:, 0] < g["x_max"] + m)
        & (rel[:, 1] >= g["y_min"] - m)
        & (rel[:, 1] < g["y_max"] + m)
    )
    inside[0] = False
    boxes, valid = live.agent_boxes.double().numpy(), live.agent_valid.numpy()
    assert 0 < int(valid.sum()) == min(int(inside.sum()), WINDOW["max_agents"])
    for box, c in zip(boxes[valid], live.agent_cls.numpy()[valid]):
        k = int(np.argmin(np.linalg.norm(rel[:, :2] - box[:2], axis=1)))
        assert inside[k] and np.linalg.norm(rel[k, :2] - box[:2]) < 1e-3
        assert abs(np.angle(np.exp(1j * (rel[k, 2] - box[4])))) < 1e-4
        np.testing.assert_allclose(box[2:4], ag["size"][k, [1, 0]], atol=1e-5)  # width, length
        assert int(c) == int(ag["cls"][k])
    # the learned-perception observer of the same history blanks all of it
    assert not bool(blind.sample(world).agent_valid.any())
    with pytest.raises(
        ValueError, match=r"perception='radar' must be one of \('learned', 'gt', 'tracked'\)"
    ):
        LiveObserver(data_cfg, weather, perception="radar")


def test_expert_ni_is_the_non_interactive_expert_in_the_loop():
    from inmp.closed_loop.policies import ExpertNIPolicy, ExpertPolicy

    world = World(WorldConfig(), 30000)
    ni, ex = ExpertNIPolicy(), ExpertPolicy()
    ni.reset(world)
    ex.reset(World(WorldConfig(), 30000))
    assert ni.driver.interactive is False and ex.driver.interactive is True
    rec = run_one(PolicySpec("expert_ni"), WorldConfig(), 30000, max_steps=15)
    assert rec["policy"] == "expert_ni" and rec["planner_mode"] == "non_interactive"
    assert rec["perception"] == "privileged" and rec["steps"] == 15 and len(rec["plan_times"]) == 15


def test_modes_reach_the_policy_and_are_rejected_where_they_do_not_apply():
    from types import SimpleNamespace

    from inmp.closed_loop.modes import apply_planner_mode
    from inmp.lit.baselines import BaselineModule
    from tests.helpers.fakes import random_batch

    with pytest.raises(ValueError, match="privileged reference driver"):
        PolicySpec("expert_ni", perception="gt")
    with pytest.raises(ValueError, match="privileged reference driver"):
        PolicySpec("expert", planner_mode="interactive")
    with pytest.raises(ValueError, match=r"planner_mode='f_ni' must be null"):
        PolicySpec("network", ckpt="x.ckpt", planner_mode="f_ni")
    # distinct modes are distinct cache keys of the runner's per-process policy cache
    a = PolicySpec("network", ckpt="x.ckpt", planner_mode="interactive")
    assert a != PolicySpec("network", ckpt="x.ckpt", planner_mode="non_interactive")
    assert hash(a) == hash(PolicySpec("network", ckpt="x.ckpt", planner_mode="interactive"))

    class Net:
        planner_cfg = {"mode": "interactive"}

        def set_planner_mode(self, mode):
            self.planner_cfg = {"mode": mode}

    module = SimpleNamespace(net=Net())
    assert apply_planner_mode(module, None) == "interactive"
    assert apply_planner_mode(module, "non_interactive") == "non_interactive"
    assert module.net.planner_cfg["mode"] == "non_interactive"
    cfg = {
        "baseline": {"name": "ego_mlp", "hidden": 16, "loss": "l1"},
        "model": {
            "bev": {"image_size": [32, 88], "num_past": 5},
            "sampler": {"future": 8, "dt": 0.5},
        },
        "optim": group_config("optim", "adam", {"scheduler": "none"}),
        "seed": 0,
    }
    baseline = BaselineModule(cfg).eval()
    assert apply_planner_mode(baseline, None) is None
    with pytest.raises(ValueError, match="planner_mode=interactive needs an INMP checkpoint"):
        apply_planner_mode(baseline, "interactive")
    batch = random_batch(2, (32, 88), (32, 32))
    torch.testing.assert_close(
        baseline.plan(batch, perception="gt")["ego_plan"], baseline.plan(batch)["ego_plan"]
    )  # accepted, and ignored
