"""Scene geometry for the camera renderer: ground polygons from the road, boxes from agents,
near-plane clipping and projection.

Ground polygons lie on z = 0 (flat world); their draw order is their material layer, not
depth, since nothing on the ground occludes anything else on it. Boxes (agent parts) are
drawn after the ground, far to near (painter's algorithm per agent, back faces culled).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

import inmp
from inmp.core.boxes import box_corners, footprint, to_frame
from inmp.world.types import LINE_DASHED, LINE_NONE, LINE_SOLID, RoadGeometry

# Ground materials, in draw order.
SIDEWALK, ASPHALT, MARKING, SHADOW = 0, 1, 2, 3
MARKING_WIDTH = 0.2  # m, wider than the real 0.15 m so that lines survive at 50 m
DASH_LENGTH, DASH_PERIOD = 3.0, 9.0  # m
SHADOW_MARGIN = 0.25  # m around an agent's footprint

# Unit box: corner k has x sign (k & 1), y sign (k & 2), top (k & 4). Faces as corner cycles,
# with outward normals: front, back, left, right, top, bottom.
_CORNER_SIGNS = np.array(
    [[(k & 1) * 2 - 1, ((k >> 1) & 1) * 2 - 1, (k >> 2) & 1] for k in range(8)], float
)
BOX_FACES = np.array(
    [[1, 3, 7, 5], [0, 2, 6, 4], [2, 3, 7, 6], [0, 1, 5, 4], [4, 5, 7, 6], [0, 1, 3, 2]]
)
BOX_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)


@dataclass
class GroundMesh:
    """Ground polygons of a road, world frame.

    polygons: list of [K, 2] arrays (lanes, areas, solid lines), with materials [len] int.
    dashes: [D, 4, 2] quads of dashed lines (vectorised culling: there are many).
    """

    polygons: list[np.ndarray]
    materials: np.ndarray
    dashes: np.ndarray


def resample_polyline(line: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every <= ``step`` m along a polyline [P, 2] (keeping its vertices); returns
    (points [Q, 2], arc length [Q])."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    extra = [
        np.linspace(s[k], s[k + 1], max(int(np.ceil(seg[k] / step)), 1) + 1)[:-1]
        for k in range(len(seg))
    ]
    s_new = np.concatenate(extra + [s[-1:]])
    pts = np.stack([np.interp(s_new, s, line[:, 0]), np.interp(s_new, s, line[:, 1])], axis=1)
    return pts, s_new


def left_normals(line: np.ndarray) -> np.ndarray:
    """[P, 2] unit normals pointing left of travel at each vertex (mean of adjacent tangents)."""
    d = np.diff(line, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    t = np.concatenate([d[:1], d[:-1] + d[1:], d[-1:]])
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset_strip(line: np.ndarray, normals: np.ndarray, a: float, b: float) -> np.ndarray:
    """Polygon [2P, 2] between the offsets ``a`` and ``b`` (m, left positive) of a polyline."""
    return np.concatenate([line + a * normals, (line + b * normals)[::-1]])


def dash_quads(
    line: np.ndarray, s: np.ndarray, normals: np.ndarray, offset: float, phase: float
) -> np.ndarray:
    """[D, 4, 2] dash quads along the ``offset`` border; dashes start where
    ``(s + phase) mod DASH_PERIOD == 0`` so that neighbouring lanes share their dashes."""
    start = np.arange(
        np.floor((s[0] + phase) / DASH_PERIOD), np.ceil((s[-1] + phase) / DASH_PERIOD) + 1
    )
    s0 = np.clip(start * DASH_PERIOD - phase, s[0], s[-1])
    s1 = np.clip(s0 + DASH_LENGTH, s[0], s[-1])
    keep = s1 - s0 > 0.3
    s0, s1 = s0[keep], s1[keep]
    half = MARKING_WIDTH / 2

    def at(sq: np.ndarray, off: float) -> np.ndarray:
        p = np.stack([np.interp(sq, s, line[:, 0]), np.interp(sq, s, line[:, 1])], axis=1)
        n = np.stack([np.interp(sq, s, normals[:, 0]), np.interp(sq, s, normals[:, 1])], axis=1)
        return p + off * n

    return np.stack(
        [
            at(s0, offset - half),
            at(s1, offset - half),
            at(s1, offset + half),
            at(s0, offset + half),
        ],
        1,
    )


def build_ground(road: RoadGeometry, step: float = 2.0) -> GroundMesh:
    """Tessellate a road into ground polygons (lanes, merge areas, sidewalks, markings)."""
    polys: list[np.ndarray] = [np.asarray(p, float) for p in road.sidewalks]
    mats = [SIDEWALK] * len(polys)
    dashes = [np.zeros((0, 4, 2))]
    for poly in road.merge_areas:
        polys.append(np.asarray(poly, float))
        mats.append(ASPHALT)
    for lane in road.lanes:
        line, s = resample_polyline(np.asarray(lane.centreline, float), step)
        n = left_normals(line)
        half = lane.width / 2
        polys.append(offset_strip(line, n, half, -half))
        mats.append(ASPHALT)
        for style, side in ((lane.left_line, 1.0), (lane.right_line, -1.0)):
            if style == LINE_SOLID:
                off = side * (half - MARKING_WIDTH / 2)  # inside the lane, so both borders show
                polys.append(
                    offset_strip(line, n, off - MARKING_WIDTH / 2, off + MARKING_WIDTH / 2)
                )
                mats.append(MARKING)
            elif style == LINE_DASHED:
                dashes.append(dash_quads(line, s, n, side * half, float(lane.centreline[0][0])))
            elif style != LINE_NONE:
                raise ValueError(
                    f"Lane {lane.name!r}: unknown line style {style}; use inmp.world.types.LINE_*"
                )
    # Marking strips after asphalt so that every lane's surface is under every marking.
    order = np.argsort(np.array(mats, int), kind="stable")
    return GroundMesh([polys[k] for k in order], np.array(mats, int)[order], np.concatenate(dashes))


def per_road_cache(build):
    """Memoise ``build(road)`` per road object (roads are static over an episode)."""
    cache: dict[int, tuple[weakref.ref, object]] = {}

    def cached(road: RoadGeometry):
        hit = cache.get(id(road))
        if hit is not None and hit[0]() is road:
            return hit[1]
        if len(cache) > 64:
            cache.clear()
        value = build(road)
        cache[id(road)] = (weakref.ref(road), value)
        return value

    cached.__doc__ = f"{build.__name__}, memoised per road object."
    return cached


ground_mesh = per_road_cache(build_ground)


def world_to_ego_xy(xy: np.ndarray, ego_state: np.ndarray) -> np.ndarray:
    """World points [..., 2] -> ego frame of ego_state (x, y, yaw, ...): rotate by -yaw."""
    c, s = np.cos(ego_state[2]), np.sin(ego_state[2])
    d = np.asarray(xy, float) - np.asarray(ego_state[:2], float)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


@dataclass
class Parts:
    """Boxes to draw, ego frame. N parts; several parts make one agent (drawn together).

    centre [N, 2], yaw [N], z [N, 2] (bottom, top), half [N, 2] (half length, half width),
    rgb [N, 6, 3] float base colour per face (BOX_FACES order), agent [N] int owner index.
    """

    centre: np.ndarray
    yaw: np.ndarray
    z: np.ndarray
    half: np.ndarray
    rgb: np.ndarray
    agent: np.ndarray

    def corners(self) -> np.ndarray:
        """[N, 8, 3] box corners."""
        xy = to_frame(self.centre, self.yaw, _CORNER_SIGNS[None, :, :2] * self.half[:, None])
        z = np.where(_CORNER_SIGNS[None, :, 2] > 0, self.z[:, 1:], self.z[:, :1])
        return np.concatenate([xy, z[..., None]], -1)

    def normals(self) -> np.ndarray:
        """[N, 6, 3] outward face normals."""
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        n = BOX_NORMALS[None]
        z = np.broadcast_to(n[..., 2], c.shape[:1] + (6,))
        return np.stack([c * n[..., 0] - s * n[..., 1], s * n[..., 0] + c * n[..., 1], z], -1)


# Part layouts as (x offset, z0, z1, length, width) fractions of the agent's size, and the
# face colour rule: "body", "glass" (sides; body-coloured roof), "tyre", "skin", "legs".
_VEHICLE_PARTS = (
    (0.0, 0.0, 0.22, 0.86, 0.94, "tyre"),
    (0.0, 0.2, 0.58, 1.0, 1.0, "body"),
    (-0.08, 0.58, 1.0, 0.56, 0.86, "glass"),
)
_TRUCK_PARTS = ((0.0, 0.0, 0.15, 0.9, 0.94, "tyre"), (0.0, 0.12, 1.0, 1.0, 1.0, "body"))
_PEDESTRIAN_PARTS = (
    (0.0, 0.0, 0.5, 0.5, 0.8, "legs"),
    (0.0, 0.5, 0.85, 1.0, 1.0, "body"),
    (0.0, 0.86, 1.0, 0.55, 0.55, "skin"),
)
_GLASS, _TYRE, _SKIN, _LEGS = (
    (60.0, 74.0, 90.0),
    (28.0, 28.0, 30.0),
    (205.0, 160.0, 130.0),
    (45.0, 50.0, 75.0),
)


def _face_colours(rule: str, body: np.ndarray) -> np.ndarray:
    """[6, 3] per-face base colour for one part."""
    fixed = {"tyre": _TYRE, "skin": _SKIN, "legs": _LEGS}
    if rule in fixed:
        return np.tile(np.array(fixed[rule]), (6, 1))
    out = np.tile(body, (6, 1))
    if rule == "glass":
        out[:4] = np.array(_GLASS) + 0.2 * body  # tinted glass, body-coloured roof
    return out


def agent_parts(agents: dict, ego_state: np.ndarray, max_range: float) -> tuple[Parts, np.ndarray]:
    """Boxes of every agent but the ego (index 0) within ``max_range`` m, ego frame.

    agents: as World.agents() (ids, cls, states [A, 5], size [A, 3], color [A, 3]); an
    optional "valid" [A] bool skips agents not alive. Returns (parts, footprints [A', 4, 2]
    of the drawn agents, for their ground shadows).
    """
    states = np.asarray(agents["states"], float)
    if states.ndim != 2 or states.shape[1] < 3:
        raise ValueError(f"agents['states'] must be [A, 5] (x, y, yaw, vx, vy), got {states.shape}")
    xy = world_to_ego_xy(states[:, :2], ego_state)
    keep = np.arange(len(states)) > 0
    keep &= np.linalg.norm(xy, axis=1) < max_range
    if "valid" in agents:
        keep &= np.asarray(agents["valid"], bool)
    cols = {k: [] for k in ("centre", "yaw", "z", "half", "rgb", "agent")}
    drawn = np.flatnonzero(keep)
    for a in drawn:
        length, width, height = (float(v) for v in agents["size"][a])
        yaw = float(states[a, 2] - ego_state[2])
        ped = int(agents["cls"][a]) == inmp.PEDESTRIAN
        layout = _PEDESTRIAN_PARTS if ped else (_TRUCK_PARTS if length > 6.5 else _VEHICLE_PARTS)
        body = np.asarray(agents["color"][a], float)
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        for dx, z0, z1, fl, fw, rule in layout:
            cols["centre"].append(xy[a] + dx * length * fwd)
            cols["yaw"].append(yaw)
            cols["z"].append((z0 * height, z1 * height))
            cols["half"].append((fl * length / 2, fw * width / 2))
            cols["rgb"].append(_face_colours(rule, body))
            cols["agent"].append(a)
    if not cols["agent"]:
        z2 = np.zeros((0, 2))
        return Parts(z2, np.zeros(0), z2, z2, np.zeros((0, 6, 3)), np.zeros(0, int)), np.zeros(
            (0, 4, 2)
        )
    parts = Parts(*(np.array(cols[k], int if k == "agent" else float) for k in cols))
    size = np.asarray(agents["size"], float)[drawn, :2] + 2 * SHADOW_MARGIN
    yaw = states[drawn, 2] - ego_state[2]
    return parts, box_corners(footprint(*xy[drawn].T, size[:, 1], size[:, 0], yaw))


def clip_near(poly: np.ndarray, near: float) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a camera-frame polygon [K, 3] to z >= near (None if empty)."""
    z = poly[:, 2]
    if z.min() >= near:
        return poly
    if z.max() < near:
        return None
    inside = z >= near
    nxt, zn = np.roll(poly, -1, axis=0), np.roll(z, -1)
    cross = inside != np.roll(inside, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, (near - z) / (zn - z), 0.0)
    inter = poly + t[:, None] * (nxt - poly)
    pts = np.stack([poly, inter], axis=1)
    return pts[np.stack([inside, cross], axis=1)]


def frustum_planes(k: np.ndarray, height: int, width: int, near: float) -> np.ndarray:
    """[5, 4] planes (a, b, c, d), inside where a x + b y + c z + d >= 0, camera frame."""
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    return np.array(
        [
            [0, 0, 1, -near],
            [fx, 0, cx, 0],
            [-fx, 0, width - cx, 0],
            [0, fy, cy, 0],
            [0, -fy, height - cy, 0],
        ],
        float,
    )


def outside_frustum(pts: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """[..., K, 3] polygons -> [...] bool: every vertex is outside one same plane (cull)."""
    side = pts @ planes[:, :3].T + planes[:, 3]
    return (side < 0).all(axis=-2).any(axis=-1)


def to_pixels(pts_cam: np.ndarray, k: np.ndarray, shift: int) -> np.ndarray:
    """Camera-frame points [..., 3] (z > 0) -> int32 OpenCV fixed-point pixel coords [..., 2].

    K's continuous pixels have column k spanning [k, k+1); OpenCV puts pixel centres at
    integers, hence the half-pixel shift.
    """
    z = pts_cam[..., 2:3]
    uv = pts_cam[..., :2] * np.array([k[0, 0], k[1, 1]]) / z + np.array([k[0, 2], k[1, 2]]) - 0.5
    return np.round(uv * (1 << shift)).astype(np.int32)
