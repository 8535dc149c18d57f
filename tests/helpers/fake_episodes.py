"""A fake episode generator (analytic trajectories, textured frames) to inject into the episode
store, so every expected value of the data tests is known in closed form; and a datamodule on it.
Spawn workers of the data tests import this module: keep it light (inmp.data lazily)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import inmp
from inmp.core.grid import BevGrid
from inmp.data.store import StoredEpisode, encode_frames, pack_maps
from inmp.world.types import Episode, Lane, RoadGeometry

ROAD_YAW = 0.3  # the road (and the ego) heads 0.3 rad from world +x: frames must rotate
SPEED = 10.0
STEPS = 101  # 10 s at 10 Hz -> 21 frames at 2 Hz -> t0 frames 4..12 (9 windows)
GRID = {"x_min": -24.0, "x_max": 24.0, "y_min": -24.0, "y_max": 24.0, "res": 1.5}
CALLS: list[int] = []  # seeds the fake generator ran for (in-process generation only)


def _along(s: np.ndarray, lateral: float = 0.0) -> np.ndarray:
    """World xy of arc length s (and lateral offset, + left) along the straight road."""
    d = np.array([np.cos(ROAD_YAW), np.sin(ROAD_YAW)])
    n = np.array([-d[1], d[0]])
    return np.asarray(s, float)[..., None] * d + lateral * n


def fake_generator(gen_cfg: dict, seed: int) -> StoredEpisode:
    """An analytic episode: ego at SPEED along the road; agent 1 15 m ahead in the ego lane at the
    same speed; 2 a pedestrian standing 6 m left at s=30; 3 a car 500 m ahead (outside the grid);
    4 a car in the left lane 8 m behind, alive from step 30. Frames: texture rolled by 2 px per
    frame along u (so the backward flow is -2 px)."""
    CALLS.append(seed)
    t = np.arange(STEPS) * 0.1
    a = 5
    states = np.zeros((STEPS, a, 5), np.float32)
    s_ego = SPEED * t + seed  # the seed shifts the start, so episodes differ
    for i, (s, lat, v) in enumerate(
        [
            (s_ego, 0.0, SPEED),
            (s_ego + 15, 0.0, SPEED),
            (np.full(STEPS, 30.0), 6.0, 0.0),
            (s_ego + 500, 0.0, SPEED),
            (s_ego - 8, 3.5, SPEED),
        ]
    ):
        states[:, i, :2] = _along(s, lat)
        states[:, i, 2] = ROAD_YAW if v else ROAD_YAW + np.pi / 2
        states[:, i, 3:5] = v * np.array([np.cos(ROAD_YAW), np.sin(ROAD_YAW)])
    valid = np.ones((STEPS, a), bool)
    valid[:30, 4] = False
    cls = np.array([inmp.VEHICLE, inmp.VEHICLE, inmp.PEDESTRIAN, inmp.VEHICLE, inmp.VEHICLE])
    size = np.tile(np.array([4.5, 1.9, 1.5], np.float32), (a, 1))
    size[2] = (0.6, 0.6, 1.8)
    lane = Lane(_along(np.arange(-20.0, 400.0, 10.0)), 3.5, 1, 2, "main", "main/0")
    road = RoadGeometry(
        [lane], [], [np.stack([_along(0, 5), _along(300, 5), _along(300, 7), _along(0, 7)])]
    )
    ep = Episode(
        0.1,
        states,
        valid,
        cls,
        size,
        np.full((a, 3), 128, np.uint8),
        lane.centreline.astype(np.float32),
        np.zeros(STEPS, np.int64),
        road,
        {"scenario": "fake", "seed": seed},
    )
    h, w = gen_cfg["image_size"]
    tex = np.random.default_rng(seed).integers(0, 255, (6, h, w + 64, 3), dtype=np.uint8)
    tex = np.stack(
        [np.repeat(np.repeat(c[::4, ::4], 4, 0), 4, 1)[:h, : w + 64] for c in tex]
    )  # blocky = trackable
    steps = np.arange(0, STEPS, 5)
    frames = [
        np.ascontiguousarray(np.roll(tex, 2 * k, axis=2)[:, :, 32 : 32 + w])
        for k in range(len(steps))
    ]
    grid = BevGrid(**gen_cfg["grid"])
    maps = [np.indices((4,) + grid.shape).sum(0) % (k + 2) == 0 for k in range(len(steps))]
    jpeg, off = encode_frames(
        frames, gen_cfg.get("codec") or "png", gen_cfg.get("jpeg_quality") or 90
    )
    bits, shape = pack_maps(maps)
    rig_k = np.tile(np.array([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1.0]]), (6, 1, 1))
    return StoredEpisode(
        ep, steps, jpeg, off, bits, shape, rig_k, np.tile(np.eye(4), (6, 1, 1)), "clear_day", seed
    )


def gen_cfg(**over) -> dict:
    return {"image_size": [16, 40], "grid": GRID, "codec": "png", **over}


def make_dm(tmp_path: Path, **over):
    from inmp.data import InmpDataModule  # lazily: spawn workers import this module, keep it light

    kw = dict(
        cache_dir=str(tmp_path),
        image_size=[16, 40],
        grid=GRID,
        batch_size=4,
        seed=0,
        window={"max_agents": 6, "route_points": 10, "route_spacing": 2.0},
        synthetic={
            "worlds": [{"scenario": "fake"}],
            "weathers": ["clear_day"],
            "codec": "png",
            "splits": {"train": [0, 2], "val": [10_000, 1], "test": [20_000, 1]},
        },
        episode_generator=fake_generator,
    )
    kw.update(over)
    return InmpDataModule(**kw)
