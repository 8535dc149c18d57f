"""A BEV tracker over closed-loop replans (beyond the paper): the planner plans against tracks,
not against one frame's detections (``perception=tracked``).

The paper plans against each frame's detections. In the loop, a car the detector misses for one
replan vanishes from the planner's world, and the commonest failure of the learned student is a
collision with a car at the ramp's end. A track is born from a detection with score >=
``birth_score`` and becomes confirmed after ``confirm_hits`` matched replans (or at once with
score >= ``confirm_score``); an unmatched confirmed track coasts at constant velocity for up to
``max_coast`` replans. Matching is greedy nearest-first within ``match_dist`` metres of the
constant-velocity prediction, then, for the tracks and detections left, of the track's last
matched centre; same class only (SORT-style, without a Kalman filter).

A track's velocity can be filtered from its own displacement: on each match, v <- (1 -
vel_gain) v + vel_gain (z - z_prev) / dt, with z the matched centre and z_prev the track's
previous matched centre (born with the detector's velocity). Why: the student's velocity head
is biased toward the SDV's own speed (the slope of its error against the speed difference is
~0.7 in the loop, +3.3 m/s for cars 0-10 m ahead in the SDV's lane; main job F, 1170 matched
detections over 12 episodes). Measured on F's weights, seeds 32000-32039, against learned
perception (65.0 %): tracked with vel_gain 0.5, before the second matching pass, 57.5 %
(n = 40, McNemar p = 0.58); the same filter on every detection above score_thresh, no births
or coasting, 55.6 % vs 77.8 % on the first 18 episodes. No gain, so the default is 0 (the
detector's velocity): displacements over 0.5 s carry the detector's position noise, lateral
included. The positions are not biased (-0.16 m).

Everything is in the world frame; ``ego_to_world`` / ``world_to_ego`` move boxes in and out of
the planner's t0 ego frame.

Boxes are ``inmp.core.boxes.BOX_FIELDS`` (x, y, w, l, yaw, vx, vy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inmp.closed_loop.control import plan_to_world
from inmp.data.windows import to_frame, to_frame_xyyaw


@dataclass(frozen=True)
class BevTrackerConfig:
    """Knobs of ``BevTracker`` (see the module docstring); ``NetworkPolicy(tracking=...)``."""

    birth_score: float = 0.15
    confirm_score: float = 0.3
    confirm_hits: int = 2
    max_coast: int = 2
    match_dist: float = 2.5
    vel_gain: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.birth_score <= self.confirm_score <= 1.0:
            raise ValueError(
                "closed_loop.tracking needs 0 <= birth_score <= confirm_score <= 1, got "
                f"{self.birth_score}, {self.confirm_score}"
            )
        if self.confirm_hits < 1 or self.max_coast < 0 or self.match_dist <= 0:
            raise ValueError(
                "closed_loop.tracking needs confirm_hits >= 1, max_coast >= 0, match_dist > 0"
            )
        if not 0.0 <= self.vel_gain <= 1.0:
            raise ValueError(f"closed_loop.tracking needs 0 <= vel_gain <= 1, got {self.vel_gain}")


def ego_to_world(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Boxes [N, 7] in the ego frame of ``pose`` (x, y, yaw) -> world frame [N, 7]."""
    out = boxes.astype(np.float64).copy()
    out[:, [0, 1, 4]] = plan_to_world(out[:, [0, 1, 4]], pose)
    out[:, 5:7] = plan_to_world(np.c_[out[:, 5:7], np.zeros(len(out))], pose * [0, 0, 1])[:, :2]
    return out


