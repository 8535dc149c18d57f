"""Drivers for the closed-loop benchmark (paper §4.3): one interface for every planner.

A ``Policy`` is reset at the start of an episode and asked ``act(world) -> (acceleration,
steering)`` once per simulation step (10 Hz). It records, per planning step, ``plan_times``
(total inference time), ``net_times`` (the network's forward, ``module.plan``) and
``flow_times`` (optical flow, teacher only), in seconds.

- ``ExpertPolicy``: the privileged ``ExpertDriver`` (true states, gap acceptance) — the upper
  bound; every step is a planning step.
- ``ExpertNIPolicy``: the same driver with ``interactive=False``: it treats every car as
  non-cooperative (plans as if nobody reacted to it) — the non-interactive reference; the SR
  gap to ``ExpertPolicy`` bounds what f_I can gain over f_NI in this world.
- ``LaneKeepPolicy``: ``LaneKeepingPolicy``, keeps its start lane and never merges — the floor.
- ``NetworkPolicy``: any module with ``plan(batch) -> {"ego_plan": [B, F, 3], ...}`` (INMP-T,
  INMP-S variants, CIL / VTP / ego-MLP baselines). Every ``sim_hz / replan_hz`` steps it builds
  the Sample of the current t0 (``LiveObserver``: the dataset's own construction), runs the
  network and hands tau_0* to a ``PlanTracker`` that drives it at 10 Hz. The plan time counts
  the Sample assembly (geometry, map raster, tensors), the flow and the network; rendering the
  cameras is the simulated sensor and is timed apart (``render_times``). ``perception``
  (learned | gt, ``inmp.closed_loop.modes``) picks what it observes and plans against;
  ``planner_mode`` (None | interactive | non_interactive) overrides the checkpoint's f_I / f_NI.
  ``streaming`` (default on, ``closed_loop.streaming``): an INMP network lifts only each step's
  new frame and reuses the episode's earlier lifted maps (``inmp.model.streaming``; the same
  F_b as the full recompute); the baselines have no lifted maps and always run in full.

Every policy names its ``perception`` (``privileged`` for the drivers that read the world's
true state) and ``planner_mode`` (None where it has none); episode records carry both.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field

import numpy as np
import torch

from inmp.closed_loop.control import PlanTracker, TrackerConfig, plan_to_world
from inmp.closed_loop.modes import (
    apply_inference,
    apply_planner_mode,
    check_inference,
    check_perception,
    check_planner_mode,
)
from inmp.closed_loop.observation import LiveObserver
from inmp.closed_loop.tracking import BevTracker, BevTrackerConfig, ego_to_world, world_to_ego
from inmp.core.sample import collate
from inmp.model.detection import Detections
from inmp.model.inmp import InmpNet
from inmp.model.streaming import StreamingBev, streamed
from inmp.world.expert import ExpertDriver, LaneKeepingPolicy
from inmp.world.sim import World

POLICY_KINDS = ("expert", "expert_ni", "lane_keep", "network")
REFERENCE_KINDS = POLICY_KINDS[
    :-1
]  # privileged drivers: no checkpoint, no perception / planner modes


class Policy:
    """Base: reset(world) per episode, act(world) -> (acc [m/s^2], steer [rad]) per step."""

    name = "policy"
    perception: str = "privileged"
    planner_mode: str | None = None

    def reset(self, world: World) -> None:
        self.plan_times: list[float] = []
        self.net_times: list[float] = []
        self.flow_times: list[float] = []
        self.render_times: list[float] = []

    def act(self, world: World) -> tuple[float, float]:
        raise NotImplementedError

    def observe(self, world: World) -> None:
        """See this step without acting (``WarmStart``: someone else drives); memoryless
        drivers ignore it."""

    def overlay(self) -> dict:
        """What the policy last planned, world frame, for videos: plan [F, 3], predictions
        [N, F, 2] + pred_valid [N], det_boxes [D, 7] (x, y, w, l, yaw, vx, vy). May be empty."""
        return {}


class _DriverPolicy(Policy):
    """A privileged driver of ``inmp.world.expert`` built on the episode's world."""

    driver_cls: type = ExpertDriver

    def __init__(self, **params):
        self.params = params

    def reset(self, world: World) -> None:
        super().reset(world)
        self.driver = self.driver_cls(world, **self.params)

    def act(self, world: World) -> tuple[float, float]:
        t = time.perf_counter()
        acc, steer = self.driver.act()
        self.plan_times.append(time.perf_counter() - t)
        return acc, steer


