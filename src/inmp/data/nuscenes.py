"""nuScenes as a source of ``inmp.core.sample.Sample`` windows, through the official devkit.

Windows. A sample is a keyframe t0 (2 Hz) with ``past - 1`` keyframes before it and ``future``
after it in the same scene (2 s / 4 s for 5 / 8). Keyframes too close to a scene's start or
end are skipped (not padded): the ego's past images and its future trajectory have no valid
mask in the contract, and inventing them would teach the planner wrong targets. Agents enter
and leave inside a window; their missing keyframes are False in agent_past_valid /
agent_future_valid.

Frames. Everything is in the t0 ego frame. nuScenes' ego frame (x forward, y left, z up, at
the rear axle) is moved forward by ``ego_centre_offset`` m to the vehicle's centre, as the
contract asks (ST-P3 / UniAD put the Zoe's centre 0.5 + 0.986 m ahead of the rear axle). The
reference pose of a keyframe is LIDAR_TOP's ego pose (as the devkit's detection eval); the
cameras' calibrations are already OpenCV-style camera -> ego.

Labels. Classes as FIERY / ST-P3 for "vehicle" (every ``vehicle.*`` category: car, truck,
bus, trailer, construction, emergency, motorcycle, bicycle) and as the devkit's detection
challenge for "pedestrian" (``human.pedestrian.*`` but stroller, wheelchair and personal
mobility); all other categories are dropped. Velocities come from ``NuScenes.box_velocity``
(global, rotated into the t0 frame; NaN -> 0).

Planning inputs. nuScenes has no route: the route is the ego's own future path, extended
straight along its last heading, resampled like the synthetic route. The command is the
nuScenes convention (as VAD / UniAD): "left" / "right" if the ego's lateral displacement at
the last future step exceeds ``command_threshold`` m, else "follow". Ego speed is the
displacement between the previous and the t0 keyframe over their time difference (past only).
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import torch
from pyquaternion import Quaternion

from inmp import PEDESTRIAN, VEHICLE
from inmp.core.grid import BevGrid
from inmp.core.rig import CameraRig
from inmp.core.sample import CAMERA_NAMES, COMMANDS, ContractError, Sample, numpy_to_sample
from inmp.data.nuscenes_map import DEFAULT_LAYERS, MapRaster, load_nuscenes_map
from inmp.data.windows import WindowConfig, resample_routes, select_agents, wrap

TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
_NOT_PEDESTRIAN = (
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "human.pedestrian.personal_mobility",
)


def category_to_class(name: str) -> int:
    """nuScenes category name -> inmp.VEHICLE / inmp.PEDESTRIAN, or 0 (dropped)."""
    if name.startswith("vehicle."):
        return VEHICLE
    if name.startswith("human.pedestrian.") and name not in _NOT_PEDESTRIAN:
        return PEDESTRIAN
    return 0


def check_dataroot(dataroot: str | Path, version: str) -> Path:
    """Raise FileNotFoundError naming what is missing from a nuScenes dataroot."""
    root = Path(dataroot)
    layout = (
        f"{version}/ (the 13 JSON tables), samples/CAM_*/ (images) and maps/ "
        "(map masks, expansion/)"
    )
    if not root.is_dir():
        raise FileNotFoundError(
            f"data.nuscenes.dataroot {str(root)!r} does not exist; it must hold "
            f"{layout} (set NUSCENES_ROOT or data.nuscenes.dataroot=...)"
        )
    if not (root / version).is_dir():
        raise FileNotFoundError(
            f"data.nuscenes.version: {root / version} does not exist; {root} must hold {layout}"
        )
    for t in TABLES:
        if not (root / version / f"{t}.json").is_file():
            raise FileNotFoundError(
                f"nuScenes table {root / version / (t + '.json')} is missing "
                f"(a {version} download has all 13: {', '.join(TABLES)})"
            )
    return root


@functools.lru_cache(maxsize=2)
def load_nuscenes(dataroot: str, version: str):
    """The devkit database, loaded once per (dataroot, version) per process (train + val share
    it)."""
    from nuscenes.nuscenes import NuScenes

    check_dataroot(dataroot, version)
    return NuScenes(version=version, dataroot=str(dataroot), verbose=False)


def split_scenes(version: str, split: str) -> list[str]:
    """Scene names of a devkit split; "train"/"val" on a v1.0-mini version mean
    mini_train/mini_val."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    if version.endswith("mini") and split in ("train", "val"):
        split = f"mini_{split}"
    if split not in splits:
        raise ValueError(
            f"data.split {split!r} is not a nuScenes split; choose from {sorted(splits)}"
        )
    return splits[split]


