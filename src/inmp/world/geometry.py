"""Lane polylines of the world modules (oriented boxes: ``inmp.core.boxes``).

All coordinates are in our world frame (x forward along the road, y left).
"""

from __future__ import annotations

import numpy as np

WINDOW = 3  # segments either side of the x-bracketing one searched by Polyline.project


class Polyline:
    """A lane centreline with arc length, for Frenet projection (s along, d to the left).

    points: [P, 2] float64, P >= 2, ordered along the direction of travel.
    """

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2:
            raise ValueError(f"Polyline points must be [P>=2, 2], got shape {pts.shape}")
        self.points = pts
        seg = np.diff(pts, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._tangent = seg / self._seg_len[:, None]
        self._s0 = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.length = float(self._s0[-1])
        self._x_monotone = bool(np.all(np.diff(pts[:, 0]) > 0))

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frenet coordinates of points xy [N, 2] -> (s [N], d [N]); d > 0 left of travel.

        Points before the start / after the end are extrapolated along the end segments, so
        s may be negative or exceed ``length``.
        """
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        n_seg = len(self._seg_len)
        if self._x_monotone and n_seg > 2 * WINDOW + 1:
            # Only segments near the point's x can be nearest on our gently curved lanes.
            k0 = np.searchsorted(self.points[:, 0], xy[:, 0]) - 1
            seg = np.clip(k0[:, None] + np.arange(-WINDOW, WINDOW + 1), 0, n_seg - 1)
        else:
            seg = np.broadcast_to(np.arange(n_seg), (xy.shape[0], n_seg))
        start = self.points[seg]  # [N, K, 2]
        tang = self._tangent[seg]
        rel = xy[:, None, :] - start
        t = np.einsum("nkd,nkd->nk", rel, tang)
        lo = np.where(seg == 0, -np.inf, 0.0)
        hi = np.where(seg == n_seg - 1, np.inf, self._seg_len[seg])
        tc = np.clip(t, lo, hi)
        dist = np.linalg.norm(rel - tc[..., None] * tang, axis=2)
        k = np.argmin(dist, axis=1)
        rows = np.arange(xy.shape[0])
        tk, rk = tang[rows, k], rel[rows, k]
        d = tk[:, 0] * rk[:, 1] - tk[:, 1] * rk[:, 0]
        return self._s0[seg[rows, k]] + tc[rows, k], d

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """Centreline points at arc lengths s [...] -> [..., 2] (extrapolated past the ends)."""
        s = np.asarray(s, dtype=np.float64)
        k = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._seg_len) - 1)
        return self.points[k] + (s - self._s0[k])[..., None] * self._tangent[k]

    def heading_at(self, s: np.ndarray | float) -> np.ndarray:
        """Heading (rad, CCW from +x) of the segment at arc lengths s [...] -> [...]."""
        s = np.asarray(s, dtype=np.float64)
        k = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._seg_len) - 1)
        return np.arctan2(self._tangent[k, 1], self._tangent[k, 0])


def route_lanes(route) -> np.ndarray:
    """A route as lanes [R, Q, 2]: one polyline [Q, 2] becomes one lane; [R, Q, 2] stays."""
    lanes = np.asarray(route, np.float64)
    return lanes[None] if lanes.ndim == 2 else lanes


def stack_polylines(lines: list[np.ndarray]) -> np.ndarray:
    """Polylines [Q_r, 2] as one array [R, max Q_r, 2], each padded with its last point (a
    repeated point is a zero-length segment, so distances to each line are unchanged)."""
    if not lines:
        raise ValueError("stack_polylines needs at least one polyline")
    q = max(len(p) for p in lines)
    return np.stack([np.concatenate([p, np.repeat(p[-1:], q - len(p), 0)]) for p in lines])
