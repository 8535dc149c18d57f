"""The embedded world as a dataset: episode generation (the store's default generator) and
``SyntheticDataset``, windows over stored episodes -> ``inmp.core.sample.Sample``.

Generation config (plain dict, hashed into the store key):
    worlds: list of ``inmp.world.sim.WorldConfig`` kwargs (e.g. one merge, one highway);
    world_weights: optional list, probability of each world per episode (default uniform);
    weathers: list of weather names for ``render_cameras``;
    image_size: [H, W]; grid: ``inmp.core.grid.BevGrid`` kwargs; codec: "jpg" | "png"; jpeg_quality;
    driver: the SDV's driver, a key of ``inmp.world.expert.DRIVERS`` (absent: the expert).
World and weather of an episode are drawn from its seed, so an episode is a function of
(config, seed) alone.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

from inmp.core.grid import BevGrid
from inmp.core.sample import Sample, numpy_to_sample
from inmp.data.flow import FlowStore
from inmp.data.store import FRAME_HZ, EpisodeStore, StoredEpisode, encode_frames, pack_maps
from inmp.data.windows import WindowConfig, step_ratio, window_geometry, window_t0_frames
from inmp.world.types import Episode


def draw_world(gen_cfg: dict, seed: int) -> tuple[dict, str]:
    """(WorldConfig kwargs, weather) of episode ``seed``: a seeded draw, separate from the sim's."""
    worlds, weathers = gen_cfg["worlds"], gen_cfg["weathers"]
    if not worlds or not weathers:
        raise ValueError(
            "data.synthetic.worlds and data.synthetic.weathers must be non-empty lists"
        )
    rng = np.random.default_rng([int(seed), 2021])
    p = gen_cfg.get("world_weights")
    if p is not None:
        if len(p) != len(worlds):
            raise ValueError(
                f"data.synthetic.world_weights has {len(p)} entries for {len(worlds)} worlds"
            )
        p = np.asarray(p, float) / np.sum(p)
    world = dict(worlds[int(rng.choice(len(worlds), p=p))])
    weather = str(weathers[int(rng.integers(len(weathers)))])
    return world, weather


def agents_at(ep: Episode, step: int) -> dict[str, np.ndarray]:
    """Every agent of the episode at ``step`` in ``World.agents()`` form plus a "valid" mask
    (index 0, the ego, is first as the renderer expects)."""
    return {
        "ids": np.arange(ep.num_agents, dtype=np.int64),
        "cls": ep.cls,
        "states": ep.states[step].astype(np.float64),
        "size": ep.size,
        "color": ep.color,
        "valid": ep.valid[step],
    }


def driver_class(name: str) -> type:
    """The driver class ``name`` of ``inmp.world.expert.DRIVERS``; a ValueError naming the
    config field otherwise."""
    from inmp.world.expert import DRIVERS

    if name not in DRIVERS:
        raise ValueError(f"data.synthetic.extra_train.driver={name!r}: one of {sorted(DRIVERS)}")
    return DRIVERS[name]


def generate_episode(gen_cfg: dict, seed: int) -> StoredEpisode:
    """Simulate episode ``seed`` with the config's driver (the expert unless ``driver`` says
    otherwise) and render its 2 Hz cameras and HD maps."""
    from inmp.core.rig import CameraRig
    from inmp.world.hdmap import render_hdmap
    from inmp.world.render import render_cameras
    from inmp.world.rollout import run_episode
    from inmp.world.sim import WorldConfig

    driver = gen_cfg.get("driver", "expert")
    policy = driver_class(driver)
    world, weather = draw_world(gen_cfg, seed)
    world = {k: tuple(v) if isinstance(v, list) else v for k, v in world.items()}
    ep = run_episode(WorldConfig(**world), seed, policy)
    ep.info = {
        **ep.info,
        "scenario": world.get("scenario", "merge"),
        "weather": weather,
        "driver": driver,
    }
    h, w = gen_cfg["image_size"]
    rig = CameraRig.nuscenes_like(int(h), int(w))
    grid = BevGrid(**gen_cfg["grid"])
    steps = np.arange(0, ep.num_steps, step_ratio(ep.dt, 1.0 / FRAME_HZ))

    def cams():
        for k, s in enumerate(steps):
            rng = np.random.default_rng([int(seed), int(k), 7])
            yield render_cameras(
                ep.road, agents_at(ep, s), ep.states[s, 0].astype(np.float64), rig, weather, rng
            )

    jpeg, offsets = encode_frames(
        cams(), gen_cfg.get("codec", "jpg"), gen_cfg.get("jpeg_quality", 90)
    )
    bits, shape = pack_maps(
        render_hdmap(ep.road, ep.states[s, 0].astype(np.float64), grid) for s in steps
    )
    return StoredEpisode(
        ep,
        steps.astype(np.int64),
        jpeg,
        offsets,
        bits,
        shape,
        rig.intrinsics,
        rig.cam_to_ego,
        weather,
        int(seed),
    )


