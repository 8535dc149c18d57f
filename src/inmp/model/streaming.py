"""Streaming F_b for the closed loop: each planning step lifts only the frames it has not seen.

``BevEncoder`` lifts each of the T past frames into that frame's own ego frame
(``BevEncoder.frame_maps``) and only then warps them into the t0 frame with ``ego_past_poses``
(``TemporalFusion``). A lifted map F_t thus depends on frame t's images (+ flow) and the rig
alone, not on t0, and at 2 Hz replanning 4 of a window's 5 frames were lifted the step before.
``StreamingBev`` keeps the lifted maps per batch slot (one slot per parallel episode), keyed by
each frame's time (the simulation step), lifts only the frames it lacks (6 images, + 6 flow
fields for the teacher) and runs the encoder's own map encoder and temporal fusion with the
current poses: the full recompute's math, only the convolutions see smaller batches
(``tests/test_streaming.py`` checks F_b within 1e-5 on live episodes).

A slot starts over (``resets`` counts why) on:

- ``episode``: a new episode key, or ``reset()`` (the closed-loop policy calls it per episode);
- ``calibration``: the window's intrinsics or cam_to_ego differ from the cached frames';
- ``pose_jump``: the frames shared with the previous window have other poses relative to each
  other than they had then, or the ego moved more than ``max_jump_m`` between the two windows
  (a teleport or relocalisation: the history is no longer one continuous drive);
- ``content``: a cached frame's images (or flow) differ from the window's under the same key
  (a caller reusing keys without a new episode key); checking costs one compare per frame.

Frames must come in time order: keys within a window must not decrease, and a window's newest
key must not be older than the previous window's newest, else ``OutOfOrderFrames``.

Inference only (eval mode, no autograd): in train mode BatchNorm normalises over the batch, so
a frame lifted alone would differ from the same frame lifted with the others.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Hashable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from inmp.model.bev import BevEncoder

RESET_REASONS = ("episode", "calibration", "pose_jump", "content")


class OutOfOrderFrames(ValueError):
    """Frames given to ``StreamingBev`` out of time order; the message names slot and keys."""


@dataclass
class _Frame:
    """One lifted frame: bev F_t [Cl, X, Y] (its own ego frame), depth logits [C, D, h, w],
    and the inputs it was lifted from (images [C, 3, H, W] uint8, flow [C, 2, H, W] or None),
    kept to verify that a key still names the same frame."""

    bev: torch.Tensor
    depth: torch.Tensor
    images: torch.Tensor
    flow: torch.Tensor | None


@dataclass
class _Slot:
    """The state of one batch slot (one episode): its lifted frames by key, the calibration
    they were lifted with, and the previous window's keys and poses [T, 4, 4] (CPU, float64)."""

    episode: Hashable = None
    intrinsics: torch.Tensor | None = None
    cam_to_ego: torch.Tensor | None = None
    frames: dict[int, _Frame] = field(default_factory=dict)
    keys: list[int] = field(default_factory=list)
    poses: torch.Tensor | None = None


def check_keys(keys: torch.Tensor | Sequence[Sequence[int]], B: int, T: int) -> list[list[int]]:
    """Frame keys [B, T] (ints, e.g. simulation steps) as lists, checked to be non-decreasing
    along T (the window's chronological order)."""
    rows = keys.tolist() if isinstance(keys, torch.Tensor) else [list(r) for r in keys]
    rows = [[int(k) for k in r] for r in rows]
    if len(rows) != B or any(len(r) != T for r in rows):
        raise ValueError(
            f"frame keys must be [B, T] = [{B}, {T}] to match the images, got "
            f"{[len(r) for r in rows]}"
        )
    for b, r in enumerate(rows):
        if any(a > c for a, c in zip(r, r[1:])):
            raise OutOfOrderFrames(
                f"slot {b}: the window's frame keys {r} decrease; past frames "
                "must be ordered oldest to newest (t0 last)"
            )
    return rows


