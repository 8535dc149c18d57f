"""HD-map raster in BEV: road, lane lines, merge areas and sidewalks in the current ego frame.

Layout of inmp.core.grid.BevGrid: ``map[m, i, j]`` with row i along x (forward) from x_min and
column j along y (left) from y_min. OpenCV draws (col, row) = (j, i), and every metric point
goes through ``metric_to_pixel`` for that.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from inmp.core.grid import BevGrid
from inmp.world.render_geom import (
    dash_quads,
    left_normals,
    offset_strip,
    per_road_cache,
    resample_polyline,
    world_to_ego_xy,
)
from inmp.world.types import LINE_DASHED, LINE_SOLID, RoadGeometry

MAP_CHANNELS = ("drivable", "lane_lines", "merge_area", "sidewalk")
MERGE_KINDS = ("merge", "junction")  # lanes that count as merge / intersection area
LINE_WIDTH = 0.3  # m, drawn at least 1 cell wide
SHIFT = 2  # fixed-point bits of OpenCV coordinates


@dataclass
class MapMesh:
    """World-frame map geometry: polygons per area channel, lane lines as polylines."""

    drivable: list[np.ndarray]
    merge_area: list[np.ndarray]
    sidewalk: list[np.ndarray]
    lines: list[np.ndarray]


def build_map_mesh(road: RoadGeometry, step: float = 2.0) -> MapMesh:
    """Lane polygons and lane border polylines (solid whole, dashed per dash)."""
    drivable = [np.asarray(p, float) for p in road.merge_areas]
    merge = list(drivable)
    lines: list[np.ndarray] = []
    for lane in road.lanes:
        line, s = resample_polyline(np.asarray(lane.centreline, float), step)
        n = left_normals(line)
        half = lane.width / 2
        poly = offset_strip(line, n, half, -half)
        drivable.append(poly)
        if lane.kind in MERGE_KINDS:
            merge.append(poly)
        for style, side in ((lane.left_line, 1.0), (lane.right_line, -1.0)):
            if style == LINE_SOLID:
                lines.append(line + side * half * n)
            elif style == LINE_DASHED:
                q = dash_quads(line, s, n, side * half, float(lane.centreline[0][0]))
                lines.extend(np.stack([q[:, [0, 3]].mean(1), q[:, [1, 2]].mean(1)], 1))
    return MapMesh(drivable, merge, [np.asarray(p, float) for p in road.sidewalks], lines)


map_mesh = per_road_cache(build_map_mesh)


def metric_to_pixel(xy: np.ndarray, grid: BevGrid, shift: int = SHIFT) -> np.ndarray:
    """Ego-frame metric points [..., 2] (x, y) -> int32 OpenCV (col=j, row=i), fixed point.

    Cell (i, j) has its centre at x = x_min + (i + 0.5) res, y = y_min + (j + 0.5) res, and
    OpenCV puts pixel centres on integers.
    """
    col = (xy[..., 1] - grid.y_min) / grid.res - 0.5
    row = (xy[..., 0] - grid.x_min) / grid.res - 0.5
    return np.round(np.stack([col, row], -1) * (1 << shift)).astype(np.int32)


def _visible(polys: list[np.ndarray], grid: BevGrid) -> list[np.ndarray]:
    """Polygons (ego frame) whose bounding box meets the grid, as pixel coordinates."""
    out = []
    for p in polys:
        lo, hi = p.min(0), p.max(0)
        if (
            hi[0] >= grid.x_min
            and lo[0] <= grid.x_max
            and hi[1] >= grid.y_min
            and lo[1] <= grid.y_max
        ):
            out.append(metric_to_pixel(p, grid))
    return out


def render_hdmap(road: RoadGeometry, ego_state: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Rasterise the road around the ego.

    road: world-frame geometry; ego_state: [>=3] (x, y, yaw, ...) world frame; grid: BEV
    layout. Returns [M, X, Y] float32 in {0, 1}, channels MAP_CHANNELS.
    """
    ego_state = np.asarray(ego_state, float)
    if ego_state.shape[0] < 3:
        raise ValueError(f"ego_state must be (x, y, yaw, ...), got shape {ego_state.shape}")
    mesh = map_mesh(road)
    canvas = np.zeros((len(MAP_CHANNELS),) + grid.shape, np.uint8)
    for c, polys in ((0, mesh.drivable), (2, mesh.merge_area), (3, mesh.sidewalk)):
        for p in _visible([world_to_ego_xy(q, ego_state) for q in polys], grid):
            cv2.fillPoly(canvas[c], [p], 1, cv2.LINE_8, SHIFT)
    thickness = max(1, int(round(LINE_WIDTH / grid.res)))
    lines = _visible([world_to_ego_xy(q, ego_state) for q in mesh.lines], grid)
    if lines:
        cv2.polylines(canvas[1], lines, False, 1, thickness, cv2.LINE_8, SHIFT)
    return canvas.astype(np.float32)
