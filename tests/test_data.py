"""Episode store, windows, dataset and datamodule (inmp.data).

Most tests use a fake episode generator (``tests.helpers.fake_episodes``: analytic trajectories,
textured frames) injected into the store, so every expected value is known in closed form; one
test runs the real world.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import inmp
from inmp.core.grid import BevGrid
from inmp.core.sample import Batch
from inmp.data.flow import FlowStore
from inmp.data.store import EpisodeStore, StoreError, config_key
from inmp.data.synthetic import SyntheticDataset
from inmp.data.windows import WindowConfig, resample_route, window_geometry, window_t0_frames
from tests.helpers.fake_episodes import CALLS, GRID, SPEED, STEPS, fake_generator, gen_cfg, make_dm


# -- store ------------------------------------------------------------------------------------
def test_store_roundtrip_and_reuse(tmp_path):
    store = EpisodeStore(tmp_path, gen_cfg(), generator=fake_generator)
    CALLS.clear()
    assert store.ensure([3, 4]) == [3, 4]
    assert CALLS == [3, 4]
    mtimes = [store.path(s).stat().st_mtime_ns for s in (3, 4)]
    again = EpisodeStore(tmp_path, gen_cfg(), generator=fake_generator)
    assert again.ensure([3, 4]) == [] and CALLS == [3, 4]  # reused, not regenerated
    assert [store.path(s).stat().st_mtime_ns for s in (3, 4)] == mtimes
    ref, got = fake_generator(gen_cfg(), 4), again.load(4)
    np.testing.assert_array_equal(got.episode.states, ref.episode.states)
    np.testing.assert_array_equal(got.episode.valid, ref.episode.valid)
    np.testing.assert_array_equal(got.frames(7), ref.frames(7))  # png is lossless
    assert got.frames(7).shape == (6, 16, 40, 3) and got.frames(7).dtype == np.uint8
    np.testing.assert_array_equal(got.hd_map(5), ref.hd_map(5))
    assert got.episode.road.lanes[0].name == "main/0" and len(got.episode.road.sidewalks) == 1
    assert got.episode.info["scenario"] == "fake" and got.weather == "clear_day"
    assert store.info(4)["num_frames"] == 21


def test_truncated_or_corrupt_entry_is_regenerated(tmp_path):
    store = EpisodeStore(tmp_path, gen_cfg(), generator=fake_generator)
    store.ensure([0, 1])
    p = store.path(0)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(StoreError, match="missing or incomplete"):
        store.load(0)
    flipped = bytearray(store.path(1).read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF  # same size, wrong content: only the sha1 catches it
    store.path(1).write_bytes(bytes(flipped))
    CALLS.clear()
    assert store.ensure([0, 1]) == [0, 1] and CALLS == [0, 1]
    assert store.path(0).read_bytes() == data
    store.load(1)
    store.path(0).with_name(store.path(0).name + ".json").unlink()  # npz without sidecar = partial
    assert store.ensure([0, 1]) == [0]


def test_config_key(tmp_path):
    a = gen_cfg()
    assert config_key(a) == config_key(dict(reversed(list(a.items()))))  # order-free
    assert config_key(a) != config_key(gen_cfg(image_size=[16, 48]))
    assert config_key(a) != config_key(gen_cfg(grid={**GRID, "res": 1.0}))
    s1, s2 = (
        EpisodeStore(tmp_path, a, fake_generator),
        EpisodeStore(tmp_path, gen_cfg(image_size=[16, 48]), fake_generator),
    )
    assert s1.dir != s2.dir
    s1.ensure([0])
    assert s2.missing([0]) == [0]


def test_parallel_generation_spawn(tmp_path):
    store = EpisodeStore(tmp_path, gen_cfg(), generator=fake_generator)
    CALLS.clear()
    assert store.ensure([0, 1], workers=2) == [0, 1]
    assert CALLS == [] and store.missing([0, 1]) == []  # ran in the worker processes
    np.testing.assert_array_equal(store.load(1).frames(3), fake_generator(gen_cfg(), 1).frames(3))


def test_jpeg_codec_is_close():
    png, jpg = (
        fake_generator(gen_cfg(), 0),
        fake_generator(gen_cfg(codec="jpg", jpeg_quality=95), 0),
    )
    assert jpg.jpeg[:2].tolist() == [0xFF, 0xD8] and png.jpeg[:4].tolist() == [
        0x89,
        0x50,
        0x4E,
        0x47,
    ]
    smooth = np.abs(jpg.frames(2).astype(float) - png.frames(2)).mean()
    assert 0 < smooth < 25  # lossy on a worst-case random texture, but the same image


# -- windows ----------------------------------------------------------------------------------
def test_window_frames():
    cfg = WindowConfig()
    fs = np.arange(0, STEPS, 5)
    assert window_t0_frames(fs, STEPS, 0.1, cfg) == list(range(4, 13))
    assert window_t0_frames(fs, STEPS, 0.1, WindowConfig(stride=3)) == [4, 7, 10]
    assert window_t0_frames(fs[:8], 36, 0.1, cfg) == []  # too short for a 4 s future


def test_window_geometry_values():
    ep = fake_generator(gen_cfg(), 0).episode
    cfg = WindowConfig(max_agents=6, route_points=10, route_spacing=2.0)
    d = window_geometry(ep, 40, cfg, BevGrid(**GRID))  # t0 = 4 s
    np.testing.assert_allclose(d["ego_past_poses"][-1], np.eye(4))
    np.testing.assert_array_equal(d["ego_past"][-1], 0.0)
    # past ego frames lie behind along x: t0 - 2 s is 20 m back
    np.testing.assert_allclose(d["ego_past_poses"][0][:3, 3], [-20.0, 0, 0], atol=1e-4)
    np.testing.assert_allclose(d["ego_past"][:, 0], [-20, -15, -10, -5, 0], atol=1e-4)
    np.testing.assert_allclose(d["ego_future"][:, 0], 5.0 * np.arange(1, 9), atol=1e-4)
    np.testing.assert_allclose(d["ego_future"][:, 1:], 0.0, atol=1e-4)
    assert d["ego_speed"] == pytest.approx(SPEED) and tuple(d["ego_size"]) == pytest.approx(
        (1.9, 4.5)
    )
    # agents nearest first: left-lane car (8.7 m), pedestrian (11.7 m), car ahead (15 m); far car
    # dropped
    assert d["agent_valid"].tolist() == [True, True, True, False, False, False]
    assert d["agent_cls"].tolist() == [inmp.VEHICLE, inmp.PEDESTRIAN, inmp.VEHICLE, 0, 0, 0]
    left, ped, ahead = d["agent_boxes"][:3]
    np.testing.assert_allclose(ahead, [15, 0, 1.9, 4.5, 0, SPEED, 0], atol=1e-4)  # x > 0, |y| small
    np.testing.assert_allclose(ped[:2], [30 - 40, 6], atol=1e-4)
    assert ped[4] == pytest.approx(np.pi / 2) and ped[5:].tolist() == [0, 0]
    np.testing.assert_allclose(left[:2], [-8, 3.5], atol=1e-4)
    assert d["agent_past_valid"][0].tolist() == [False, False, True, True, True]  # alive from 3 s
    np.testing.assert_array_equal(d["agent_past"][0, :2], 0.0)  # invalid rows zeroed
    np.testing.assert_allclose(d["agent_past"][1, :, :2], np.tile([-10, 6], (5, 1)), atol=1e-4)
    np.testing.assert_allclose(d["agent_future"][2, :, 0], 15 + 5.0 * np.arange(1, 9), atol=1e-4)
    assert d["agent_future_valid"][:3].all() and not d["agent_future_valid"][3:].any()
    assert d["route"].shape == (3, 10, 2)  # one lane, repeated to route_branches
    np.testing.assert_allclose(d["route"][..., 0], np.tile(2.0 * np.arange(10), (3, 1)), atol=1e-4)
    np.testing.assert_allclose(d["route"][..., 1], 0.0, atol=1e-4)


def test_resample_route_clamps_and_projects():
    r = resample_route(np.array([[-5.0, 1.0], [5.0, 1.0], [5.0, 11.0]]), 6, 4.0)
    np.testing.assert_allclose(r, [[0, 1], [4, 1], [5, 4], [5, 8], [5, 11], [5, 11]])


# -- dataset / datamodule ---------------------------------------------------------------------
def test_datamodule_batches_match_contract(tmp_path):
    dm = make_dm(tmp_path)
    dm.prepare_data()
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 18 and len(dm.datasets["val"]) == 9
    b = next(iter(dm.train_dataloader()))
    assert isinstance(b, Batch)
    b.validate()
    assert b.images.shape == (4, 5, 6, 3, 16, 40) and b.images.dtype == torch.uint8
    assert b.hd_map.shape == (4, 4, 32, 32) and b.hd_map.dtype == torch.float32
    assert b.agent_boxes.shape == (4, 6, 7) and b.agent_future.shape == (4, 6, 8, 3)
    assert b.route.shape == (4, 3, 10, 2) and b.ego_past_poses.shape == (4, 5, 4, 4)
    assert b.flow is None
    torch.testing.assert_close(b.ego_past_poses[:, -1], torch.eye(4).expand(4, 4, 4))
    assert (b.ego_past[:, -1] == 0).all()
    # the GT car ahead in the ego lane: the one valid vehicle with |y| < 1, 15 m ahead everywhere
    lane = b.agent_valid & (b.agent_cls == inmp.VEHICLE) & (b.agent_boxes[..., 1].abs() < 1)
    assert lane.sum(1).tolist() == [1] * 4
    torch.testing.assert_close(b.agent_boxes[lane][:, 0], torch.full((4,), 15.0))
    assert b.meta[0]["source"] == "synthetic"
    # images are the stored frames: the newest past frame of the window
    s = dm.datasets["train"][0]
    ep = dm.episode_store().load(s.meta["episode"])
    k = s.meta["t0"] // 5
    np.testing.assert_array_equal(s.images[-1].numpy(), ep.frames(k).transpose(0, 3, 1, 2))


def test_blank_cameras_change_nothing_else(tmp_path):
    full, blank = make_dm(tmp_path), make_dm(tmp_path, images=False)
    full.prepare_data()
    x, y = next(iter(full.train_dataloader())), next(iter(blank.train_dataloader()))
    assert x.images.any() and y.images.shape == x.images.shape and not y.images.any()
    for name in ("ego_past", "ego_future", "route", "agent_boxes", "hd_map", "intrinsics"):
        assert torch.equal(getattr(x, name), getattr(y, name)), name


def _order(dm) -> list:
    return [(m["episode"], m["t0"]) for b in dm.train_dataloader() for m in b.meta]


def test_shuffle_is_seeded(tmp_path):
    a, b, c = (make_dm(tmp_path, batch_size=3, seed=sd) for sd in (0, 0, 1))  # 18 windows: no drop
    a.prepare_data()
    first = _order(a)
    assert first == _order(b)
    assert first != _order(c) and sorted(first) == sorted(_order(c))
    x, y = next(iter(a.train_dataloader())), next(iter(b.train_dataloader()))
    assert torch.equal(x.images, y.images) and torch.equal(x.agent_boxes, y.agent_boxes)
    workers = make_dm(tmp_path, batch_size=3, num_workers=2)  # per-worker caches, same data
    z = next(iter(workers.train_dataloader()))
    assert (
        _order(workers) == first
        and torch.equal(z.images, x.images)
        and torch.equal(z.route, x.route)
    )


def test_ddp_batch_size_and_sampler(tmp_path):
    dm = make_dm(tmp_path, batch_size=6)
    dm.prepare_data()
    dm.trainer = SimpleNamespace(world_size=4, global_rank=0)
    with pytest.raises(ValueError, match=r"data.batch_size=6 .* world size 4"):
        dm.setup("fit")
    dm.trainer = SimpleNamespace(world_size=2, global_rank=1)
    dm.setup("fit")
    dl = dm.train_dataloader()
    assert dl.batch_size == 3 and dl.sampler.seed == 0 and dl.sampler.rank == 1
    dl.sampler.set_epoch(0)
    e0 = list(dl.sampler)
    dl.sampler.set_epoch(1)
    assert len(e0) == 9 and e0 != list(dl.sampler)


def test_flow_present_iff_configured(tmp_path):
    dm = make_dm(tmp_path, flow=True)
    dm.prepare_data()
    flow_dirs = list(Path(dm.episode_store().dir).glob("flow_*"))
    assert len(flow_dirs) == 1
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    b.validate()
    assert b.flow.shape == (4, 5, 6, 2, 16, 40) and b.flow.dtype == torch.float32
    # fake frames roll +2 px along u per frame: I_t(u) = I_{t-1}(u - 2), so O_t = -2 (eq. 2)
    centre = b.flow[:, 1:, :, 0, 4:-4, 8:-8]
    assert centre.median().item() == pytest.approx(-2.0, abs=0.5)
    assert b.flow[:, :, :, 1, 4:-4, 8:-8].abs().median().item() < 0.5
    student = make_dm(tmp_path)
    student.setup("fit")
    assert next(iter(student.train_dataloader())).flow is None


def test_flow_frame_zero_and_previous_frame(tmp_path):
    store = EpisodeStore(tmp_path, gen_cfg(), generator=fake_generator)
    store.ensure([0])
    fs = FlowStore(store, "ultrafast")
    fs.ensure([0])
    f = fs.load(0, [0, 1])
    assert (f[0] == 0).all() and np.median(f[1, :, 0]) == pytest.approx(-2.0, abs=0.5)
    ds = SyntheticDataset(store, [0], {"max_agents": 6}, flow=True)
    # the window's first past frame (k=0 only at the first window) uses frame k-1 when it exists
    assert (ds[0].flow[0] == 0).all() and np.median(ds[1].flow[0, :, 0].numpy()) == pytest.approx(
        -2.0, abs=0.5
    )
    p = fs.path(0)
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(StoreError, match="flow for episode 0 is missing"):
        fs.load(0, [1])
    assert fs.ensure([0]) == [0]


def test_bad_config_errors(tmp_path):
    with pytest.raises(ValueError, match="data.source"):
        make_dm(tmp_path, source="carla")
    with pytest.raises(ValueError, match="data.window.max_agents"):
        WindowConfig(max_agents=0)
    with pytest.raises(ValueError, match="data.flow_preset"):
        FlowStore(EpisodeStore(tmp_path, gen_cfg(), fake_generator), "slow")


# -- the real embedded world ------------------------------------------------------------------
def test_real_world_tiny_config(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(str(conf), version_base=None):
        cfg = compose(
            None,
            overrides=[
                "+data=synthetic_tiny",
                "+model=tiny",
                f"+paths.cache_dir={tmp_path}",
                "data.synthetic.splits={train:[0,1],val:[10000,1],test:[20000,1]}",
            ],
        )
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    b.validate()
    h, w = cfg.data.image_size
    assert b.images.shape[-2:] == (h, w) and b.hd_map.shape[-2:] == BevGrid(**cfg.data.grid).shape
    assert b.images.float().std() > 5  # rendered, not blank
    assert (b.hd_map[:, 0].flatten(1).mean(1) > 0.05).all()  # the ego stands on drivable road
    info = dm.episode_store().info(0)
    assert info["num_frames"] == len(info["frame_steps"]) >= 13 and info["frame_steps"][1] == 5
    assert info["weather"] in cfg.data.synthetic.weathers
