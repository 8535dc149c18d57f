"""A tiny nuScenes-format dataset, written at test time (nothing of nuScenes is committed). It
ships in the package rather than under tests/helpers because the README names it
(``inmp.data.nuscenes_fixture``) as where the nuScenes tests' data comes from, so users can build
the same devkit-loadable layout without the real dataset.

``make_nuscenes_fixture`` writes, under ``root`` only: the 13 schema tables as JSON under
``root/<version>/``, 6 camera JPGs + a LIDAR_TOP point cloud per keyframe (2 Hz, keyframes
only, no sweeps) under ``root/samples/``, the map-mask PNG of the ``map`` table and the map
expansion ``root/maps/expansion/<LOCATION>.json``. It loads with the real devkit:
``NuScenes(version, root)`` and ``NuScenesMap(root, LOCATION)``, and its annotations carry
lidar/radar point counts and one attribute each, so ``DetectionEval`` runs on it too.

Geometry (the tests' analytic reference). Scene ``s`` has a straight road; its road frame
starts at ``scene_start(s)`` with heading ``START_YAW``; ``road_to_world(s, along, lateral)``
maps it to global coordinates (lateral positive to the left). The ego starts at the road
origin and drives ``ego_speed`` m/s along it (turning at ``ego_yaw_rate`` rad/s if given).
Road: drivable for lateral in [ROAD_RIGHT, ROAD_LEFT] (two lanes, divider at LANE_DIVIDER),
a cross street (a junction road_segment) for along in JUNCTION, a walkway for lateral in
WALKWAY. Agents are listed in ``AGENTS``: "follow" agents keep a fixed offset in the ego's
frame at every keyframe (the lead car is exactly LEAD_GAP m ahead of the ego pose, yaw
LEAD_YAW relative), "fixed" ones stand still, "walk" ones cross the road.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pyquaternion import Quaternion

from inmp.core.rig import CameraRig

LOCATION = "singapore-onenorth"
CANVAS_EDGE = (1585.6, 2025.0)  # onenorth's size in metres, as the devkit expects
START_YAW = np.deg2rad(30.0)
KEYFRAME_US = 500_000
FIRST_TIMESTAMP = 1_532_402_927_647_951
# Scene names the devkit's create_splits_scenes() puts in mini_train+train / mini_val+val.
SCENE_NAMES = ("scene-0061", "scene-0103", "scene-0553", "scene-0916", "scene-0655", "scene-0757")
ROAD_RIGHT, ROAD_LEFT, LANE_DIVIDER = -2.0, 6.0, 2.0
ROAD_ALONG = (-60.0, 200.0)
JUNCTION = (40.0, 60.0)
JUNCTION_HALF_WIDTH = 30.0
WALKWAY = (7.0, 10.0)
CROSSING = (24.0, 27.0)
LEAD_GAP, LEAD_YAW = 10.0, 0.1
LIDAR_TRANSLATION = (0.985793, 0.0, 1.84019)


@dataclass(frozen=True)
class FixtureAgent:
    """One annotated instance. kind "follow": (ahead, left, rel_yaw) in the ego frame at each
    keyframe; "fixed": (along, lateral, rel_yaw) in the road frame; "walk": (along, lateral,
    lateral speed m/s). Present at keyframes first..last (inclusive, negative counts from the
    end)."""

    name: str
    category: str
    size: tuple[float, float, float]  # nuScenes (w, l, h)
    kind: str
    params: tuple[float, float, float]
    first: int = 0
    last: int = -1
    attribute: str = "vehicle.moving"


AGENTS = (
    FixtureAgent("lead", "vehicle.car", (1.9, 4.6, 1.7), "follow", (LEAD_GAP, 0.0, LEAD_YAW)),
    FixtureAgent("truck", "vehicle.truck", (2.5, 7.0, 3.0), "follow", (-15.0, 0.0, 0.0)),
    FixtureAgent("far", "vehicle.car", (1.9, 4.6, 1.7), "follow", (120.0, 0.0, 0.0)),
    FixtureAgent(
        "parked",
        "vehicle.car",
        (1.8, 4.3, 1.6),
        "fixed",
        (30.0, 4.5, np.pi),
        3,
        9,
        "vehicle.parked",
    ),
    FixtureAgent(
        "ped",
        "human.pedestrian.adult",
        (0.6, 0.7, 1.75),
        "walk",
        (25.0, -8.0, 1.2),
        attribute="pedestrian.moving",
    ),
    FixtureAgent(
        "stroller",
        "human.pedestrian.stroller",
        (0.6, 1.0, 1.1),
        "fixed",
        (12.0, -6.0, 0.0),
        attribute="pedestrian.standing",
    ),
    FixtureAgent(
        "barrier",
        "movable_object.barrier",
        (2.0, 0.5, 1.0),
        "fixed",
        (20.0, -3.0, 0.0),
        attribute="",
    ),
)
CATEGORIES = (
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.trafficcone",
    "vehicle.bicycle",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.motorcycle",
    "vehicle.truck",
    "vehicle.trailer",
    "vehicle.construction",
    "static_object.bicycle_rack",
)
ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
    "cycle.with_rider",
    "cycle.without_rider",
)
VISIBILITIES = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


def token(*parts) -> str:
    """Deterministic 32-hex token, like nuScenes'."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def scene_start(scene: int) -> np.ndarray:
    """Global (x, y) of scene ``scene``'s road origin (scenes 300 m apart, inside the canvas)."""
    return np.array([400.0, 500.0 + 300.0 * scene])