class SyntheticDataset(torch.utils.data.Dataset):
    """Windows over the stored episodes ``seeds`` of ``store``, as contract Samples.

    Episodes are loaded lazily and kept in a small LRU cache owned by each DataLoader worker
    (the cache is dropped when the dataset is pickled into a worker). ``flow`` adds the
    teacher's backward flow from the FlowStore of ``flow_preset`` (which must be ensured).
    ``ego_label``: whether the SDV's recorded future is an expert's, i.e. an L_P target
    (``Sample.ego_future_valid``); False for the episodes of a data driver. ``images=False``
    serves blank (zero) cameras without decoding them: for planners that read none
    (``experiment=ego_mlp``), whose large batches are otherwise bound by JPEG decoding.
    """

    def __init__(
        self,
        store: EpisodeStore,
        seeds: list[int],
        window: WindowConfig | dict | None = None,
        flow: bool = False,
        flow_preset: str = "ultrafast",
        cache_size: int = 8,
        ego_label: bool = True,
        images: bool = True,
    ):
        self.store = store
        self.images = bool(images)
        self.ego_label = bool(ego_label)
        self.cfg = window if isinstance(window, WindowConfig) else WindowConfig(**(window or {}))
        self.grid = BevGrid(**store.gen_cfg["grid"])
        self.flow = FlowStore(store, flow_preset) if flow else None
        self.cache_size = cache_size
        self._cache: OrderedDict[int, StoredEpisode] = OrderedDict()
        self.index: list[tuple[int, int, int]] = []  # (seed, t0 frame k, t0 step)
        for seed in seeds:
            info = store.info(seed)
            fs = np.asarray(info["frame_steps"])
            for k in window_t0_frames(fs, info["num_steps"], info["dt"], self.cfg):
                self.index.append((int(seed), k, int(fs[k])))

    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_cache": OrderedDict()}

    def episode(self, seed: int) -> StoredEpisode:
        if seed in self._cache:
            self._cache.move_to_end(seed)
            return self._cache[seed]
        se = self.store.load(seed)
        self._cache[seed] = se
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return se

    def __getitem__(self, i: int) -> Sample:
        seed, k, step = self.index[i]
        se = self.episode(seed)
        ks = list(range(k - self.cfg.past + 1, k + 1))
        d = window_geometry(se.episode, step, self.cfg, self.grid)
        h, w = self.store.gen_cfg["image_size"]
        alloc = np.empty if self.images else np.zeros  # decoded frames fill every pixel
        imgs = alloc((len(ks), len(se.intrinsics), h, w, 3), np.uint8)
        for t, j in enumerate(ks if self.images else ()):
            se.frames(j, out=imgs[t])
        flow = self.flow.load(seed, ks) if self.flow is not None else None
        meta = {
            "source": "synthetic",
            "episode": seed,
            "t0": step,
            "weather": se.weather,
            "scenario": se.episode.info.get("scenario", ""),
            "driver": se.episode.info.get("driver", "expert"),
        }
        d["ego_future_valid"] = np.array(self.ego_label)
        return assemble_sample(d, imgs, se.hd_map(k), se.intrinsics, se.cam_to_ego, flow, meta)


def assemble_sample(
    geometry: dict[str, np.ndarray],
    images: np.ndarray,
    hd_map: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_ego: np.ndarray,
    flow: np.ndarray | None,
    meta: dict,
) -> Sample:
    """A validated Sample from ``window_geometry``'s fields plus the sensors of the window.

    images: [T, C, H, W, 3] uint8 RGB; hd_map: [M, X, Y]; intrinsics [C, 3, 3]; cam_to_ego
    [C, 4, 4]; flow: [T, C, 2, H, W] or None. Shared with the closed-loop observer, which builds
    Samples from a live world exactly as this dataset does.
    """
    d = dict(geometry)
    d["images"] = images.transpose(0, 1, 4, 2, 3)
    d["hd_map"] = hd_map
    d["intrinsics"] = intrinsics
    d["cam_to_ego"] = cam_to_ego
    if flow is not None:
        d["flow"] = flow
    return numpy_to_sample(d, meta).validate(num_cameras=len(intrinsics))