class ExpertPolicy(_DriverPolicy):
    """The privileged expert with its gap acceptance: the upper bound."""

    name = "expert"
    driver_cls = ExpertDriver
    planner_mode = "interactive"


class ExpertNIPolicy(_DriverPolicy):
    """``ExpertDriver(interactive=False)``: the privileged non-interactive reference."""

    name = "expert_ni"
    driver_cls = ExpertDriver
    planner_mode = "non_interactive"

    def __init__(self) -> None:
        super().__init__(interactive=False)


class LaneKeepPolicy(_DriverPolicy):
    """Keeps its start lane and never merges: the floor."""

    name = "lane_keep"
    driver_cls = LaneKeepingPolicy


def episode_weather(weathers: list[str], seed: int) -> str:
    """The weather of closed-loop episode ``seed``: a seeded draw from ``weathers``."""
    return str(weathers[int(np.random.default_rng([int(seed), 4303]).integers(len(weathers)))])


class NetworkPolicy(Policy):
    """A learned planner in the loop (see the module docstring).

    module: a Teacher / Student / Baseline module in eval mode. data_cfg: the checkpoint's
    ``data`` config. replan_hz: planning rate (sim_hz must be a multiple). weathers: drawn per
    episode (default: the data config's ``synthetic.weathers``). Candidate sampling is seeded
    with the episode seed, so an episode is reproducible. perception: learned | gt (passed to
    ``LiveObserver`` and ``module.plan``). planner_mode: None keeps the checkpoint's planner,
    interactive / non_interactive sets it (``module.net.set_planner_mode``; an error for a
    module without planner modes, i.e. a baseline). streaming: reuse the lifted maps of the
    episode's earlier frames (INMP networks; ``stream`` is None otherwise, or when off).
    inference: overrides of the trained net's inference knobs (``modes.apply_inference``).
    """

    def __init__(
        self,
        module,
        data_cfg: dict,
        replan_hz: float = 2.0,
        weathers: list[str] | None = None,
        tracker: TrackerConfig | None = None,
        device: str = "cpu",
        name: str = "network",
        perception: str = "learned",
        planner_mode: str | None = None,
        streaming: bool = True,
        inference=None,
        tracking: BevTrackerConfig | None = None,
    ):
        self.perception = check_perception(perception)
        self.planner_mode = apply_planner_mode(module, planner_mode)  # the mode in effect
        self.inference = apply_inference(module, inference)
        self.module, self.data_cfg = module, data_cfg
        self.replan_hz, self.device, self.name = float(replan_hz), device, name
        self.weathers = list(
            weathers or (data_cfg.get("synthetic") or {}).get("weathers") or ["clear_day"]
        )
        self.tracker_cfg = tracker or TrackerConfig()
        self.use_flow = bool(getattr(getattr(module, "net", None), "use_flow", False))
        self.plan_dt = float(module.cfg["model"]["sampler"]["dt"])
        net = getattr(module, "net", None)
        self.stream = StreamingBev(net.encoder) if streaming and isinstance(net, InmpNet) else None
        self.mot = BevTracker(tracking) if self.perception == "tracked" else None

    def reset(self, world: World) -> None:
        super().reset(world)
        every = world.cfg.sim_hz / self.replan_hz
        if self.replan_hz <= 0 or abs(every - round(every)) > 1e-6:
            raise ValueError(
                f"closed_loop.replan_hz={self.replan_hz} must divide the simulation "
                f"rate sim_hz={world.cfg.sim_hz} (e.g. 2, 5 or 10)"
            )
        self.every = int(round(every))
        self.observer = LiveObserver(
            self.data_cfg, episode_weather(self.weathers, world.seed), self.perception
        )
        self.tracker = PlanTracker(self.tracker_cfg, world.dt)
        if self.mot is not None:
            self.mot.reset()
        self.last: dict = {}
        if self.stream is not None:
            self.stream.reset()  # also keyed by episode; an explicit reset costs nothing
        torch.manual_seed(world.seed)

    def observe(self, world: World) -> None:
        self.observer.record(world)

    def act(self, world: World) -> tuple[float, float]:
        self.observe(world)
        # after a warm start the first own step may fall between two planning steps
        if self.observer.step % self.every == 0 or self.tracker.path is None:
            self._replan(world)
        return self.tracker.control(world.ego_state(), world.t)

    def _replan(self, world: World) -> None:
        sample = self.observer.sample(world, flow=self.use_flow)
        timings = self.observer.timings
        batch = collate([sample]).to(self.device)
        t = time.perf_counter()
        with streamed(self.module.net, self.stream) if self.stream is not None else nullcontext():
            out = self.module.plan(
                batch, perception=self.perception, **self._tracked(world.ego_state()[:3], world.t)
            )
        plan = out["ego_plan"][0].double().cpu().numpy()
        net = time.perf_counter() - t
        self.net_times.append(net)
        self.render_times.append(timings["render"])
        if self.use_flow:
            self.flow_times.append(timings["flow"])
        self.plan_times.append(timings["assemble"] + timings["flow"] + net)
        pose = world.ego_state()[:3]
        self.tracker.set_plan(plan, pose, world.t, self.plan_dt)
        self.last = {"pose": pose, "out": {k: v[0].cpu() for k, v in out.items()}}

    def _tracked(self, pose: np.ndarray, t: float) -> dict:
        """``module.plan``'s tracker argument for perception=tracked ({} otherwise): detections of
        one sample (t0 ego frame) in, the confirmed tracks of this episode (same frame) out."""
        if self.mot is None:
            return {}

        def track(d: Detections) -> Detections:
            v = d.valid[0].cpu().numpy()
            boxes = ego_to_world(d.boxes[0].double().cpu().numpy()[v], pose)
            scores, cls = d.scores[0].cpu().numpy()[v], d.cls[0].cpu().numpy()[v]
            keep = self.mot.update(boxes, scores, cls, t)
            return Detections.of_sample(
                world_to_ego(self.mot.boxes[keep], pose),
                self.mot.score[keep],
                self.mot.cls[keep],
                d.boxes.device,
            )

        track.birth_score = self.mot.cfg.birth_score
        return {"tracker": track}

    def overlay(self) -> dict:
        if not self.last:
            return {}
        pose, out = self.last["pose"], self.last["out"]
        res = {"plan": plan_to_world(out["ego_plan"].double().numpy(), pose)}
        if "predictions" in out:
            pred = out["predictions"].double().numpy()
            res["predictions"] = (
                np.stack([plan_to_world(p, pose)[:, :2] for p in pred])
                if len(pred)
                else np.zeros((0, pred.shape[1], 2))
            )
            res["pred_valid"] = out["actor_valid"].numpy()
        if "boxes" in out:
            b = out["boxes"].double().numpy()
            xy = plan_to_world(np.concatenate([b[:, :2], b[:, 4:5]], 1), pose)
            res["det_boxes"] = np.concatenate([xy[:, :2], b[:, 2:4], xy[:, 2:3], b[:, 5:7]], 1)
            res["det_boxes"] = res["det_boxes"][out["valid"].numpy()]
        return res


