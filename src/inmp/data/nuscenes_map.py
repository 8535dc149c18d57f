"""The HD-map raster M_t0 (paper §3.1) of a nuScenes sample, from the devkit's map expansion.

Geometry comes from ``NuScenesMap`` (``extract_polygon`` / ``extract_line``); it is rasterised
here straight into the ``inmp.core.grid`` layout ([M, X, Y], i along x forward, j along y left) in
the t0 ego frame, rather than through ``NuScenesMap.get_map_mask``, whose patch is north-up /
rows-along-y and which fails on shapely 2 (it iterates a MultiPolygon: TypeError, checked with
devkit 1.1.9 / shapely 2.2). Default channels, in the order of the synthetic world's
``inmp.world.hdmap.MAP_CHANNELS`` (drivable, lane_lines, merge_area, sidewalk) so channel c
means the same on both sources: "drivable" (drivable_area), "lane_lines" (lane + road
dividers), "junction" (intersection road segments), "walkway"; "ped_crossing", "lane",
"carpark" and "stop_line" may be asked for too. Filling is cv2's (as the devkit's masks): a
polygon also covers the cells its border passes through.
"""

from __future__ import annotations

import warnings

import cv2
import matplotlib.style
import numpy as np
from shapely import STRtree
from shapely.geometry import LineString, Polygon, box

from inmp.core.grid import BevGrid

DEFAULT_LAYERS = ("drivable", "lane_lines", "junction", "walkway")
_POLYGON_LAYERS = {
    "walkway": "walkway",
    "ped_crossing": "ped_crossing",
    "lane": "lane",
    "carpark": "carpark_area",
    "stop_line": "stop_line",
}
_SHIFT = 4  # cv2 sub-pixel bits: vertices are placed to 1/16 of a cell


def load_nuscenes_map(dataroot: str, location: str):
    """``NuScenesMap(dataroot, location)``; devkit 1.1.x calls
    ``plt.style.use('seaborn-whitegrid')`` at import, a style matplotlib >= 3.6 no longer has, so
    it is aliased to a no-op first."""
    matplotlib.style.library.setdefault("seaborn-whitegrid", {})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)  # the devkit's `is 'Polygon'` comparisons
        from nuscenes.map_expansion.map_api import NuScenesMap
    return NuScenesMap(dataroot=dataroot, map_name=location)


def layer_geometries(nusc_map, layer: str) -> list[Polygon | LineString]:
    """Global-frame shapely geometry of one raster channel."""
    if layer == "drivable":
        return [
            nusc_map.extract_polygon(t) for r in nusc_map.drivable_area for t in r["polygon_tokens"]
        ]
    if layer == "junction":
        return [
            nusc_map.extract_polygon(r["polygon_token"])
            for r in nusc_map.road_segment
            if r["is_intersection"]
        ]
    if layer == "lane_lines":
        return [
            nusc_map.extract_line(r["line_token"])
            for r in nusc_map.lane_divider + nusc_map.road_divider
        ]
    if layer in _POLYGON_LAYERS:
        return [
            nusc_map.extract_polygon(r["polygon_token"])
            for r in getattr(nusc_map, _POLYGON_LAYERS[layer])
        ]
    known = ["drivable", "junction", "lane_lines", *_POLYGON_LAYERS]
    raise ValueError(f"data.map_layers: unknown layer {layer!r}; choose from {known}")


class MapRaster:
    """Rasterises the map layers of one location around any ego pose.

    layers: channel names (see the module docstring); line_width: metres of a drawn line.
    """

    def __init__(self, nusc_map, layers: tuple[str, ...], grid: BevGrid, line_width: float = 0.5):
        self.layers, self.grid, self.line_width = tuple(layers), grid, line_width
        self.geoms = {
            name: [g for g in layer_geometries(nusc_map, name) if not g.is_empty]
            for name in self.layers
        }
        self.trees = {name: STRtree(g) for name, g in self.geoms.items()}

    def render(self, world_from_ego: np.ndarray) -> np.ndarray:
        """world_from_ego: [4, 4] pose of the t0 ego frame -> hd_map [M, X, Y] float32 in {0, 1}."""
        g = self.grid
        ego_from_world = np.linalg.inv(world_from_ego)
        corners = np.array(
            [[g.x_min, g.y_min], [g.x_max, g.y_min], [g.x_max, g.y_max], [g.x_min, g.y_max]]
        )
        cw = corners @ world_from_ego[:2, :2].T + world_from_ego[:2, 3]
        query = box(*cw.min(0), *cw.max(0))
        out = np.zeros((len(self.layers), g.nx, g.ny), np.uint8)
        thickness = max(1, int(round(self.line_width / g.res)))
        for c, name in enumerate(self.layers):
            for k in self.trees[name].query(query):
                geom = self.geoms[name][k]
                if isinstance(geom, LineString):
                    cv2.polylines(
                        out[c],
                        [self._pixels(geom.coords, ego_from_world)],
                        False,
                        1,
                        thickness,
                        cv2.LINE_8,
                        _SHIFT,
                    )
                else:
                    self._fill(out[c], geom, ego_from_world)
        return out.astype(np.float32)

    def _pixels(self, coords, ego_from_world: np.ndarray) -> np.ndarray:
        """Global (x, y) -> cv2 fixed-point (col, row) = (j, i) points, cell centres at integers."""
        xy = (
            np.asarray(coords, np.float64)[:, :2] @ ego_from_world[:2, :2].T + ego_from_world[:2, 3]
        )
        g = self.grid
        rc = np.stack([(xy[:, 1] - g.y_min) / g.res - 0.5, (xy[:, 0] - g.x_min) / g.res - 0.5], -1)
        return np.round(rc * (1 << _SHIFT)).astype(np.int32)

    def _fill(self, mask: np.ndarray, poly: Polygon, ego_from_world: np.ndarray) -> None:
        ext = [self._pixels(poly.exterior.coords, ego_from_world)]
        if not poly.interiors:
            cv2.fillPoly(mask, ext, 1, cv2.LINE_8, _SHIFT)
            return
        # holes are cut from this polygon only, not from overlapping ones already drawn
        tmp = np.zeros_like(mask)
        cv2.fillPoly(tmp, ext, 1, cv2.LINE_8, _SHIFT)
        cv2.fillPoly(
            tmp,
            [self._pixels(h.coords, ego_from_world) for h in poly.interiors],
            0,
            cv2.LINE_8,
            _SHIFT,
        )
        mask |= tmp
