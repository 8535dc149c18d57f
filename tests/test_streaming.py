"""inmp.model.streaming: streamed F_b equals the full recompute on live closed-loop windows,
the reset cases, the out-of-order error, batch > 1, and the closed loop driving with it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from inmp.closed_loop.episodes import drive
from inmp.closed_loop.observation import LiveObserver
from inmp.closed_loop.policies import NetworkPolicy, PolicySpec
from inmp.core.sample import collate
from inmp.jobs.config import group_config
from inmp.jobs.schema import build_net
from inmp.model.streaming import OutOfOrderFrames, StreamingBev, batch_frame_keys, streamed
from inmp.world.expert import ExpertDriver
from inmp.world.sim import World, WorldConfig
from tests.helpers.tiny_model import DATA, PLANNER, WORLD, tiny_student

CONF = Path(__file__).resolve().parents[1] / "conf"
STEPS = range(0, 40, 5)  # 2 Hz planning steps 0 .. 35: the padded start and the full window


def tiny_net(use_flow: bool):
    cfg = group_config("model", "tiny", {"bev": {"use_flow": use_flow}})
    torch.manual_seed(0)
    net = build_net(cfg, PLANNER).eval()
    # Random init gives F_b ~ 1e-2; scaling the last BatchNorm makes it O(1), so the 1e-5
    # tolerance below is a relative one too.
    net.encoder.temporal.net[-1].weight.data.mul_(50.0)
    return net


@pytest.fixture(scope="module")
def samples() -> list:
    """Samples (with flow) of one live expert episode at the planning steps ``STEPS``."""
    seed = 7
    world = World(WorldConfig.from_dict(WORLD), seed)
    driver, obs, out = ExpertDriver(world), LiveObserver(DATA, "rain_day"), []
    for step in range(STEPS[-1] + 1):
        obs.record(world)
        if step in STEPS:
            out.append(obs.sample(world, flow=True))
        world.step(*driver.act())
    return out


@pytest.fixture(scope="module")
def windows(samples) -> list:
    """The batches (B = 1) of ``samples``."""
    return [collate([s]) for s in samples]


def full(net, batch):
    with torch.no_grad():
        return net.encode(batch, return_depth=True)


def streamed_fb(state: StreamingBev, batch, episode="ep"):
    keys, _ = batch_frame_keys(batch)
    return state(
        batch.images,
        batch.intrinsics,
        batch.cam_to_ego,
        batch.ego_past_poses,
        batch.hd_map,
        batch.flow,
        keys,
        [episode] * batch.batch_size,
    )


def assert_equal_to_full(net, state, batch, episode="ep") -> None:
    F_s, d_s = streamed_fb(state, batch, episode)
    F_f, d_f = full(net, batch)
    assert float(F_f.abs().max()) > 0.3
    torch.testing.assert_close(F_s, F_f, atol=1e-5, rtol=0)
    torch.testing.assert_close(d_s, d_f, atol=1e-5, rtol=0)


@pytest.mark.parametrize("use_flow", [False, True], ids=["student", "teacher"])
def test_streamed_F_b_equals_the_full_recompute_at_every_step_of_a_live_episode(windows, use_flow):
    net = tiny_net(use_flow)
    state = StreamingBev(net.encoder)
    assert windows[0].meta[0]["frame_steps"] == [0] * 5  # the padded start: one frame
    assert windows[-1].meta[0]["frame_steps"] == [15, 20, 25, 30, 35]
    for batch in windows:
        assert_equal_to_full(net, state, batch)
    # each 2 Hz frame lifted once (8 distinct frames) instead of 5 per step (40)
    assert state.lifted == len(STEPS) and not state.resets


def test_a_replan_at_the_same_step_lifts_nothing(windows):
    net = tiny_net(False)
    state = StreamingBev(net.encoder)
    for batch in (windows[3], windows[3]):
        assert_equal_to_full(net, state, batch)
    assert state.lifted == 4 and state.reused == 4  # keys 0, 5, 10, 15


def _with(batch, **fields):
    return dataclasses.replace(batch, **fields)


def _poses_shifted(batch, dx: float, frames: slice):
    poses = batch.ego_past_poses.clone()
    poses[:, frames, 0, 3] += dx
    return _with(batch, ego_past_poses=poses)


@pytest.mark.parametrize("case", ["episode", "calibration", "pose_jump", "teleport", "content"])
def test_the_state_resets_and_still_equals_the_full_recompute(windows, case):
    net = tiny_net(True)
    state = StreamingBev(net.encoder)
    for batch in windows[:5]:  # steps 0 .. 20: frames 0, 5, 10, 15, 20
        assert_equal_to_full(net, state, batch)
    nxt, episode = windows[5], "ep"  # step 25: frames 5 .. 25
    if case == "episode":
        episode = "another episode"
    elif case == "calibration":
        K = nxt.intrinsics.clone()
        K[:, :, 0, 0] *= 1.05
        nxt = _with(nxt, intrinsics=K)
    elif case == "pose_jump":  # one shared frame moved 1 m against the others
        nxt = _poses_shifted(nxt, 1.0, slice(1, 2))
    elif case == "teleport":  # a consistent history, 100 m from the last one
        nxt = _poses_shifted(nxt, -100.0, slice(0, 4))
    elif case == "content":  # frame 10 re-rendered under the same key
        images = nxt.images.clone()
        images[:, 1] = 255 - images[:, 1]
        nxt = _with(nxt, images=images)
    lifted = state.lifted
    assert_equal_to_full(net, state, nxt, episode)
    assert dict(state.resets) == {
        "episode" if case == "episode" else "pose_jump" if case == "teleport" else case: 1
    }
    assert state.lifted - lifted == 5  # the whole window again


def test_without_a_change_nothing_resets(windows):
    net = tiny_net(True)
    state = StreamingBev(net.encoder)
    for batch in windows[:6]:
        streamed_fb(state, batch)
    assert not state.resets and state.lifted == 6


def test_frames_out_of_order_raise_a_clear_error(windows):
    net = tiny_net(False)
    state = StreamingBev(net.encoder)
    streamed_fb(state, windows[4])
    with pytest.raises(
        OutOfOrderFrames, match="newest frame 15 is older than the previous window's 20"
    ):
        streamed_fb(state, windows[3])
    b = windows[4]
    with pytest.raises(OutOfOrderFrames, match="decrease"):
        state(
            b.images,
            b.intrinsics,
            b.cam_to_ego,
            b.ego_past_poses,
            b.hd_map,
            None,
            [[0, 5, 15, 10, 20]],
        )
    streamed_fb(state, windows[3], episode="a new episode")  # a new episode may start anywhere
    state.reset()
    streamed_fb(state, windows[2])  # and so may a reset slot


@pytest.mark.parametrize("use_flow", [False, True], ids=["student", "teacher"])
def test_batch_of_parallel_episodes_equals_the_full_recompute(samples, use_flow):
    """Two slots at different phases (slot 1 runs 2 steps ahead, as another episode)."""
    net = tiny_net(use_flow)
    state = StreamingBev(net.encoder)
    for i in range(4):
        other = dataclasses.replace(
            samples[i + 2], meta={**samples[i + 2].meta, "episode": "other"}
        )
        batch = collate([samples[i], other])
        F_s, d_s = state(
            batch.images,
            batch.intrinsics,
            batch.cam_to_ego,
            batch.ego_past_poses,
            batch.hd_map,
            batch.flow,
            *batch_frame_keys(batch),
        )
        F_f, d_f = full(net, batch)
        torch.testing.assert_close(F_s, F_f, atol=1e-5, rtol=0)
        torch.testing.assert_close(d_s, d_f, atol=1e-5, rtol=0)
    assert state.lifted == 4 + 6 and not state.resets  # slot 0: frames 0..15, slot 1: 0..25


def test_streamed_block_swaps_encode_for_one_call_and_needs_frame_keys(windows):
    net = tiny_net(False)
    state = StreamingBev(net.encoder)
    with streamed(net, state):
        out = net(windows[1], generator=torch.Generator().manual_seed(0))
        with pytest.raises(RuntimeError, match="already replaced"), streamed(net, state):
            pass
    assert "encode" not in vars(net) and state.lifted == 2
    ref = net(windows[1], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out.F_b, ref.F_b, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.ego_plan, ref.ego_plan)
    shuffled = _with(windows[1], meta=[{"source": "synthetic", "episode": 3, "t0": 4}])
    with pytest.raises(ValueError, match="frame_steps"), streamed(net, state):
        net(shuffled)
    with pytest.raises(RuntimeError, match="inference-only"):
        StreamingBev(tiny_net(False).encoder.train())(*[None] * 7)


def test_the_closed_loop_streams_by_default_and_drives_as_the_full_recompute():
    assert PolicySpec("network", "x.ckpt").streaming
    rec, policies = {}, {}
    for streaming in (True, False):
        policy = NetworkPolicy(tiny_student(), DATA, streaming=streaming)
        rec[streaming] = drive(World(WorldConfig.from_dict(WORLD), 11), policy, max_steps=30)
        policies[streaming] = policy
    assert policies[True].stream.lifted == 6 and policies[False].stream is None  # steps 0..25
    for key in ("final_x", "mean_speed", "steps", "success", "collision"):
        assert rec[True][key] == pytest.approx(rec[False][key], abs=1e-9), key
    torch.testing.assert_close(
        policies[True].last["out"]["ego_plan"], policies[False].last["out"]["ego_plan"]
    )


@pytest.mark.parametrize("warmup_s, replans", [(2.0, [20, 25]), (1.2, [12, 15, 20, 25])])
def test_a_warm_start_lets_the_expert_drive_while_the_network_watches(warmup_s, replans):
    from inmp.closed_loop.policies import WarmStart

    module, seen = tiny_student(), []
    plan = module.plan
    module.plan = lambda batch, **kw: seen.append(batch.meta[0]) or plan(batch, **kw)
    policy = PolicySpec("network", "x.ckpt", warmup_s=warmup_s)
    assert PolicySpec("network", "x.ckpt").warmup_s == 0.0 and policy != PolicySpec(
        "network", "x.ckpt"
    )
    warm = WarmStart(NetworkPolicy(module, DATA), warmup_s)
    poses: list = []
    rec = drive(
        World(WorldConfig.from_dict(WORLD), 11),
        warm,
        max_steps=30,
        on_step=lambda w, p: poses.append(w.ego_state().copy()),
    )
    # the expert's own drive, step for step, until the network takes over
    world = World(WorldConfig.from_dict(WORLD), 11)
    expert, ref = ExpertDriver(world), [world.ego_state().copy()]
    for _ in range(round(warmup_s * 10)):
        world.step(*expert.act())
        ref.append(world.ego_state().copy())
    np.testing.assert_allclose(np.array(poses[: len(ref)]), np.array(ref))
    assert [m["t0"] for m in seen] == replans and len(rec["net_times"]) == len(replans)
    assert rec["warmup_s"] == warmup_s and rec["steps"] == 30 and rec["policy"] == warm.name
    # observed throughout: the first own plan sees a real past (no repeated start frame)
    assert seen[0]["frame_steps"] == [max(0, replans[0] - 20 + 5 * j) for j in range(5)]
    assert len(warm.policy.observer.frames) == 30
    with pytest.raises(ValueError, match="closed_loop.warmup_s=-1"):
        PolicySpec("expert", warmup_s=-1.0)
    assert isinstance(PolicySpec("expert", warmup_s=2.0)(), WarmStart)
