"""mp4 of a closed-loop episode: the front camera over a BEV of the scene and the planner's view.

BEV (ego-centred, heading up, 0.2 m/px): road, merge areas and sidewalks, the route (yellow),
every agent's true box (its body colour; the ego white), and from the policy's last planning
step its detections (green outlines), actor predictions (cyan) and the plan tau_0* (red). The
front camera is rendered at 480x176 with the episode's weather. Drawn with OpenCV directly;
written with ``cv2.VideoWriter`` (mp4v) at the simulation rate.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from inmp.closed_loop.policies import Policy
from inmp.core.boxes import box_corners, footprint
from inmp.core.rig import CameraRig
from inmp.world.geometry import route_lanes
from inmp.world.render import render_cameras
from inmp.world.sim import World

WIDTH, BEV_H, CAM_H = 480, 480, 176
RES = 0.2  # [m / px]
EGO_ROW = 0.65  # ego's row, as a fraction of the BEV height (more road ahead)
COLORS = {
    "bg": (40, 70, 40),
    "road": (75, 75, 78),
    "merge": (95, 85, 60),
    "side": (130, 125, 118),
    "line": (200, 200, 200),
    "route": (240, 210, 40),
    "det": (60, 230, 60),
    "pred": (60, 210, 230),
    "plan": (235, 50, 50),
    "text": (255, 255, 255),
}  # RGB


def _front_rig() -> CameraRig:
    full = CameraRig.nuscenes_like(CAM_H, WIDTH)
    return CameraRig(full.names[:1], full.intrinsics[:1], full.cam_to_ego[:1], CAM_H, WIDTH)


class BevCanvas:
    """World -> pixel transform of a BEV centred on pose (x, y, yaw), heading up."""

    def __init__(self, pose: np.ndarray):
        self.pose = np.asarray(pose[:3], np.float64)
        self.img = np.empty((BEV_H, WIDTH, 3), np.uint8)
        self.img[:] = COLORS["bg"]

    def px(self, xy: np.ndarray) -> np.ndarray:
        """World points [..., 2] -> int32 pixel (col, row) [..., 2]."""
        c, s = np.cos(self.pose[2]), np.sin(self.pose[2])
        d = np.asarray(xy, np.float64) - self.pose[:2]
        fx, fy = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
        return (
            np.stack([WIDTH / 2 - fy / RES, BEV_H * EGO_ROW - fx / RES], -1)
            .round()
            .astype(np.int32)
        )

    def poly(self, xy: np.ndarray, color: tuple, filled: bool = True, thickness: int = 1) -> None:
        pts = self.px(xy)[None]
        if filled:
            cv2.fillPoly(self.img, pts, color, cv2.LINE_AA)
        else:
            cv2.polylines(self.img, pts, True, color, thickness, cv2.LINE_AA)

    def line(self, xy: np.ndarray, color: tuple, thickness: int = 2, dots: bool = False) -> None:
        pts = self.px(xy)
        cv2.polylines(self.img, [pts], False, color, thickness, cv2.LINE_AA)
        if dots:
            for p in pts:
                cv2.circle(self.img, (int(p[0]), int(p[1])), 3, color, -1, cv2.LINE_AA)

    def boxes(self, boxes: np.ndarray, colors, filled: bool = True) -> None:
        """Boxes [N, >=5] (``inmp.core.boxes.BOX_FIELDS``) in one colour or [N, 3] colours."""
        if len(boxes) == 0:
            return
        for k, corners in enumerate(box_corners(np.asarray(boxes, np.float64))):
            col = colors if isinstance(colors, tuple) else tuple(int(c) for c in colors[k])
            self.poly(corners, col, filled, 2)


def _lane_polygon(centre: np.ndarray, width: float) -> np.ndarray:
    d = np.gradient(centre, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([centre + n * width / 2, (centre - n * width / 2)[::-1]])


def draw_frame(world: World, policy: Policy, rig: CameraRig | None = None) -> np.ndarray:
    """One RGB frame [CAM_H + BEV_H, WIDTH, 3] uint8 of the current world state."""
    ego = world.ego_state()
    agents = world.agents()
    cv = BevCanvas(ego)
    road = world.road
    for q in road.sidewalks:
        cv.poly(q, COLORS["side"])
    for lane in road.lanes:
        cv.poly(_lane_polygon(np.asarray(lane.centreline, np.float64), lane.width), COLORS["road"])
    for q in road.merge_areas:
        cv.poly(q, COLORS["merge"])
    for lane in road.lanes:
        cv.line(np.asarray(lane.centreline), COLORS["line"], 1)
    for lane in route_lanes(world.planner_route):  # the route the planner gets
        cv.line(lane, COLORS["route"], 1)
    st, size = agents["states"], agents["size"]
    boxes = footprint(st[:, 0], st[:, 1], size[:, 1], size[:, 0], st[:, 2])
    colors = agents["color"].copy()
    colors[0] = (255, 255, 255)
    cv.boxes(boxes, colors)
    ov = policy.overlay()
    if "det_boxes" in ov:
        d = ov["det_boxes"]
        cv.boxes(d, COLORS["det"], False)
    for traj, ok in zip(ov.get("predictions", []), ov.get("pred_valid", [])):
        if ok:
            cv.line(traj, COLORS["pred"], 1)
    if "plan" in ov:
        cv.line(np.concatenate([ego[None, :2], ov["plan"][:, :2]]), COLORS["plan"], 2, dots=True)
    s = world.status()
    flags = " ".join(k for k in ("collision", "offroad", "goal") if s[k])
    text = f"{policy.name}  t={world.t:4.1f}s  v={np.hypot(ego[3], ego[4]):4.1f}m/s  {flags}"
    cv2.putText(
        cv.img, text, (8, BEV_H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, COLORS["text"], 1, cv2.LINE_AA
    )
    weather = getattr(getattr(policy, "observer", None), "weather", "clear_day")
    cam = render_cameras(road, agents, ego, rig or _front_rig(), weather)[0]
    return np.concatenate([cam, cv.img], 0)


class EpisodeVideo:
    """Context manager: ``add(world, policy)`` appends a frame; the mp4 is closed on exit."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rig, self.writer = _front_rig(), None

    def add(self, world: World, policy: Policy) -> None:
        frame = draw_frame(world, policy, self.rig)
        if self.writer is None:
            self.writer = cv2.VideoWriter(
                str(self.path),
                cv2.VideoWriter_fourcc(*"mp4v"),
                float(world.cfg.sim_hz),
                (frame.shape[1], frame.shape[0]),
            )
            if not self.writer.isOpened():
                raise RuntimeError(f"cv2.VideoWriter cannot write {self.path} (mp4v codec)")
        self.writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))

    def __enter__(self) -> "EpisodeVideo":
        return self

    def __exit__(self, *exc) -> None:
        if self.writer is not None:
            self.writer.release()
