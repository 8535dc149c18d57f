"""Look at the embedded world: one PNG with the 6 cameras and the HD map with agents in BEV.

    python -m inmp.world.preview --out world.png --seed 0 [--scenario merge]
        [--weather clear_day] [--steps 30] [--driver expert]

The world is advanced ``--steps`` steps by its ExpertDriver (or ``--driver``, a data driver of
``inmp.world.expert.DRIVERS``) first. Cameras in the nuScenes
layout (front row FL F FR, back row BL B BR); the map has forward up and left on the left,
with the agents (vehicles orange, pedestrians magenta), the ego (green), the route (cyan) and
the camera frusta (yellow).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

import inmp
from inmp.core.boxes import box_corners, footprint
from inmp.core.grid import BevGrid
from inmp.core.rig import CameraRig
from inmp.world.geometry import route_lanes
from inmp.world.hdmap import MAP_CHANNELS, metric_to_pixel, render_hdmap
from inmp.world.render import WEATHERS, render_cameras
from inmp.world.render_geom import world_to_ego_xy

LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
MAP_COLOURS = {
    "drivable": (105, 105, 108),
    "merge_area": (150, 125, 60),
    "sidewalk": (160, 135, 110),
    "lane_lines": (240, 240, 240),
}
CLASS_COLOURS = {inmp.VEHICLE: (255, 150, 40), inmp.PEDESTRIAN: (255, 60, 200)}
EGO_COLOUR, ROUTE_COLOUR, FRUSTUM_COLOUR = (60, 220, 90), (0, 200, 255), (120, 112, 50)
TITLE_H = 16


def titled(img: np.ndarray, title: str) -> np.ndarray:
    """Image [H, W, 3] with a black title bar on top."""
    bar = np.zeros((TITLE_H, img.shape[1], 3), np.uint8)
    cv2.putText(
        bar, title, (4, TITLE_H - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
    )
    return np.concatenate([bar, img], 0)


def camera_mosaic(images: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """[C, H, W, 3] camera images -> nuScenes layout mosaic [2 (H + title), 3 W, 3]."""
    by_name = dict(zip(names, images))
    rows = [np.concatenate([titled(by_name[n], n) for n in row], 1) for row in LAYOUT]
    return np.concatenate(rows, 0)


def map_image(
    hd_map: np.ndarray,
    grid: BevGrid,
    agents: dict,
    ego_state: np.ndarray,
    route: np.ndarray | None,
    rig: CameraRig,
    frustum_m: float = 12.0,
) -> np.ndarray:
    """HD map [M, X, Y] + agents, ego, route and frusta -> RGB [X, Y, 3], forward up, left left."""
    img = np.full(grid.shape + (3,), 30, np.uint8)
    for name in ("drivable", "merge_area", "sidewalk", "lane_lines"):
        img[hd_map[MAP_CHANNELS.index(name)] > 0.5] = MAP_COLOURS[name]
    shift = 2
    for k, t in zip(rig.intrinsics, rig.cam_to_ego):
        half = np.arctan(rig.width / 2 / k[0, 0])
        yaw = np.arctan2(t[1, 2], t[0, 2])
        ends = [
            t[:2, 3] + frustum_m * np.array([np.cos(yaw + s * half), np.sin(yaw + s * half)])
            for s in (-1, 1)
        ]
        pts = metric_to_pixel(np.stack([ends[0], t[:2, 3], ends[1]]), grid, shift)
        cv2.polylines(img, [pts], False, FRUSTUM_COLOUR, 1, cv2.LINE_AA, shift)
    for lane in [] if route is None else route_lanes(route):
        if len(lane) > 1:
            pts = metric_to_pixel(world_to_ego_xy(lane, ego_state), grid, shift)
            cv2.polylines(img, [pts], False, ROUTE_COLOUR, 1, cv2.LINE_AA, shift)
    states = np.asarray(agents["states"], float)
    xy = world_to_ego_xy(states[:, :2], ego_state)
    size = np.asarray(agents["size"], float)
    corners = box_corners(footprint(*xy.T, size[:, 1], size[:, 0], states[:, 2] - ego_state[2]))
    for a in range(len(states)):
        colour = EGO_COLOUR if a == 0 else CLASS_COLOURS.get(int(agents["cls"][a]), (255, 255, 255))
        cv2.fillConvexPoly(
            img, metric_to_pixel(corners[a], grid, shift), colour, cv2.LINE_AA, shift
        )
        nose = metric_to_pixel(np.stack([xy[a], corners[a, :2].mean(0)]), grid, shift)
        cv2.line(img, tuple(nose[0]), tuple(nose[1]), (0, 0, 0), 1, cv2.LINE_AA, shift)
    return np.ascontiguousarray(img[::-1, ::-1])


def compose(
    images: np.ndarray,
    hd_map: np.ndarray,
    grid: BevGrid,
    agents: dict,
    ego_state: np.ndarray,
    route: np.ndarray | None,
    rig: CameraRig,
    title: str,
) -> np.ndarray:
    """Cameras mosaic next to the BEV map (scaled to the mosaic's height), RGB."""
    cams = camera_mosaic(images, rig.names)
    bev = map_image(hd_map, grid, agents, ego_state, route, rig)
    side = cams.shape[0] - TITLE_H
    bev = titled(cv2.resize(bev, (side, side), interpolation=cv2.INTER_NEAREST), title)
    return np.concatenate([cams, bev], 1)


def main(argv: list[str] | None = None) -> Path:
    """``python -m inmp.world.preview``: write the preview PNG of one world state; its path."""
    from inmp.world.expert import DRIVERS
    from inmp.world.sim import World, WorldConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", default="merge")
    ap.add_argument("--weather", default="clear_day", choices=tuple(WEATHERS))
    ap.add_argument("--steps", type=int, default=30, help="driver steps before the snapshot")
    ap.add_argument("--driver", default="expert", choices=tuple(DRIVERS))
    ap.add_argument("--scale", type=float, default=1.0, help="upscale of the written PNG")
    args = ap.parse_args(argv)
    world = World(WorldConfig(scenario=args.scenario), seed=args.seed)
    driver = DRIVERS[args.driver](world)
    for _ in range(args.steps):
        if world.status()["done"]:
            break
        world.step(*driver.act())
    rig, grid = CameraRig.nuscenes_like(), BevGrid()
    agents, ego = world.agents(), world.ego_state()
    images = render_cameras(world.road, agents, ego, rig, args.weather)
    hd_map = render_hdmap(world.road, ego, grid)
    title = (
        f"{args.scenario} seed {args.seed} t={world.t:.1f}s {args.weather} cmd {world.command()}"
        + ("" if args.driver == "expert" else f" {args.driver}")
    )
    img = compose(images, hd_map, grid, agents, ego, world.planner_route, rig, title)
    img = cv2.resize(img, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {args.out}")
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")
    return args.out


if __name__ == "__main__":
    main()