class WarmStart(Policy):
    """The privileged expert drives the first ``seconds`` of an episode while ``policy`` only
    observes (``Policy.observe``), then ``policy`` drives. A learned planner then takes over
    with a real past (its window of 5 frames over 2 s is full at 2 s) instead of the padded
    start, whose standing past at speed no training window shows: a common start for every
    driver, so that a floor fails on its planning, not on that artefact. ``plan_times`` and
    the rest of the record are ``policy``'s."""

    def __init__(self, policy: Policy, seconds: float):
        self.policy, self.warmup_s = policy, float(seconds)
        self.name, self.perception = policy.name, policy.perception
        self.planner_mode = policy.planner_mode

    def reset(self, world: World) -> None:
        self.policy.reset(world)
        self.expert = ExpertDriver(world)
        self.left = int(round(self.warmup_s * world.cfg.sim_hz))

    def act(self, world: World) -> tuple[float, float]:
        if self.left <= 0:
            return self.policy.act(world)
        self.left -= 1
        self.policy.observe(world)
        return self.expert.act()

    def overlay(self) -> dict:
        return self.policy.overlay()

    def __getattr__(self, name: str):  # plan_times, net_times, ...: the driver's own
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)


@dataclass(frozen=True)
class PolicySpec:
    """A picklable recipe for a policy, built inside each worker process (which loads the
    checkpoint itself). kind: expert | expert_ni | lane_keep | network (needs ckpt).
    perception / planner_mode / inference: a network's modes and inference overrides
    (``inmp.closed_loop.modes``); the references are privileged and take none. They are
    fields, so the per-process policy cache
    (``inmp.closed_loop.episodes``) never hands one mode's policy to another. streaming: a
    network's streaming encoder (``NetworkPolicy``); the references ignore it. warmup_s > 0:
    the expert drives that long first (``WarmStart``), the same for every kind."""

    kind: str
    ckpt: str | None = None
    replan_hz: float = 2.0
    weathers: tuple[str, ...] | None = None
    tracker: tuple[tuple[str, float], ...] = field(default_factory=tuple)
    device: str = "cpu"
    perception: str = "learned"
    planner_mode: str | None = None
    streaming: bool = True
    inference: tuple[tuple[str, float], ...] = field(default_factory=tuple)
    warmup_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.warmup_s >= 0:
            raise ValueError(
                f"closed_loop.warmup_s={self.warmup_s} must be >= 0 (seconds the expert "
                "drives before the policy; 0: the policy drives from the start)"
            )
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"policy kind {self.kind!r} is unknown; use one of {POLICY_KINDS}")
        if self.kind == "network" and not self.ckpt:
            raise ValueError("a network policy needs ckpt=<path of a .ckpt>")
        check_perception(self.perception)
        check_planner_mode(self.planner_mode)
        check_inference(self.inference)
        if self.kind in REFERENCE_KINDS and (
            self.perception != "learned" or self.planner_mode or self.inference
        ):
            raise ValueError(
                f"{self.kind} is a privileged reference driver (it reads the world's "
                "true state): perception / planner_mode / inference apply to "
                "networks only"
            )
        TrackerConfig(**dict(self.tracker))

    def __call__(self) -> Policy:
        policy = self._build()
        return WarmStart(policy, self.warmup_s) if self.warmup_s > 0 else policy

    def _build(self) -> Policy:
        if self.kind == "expert":
            return ExpertPolicy()
        if self.kind == "expert_ni":
            return ExpertNIPolicy()
        if self.kind == "lane_keep":
            return LaneKeepPolicy()
        from inmp.jobs.checkpoint import load_module

        module, cfg = load_module(self.ckpt, self.device)
        return NetworkPolicy(
            module,
            cfg["data"],
            self.replan_hz,
            list(self.weathers) if self.weathers else None,
            TrackerConfig(**dict(self.tracker)),
            self.device,
            name=str(cfg.get("experiment_name", "network")),
            perception=self.perception,
            planner_mode=self.planner_mode,
            streaming=self.streaming,
            inference=self.inference,
        )
