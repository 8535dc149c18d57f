"""Camera renderer of the embedded world: OpenCV rasterisation of road and agents into a rig.

Per camera: a precomputed sky / grass background, ground polygons (sidewalks, asphalt,
markings, agent shadows) in material order, a per-pixel distance haze on the ground (exact on
a flat world: the ground distance of every pixel's ray is known), then agent boxes far to near
with back faces culled, Lambertian shading from the sun and haze by distance. Weather / light
variants change the palette, the sun, the haze and add rain streaks.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from inmp.core.rig import CameraRig
from inmp.world.render_geom import (
    ASPHALT,
    BOX_FACES,
    MARKING,
    SHADOW,
    SIDEWALK,
    agent_parts,
    clip_near,
    frustum_planes,
    ground_mesh,
    outside_frustum,
    to_pixels,
    world_to_ego_xy,
)
from inmp.world.types import RoadGeometry

NEAR = 0.1  # m, near clipping plane
SHIFT = 2  # fixed-point bits of OpenCV polygon coordinates (sub-pixel accuracy)
MAX_RANGE = 150.0  # m, agents and dashes further from the ego are not drawn


@dataclass(frozen=True)
class Weather:
    """A light / weather variant. Colours RGB 0..255; sun angles in degrees, world frame."""

    sky_zenith: tuple
    sky_horizon: tuple
    fog_dist: float  # m, haze alpha = 1 - exp(-distance / fog_dist)
    grass: tuple
    asphalt: tuple
    marking: tuple
    sidewalk: tuple
    sun_azimuth: float
    sun_elevation: float
    light: tuple  # multiplier of the shaded colour per channel
    ambient: float
    diffuse: float
    rain_streaks: int = 0  # per camera
    contrast: float = 1.0  # < 1 blends the final image towards the haze colour


WEATHERS = {
    "clear_day": Weather(
        (85, 135, 210),
        (190, 208, 232),
        260.0,
        (92, 122, 62),
        (88, 88, 92),
        (236, 236, 228),
        (168, 163, 152),
        140.0,
        50.0,
        (1.0, 1.0, 0.97),
        0.5,
        0.6,
    ),
    "rain_day": Weather(
        (112, 117, 126),
        (158, 162, 168),
        90.0,
        (70, 90, 58),
        (58, 60, 66),
        (205, 205, 200),
        (130, 130, 128),
        140.0,
        60.0,
        (0.86, 0.88, 0.92),
        0.62,
        0.15,
        140,
        0.85,
    ),
    "clear_sunset": Weather(
        (58, 68, 132),
        (250, 158, 92),
        200.0,
        (72, 86, 48),
        (82, 74, 72),
        (232, 214, 196),
        (150, 130, 118),
        200.0,
        9.0,
        (1.0, 0.74, 0.52),
        0.38,
        0.75,
    ),
    "rain_sunset": Weather(
        (68, 64, 84),
        (168, 122, 98),
        80.0,
        (58, 66, 46),
        (52, 50, 54),
        (196, 182, 170),
        (112, 102, 98),
        200.0,
        9.0,
        (0.82, 0.66, 0.56),
        0.48,
        0.2,
        140,
        0.85,
    ),
}


def weather_params(weather: str) -> Weather:
    """The Weather of a variant name; unknown -> ValueError listing the valid ones."""
    if weather not in WEATHERS:
        raise ValueError(f"weather={weather!r} is unknown; use one of {', '.join(WEATHERS)}")
    return WEATHERS[weather]


def _rig_key(rig: CameraRig) -> tuple:
    k, t = (np.ascontiguousarray(a, np.float64).tobytes() for a in (rig.intrinsics, rig.cam_to_ego))
    return k, t, rig.height, rig.width


@lru_cache(maxsize=16)
def _background(rig_key: tuple, weather: str) -> tuple[np.ndarray, np.ndarray]:
    """Sky gradient over grass [C, H, W, 3] uint8 and the ground haze alpha [C, H, W] float32
    (0 on sky pixels), from every pixel's ray."""
    k_bytes, t_bytes, h, w = rig_key
    ks = np.frombuffer(k_bytes).reshape(-1, 3, 3)
    ts = np.frombuffer(t_bytes).reshape(-1, 4, 4)
    p = weather_params(weather)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], -1)
    backs, alphas = [], []
    for k, t in zip(ks, ts):
        ray = pix @ np.linalg.inv(k).T @ t[:3, :3].T  # ego-frame directions [H, W, 3]
        horiz = np.linalg.norm(ray[..., :2], axis=-1)
        elev = np.arctan2(ray[..., 2], horiz)
        sky_t = np.clip(elev / np.deg2rad(25.0), 0, 1)[..., None] ** 0.7
        sky = (1 - sky_t) * np.array(p.sky_horizon) + sky_t * np.array(p.sky_zenith)
        ground = ray[..., 2] < -1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = np.where(ground, t[2, 3] / -ray[..., 2] * horiz, np.inf)
        alpha = np.where(ground, 1 - np.exp(-dist / p.fog_dist), 0.0)
        backs.append(np.where(ground[..., None], np.array(p.grass, float), sky))
        alphas.append(alpha)
    return np.clip(np.stack(backs), 0, 255).astype(np.uint8), np.stack(alphas).astype(np.float32)