def pose_matrix(rec: dict) -> np.ndarray:
    """A devkit record with translation + rotation (w, x, y, z) -> [4, 4] float64."""
    t = np.eye(4)
    t[:3, :3] = Quaternion(rec["rotation"]).rotation_matrix
    t[:3, 3] = rec["translation"]
    return t


def xyyaw(m: np.ndarray) -> np.ndarray:
    """[..., 4, 4] poses -> [..., 3] (x, y, yaw of the x axis)."""
    return np.stack([m[..., 0, 3], m[..., 1, 3], np.arctan2(m[..., 1, 0], m[..., 0, 0])], -1)


class NuScenesDataset(torch.utils.data.Dataset):
    """nuScenes windows as validated ``Sample``s (see the module docstring for the conventions).

    dataroot/version/split: devkit layout and split name (train, val, mini_train, ...);
    image_size: [H, W] of the stored images (resized with cv2, K rescaled); grid: BevGrid kwargs;
    max_agents / past / future / route_points / route_spacing / agent_margin: as the synthetic
    source (``inmp.data.windows.WindowConfig``); flow: add DIS backward flow (teacher);
    map_layers: hd_map channels (``inmp.data.nuscenes_map``); min_visibility: keep annotations
    whose visibility token is >= this (1 keeps all, FIERY uses 2); window: WindowConfig kwargs
    (the datamodule's ``data.window``), overriding the single arguments; splits: maps the
    datamodule's split names to devkit ones (e.g. {"test": "val"}; unnamed ones pass through);
    images: false serves blank cameras without reading them (planners that read none).
    """

    def __init__(
        self,
        dataroot: str,
        version: str = "v1.0-trainval",
        split: str = "train",
        image_size: tuple[int, int] = (128, 352),
        grid: dict | None = None,
        max_agents: int = 32,
        past: int = 5,
        future: int = 8,
        flow: bool = False,
        flow_preset: str = "ultrafast",
        map_layers: tuple[str, ...] = DEFAULT_LAYERS,
        route_points: int = 20,
        route_spacing: float = 3.0,
        agent_margin: float = 2.0,
        command_threshold: float = 2.0,
        ego_centre_offset: float = 1.5,
        ego_size: tuple[float, float] = (1.85, 4.084),
        min_visibility: int = 1,
        window: dict | None = None,
        splits: dict | None = None,
        images: bool = True,
    ):
        self.dataroot, self.version = str(dataroot), version
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.images = bool(images)
        self.grid = BevGrid(**(grid or {}))
        self.window = WindowConfig(
            **{
                "past": past,
                "future": future,
                "max_agents": max_agents,
                "route_points": route_points,
                "route_spacing": route_spacing,
                "agent_margin": agent_margin,
                **(window or {}),
            }
        )
        past, future = self.window.past, self.window.future
        self.flow, self.flow_preset, self.map_layers = bool(flow), flow_preset, tuple(map_layers)
        self.command_threshold, self.min_visibility = command_threshold, int(min_visibility)
        self.ego_size = np.asarray(ego_size, np.float32)
        self.centre = np.eye(4)
        self.centre[0, 3] = ego_centre_offset
        scenes = set(split_scenes(version, (splits or {}).get(split, split)))
        self.nusc = load_nuscenes(self.dataroot, version)
        self.windows: list[
            list[str]
        ] = []  # per window: the past + future sample tokens, t0 at past-1
        for scene in self.nusc.scene:
            if scene["name"] in scenes:
                tokens = self._scene_samples(scene)
                span = past + future
                self.windows += [tokens[k : k + span] for k in range(len(tokens) - span + 1)]
        if not self.windows:
            raise ValueError(
                f"nuScenes {version} split {split!r} at {dataroot} has no scene with "
                f"{past + future} keyframes (the split's scenes are not in this version?)"
            )
        self._tracks: dict[str, dict[str, str]] = {}  # instance -> sample -> annotation
        for ann in self.nusc.sample_annotation:
            self._tracks.setdefault(ann["instance_token"], {})[ann["sample_token"]] = ann["token"]
        # built here, not lazily, so DataLoader workers inherit them (a map JSON takes seconds to
        # parse)
        self._maps = {
            loc: MapRaster(load_nuscenes_map(self.dataroot, loc), self.map_layers, self.grid)
            for loc in sorted({self._location(w[0]) for w in self.windows})
        }

    def _scene_samples(self, scene: dict) -> list[str]:
        """The scene's keyframe tokens in time order; checks that each has the 6 cameras."""
        out, tok = [], scene["first_sample_token"]
        while tok:
            rec = self.nusc.get("sample", tok)
            missing = [c for c in CAMERA_NAMES if c not in rec["data"]]
            if missing or "LIDAR_TOP" not in rec["data"]:
                raise ContractError(
                    f"nuScenes sample {tok} of {scene['name']} lacks {missing or ['LIDAR_TOP']}; "
                    f"the rig must have exactly {len(CAMERA_NAMES)} cameras "
                    f"({', '.join(CAMERA_NAMES)}) and LIDAR_TOP"
                )
            out.append(tok)
            tok = rec["next"]
        return out

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, idx: int) -> Sample:
        tokens = self.windows[idx]
        t = self.window.past
        samples = [self.nusc.get("sample", s) for s in tokens]
        world_from_ego = np.stack([self._ego_pose(s) for s in samples])  # [T+F, 4, 4]
        ego_from_world = np.linalg.inv(world_from_ego[t - 1])
        rel = ego_from_world @ world_from_ego
        rel[t - 1] = np.eye(4)
        images, intrinsics, cam_to_ego = self._cameras(samples[:t])
        d = {
            "images": images,
            "intrinsics": intrinsics,
            "cam_to_ego": cam_to_ego,
            "ego_past_poses": rel[:t],
            "hd_map": self._maps[self._location(tokens[t - 1])].render(world_from_ego[t - 1]),
            **self._agents(tokens, ego_from_world),
            **self._ego(samples, rel),
        }
        if self.flow:
            d["flow"] = self._flow(samples[0], images)
        scene = self.nusc.get("scene", samples[t - 1]["scene_token"])["name"]
        meta = {
            "source": "nuscenes",
            "episode": scene,
            "t0": tokens[t - 1],
            "sample_token": tokens[t - 1],
        }
        return numpy_to_sample(d, meta).validate()

    def _ego_pose(self, sample: dict) -> np.ndarray:
        """world <- t ego-centre frame [4, 4], from LIDAR_TOP's ego pose."""
        sd = self.nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        return pose_matrix(self.nusc.get("ego_pose", sd["ego_pose_token"])) @ self.centre

    def _cameras(self, samples: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """images [T, C, 3, H, W] uint8 RGB resized; K [C, 3, 3] rescaled; cam_to_ego [C, 4, 4]
        (t0's rig)."""
        h, w = self.image_size
        images = np.stack([[self._image(s["data"][c]) for c in CAMERA_NAMES] for s in samples])
        ks, ts = [], []
        for c in CAMERA_NAMES:
            sd = self.nusc.get("sample_data", samples[-1]["data"][c])
            cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            rig = CameraRig(
                (c,),
                np.asarray(cs["camera_intrinsic"])[None],
                pose_matrix(cs)[None],
                sd["height"],
                sd["width"],
            ).rescaled(h, w)
            ks.append(rig.intrinsics[0])
            ts.append(np.linalg.inv(self.centre) @ rig.cam_to_ego[0])
        return images, np.stack(ks), np.stack(ts)

    def _image(self, sd_token: str) -> np.ndarray:
        if not self.images:
            return np.zeros((3, *self.image_size), np.uint8)
        path = self.nusc.get_sample_data_path(sd_token)
        bgr = cv2.imread(path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(
                f"nuScenes image {path} is missing or unreadable (samples/ incomplete?)"
            )
        h, w = self.image_size
        if bgr.shape[:2] != (h, w):
            bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)

    def _location(self, sample_token: str) -> str:
        scene = self.nusc.get("scene", self.nusc.get("sample", sample_token)["scene_token"])
        return self.nusc.get("log", scene["log_token"])["location"]

    def _agents(self, tokens: list[str], ego_from_world: np.ndarray) -> dict[str, np.ndarray]:
        """agent_boxes / cls / valid and past / future tracks of the agents annotated at t0."""
        cfg, t = self.window, self.window.past
        anns = [
            self.nusc.get("sample_annotation", a)
            for a in self.nusc.get("sample", tokens[t - 1])["anns"]
        ]
        anns = [
            a
            for a in anns
            if category_to_class(a["category_name"])
            and int(a["visibility_token"] or 0) >= self.min_visibility
        ]
        poses = (
            np.stack([ego_from_world @ pose_matrix(a) for a in anns])
            if anns
            else np.zeros((0, 4, 4))
        )
        # select_agents skips row 0 (the synthetic source's ego): prepend a placeholder
        xy = np.concatenate([np.zeros((1, 2)), poses[:, :2, 3]])
        sel = (
            select_agents(xy, np.ones(len(xy), bool), self.grid, cfg.agent_margin, cfg.max_agents)
            - 1
        )
        n, k = cfg.max_agents, len(sel)
        boxes = np.zeros((n, 7))
        cls = np.zeros(n, np.int64)
        track = np.zeros((n, len(tokens), 3))
        valid = np.zeros((n, len(tokens)), bool)
        for r, i in enumerate(sel):
            a = anns[i]
            vel = self.nusc.box_velocity(a["token"])
            vel = ego_from_world[:2, :3] @ np.nan_to_num(vel, nan=0.0)
            boxes[r] = [*xyyaw(poses[i])[:2], a["size"][0], a["size"][1], xyyaw(poses[i])[2], *vel]
            cls[r] = category_to_class(a["category_name"])
            inst = self._tracks[a["instance_token"]]
            for j, s in enumerate(tokens):
                if s in inst:
                    track[r, j] = xyyaw(
                        ego_from_world @ pose_matrix(self.nusc.get("sample_annotation", inst[s]))
                    )
                    valid[r, j] = True
        return {
            "agent_boxes": boxes,
            "agent_cls": cls,
            "agent_valid": np.arange(n) < k,
            "agent_past": track[:, :t],
            "agent_past_valid": valid[:, :t],
            "agent_future": track[:, t:],
            "agent_future_valid": valid[:, t:],
        }

    def _ego(self, samples: list[dict], rel: np.ndarray) -> dict[str, np.ndarray]:
        """ego_past / ego_future / speed / size / route / command from the keyframe poses."""
        cfg, t = self.window, self.window.past
        traj = xyyaw(rel)
        traj[:, 2] = wrap(traj[:, 2])
        speed = 0.0
        if t >= 2:
            dt = (samples[t - 1]["timestamp"] - samples[t - 2]["timestamp"]) * 1e-6
            speed = float(np.linalg.norm(traj[t - 1, :2] - traj[t - 2, :2]) / max(dt, 1e-3))
        future = traj[t:]
        last = future[-1]
        reach = cfg.route_points * cfg.route_spacing
        tip = last[:2] + reach * np.array([np.cos(last[2]), np.sin(last[2])])
        route = resample_routes(  # one lane: the path itself, repeated to route_branches
            np.vstack([np.zeros(2), future[:, :2], tip]),
            cfg.route_points,
            cfg.route_spacing,
            cfg.route_branches,
        )
        lateral = last[1]
        command = (
            COMMANDS.index("left")
            if lateral > self.command_threshold
            else COMMANDS.index("right")
            if lateral < -self.command_threshold
            else COMMANDS.index("follow")
        )
        return {
            "ego_past": traj[:t],
            "ego_future": future,
            "ego_speed": np.array(speed),
            "ego_size": self.ego_size,
            "route": route,
            "command": np.array(command),
        }

    def _flow(self, first: dict, images: np.ndarray) -> np.ndarray:
        """Backward DIS flow [T, C, 2, H, W]; frame 0 uses the keyframe before the window (zero at
        a scene start)."""
        from inmp.data.flow import backward_flow

        prev = None
        if first["prev"]:
            before = self.nusc.get("sample", first["prev"])
            prev = np.stack([self._image(before["data"][c]) for c in CAMERA_NAMES])
        out = np.zeros((len(images), len(CAMERA_NAMES), 2, *self.image_size), np.float32)
        hwc = images.transpose(0, 1, 3, 4, 2)
        for k in range(len(images)):
            for c in range(len(CAMERA_NAMES)):
                if k > 0 or prev is not None:
                    p = hwc[k - 1, c] if k > 0 else prev[c].transpose(1, 2, 0)
                    out[k, c] = backward_flow(
                        np.ascontiguousarray(hwc[k, c]), np.ascontiguousarray(p), self.flow_preset
                    )
        return out
