"""What a learned planner sees of a live World: Samples built exactly as the dataset builds them.

``LiveObserver`` records every agent at the simulation rate (10 Hz, ``World.agents()``, as
``run_episode`` does) and, for a planning step at the current time t0, assembles the window
that ``SyntheticDataset`` would have cut from a stored episode:

- geometry from ``inmp.data.windows.window_geometry`` on the recorded history turned into an
  ``Episode`` (``inmp.world.rollout.to_episode``): past ego poses, ego past / speed / size, route,
  command, all in the t0 ego frame of the same ``data.window`` config;
- cameras rendered with ``render_cameras`` at the past frames t0 - (T-1) * 0.5 s .. t0 with the
  checkpoint's image size, the nuScenes-like rig and the episode's weather, passed through the
  dataset's image codec (JPEG q90 by default) so the pixels are distributed as in training;
- the HD map raster ``render_hdmap`` at t0 on the data config's BEV grid;
- the teacher's backward flow (``inmp.data.flow``: the dataset's DIS preset, call order and
  quantisation) between each past frame and the frame 0.5 s before it.

Differences from a training window, on purpose: the future is unknown (agent_future zero and
invalid, ego_future zero), and with ``perception="learned"`` (the benchmark) the agents' ground
truth (boxes, classes, past tracks) is blanked too, so a planner can only act on what it
perceives. ``perception="gt"`` keeps the agents' present-time ground truth (agent_boxes,
agent_cls, agent_valid, agent_past, agent_past_valid: exactly the dataset's), for planning
against perfect perception (``InmpModule.plan(batch, perception="gt")``); the future stays
blanked either way, so no planner ever sees where anyone will be. At the episode start fewer
than T past frames exist: the window is padded by repeating the first frame (cameras, poses and
agents alike), i.e. the scene is treated as static before t = 0; its flow is then zero, as the
dataset's first frame.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from inmp.closed_loop.modes import check_perception
from inmp.core.grid import BevGrid
from inmp.core.rig import CameraRig
from inmp.core.sample import Sample
from inmp.data.flow import frame_flow, make_dis
from inmp.data.store import encode_frames
from inmp.data.synthetic import assemble_sample
from inmp.data.windows import WindowConfig, step_ratio, window_geometry
from inmp.world.hdmap import render_hdmap
from inmp.world.render import render_cameras
from inmp.world.rollout import to_episode
from inmp.world.sim import World

# Never observable: the future. Observable only with perception="gt": the agents' present GT.
_FUTURE = ("agent_future", "agent_future_valid", "ego_future")
_PRESENT_GT = ("agent_boxes", "agent_cls", "agent_valid", "agent_past", "agent_past_valid")


class LiveObserver:
    """Rolling history of one episode -> contract Samples at the current time.

    data_cfg: the checkpoint's ``data`` config (image_size, grid, window, flow_preset,
    synthetic.codec / jpeg_quality). perception: ``learned`` blanks the agents' ground truth,
    ``gt`` keeps their present state (see the module docstring). Call ``record(world)`` once
    per sim step (before acting), then ``sample(world, flow)`` at planning steps. ``timings``
    of the last sample: render (the simulated sensors, not inference), flow, assemble
    (geometry + map + tensors).
    """

    def __init__(self, data_cfg: dict, weather: str = "clear_day", perception: str = "learned"):
        self.perception = check_perception(perception)
        self._blanked = _FUTURE + (_PRESENT_GT if self.perception != "gt" else ())
        self.window = WindowConfig(**(data_cfg.get("window") or {}))
        self.grid = BevGrid(**data_cfg["grid"])
        h, w = (int(s) for s in data_cfg["image_size"])
        self.rig = CameraRig.nuscenes_like(h, w)
        syn = data_cfg.get("synthetic") or {}
        self.codec, self.quality = syn.get("codec", "jpg"), int(syn.get("jpeg_quality", 90))
        # One DIS object per episode, fed frame after frame as ``episode_flow`` feeds it: DIS
        # keeps state between calls (a fresh one differs by ~0.1 px on average).
        self._flow_preset = data_cfg.get("flow_preset", "ultrafast")
        make_dis(self._flow_preset)  # fail early on a bad preset name
        self.weather = weather
        self.frames: list[dict] = []
        self.commands: list[int] = []
        self._images: dict[int, np.ndarray] = {}
        self._flow: dict[int, np.ndarray] = {}
        self.timings: dict[str, float] = {}

    def record(self, world: World) -> None:
        """Append the world's current state (call once per step, at step index len(frames))."""
        self._road = world.road
        self.frames.append(world.agents())
        self.commands.append(world.command())

    @property
    def step(self) -> int:
        return len(self.frames) - 1

    def camera_images(self, step: int, seed: int, r: int) -> np.ndarray:
        """[C, H, W, 3] uint8 of recorded step ``step`` after the dataset's codec (cached).

        A step on the 2 Hz grid (every r-th) gets the sensor noise of the stored frame
        ``step // r`` (``generate_episode``'s seeding), any other step its own stream."""
        if step not in self._images:
            f = self.frames[step]
            key = [int(seed), step // r, 7] if step % r == 0 else [int(seed), int(step), 8]
            rng = np.random.default_rng(key)
            cams = render_cameras(self._road, f, f["states"][0], self.rig, self.weather, rng)
            buf, off = encode_frames([cams], self.codec, self.quality)
            self._images[step] = np.stack(
                [
                    cv2.cvtColor(
                        cv2.imdecode(buf[off[0, c] : off[0, c + 1]], cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB,
                    )
                    for c in range(len(cams))
                ]
            )
        return self._images[step]

    def _flow_at(self, step: int, r: int, seed: int) -> np.ndarray:
        """[C, 2, H, W] float32 backward flow of ``step`` against ``step - r`` (0 at the start)."""
        if step not in self._flow:
            if step - r < 0:
                c, (h, w) = self.rig.num_cameras, (self.rig.height, self.rig.width)
                self._flow[step] = np.zeros((c, 2, h, w), np.float32)
            else:
                prev, curr = (
                    self.camera_images(step - r, seed, r),
                    self.camera_images(step, seed, r),
                )
                self._flow[step] = frame_flow(curr, prev, self._flow_preset).astype(np.float32)
        return self._flow[step]

    def sample(self, world: World, flow: bool = False) -> Sample:
        """The Sample with t0 = the last recorded step (see the module docstring)."""
        if not self.frames:
            raise RuntimeError("LiveObserver.sample before any record(world)")
        cfg, t0 = self.window, self.step
        r = step_ratio(world.dt, cfg.frame_dt)
        span = (cfg.past - 1) * r
        steps = [max(0, t0 - span + i) for i in range(span + 1)]
        past = [steps[j * r] for j in range(cfg.past)]

        t = time.perf_counter()
        images = np.stack([self.camera_images(s, world.seed, r) for s in past])
        self.timings["render"] = time.perf_counter() - t

        t = time.perf_counter()
        flows = np.stack([self._flow_at(s, r, world.seed) for s in past]) if flow else None
        self.timings["flow"] = time.perf_counter() - t

        t = time.perf_counter()
        # The future is unknown: window_geometry needs one, so the present is held for F steps
        # and every future field is blanked below (the agents' GT too, unless perception=gt).
        held = [self.frames[s] for s in steps] + [self.frames[t0]] * (cfg.future * r)
        cmds = [self.commands[s] for s in steps] + [self.commands[t0]] * (cfg.future * r)
        geom = window_geometry(to_episode(world, held, cmds), span, cfg, self.grid)
        for name in self._blanked:
            geom[name] = np.zeros_like(geom[name])
        hd_map = render_hdmap(world.road, self.frames[t0]["states"][0], self.grid)
        # frame_steps: each past frame's identity (its simulation step; the padded start
        # repeats step 0), the key under which inmp.model.streaming caches its lifted map.
        meta = {
            "source": "closed_loop",
            "episode": world.seed,
            "t0": t0,
            "weather": self.weather,
            "scenario": world.cfg.scenario,
            "frame_steps": list(past),
        }
        s = assemble_sample(
            geom, images, hd_map, self.rig.intrinsics, self.rig.cam_to_ego, flows, meta
        )
        self.timings["assemble"] = time.perf_counter() - t
        self._forget(t0 - span - r)
        return s

    def _forget(self, before: int) -> None:
        """Drop cached sensor frames no future window can use (keeps memory flat)."""
        for cache in (self._images, self._flow):
            for k in [k for k in cache if k < before]:
                del cache[k]