@lru_cache(maxsize=16)
def _haze_weights(rig_key: tuple, weather: str) -> tuple[np.ndarray, np.ndarray]:
    """Ground haze as 8-bit fixed point: hazed = (img * keep + add) >> 8, [C, H, W, 1|3] uint16."""
    alpha = _background(rig_key, weather)[1][..., None]
    keep = np.round((1 - alpha) * 256).astype(np.uint16)
    add = np.round(alpha * 256 * np.array(weather_params(weather).sky_horizon)).astype(np.uint16)
    return keep, add


def _sun_ego(p: Weather, ego_yaw: float) -> np.ndarray:
    az, el = np.deg2rad(p.sun_azimuth) - ego_yaw, np.deg2rad(p.sun_elevation)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _haze(rgb: np.ndarray, dist: np.ndarray, p: Weather) -> np.ndarray:
    a = (1 - np.exp(-dist / p.fog_dist))[..., None]
    return rgb * (1 - a) + np.array(p.sky_horizon) * a


def _fill(img: np.ndarray, pts_cam: np.ndarray, k: np.ndarray, colour: tuple) -> None:
    """Near-clip, project and fill one camera-frame polygon [K, 3]."""
    poly = clip_near(pts_cam, NEAR)
    if poly is not None and len(poly) >= 3:
        cv2.fillPoly(img, [to_pixels(poly, k, SHIFT)], colour, cv2.LINE_8, SHIFT)


def _draw_ground(img, polys, mats, dashes, shadows, e2c, k, planes, colours) -> None:
    """Ground layer of one camera: polygons (ego xy) in material order, then dashes, shadows."""
    a, b = e2c[:3, :2], e2c[:3, 3]
    for poly, m in zip(polys, mats):
        pc = poly @ a.T + b
        if not outside_frustum(pc, planes):
            _fill(img, pc, k, colours[m])
    for group, m in ((dashes, MARKING), (shadows, SHADOW)):
        if not len(group):
            continue
        qc = group @ a.T + b  # [D, 4, 3]
        qc = qc[~outside_frustum(qc, planes)]
        front = (qc[..., 2] >= NEAR).all(-1)
        for q in to_pixels(qc[front], k, SHIFT):
            cv2.fillConvexPoly(img, q, colours[m], cv2.LINE_8, SHIFT)
        for q in qc[~front]:
            _fill(img, q, k, colours[m])


def _draw_boxes(img, corners, normals, face_rgb, agent, agent_xy, e2c, cam_pos, k, planes) -> None:
    """Agent boxes of one camera, far agents first; only faces turned to the camera."""
    centres = corners[:, BOX_FACES].mean(axis=2)  # [N, 6, 3]
    facing = np.einsum("nfi,nfi->nf", normals, centres - cam_pos) < 0
    faces_c = corners[:, BOX_FACES] @ e2c[:3, :3].T + e2c[:3, 3]  # [N, 6, 4, 3]
    facing &= ~outside_frustum(faces_c, planes)
    dist = np.linalg.norm(agent_xy[agent] - cam_pos[:2], axis=1)
    for n in np.lexsort((np.arange(len(agent)), -dist)):
        for f in np.flatnonzero(facing[n]):
            _fill(img, faces_c[n, f], k, face_rgb[n, f])


