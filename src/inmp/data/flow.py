"""Backward optical flow O_t^k for the teacher (paper §3.1, eq. 2), cached beside the episodes.

Eq. 2:  I_t(u, v) = I_{t-1}(u + O_t(u, v, 1), v + O_t(u, v, 2)),
so O_t points from a pixel of frame t to where it was in frame t-1. The paper uses PWC-Net; no
weights can be downloaded here, so OpenCV's DIS flow stands in. ``cv2.DISOpticalFlow.calc(a, b)``
returns f with a(x) ~ b(x + f), hence O_t = calc(I_t, I_{t-1}). Channel 0 is u (column, x right),
channel 1 is v (row, y down). Frames are the stored 2 Hz frames; frame 0 of an episode has no
predecessor and gets zeros, every other frame (including a window's first) uses the frame before.

Flow is computed only when the data config asks for it (``data.flow=true``), per episode, into
``<episode dir>/flow_<key>/episode_<seed>.npz`` (float16, one member per frame).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from inmp.data.store import (
    EpisodeStore,
    StoreError,
    read_sidecar,
    run_parallel,
    warn_regenerating,
    write_entry,
)

FLOW_VERSION = 1
# Stored flow is rounded to 1/16 px (error <= 1/32 px, far below DIS's accuracy): the float16
# files then compress ~4x better (measured 3.2 MB -> 0.84 MB for 8 frames at 128x352).
FLOW_QUANTUM = 1.0 / 16.0
PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def make_dis(preset: str = "ultrafast") -> cv2.DISOpticalFlow:
    """OpenCV's DIS optical flow at one of ``PRESETS`` (``data.flow_preset``)."""
    if preset not in PRESETS:
        raise ValueError(f"data.flow_preset must be one of {sorted(PRESETS)}, got {preset!r}")
    return cv2.DISOpticalFlow_create(PRESETS[preset])


def backward_flow(curr: np.ndarray, prev: np.ndarray, preset: str = "ultrafast") -> np.ndarray:
    """O_t of eq. 2 from RGB frames I_t = curr, I_{t-1} = prev ([H, W, 3] uint8) -> [2, H, W]
    float32.

    A fresh DIS object per pair (~10 us): a reused one carries state between calls, which made
    the flow of a frame depend on what was computed before it (~0.1 px)."""
    g1 = cv2.cvtColor(curr, cv2.COLOR_RGB2GRAY)
    g0 = cv2.cvtColor(prev, cv2.COLOR_RGB2GRAY)
    return make_dis(preset).calc(g1, g0, None).transpose(2, 0, 1)


def frame_flow(curr: np.ndarray, prev: np.ndarray, preset: str = "ultrafast") -> np.ndarray:
    """Backward flow of every camera, rounded to FLOW_QUANTUM (what the caches store).

    curr, prev: [C, H, W, 3] uint8 -> [C, 2, H, W] float16."""
    o = np.stack(
        [
            backward_flow(np.ascontiguousarray(c), np.ascontiguousarray(p), preset)
            for c, p in zip(curr, prev)
        ]
    )
    return (np.round(o / FLOW_QUANTUM) * FLOW_QUANTUM).astype(np.float16)


def episode_flow(frames: list[np.ndarray], preset: str = "ultrafast") -> np.ndarray:
    """Flow of every 2 Hz frame of an episode (frame 0 is zero).

    frames: K x [C, H, W, 3] uint8 -> [K, C, 2, H, W] float16."""
    make_dis(preset)  # validates the preset name up front
    c, h, w, _ = frames[0].shape
    out = np.zeros((len(frames), c, 2, h, w), np.float16)
    for k in range(1, len(frames)):
        out[k] = frame_flow(frames[k], frames[k - 1], preset)
    return out


def _write_flow(path: Path, store: EpisodeStore, seed: int, preset: str) -> None:
    """Pool job: compute and write one episode's flow."""
    cv2.setNumThreads(1)
    se = store.load(seed)
    flow = episode_flow([se.frames(k) for k in range(se.num_frames)], preset)
    write_entry(
        path,
        {f"k{k}": f for k, f in enumerate(flow)},
        {"seed": seed, "num_frames": len(flow)},
        level=6,
    )


class FlowStore:
    """Cached backward flow for the episodes of one EpisodeStore and one DIS preset."""

    def __init__(self, store: EpisodeStore, preset: str = "ultrafast"):
        make_dis(preset)  # validates the preset name early
        self.store, self.preset = store, preset
        text = json.dumps(
            {"store": store.key, "preset": preset, "version": FLOW_VERSION}, sort_keys=True
        )
        self.key = hashlib.sha1(text.encode()).hexdigest()[:16]
        self.dir = store.dir / f"flow_{self.key}"

    def path(self, seed: int) -> Path:
        return self.dir / f"episode_{int(seed)}.npz"

    def ensure(self, seeds: Iterable[int], workers: int = 1) -> list[int]:
        """Compute the flow of every episode lacking an intact flow file; returns those seeds."""
        todo = [int(s) for s in seeds if read_sidecar(self.path(s), full=True) is None]
        warn_regenerating(self.path(s) for s in todo)
        jobs = [(self.path(s), self.store, s, self.preset) for s in todo]
        run_parallel(_write_flow, jobs, workers, desc=f"flow {self.preset}")
        return todo

    def load(self, seed: int, frames: Iterable[int]) -> np.ndarray:
        """[len(frames), C, 2, H, W] float32 flow of the given 2 Hz frames of episode ``seed``."""
        p = self.path(seed)
        if read_sidecar(p, full=False) is None:
            raise StoreError(
                f"flow for episode {seed} is missing in {self.dir}; with data.flow=true "
                "InmpDataModule.prepare_data computes it (FlowStore.ensure)"
            )
        with np.load(p) as z:
            return np.stack([z[f"k{k}"] for k in frames]).astype(np.float32)