def pose_jump(
    prev_keys: list[int],
    prev_poses: torch.Tensor,
    keys: list[int],
    poses: torch.Tensor,
    tol: float,
    max_jump_m: float,
) -> bool:
    """Whether two windows of one slot fail to describe one continuous drive.

    prev_poses / poses [T, 4, 4] float64 (frame t -> that window's t0). With M = the previous
    t0 -> the new t0 (from the newest shared frame), every shared frame must satisfy
    ``poses[k] = M @ prev_poses[k]`` within ``tol`` (m, and rad-sized rotation entries), and
    M may not move the ego more than ``max_jump_m``. No shared frame: nothing cached is
    reused, so nothing can jump."""
    prev_at = {k: i for i, k in enumerate(prev_keys)}
    shared = [(i, prev_at[k]) for i, k in enumerate(keys) if k in prev_at]
    if not shared:
        return False
    i, j = shared[-1]
    M = poses[i] @ torch.linalg.inv(prev_poses[j])
    if float(torch.linalg.vector_norm(M[:3, 3])) > max_jump_m:
        return True
    new = poses[[i for i, _ in shared]]
    old = M @ prev_poses[[j for _, j in shared]]
    return float((new - old)[:, :3].abs().max()) > tol


class StreamingBev:
    """F_b of ``BevEncoder`` over a stream of windows, lifting each frame once (module docstring).

    encoder: the (eval-mode) BevEncoder whose parts are used. max_jump_m: ego motion between
    two successive windows above which the history is dropped (40 m/s at 2 Hz is 20 m). tol:
    the pose consistency tolerance of shared frames. ``lifted`` / ``reused`` count frames
    lifted / taken from the cache (distinct keys per window), ``resets`` the slot restarts by
    reason (``RESET_REASONS``).
    """

    def __init__(self, encoder: BevEncoder, max_jump_m: float = 25.0, tol: float = 1e-2) -> None:
        self.encoder, self.max_jump_m, self.tol = encoder, float(max_jump_m), float(tol)
        self.slots: list[_Slot] = []
        self._maps: torch.Tensor | None = None  # the window buffer [B, T, Cl, X, Y], reused
        self.lifted, self.reused = 0, 0
        self.resets: Counter[str] = Counter()

    def reset(self, slot: int | None = None) -> None:
        """Forget one slot's frames (a new episode there), or every slot's."""
        if slot is None:
            self.slots = []
        elif slot < len(self.slots):
            self.slots[slot] = _Slot()

    def __call__(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        ego_past_poses: torch.Tensor,
        hd_map: torch.Tensor,
        flow: torch.Tensor | None,
        keys: torch.Tensor | Sequence[Sequence[int]],
        episodes: Sequence[Hashable] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(F_b [B, bev_ch, X, Y] in the t0 frame, t0 depth logits [B, C, D, h, w]).

        The tensors are ``BevEncoder.forward``'s (images [B, T, C, 3, H, W] uint8, intrinsics
        [B, C, 3, 3], cam_to_ego [B, C, 4, 4], ego_past_poses [B, T, 4, 4], hd_map [B, M, Hb, Wb],
        flow [B, T, C, 2, H, W] for the teacher); keys [B, T] the frames' times (equal keys =
        the same frame, as in the padded episode start); episodes [B] per-slot episode keys.
        """
        enc = self.encoder
        if enc.training:
            raise RuntimeError(
                "StreamingBev is inference-only: call .eval() first (train-mode "
                "BatchNorm normalises over the batch, so frames lifted one by "
                "one would differ from the full recompute)"
            )
        flow = flow if enc.cfg.use_flow else None
        enc._check(images, intrinsics, cam_to_ego, ego_past_poses, hd_map, flow)
        B, T = images.shape[:2]
        rows = check_keys(keys, B, T)
        if episodes is not None and len(episodes) != B:
            raise ValueError(f"episodes has {len(episodes)} keys for a batch of {B}")
        self.slots += [_Slot() for _ in range(B - len(self.slots))]
        poses64 = ego_past_poses.detach().to("cpu", torch.float64)
        with torch.no_grad():
            todo: list[tuple[int, int]] = []
            for b in range(B):
                ep = None if episodes is None else episodes[b]
                todo += self._missing(
                    b,
                    rows[b],
                    ep,
                    intrinsics[b],
                    cam_to_ego[b],
                    poses64[b],
                    images[b],
                    None if flow is None else flow[b],
                )
            self._lift(todo, rows, images, intrinsics, cam_to_ego, flow)
            maps = self._window_maps(rows)
            depth = torch.stack([self.slots[b].frames[rows[b][-1]].depth for b in range(B)])
            # The tail of BevEncoder.forward, on the same modules.
            F_b = enc.temporal(maps, ego_past_poses, enc.map_encoder(enc._layout(hd_map.float())))
        for b in range(B):
            self._keep_window(self.slots[b], rows[b], poses64[b])
        return F_b, depth

    def _window_maps(self, rows: list[list[int]]) -> torch.Tensor:
        """The cached F_t of every slot's window, [B, T, Cl, X, Y], in one copy into a buffer
        kept between calls: at the paper preset a window is 50 MB per slot, and a fresh
        allocation per step (page faults) cost as much as the copy itself."""
        bevs = [self.slots[b].frames[k].bev for b, r in enumerate(rows) for k in r]
        shape = (len(rows), len(rows[0]), *bevs[0].shape)
        buf = self._maps
        if (
            buf is None
            or buf.shape != shape
            or buf.dtype != bevs[0].dtype
            or buf.device != bevs[0].device
        ):
            buf = self._maps = bevs[0].new_empty(shape)
        torch.stack(bevs, out=buf.view(-1, *shape[2:]))
        return buf

    def _missing(
        self,
        b: int,
        keys: list[int],
        episode: Hashable,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        poses: torch.Tensor,
        images: torch.Tensor,
        flow: torch.Tensor | None,
    ) -> list[tuple[int, int]]:
        """(b, t) of the first occurrence of every key of slot b's window not yet lifted, after
        restarting the slot if its cache no longer fits the window."""
        slot = self.slots[b]
        reason = self._stale(b, slot, keys, episode, intrinsics, cam_to_ego, poses, images, flow)
        if reason is not None:
            if slot.frames:
                self.resets[reason] += 1
            slot = self.slots[b] = _Slot()
        slot.episode, slot.intrinsics, slot.cam_to_ego = episode, intrinsics, cam_to_ego
        first = {k: t for t, k in reversed(list(enumerate(keys)))}
        self.reused += sum(k in slot.frames for k in first)
        return [(b, t) for k, t in sorted(first.items()) if k not in slot.frames]

    def _stale(
        self,
        b: int,
        slot: _Slot,
        keys: list[int],
        episode: Hashable,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        poses: torch.Tensor,
        images: torch.Tensor,
        flow: torch.Tensor | None,
    ) -> str | None:
        """Why slot b's cache cannot serve this window (a RESET_REASONS entry), or None."""
        if not slot.keys:
            return None
        if episode != slot.episode:
            return "episode"
        if keys[-1] < slot.keys[-1]:
            raise OutOfOrderFrames(
                f"slot {b}: the window's newest frame {keys[-1]} is older than the previous "
                f"window's {slot.keys[-1]} (keys {keys} after {slot.keys}); frames must arrive in "
                "time order within an episode; call reset() or pass a new episode key to start over"
            )
        if not (
            torch.equal(intrinsics, slot.intrinsics) and torch.equal(cam_to_ego, slot.cam_to_ego)
        ):
            return "calibration"
        if pose_jump(slot.keys, slot.poses, keys, poses, self.tol, self.max_jump_m):
            return "pose_jump"
        for t, k in enumerate(keys):
            f = slot.frames.get(k)
            if f is not None and not (
                torch.equal(f.images, images[t]) and (flow is None or torch.equal(f.flow, flow[t]))
            ):
                return "content"
        return None

    def _lift(
        self,
        todo: list[tuple[int, int]],
        rows: list[list[int]],
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        flow: torch.Tensor | None,
    ) -> None:
        """Lift the frames ``todo`` [(b, t)] of every slot in one ``frame_maps`` call (each as a
        one-frame window with its slot's rig) and cache them."""
        if not todo:
            return
        self.lifted += len(todo)
        b = torch.tensor([i for i, _ in todo], device=images.device)
        t = torch.tensor([j for _, j in todo], device=images.device)
        new_flow = None if flow is None else flow[b, t]
        maps, depth = self.encoder.frame_maps(
            images[b, t][:, None],
            intrinsics[b],
            cam_to_ego[b],
            None if new_flow is None else new_flow[:, None],
        )
        for n, (i, j) in enumerate(todo):
            # Clones: a view would keep the whole batch's tensors alive in the cache.
            self.slots[i].frames[rows[i][j]] = _Frame(
                maps[n, 0].clone(),
                depth[n].clone(),
                images[i, j].clone(),
                None if new_flow is None else new_flow[n].clone(),
            )

    @staticmethod
    def _keep_window(slot: _Slot, keys: list[int], poses: torch.Tensor) -> None:
        """Remember the window (keys, poses) and drop frames it no longer holds: later windows
        only move forward in time."""
        slot.frames = {k: f for k, f in slot.frames.items() if k in keys}
        slot.keys, slot.poses = list(keys), poses