def road_to_world(scene: int, along, lateral) -> np.ndarray:
    """Road-frame (along, lateral) -> global (x, y) [..., 2]."""
    c, s = np.cos(START_YAW), np.sin(START_YAW)
    a, l = np.asarray(along, float), np.asarray(lateral, float)
    return scene_start(scene) + np.stack([c * a - s * l, s * a + c * l], -1)


def ego_state(scene: int, t: float, speed: float, yaw_rate: float) -> tuple[float, float, float]:
    """Global (x, y, yaw) of the ego (the nuScenes ego frame) t seconds into the scene."""
    if abs(yaw_rate) < 1e-9:
        x, y = road_to_world(scene, speed * t, 0.0)
        return float(x), float(y), float(START_YAW)
    r, yaw = speed / yaw_rate, START_YAW + yaw_rate * t
    x0, y0 = scene_start(scene)
    x = x0 + r * (np.sin(yaw) - np.sin(START_YAW))
    y = y0 - r * (np.cos(yaw) - np.cos(START_YAW))
    return float(x), float(y), float(yaw)


def _yaw_quat(yaw: float) -> list[float]:
    return list(Quaternion(axis=[0.0, 0.0, 1.0], angle=yaw).elements)


def _agent_pose(a: FixtureAgent, scene: int, k: int, ego: tuple[float, float, float]) -> tuple:
    """Global (x, y, yaw) of agent ``a`` at keyframe k."""
    p0, p1, p2 = a.params
    if a.kind == "follow":
        c, s = np.cos(ego[2]), np.sin(ego[2])
        return ego[0] + c * p0 - s * p1, ego[1] + s * p0 + c * p1, ego[2] + p2
    if a.kind == "fixed":
        x, y = road_to_world(scene, p0, p1)
        return x, y, START_YAW + p2
    x, y = road_to_world(scene, p0, p1 + p2 * k * KEYFRAME_US * 1e-6)
    return x, y, START_YAW + np.pi / 2


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A blurred-noise image with blocks (structure for optical flow), [h, w, 3] uint8."""
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 2.0)
    for _ in range(12):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.rectangle(
            img, (x, y), (x + int(rng.integers(4, 30)), y + int(rng.integers(4, 20))), colour, -1
        )
    return img


class _Tables(dict):
    def add(self, table: str, **rec) -> str:
        self.setdefault(table, []).append(rec)
        return rec["token"]


def _static_tables(t: _Tables, rig: CameraRig) -> dict[str, str]:
    """category, attribute, visibility, sensor; returns the channel -> sensor token map."""
    for i, name in enumerate(CATEGORIES):
        t.add("category", token=token("category", name), name=name, description=name, index=i)
    for name in ATTRIBUTES:
        t.add("attribute", token=token("attribute", name), name=name, description=name)
    for tok, level in VISIBILITIES:
        t.add("visibility", token=tok, level=level, description=level)
    sensors = {}
    for ch in (*rig.names, "LIDAR_TOP"):
        modality = "lidar" if ch == "LIDAR_TOP" else "camera"
        sensors[ch] = t.add("sensor", token=token("sensor", ch), channel=ch, modality=modality)
    return sensors


def _calibrations(
    t: _Tables, rig: CameraRig, sensors: dict[str, str], scene: int
) -> dict[str, str]:
    """One calibrated_sensor per channel per scene (nuScenes calibrates per log)."""
    out = {}
    for c, ch in enumerate(rig.names):
        out[ch] = t.add(
            "calibrated_sensor",
            token=token("calib", scene, ch),
            sensor_token=sensors[ch],
            translation=[float(v) for v in rig.cam_to_ego[c, :3, 3]],
            rotation=list(Quaternion(matrix=rig.cam_to_ego[c, :3, :3]).elements),
            camera_intrinsic=rig.intrinsics[c].tolist(),
        )
    out["LIDAR_TOP"] = t.add(
        "calibrated_sensor",
        token=token("calib", scene, "LIDAR_TOP"),
        sensor_token=sensors["LIDAR_TOP"],
        translation=list(LIDAR_TRANSLATION),
        rotation=_yaw_quat(-np.pi / 2),
        camera_intrinsic=[],
    )
    return out


def _write_scene(
    t: _Tables,
    root: Path,
    scene: int,
    n_samples: int,
    rig: CameraRig,
    sensors: dict[str, str],
    rng: np.random.Generator,
    speed: float,
    yaw_rate: float,
) -> None:
    name = SCENE_NAMES[scene]
    log = t.add(
        "log",
        token=token("log", scene),
        logfile=f"fixture-{name}",
        vehicle="n015",
        date_captured="2018-07-24",
        location=LOCATION,
    )
    calib = _calibrations(t, rig, sensors, scene)
    samples = [token("sample", scene, k) for k in range(n_samples)]
    t.add(
        "scene",
        token=token("scene", scene),
        log_token=log,
        nbr_samples=n_samples,
        first_sample_token=samples[0],
        last_sample_token=samples[-1],
        name=name,
        description="inmp nuScenes-format fixture",
    )
    textures = {ch: _texture(rng, rig.height, rig.width + 4 * n_samples) for ch in rig.names}
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
    for k, st in enumerate(samples):
        ts = FIRST_TIMESTAMP + scene * 10**9 + k * KEYFRAME_US
        t.add(
            "sample",
            token=st,
            timestamp=ts,
            scene_token=token("scene", scene),
            prev=samples[k - 1] if k else "",
            next=samples[k + 1] if k + 1 < n_samples else "",
        )
        for c, ch in enumerate((*rig.names, "LIDAR_TOP")):
            sd_ts = ts + (
                0 if ch == "LIDAR_TOP" else 8000 * (c + 1)
            )  # cameras fire after the lidar
            x, y, yaw = ego_state(
                scene, (sd_ts - FIRST_TIMESTAMP - scene * 10**9) * 1e-6, speed, yaw_rate
            )
            pose = t.add(
                "ego_pose",
                token=token("pose", scene, ch, k),
                timestamp=sd_ts,
                translation=[x, y, 0.0],
                rotation=_yaw_quat(yaw),
            )
            stem = f"{name}__{ch}__{sd_ts}"
            if ch == "LIDAR_TOP":
                fname = f"samples/LIDAR_TOP/{stem}.pcd.bin"
                rng.standard_normal((64, 5)).astype(np.float32).tofile(root / fname)
                h = w = 0
            else:
                fname = f"samples/{ch}/{stem}.jpg"
                (root / "samples" / ch).mkdir(parents=True, exist_ok=True)
                # the crop slides 4 px per keyframe: the scene moves, the flow is non-zero
                img = textures[ch][:, 4 * k : 4 * k + rig.width]
                cv2.imwrite(
                    str(root / fname), cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
                )
                h, w = rig.height, rig.width
            t.add(
                "sample_data",
                token=token("sd", scene, ch, k),
                sample_token=st,
                ego_pose_token=pose,
                calibrated_sensor_token=calib[ch],
                timestamp=sd_ts,
                fileformat="pcd" if ch == "LIDAR_TOP" else "jpg",
                is_key_frame=True,
                height=h,
                width=w,
                filename=fname,
                prev=token("sd", scene, ch, k - 1) if k else "",
                next=token("sd", scene, ch, k + 1) if k + 1 < n_samples else "",
            )
    for a in AGENTS:
        first, last = a.first % n_samples, a.last % n_samples
        anns = [token("ann", scene, a.name, k) for k in range(first, last + 1)]
        inst = token("instance", scene, a.name)
        t.add(
            "instance",
            token=inst,
            category_token=token("category", a.category),
            nbr_annotations=len(anns),
            first_annotation_token=anns[0],
            last_annotation_token=anns[-1],
        )
        for i, k in enumerate(range(first, last + 1)):
            ego = ego_state(scene, k * KEYFRAME_US * 1e-6, speed, yaw_rate)
            x, y, yaw = _agent_pose(a, scene, k, ego)
            t.add(
                "sample_annotation",
                token=anns[i],
                sample_token=samples[k],
                instance_token=inst,
                visibility_token="4",
                attribute_tokens=[token("attribute", a.attribute)] if a.attribute else [],
                translation=[float(x), float(y), a.size[2] / 2],
                size=list(a.size),
                rotation=_yaw_quat(yaw),
                prev=anns[i - 1] if i else "",
                next=anns[i + 1] if i + 1 < len(anns) else "",
                num_lidar_pts=40,
                num_radar_pts=2,
            )


class _MapBuilder:
    """Nodes / lines / polygons of the map expansion JSON, deduplicated by token."""

    def __init__(self):
        self.layers: dict = {
            k: []
            for k in (
                "polygon",
                "line",
                "node",
                "drivable_area",
                "road_segment",
                "road_block",
                "lane",
                "ped_crossing",
                "walkway",
                "stop_line",
                "carpark_area",
                "road_divider",
                "lane_divider",
                "traffic_light",
                "lane_connector",
            )
        }

    def nodes(self, key: str, xy: np.ndarray) -> list[str]:
        toks = [token("node", key, i) for i in range(len(xy))]
        for tk, (x, y) in zip(toks, xy):
            self.layers["node"].append({"token": tk, "x": float(x), "y": float(y)})
        return toks

    def polygon(self, key: str, scene: int, along: tuple, lateral: tuple) -> str:
        """A road-frame rectangle as a polygon record; returns its token."""
        a0, a1 = along
        l0, l1 = lateral
        xy = road_to_world(scene, [a0, a1, a1, a0], [l0, l0, l1, l1])
        tk = token("polygon", key)
        self.layers["polygon"].append(
            {"token": tk, "exterior_node_tokens": self.nodes(key, xy), "holes": []}
        )
        return tk

    def line(self, key: str, scene: int, along: tuple, lateral: float) -> tuple[str, list[str]]:
        xy = road_to_world(scene, np.linspace(*along, 6), np.full(6, lateral))
        tk, nodes = token("line", key), self.nodes(key, xy)
        self.layers["line"].append({"token": tk, "node_tokens": nodes})
        return tk, nodes


def _map_json(n_scenes: int) -> dict:
    b, arclines, connectivity = _MapBuilder(), {}, {}
    L = b.layers
    for s in range(n_scenes):
        da = token("drivable_area", s)
        main = b.polygon(f"{s}/main", s, ROAD_ALONG, (ROAD_RIGHT, ROAD_LEFT))
        cross = b.polygon(f"{s}/cross", s, JUNCTION, (-JUNCTION_HALF_WIDTH, JUNCTION_HALF_WIDTH))
        L["drivable_area"].append({"token": da, "polygon_tokens": [main, cross]})
        segs = [
            (ROAD_ALONG[0], JUNCTION[0], False),
            (*JUNCTION, True),
            (JUNCTION[1], ROAD_ALONG[1], False),
        ]
        for i, (a0, a1, inter) in enumerate(segs):
            lat = (-JUNCTION_HALF_WIDTH, JUNCTION_HALF_WIDTH) if inter else (ROAD_RIGHT, ROAD_LEFT)
            seg = token("road_segment", s, i)
            L["road_segment"].append(
                {
                    "token": seg,
                    "polygon_token": b.polygon(f"{s}/seg{i}", s, (a0, a1), lat),
                    "is_intersection": inter,
                    "drivable_area_token": da,
                }
            )
            if not inter:
                e0, _ = b.line(f"{s}/seg{i}/from", s, (a0, a0 + 1e-3), ROAD_RIGHT)
                e1, _ = b.line(f"{s}/seg{i}/to", s, (a1, a1 + 1e-3), ROAD_RIGHT)
                L["road_block"].append(
                    {
                        "token": token("road_block", s, i),
                        "road_segment_token": seg,
                        "polygon_token": b.polygon(f"{s}/block{i}", s, (a0, a1), lat),
                        "from_edge_line_token": e0,
                        "to_edge_line_token": e1,
                    }
                )
        div, div_nodes = b.line(f"{s}/divider", s, ROAD_ALONG, LANE_DIVIDER)
        segments = [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in div_nodes]
        L["lane_divider"].append(
            {
                "token": token("lane_divider", s),
                "line_token": div,
                "lane_divider_segments": segments,
            }
        )
        for i, (l0, l1, sign) in enumerate(
            ((ROAD_RIGHT, LANE_DIVIDER, 1), (LANE_DIVIDER, ROAD_LEFT, -1))
        ):
            lane = token("lane", s, i)
            e0, _ = b.line(f"{s}/lane{i}/from", s, (ROAD_ALONG[0], ROAD_ALONG[0] + 1e-3), l0)
            e1, _ = b.line(f"{s}/lane{i}/to", s, (ROAD_ALONG[1], ROAD_ALONG[1] + 1e-3), l0)
            L["lane"].append(
                {
                    "token": lane,
                    "polygon_token": b.polygon(f"{s}/lane{i}", s, ROAD_ALONG, (l0, l1)),
                    "lane_type": "CAR",
                    "from_edge_line_token": e0,
                    "to_edge_line_token": e1,
                    "left_lane_divider_segments": segments if sign > 0 else [],
                    "right_lane_divider_segments": segments if sign < 0 else [],
                }
            )
            mid = (l0 + l1) / 2
            a0, a1 = ROAD_ALONG if sign > 0 else ROAD_ALONG[::-1]
            yaw = START_YAW if sign > 0 else START_YAW + np.pi
            p0, p1 = road_to_world(s, a0, mid), road_to_world(s, a1, mid)
            arclines[lane] = [
                {
                    "start_pose": [*map(float, p0), float(yaw)],
                    "end_pose": [*map(float, p1), float(yaw)],
                    "shape": "LSR",
                    "radius": 999.0,
                    "segment_length": [0.0, float(abs(a1 - a0)), 0.0],
                }
            ]
            connectivity[lane] = {"incoming": [], "outgoing": []}
        L["walkway"].append(
            {
                "token": token("walkway", s),
                "polygon_token": b.polygon(f"{s}/walk", s, ROAD_ALONG, WALKWAY),
            }
        )
        L["ped_crossing"].append(
            {
                "token": token("ped_crossing", s),
                "road_segment_token": token("road_segment", s, 0),
                "polygon_token": b.polygon(f"{s}/crossing", s, CROSSING, (ROAD_RIGHT, ROAD_LEFT)),
            }
        )
    return {
        **L,
        "version": "1.3",
        "canvas_edge": list(CANVAS_EDGE),
        "arcline_path_3": arclines,
        "connectivity": connectivity,
    }


def make_nuscenes_fixture(
    root: Path,
    version: str = "v1.0-mini",
    n_scenes: int = 1,
    n_samples: int = 16,
    seed: int = 0,
    image_size: tuple[int, int] = (90, 160),
    ego_speed: float = 5.0,
    ego_yaw_rate: float = 0.0,
) -> Path:
    """Write the fixture under ``root`` and return ``root`` (the devkit's dataroot).

    n_samples keyframes per scene (>= 13 gives a 5-past + 8-future window); scene s is named
    SCENE_NAMES[s] (even s: mini_train / train, odd s: mini_val / val). image_size is (H, W).
    """
    if not 1 <= n_scenes <= len(SCENE_NAMES):
        raise ValueError(f"n_scenes must be in [1, {len(SCENE_NAMES)}], got {n_scenes}")
    if n_samples < 10:
        raise ValueError(f"n_samples must be >= 10 (the agents' tracks need it), got {n_samples}")
    root = Path(root)
    (root / version).mkdir(parents=True, exist_ok=True)
    (root / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    rig = CameraRig.nuscenes_like(*image_size)
    rng = np.random.default_rng(seed)
    t = _Tables()
    sensors = _static_tables(t, rig)
    for s in range(n_scenes):
        _write_scene(t, root, s, n_samples, rig, sensors, rng, ego_speed, ego_yaw_rate)
    mask_file = f"maps/{token('map', LOCATION)}.png"
    cv2.imwrite(str(root / mask_file), np.full((64, 64), 255, np.uint8))
    t.add(
        "map",
        token=token("map", LOCATION),
        log_tokens=[r["token"] for r in t["log"]],
        category="semantic_prior",
        filename=mask_file,
    )
    for name, records in t.items():
        (root / version / f"{name}.json").write_text(json.dumps(records, indent=0))
    (root / "maps" / "expansion" / f"{LOCATION}.json").write_text(json.dumps(_map_json(n_scenes)))
    return root