def _rain(img: np.ndarray, p: Weather, rng: np.random.Generator) -> None:
    """Slanted light streaks blended into one image, in place."""
    h, w = img.shape[:2]
    n = p.rain_streaks
    x0 = rng.uniform(0, w, n)
    y0 = rng.uniform(0, h, n)
    ln = rng.uniform(5, 14, n) * h / 128
    overlay = img.copy()
    colour = tuple(float(c) for c in np.array(p.sky_horizon) * 0.4 + 140)
    for x, y, l in zip(x0, y0, ln):
        cv2.line(overlay, (int(x), int(y)), (int(x - 0.25 * l), int(y + l)), colour, 1, cv2.LINE_AA)
    cv2.addWeighted(img, 0.55, overlay, 0.45, 0.0, dst=img)


def render_cameras(
    road: RoadGeometry,
    agents: dict,
    ego_state: np.ndarray,
    rig: CameraRig,
    weather: str = "clear_day",
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Render the scene into every camera of the rig.

    road: static geometry (world frame). agents: as World.agents() (states [A, 5] world frame,
    size [A, 3] length / width / height, cls [A], color [A, 3] uint8; index 0 is the ego and is
    not drawn; an optional "valid" [A] bool). ego_state: [5] (x, y, yaw, vx, vy) world frame.
    rng: None renders deterministically; a generator randomises the rain and adds pixel noise.
    Returns images [C, H, W, 3] uint8 RGB.
    """
    p = weather_params(weather)
    ego_state = np.asarray(ego_state, float)
    out = _background(_rig_key(rig), weather)[0].copy()
    light = np.array(p.light)
    colours = {
        SIDEWALK: p.sidewalk,
        ASPHALT: p.asphalt,
        MARKING: p.marking,
        SHADOW: 0.35 * np.array(p.asphalt),
    }
    colours = {
        m: tuple(float(x) for x in np.clip(np.array(c) * light, 0, 255)) for m, c in colours.items()
    }
    mesh = ground_mesh(road)
    polys = [world_to_ego_xy(q, ego_state) for q in mesh.polygons]
    dashes = world_to_ego_xy(mesh.dashes, ego_state)
    dashes = dashes[np.linalg.norm(dashes.mean(axis=1), axis=-1) < MAX_RANGE]
    parts, shadows = agent_parts(agents, ego_state, MAX_RANGE)
    corners, normals = parts.corners(), parts.normals()
    sun = np.clip(normals @ _sun_ego(p, ego_state[2]), 0, None)
    shade = p.ambient * (0.8 + 0.2 * normals[..., 2]) + p.diffuse * sun  # sky light + Lambert
    face_rgb = _haze(
        parts.rgb * shade[..., None] * light, np.linalg.norm(parts.centre, axis=1)[:, None], p
    )
    face_rgb = np.clip(face_rgb, 0, 255)
    agent_xy = world_to_ego_xy(np.asarray(agents["states"], float)[:, :2], ego_state)
    e2c_all = rig.ego_to_cam()
    planes = [frustum_planes(k, rig.height, rig.width, NEAR) for k in rig.intrinsics]
    for c in range(rig.num_cameras):
        _draw_ground(
            out[c],
            polys,
            mesh.materials,
            dashes,
            shadows,
            e2c_all[c],
            rig.intrinsics[c],
            planes[c],
            colours,
        )
    keep, add = _haze_weights(_rig_key(rig), weather)
    out = ((out * keep + add) >> 8).astype(np.uint8)
    for c in range(rig.num_cameras):
        _draw_boxes(
            out[c],
            corners,
            normals,
            face_rgb,
            parts.agent,
            agent_xy,
            e2c_all[c],
            rig.cam_to_ego[c, :3, 3],
            rig.intrinsics[c],
            planes[c],
        )
    return _weather_effects(out, p, rng)


def _weather_effects(out: np.ndarray, p: Weather, rng: np.random.Generator | None) -> np.ndarray:
    """Rain streaks, contrast loss and optional sensor noise on [C, H, W, 3] uint8."""
    if p.rain_streaks:
        streak_rng = rng if rng is not None else np.random.default_rng(0)
        for img in out:
            _rain(img, p, streak_rng)
    if p.contrast < 1.0:
        haze = (1 - p.contrast) * np.array(p.sky_horizon, np.float32)
        out = (out * np.float32(p.contrast) + haze).astype(np.uint8)
    if rng is not None:
        noise = rng.standard_normal(out.shape, dtype=np.float32) * 2.0
        out = np.clip(out + noise, 0, 255).astype(np.uint8)
    return out
