"""Speed of the embedded world's renderer: ms per 6-camera frame (352x128) and per HD map.

    python benchmarks/bench_render.py [--frames 30] [--scenario merge]

Scene: the real simulator (inmp.world.sim) after a few steps. Times are process CPU time per
call on one core (the machine is shared; wall time is printed as well). The design target
(a numpy prototype measured before this renderer): ~48 ms per 6 cameras, ~6 ms per 200x200 map.
"""

from __future__ import annotations

import argparse
import time

import cv2

from inmp.core.grid import BevGrid
from inmp.core.rig import CameraRig
from inmp.world.hdmap import render_hdmap
from inmp.world.render import render_cameras
from inmp.world.sim import World, WorldConfig


def timed(fn, n: int) -> tuple[float, float]:
    """(cpu ms, wall ms) per call of fn, after one warm-up call."""
    fn()
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        fn()
    return (time.process_time() - c0) / n * 1e3, (time.perf_counter() - w0) / n * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--scenario", default="merge")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    world = World(WorldConfig(scenario=args.scenario), seed=0)
    for _ in range(20):
        world.step(0.0, 0.0)
    agents, ego, road = world.agents(), world.ego_state(), world.road
    rig, grid = CameraRig.nuscenes_like(128, 352), BevGrid()
    print(f"scene: {args.scenario}, {len(agents['ids'])} agents, {len(road.lanes)} lanes")
    for weather in ("clear_day", "rain_sunset"):
        cpu, wall = timed(lambda: render_cameras(road, agents, ego, rig, weather), args.frames)
        print(
            f"render_cameras 6x128x352 {weather:12s}: {cpu:6.1f} ms cpu  {wall:6.1f} ms wall  "
            "(prototype ~48 ms)"
        )
    cpu, wall = timed(lambda: render_hdmap(road, ego, grid), args.frames * 3)
    print(
        f"render_hdmap   {grid.nx}x{grid.ny}              : {cpu:6.1f} ms cpu  "
        f"{wall:6.1f} ms wall  (prototype ~6 ms)"
    )


if __name__ == "__main__":
    main()