def world_to_ego(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of ``ego_to_world``."""
    out = boxes.astype(np.float64).copy()
    out[:, [0, 1, 4]] = to_frame_xyyaw(pose, out[:, [0, 1, 4]])
    out[:, 5:7] = to_frame(pose * [0, 0, 1], out[:, 5:7])
    return out


class BevTracker:
    """Tracks of one episode (``reset`` per episode; ``update`` once per replan)."""

    def __init__(self, cfg: BevTrackerConfig | None = None) -> None:
        self.cfg = cfg or BevTrackerConfig()
        self.reset()

    def reset(self) -> None:
        self.boxes = np.zeros((0, 7))  # world frame
        self.cls = np.zeros(0, np.int64)
        self.score = np.zeros(0)
        self.hits = np.zeros(0, np.int64)
        self.misses = np.zeros(0, np.int64)
        self.seen_xy = np.zeros((0, 2))  # the last matched centre of each track
        self.seen_t = np.zeros(0)  # and when
        self.t: float | None = None

    def update(
        self, boxes: np.ndarray, scores: np.ndarray, cls: np.ndarray, t: float
    ) -> np.ndarray:
        """Detections of this replan (world frame: boxes [D, 7], scores [D], cls [D]) at time
        ``t`` [s] -> the indices of the confirmed tracks to plan against (into ``self.boxes``)."""
        cfg = self.cfg
        dt = 0.0 if self.t is None else float(t - self.t)
        self.t = float(t)
        self.boxes[:, :2] += dt * self.boxes[:, 5:7]  # constant-velocity prediction
        keep = scores >= cfg.birth_score
        boxes, scores, cls = boxes[keep], scores[keep], cls[keep]
        matched_t, matched_d = _greedy_match(self.boxes, self.cls, boxes, cls, cfg.match_dist)
        # second pass, the tracks and detections left: a track's last matched centre (a track
        # born with a wrong velocity, e.g. a stopped car seen at 13 m/s, is predicted away from
        # its next detection, and would be reborn with that velocity every replan)
        rest_t = np.setdiff1d(np.arange(len(self.boxes)), matched_t)
        rest_d = np.setdiff1d(np.arange(len(boxes)), matched_d)
        i, j = _greedy_match(
            self.seen_xy[rest_t], self.cls[rest_t], boxes[rest_d], cls[rest_d], cfg.match_dist
        )
        matched_t = np.concatenate([matched_t, rest_t[i]])
        matched_d = np.concatenate([matched_d, rest_d[j]])
        vel = self.boxes[matched_t, 5:7]
        gap = (t - self.seen_t[matched_t])[:, None]
        disp = (boxes[matched_d, :2] - self.seen_xy[matched_t]) / np.maximum(gap, 1e-6)
        self.boxes[matched_t] = boxes[matched_d]
        self.boxes[matched_t, 5:7] = np.where(
            gap > 0, (1 - cfg.vel_gain) * vel + cfg.vel_gain * disp, boxes[matched_d, 5:7]
        )
        self.seen_xy[matched_t] = boxes[matched_d, :2]
        self.seen_t[matched_t] = t
        self.score[matched_t] = np.maximum(scores[matched_d], 0.5 * self.score[matched_t])
        self.hits[matched_t] += 1
        self.misses[matched_t] = 0
        lost = np.setdiff1d(np.arange(len(self.boxes)), matched_t)
        self.misses[lost] += 1
        new = np.setdiff1d(np.arange(len(boxes)), matched_d)
        self.boxes = np.concatenate([self.boxes, boxes[new]])
        self.cls = np.concatenate([self.cls, cls[new]])
        self.score = np.concatenate([self.score, scores[new]])
        self.hits = np.concatenate([self.hits, np.ones(len(new), np.int64)])
        self.misses = np.concatenate([self.misses, np.zeros(len(new), np.int64)])
        self.seen_xy = np.concatenate([self.seen_xy, boxes[new, :2]])
        self.seen_t = np.concatenate([self.seen_t, np.full(len(new), float(t))])
        confirmed = (self.hits >= cfg.confirm_hits) | (self.score >= cfg.confirm_score)
        alive = (self.misses == 0) | (confirmed & (self.misses <= cfg.max_coast))
        for name in ("boxes", "cls", "score", "hits", "misses", "seen_xy", "seen_t"):
            setattr(self, name, getattr(self, name)[alive])
        confirmed = confirmed[alive]
        return np.flatnonzero(confirmed)


def _greedy_match(
    a: np.ndarray, a_cls: np.ndarray, b: np.ndarray, b_cls: np.ndarray, max_dist: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-first one-to-one pairs (i into a, j into b) of same-class centres (the first two
    columns) within ``max_dist``."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    d = np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=-1)
    d[a_cls[:, None] != b_cls[None, :]] = np.inf
    pairs_i, pairs_j = [], []
    for flat in np.argsort(d, axis=None):
        i, j = divmod(int(flat), d.shape[1])
        if d[i, j] > max_dist:
            break
        if i in pairs_i or j in pairs_j:
            continue
        pairs_i.append(i)
        pairs_j.append(j)
    return np.array(pairs_i, np.int64), np.array(pairs_j, np.int64)
