"""DAgger windows (Ross et al., AISTATS 2011) for the SDV's cheap energies: the SDV drives
closed-loop episodes, and at its planning steps a copy of the world is handed to the privileged
expert for the window's future (4 s), which is the window's label.

Why: fitted on the expert's windows alone, the SDV's cheap energies (``inmp.jobs.sdv_prior``)
buy plan L2 but lose the closed loop at 32 cars, as collisions in the merge zone: the expert's
windows never show the states a learned SDV drifts into (closing on a main-lane car it cannot
merge in front of). The windows here are exactly those states. Each keeps the SDV's node,
route, past and GT actors as ``window_geometry`` cuts a stored window, and the actor nodes the
SDV planned against at that t0 (``det_*``: its detections), so a fit reads them as it reads the
expert's (docs/results.md, "DAgger for the SDV's cheap energies").
Beyond the paper (it trains on its logged windows only).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np
import torch

from inmp.closed_loop.policies import Policy
from inmp.core.grid import BevGrid
from inmp.core.rig import CameraRig
from inmp.core.sample import collate
from inmp.data.synthetic import assemble_sample
from inmp.data.windows import WindowConfig, step_ratio, window_geometry
from inmp.model.inmp import box_state
from inmp.world.expert import ON_LANE, ExpertDriver
from inmp.world.hdmap import render_hdmap
from inmp.world.rollout import to_episode
from inmp.world.sim import World

# what a fit reads per window: the SDV's node and cheap inputs
KEYS = ("state", "cls", "gt", "gt_valid", "route", "ego_past", "ego_speed")
ACTOR_KEYS = ("actor_state", "actor_valid", "actor_cls")  # the GT actors (E_m's ``stream``)
DET_KEYS = ("det_state", "det_valid", "det_cls")  # the SDV's own detection nodes


def actor_rows(n, keys: tuple[str, ...] = ACTOR_KEYS) -> dict:
    """The actor nodes of Nodes n (state, valid, cls; node 0, the SDV, dropped) under ``keys``."""
    return dict(zip(keys, (n.state[:, 1:], n.valid[:, 1:], n.cls[:, 1:]), strict=True))


def window_rows(n, batch) -> dict:
    """KEYS and ACTOR_KEYS of a batch and its ``gt_nodes`` n: what a fit reads per window."""
    return {
        "state": n.state[:, 0],
        "cls": n.cls[:, 0],
        "gt": n.gt[:, 0],
        "gt_valid": n.gt_valid[:, 0],
        **actor_rows(n),
        "route": batch.route,
        "ego_past": batch.ego_past,
        "ego_speed": batch.ego_speed,
    }


def expert_future(world: World, steps: int) -> tuple[list[dict], list[int]]:
    """The agents' frames and commands of the next ``steps`` sim steps with the expert
    driving a copy of ``world`` (the world itself is untouched). The expert starts on the lane
    of its plan the SDV occupies: the main lane once the SDV is within ON_LANE of it."""
    w = copy.deepcopy(world)
    expert = ExpertDriver(w)
    ego = w.ego_state()[None, :2]
    for k in range(len(expert.plan) - 1, 0, -1):
        if abs(float(expert.plan[k].project(ego)[1][0])) < ON_LANE / 2:
            expert.k = k
            break
    frames, cmds = [], []
    for _ in range(steps):
        w.step(*expert.act())
        frames.append(w.agents())
        cmds.append(w.command())
    return frames, cmds


def label_every(sim_hz: float, replan_hz: float, label_hz: float) -> int:
    """Sim steps between labelled windows. A window keeps the actor nodes the SDV planned
    against at its t0, so labels fall on planning steps: label_hz must divide replan_hz."""
    replan = round(sim_hz / replan_hz)
    every = round(sim_hz / label_hz)
    if label_hz > replan_hz or every % replan:
        raise ValueError(
            f"label_hz={label_hz} must divide replan_hz={replan_hz} (labels fall on planning "
            f"steps), e.g. label_hz={replan_hz / 2:g}"
        )
    return every


class Labeller:
    """``drive``'s on_step hook: records every frame and, at planning steps with a full past,
    one labelled window of the SDV's node and cheap inputs (KEYS) from the network policy's own
    ``gt_nodes``."""

    def __init__(self, data_cfg: dict, every: int, detections: bool = False):
        self.window = WindowConfig(**(data_cfg.get("window") or {}))
        self.grid = BevGrid(**data_cfg["grid"])
        h, w = (int(s) for s in data_cfg["image_size"])
        self.rig = CameraRig.nuscenes_like(h, w)
        self.every, self.detections = every, detections
        self.frames: list[dict] = []
        self.cmds: list[int] = []
        keys = (*KEYS, *ACTOR_KEYS, *(DET_KEYS if detections else ()), "episode", "t0")
        self.rows: dict[str, list] = {k: [] for k in keys}
        self._pending: dict | None = None

    def __call__(self, world: World, policy) -> None:
        if self._pending is not None:  # the policy has planned at its t0 since: its actors
            out = policy.last["out"]
            row, self._pending = self._pending, None
            planned = (box_state(out["actor_boxes"])[None], out["actor_valid"][None])
            row |= dict(zip(DET_KEYS, (*planned, out["actor_cls"][None]), strict=True))
            self._append(row)
        self.frames.append(world.agents())
        self.cmds.append(world.command())
        cfg, t0 = self.window, len(self.frames) - 1
        r = step_ratio(world.dt, cfg.frame_dt)
        span = (cfg.past - 1) * r
        if t0 < span or t0 % self.every or world.status()["done"]:
            return
        fut, fut_cmds = expert_future(world, cfg.future * r)
        frames = self.frames[t0 - span :] + fut
        cmds = self.cmds[t0 - span :] + fut_cmds
        geom = window_geometry(to_episode(world, frames, cmds), span, cfg, self.grid)
        # the cheap terms read no sensor: blank cameras keep the Sample's contract
        c, (h, w) = self.rig.num_cameras, (self.rig.height, self.rig.width)
        images = np.zeros((cfg.past, c, h, w, 3), np.uint8)
        hd_map = render_hdmap(world.road, self.frames[t0]["states"][0], self.grid)
        s = assemble_sample(
            geom, images, hd_map, self.rig.intrinsics, self.rig.cam_to_ego, None, {}
        )
        batch = collate([s])
        n = policy.module.net.gt_nodes(batch)
        row = {
            **window_rows(n, batch),
            "episode": torch.tensor([world.seed]),
            "t0": torch.tensor([t0]),
        }
        if self.detections:  # completed at the next step, after the policy's plan at t0
            self._pending = row
        else:
            self._append(row)

    def _append(self, row: dict) -> None:
        for k, v in row.items():
            self.rows[k].append(v.detach().float() if v.is_floating_point() else v)


def labelled_episode(
    policy: Policy, world_cfg, seed: int, replan_hz: float, label_hz: float
) -> tuple[dict, dict]:
    """One closed-loop episode of ``policy`` (a network policy, or one that wraps it and
    exposes its ``data_cfg`` / ``module`` / ``last``) with its windows labelled at ``label_hz``."""
    from inmp.closed_loop.episodes import drive

    world = World(world_cfg, seed)
    every = label_every(world.cfg.sim_hz, replan_hz, label_hz)
    hook = Labeller(policy.data_cfg, every, detections=True)
    rec = drive(world, policy, on_step=hook)
    rows = {k: torch.cat(v) for k, v in hook.rows.items() if v}
    return {k: rec[k] for k in ("success", "collision", "timeout", "seed")}, rows


def network_episode(
    ckpt: str, world_cfg, seed: int, replan_hz: float, label_hz: float
) -> tuple[dict, dict]:
    """``labelled_episode`` of the checkpoint's own SDV (a worker's job: picklable)."""
    from inmp.closed_loop.episodes import _policy
    from inmp.closed_loop.policies import PolicySpec

    policy = _policy(PolicySpec(kind="network", ckpt=ckpt, replan_hz=replan_hz))
    return labelled_episode(policy, world_cfg, seed, replan_hz, label_hz)


def rollout_windows(
    jobs: list[tuple], workers: int, episode: Callable = network_episode
) -> tuple[list[dict], dict]:
    """Each job's ``episode(*job)`` on ``workers`` spawn processes: the episodes' records and
    their labelled windows concatenated (the order of ``jobs``)."""
    from inmp.closed_loop.episodes import _init_worker

    ctx = get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool:
        results = list(pool.map(episode, *zip(*jobs)))
    parts = [rows for _, rows in results if rows]
    if not parts:
        raise ValueError(f"no labelled window in {len(jobs)} episodes (all shorter than a past)")
    return [r for r, _ in results], {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def merge_windows(ds: list[dict]) -> dict:
    """The windows of several collect / rollout dicts in one; their ``meta`` (sampler, past)
    must agree but for the SDV's ``follow_route``, which the fit chooses."""

    def sdv_prior(meta: dict) -> dict:
        return {k: v for k, v in (meta["sampler"].get("ego") or {}).items() if k != "follow_route"}

    metas = [
        {**d["meta"], "sampler": {**d["meta"]["sampler"], "ego": sdv_prior(d["meta"])}} for d in ds
    ]
    if any(m != metas[0] for m in metas):
        raise ValueError("the windows come from different sampler / past configs")
    keys = [k for k in ds[0] if k != "meta" and all(k in d for d in ds)]
    out = {k: torch.cat([d[k].to(ds[0][k].dtype) for d in ds]) for k in keys}
    out["meta"] = metas[0]
    return out
