"""Driving N closed-loop episodes in parallel and recording what ``ClosedLoopStats`` needs.

Episode i runs world config ``world_cfgs[i % len(world_cfgs)]`` with seed ``seeds[i]`` (seeds
should be held out from every data split). Workers are spawn processes (safe with torch and
OpenCV threads), one torch / OpenCV thread each; each builds its policy from the picklable
factory once (a network policy loads its checkpoint there) and reuses it across its episodes.

Outcome (paper §4.3, from ``World.status()`` after the last step): success = goal reached
before the time limit with no collision and without leaving the road; an episode that stops
for any other reason than goal / collision / offroad is a timeout (the World's duration_s or
``max_steps``). Right-lane time counts the steps after which ``World.on_route()`` holds.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from inmp.closed_loop.policies import Policy
from inmp.world.sim import World, WorldConfig

_POLICIES: dict = {}  # per process: factory -> built policy (checkpoint loaded once)


def _policy(factory: Callable[[], Policy]) -> Policy:
    try:
        hash(factory)
    except TypeError:  # an unhashable factory: build every time
        return factory()
    if factory not in _POLICIES:
        _POLICIES[factory] = factory()
    return _POLICIES[factory]


def drive(
    world: World,
    policy: Policy,
    max_steps: int | None = None,
    on_step: Callable[[World, Policy], None] | None = None,
) -> dict:
    """Run one episode of ``policy`` in ``world`` until done (or ``max_steps``); the record."""
    policy.reset(world)
    steps, on_route, t = 0, 0, time.perf_counter()
    if on_step is not None:
        on_step(world, policy)
    while not world.status()["done"] and (max_steps is None or steps < max_steps):
        acc, steer = policy.act(world)
        world.step(acc, steer)
        steps += 1
        on_route += bool(world.on_route())
        if on_step is not None:
            on_step(world, policy)
    st = world.status()
    ego = world.ego_state()
    failed = st["collision"] or st["offroad"]
    return {
        "success": bool(st["goal"] and not failed),
        "collision": bool(st["collision"]),
        "offroad": bool(st["offroad"]),
        "timeout": not (st["goal"] or failed),
        "goal": bool(st["goal"]),
        "on_route_time": on_route * world.dt,
        "drive_time": steps * world.dt,
        "plan_times": list(policy.plan_times),
        "net_times": list(policy.net_times),
        "flow_times": list(policy.flow_times),
        "render_times": list(policy.render_times),
        "steps": steps,
        "seed": world.seed,
        "scenario": world.cfg.scenario,
        "policy": policy.name,
        "perception": policy.perception,
        "planner_mode": policy.planner_mode,
        "warmup_s": float(getattr(policy, "warmup_s", 0.0)),
        "final_x": float(ego[0]),
        "mean_speed": float(ego[0] - world.layout.ego_start[0]) / max(steps * world.dt, 1e-9),
        "wall_time": time.perf_counter() - t,
        "world": asdict(world.cfg),
    }


def run_one(
    factory: Callable[[], Policy],
    cfg: WorldConfig,
    seed: int,
    max_steps: int | None = None,
    video_path: str | None = None,
) -> dict:
    """One episode in this process (pool job); writes an mp4 to ``video_path`` if given."""
    policy = _policy(factory)
    world = World(cfg, seed)
    if video_path is None:
        return drive(world, policy, max_steps)
    from inmp.closed_loop.video import EpisodeVideo

    with EpisodeVideo(video_path) as video:
        rec = drive(world, policy, max_steps, on_step=video.add)
    return {**rec, "video": str(video_path)}


def _init_worker() -> None:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def run_closed_loop(
    policy_factory: Callable[[], Policy],
    world_cfgs: Sequence[WorldConfig],
    seeds: Sequence[int],
    workers: int = 1,
    max_steps: int | None = None,
    video_seed: int | None = None,
    video_dir: str | Path = ".",
    video_suffix: str = "",
) -> list[dict]:
    """Episode records (see ``drive``) for every seed, in seed order.

    policy_factory: picklable, hashable callable returning a fresh Policy (e.g. PolicySpec).
    workers <= 1 runs in this process. video_seed: that episode is also written to
    ``video_dir/episode_<seed><video_suffix>.mp4`` (the suffix keeps the videos of different
    evaluation modes of one run dir apart, e.g. ``_gt``).
    """
    if not world_cfgs:
        raise ValueError("run_closed_loop needs at least one world config")
    seeds = [int(s) for s in seeds]
    jobs = []
    for i, seed in enumerate(seeds):
        video = (
            str(Path(video_dir) / f"episode_{seed}{video_suffix}.mp4")
            if seed == video_seed
            else None
        )
        jobs.append((policy_factory, world_cfgs[i % len(world_cfgs)], seed, max_steps, video))
    out: list[dict | None] = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="closed loop", unit="ep", dynamic_ncols=True)
    try:
        if workers <= 1:
            _init_worker()
            for i, job in enumerate(jobs):
                out[i] = _checked(run_one, job)
                bar.update(1)
        else:
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(
                min(workers, len(jobs)), mp_context=ctx, initializer=_init_worker
            ) as pool:
                futs = {pool.submit(run_one, *job): i for i, job in enumerate(jobs)}
                for fut in as_completed(futs):
                    i = futs[fut]
                    try:
                        out[i] = fut.result()
                    except Exception as exc:
                        raise RuntimeError(
                            f"closed-loop episode seed={seeds[i]} failed: "
                            f"{type(exc).__name__}: {exc}"
                        ) from exc
                    bar.update(1)
                    bar.set_postfix(SR=f"{np.mean([o['success'] for o in out if o]):.2f}")
    finally:
        bar.close()
    return out  # type: ignore[return-value]


def _checked(fn: Callable, job: tuple) -> dict:
    try:
        return fn(*job)
    except Exception as exc:
        raise RuntimeError(
            f"closed-loop episode seed={job[2]} failed: {type(exc).__name__}: {exc}"
        ) from exc