def batch_frame_keys(batch) -> tuple[list[list[int]], list[Hashable]]:
    """(frame keys [B][T], episode keys [B]) from ``batch.meta`` as ``LiveObserver`` writes it
    (``frame_steps``: the simulation step of each past frame; ``source`` + ``episode``)."""
    metas = batch.meta if isinstance(batch.meta, list) else [batch.meta]
    missing = [b for b, m in enumerate(metas) if "frame_steps" not in (m or {})]
    if missing:
        raise ValueError(
            f"streaming needs batch.meta[b]['frame_steps'] (the T past frames' "
            f"times) for every element; missing for {missing}. LiveObserver sets it; "
            "shuffled open-loop windows use the full encoder instead"
        )
    return (
        [list(m["frame_steps"]) for m in metas],
        [(m.get("source"), m.get("episode")) for m in metas],
    )


@contextmanager
def streamed(net, state: StreamingBev) -> Iterator[None]:
    """Within the block, ``net.encode(batch)`` (an ``InmpNet``) takes F_b from ``state``.

    Why a patch and not an argument: every module's ``plan`` (``inmp.lit``) calls
    ``net(batch)``, and ``InmpNet.forward`` reaches the encoder only through ``encode``; setting
    it on the instance for one call streams all of them without touching their code. Frame and
    episode keys come from ``batch.meta`` (``batch_frame_keys``).
    """
    if "encode" in vars(net):
        raise RuntimeError("net.encode is already replaced (nested streamed blocks?)")
    if net.encoder is not state.encoder:
        raise ValueError("the StreamingBev was built for another network's encoder")

    def encode(batch, return_depth: bool = False):
        keys, episodes = batch_frame_keys(batch)
        F_b, depth = state(
            batch.images,
            batch.intrinsics,
            batch.cam_to_ego,
            batch.ego_past_poses,
            batch.hd_map,
            batch.flow,
            keys,
            episodes,
        )
        return (F_b, depth) if return_depth else F_b

    net.encode = encode
    try:
        yield
    finally:
        del net.encode


__all__ = [
    "OutOfOrderFrames",
    "RESET_REASONS",
    "StreamingBev",
    "batch_frame_keys",
    "check_keys",
    "pose_jump",
    "streamed",
]
