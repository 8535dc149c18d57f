"""How low can the open-loop plan L2 @4 s go from exact state? Imitation ceilings of the target.

The main job misses plan L2 @4 s <= 3 m (5.33 m; the SDV's constant velocity 6.93 m, the
sampler's best candidate 1.38 m). Is 3 m within reach of *any* model that sees what INMP-S
could see, or does the expert's future depend on what no observation holds (a car's hidden
willingness to yield, and how it reacts to the SDV)? This benchmark fits MLPs to the expert's
future (8 waypoints, t0 ego frame) from *exact* state, with seven information sets:

- ``status``: the SDV's past 5 poses, speed and command (the inputs of ``experiment=ego_mlp``);
- ``route``: its speed, command and route (40 points every 3 m on each of its lanes: where
  the ramp ends), not its past;
- ``ego``: both (the ego-status floor with the route, exact);
- ``nodes``: + the 8 nearest agents inside the grid, present state only (what INMP's actor
  nodes carry: ``model.max_actors``);
- ``grid``: + every agent inside the BEV grid (+-32 m, what perfect perception could give
  INMP) with its present state and last 1.5 s;
- ``wide``: + agents within +-80 m (about what the privileged expert sees);
- ``coop``: ``wide`` + each car's hidden cooperative flag (what no sensor sees).

Episodes are rolled out again from their seeds, state only (no rendering, ~2 s each): the main
job's 80 train episodes and its 16 val episodes (the same 380 windows as its open-loop
evaluation; the SDV's constant velocity printed here must equal its ``ego CV`` floor), plus
``--more`` extra train seeds of the same world mix. Each arm is trained on 80 and on 80 +
``--more`` episodes, unimodal (loss: the mean waypoint L2) and with ``--modes`` M modes
(winner-take-all + a mode classifier; the argmax mode and, as a bound, the min over modes),
``--seeds`` training seeds each; 10 % of the train episodes pick the best step. Prints plan L2
@4 s on the val windows: the mean over seeds, their range, and a bootstrap 95 % interval over
the val episodes (n = 16 episodes, 380 windows).

    python benchmarks/bench_plan_ceiling.py [--more 720] [--seeds 3] [--modes 6] [--steps 3000]
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import nn

from inmp import VEHICLE
from inmp.core.grid import BevGrid
from inmp.data.datamodule import split_seeds
from inmp.data.store import FRAME_HZ
from inmp.data.synthetic import draw_world
from inmp.data.windows import (
    WindowConfig,
    select_agents,
    step_ratio,
    to_frame,
    window_geometry,
    window_t0_frames,
)
from inmp.jobs.config import conf_dir
from inmp.world.expert import ExpertDriver
from inmp.world.rollout import run_episode
from inmp.world.sim import World, WorldConfig
from inmp.world.types import Episode

ARMS = ("status", "route", "ego", "nodes", "grid", "wide", "coop")
PAST, SPEED, ROUTE = slice(0, 15), 15, slice(19, None)  # columns of the ego features
GRID_HALF, WIDE_HALF, AGENTS = 32.0, 80.0, 16


class _CoopRecorder:
    """The expert, noting every car's hidden cooperative flag and every agent id it meets."""

    def __init__(self) -> None:
        self.world: World | None = None
        self.driver: ExpertDriver | None = None
        self.coop: dict[int, bool] = {}
        self.ids: set[int] = set()

    def note(self) -> None:
        self.coop.update({int(v.agent_id): bool(v.cooperative) for v in self.world.hw.vehicles[1:]})
        self.ids.update(int(i) for i in self.world.agents()["ids"])

    def __call__(self, world: World) -> tuple[float, float]:
        if self.driver is None:
            self.world, self.driver = world, ExpertDriver(world)
        self.note()
        return self.driver(world)


def rollout(args: tuple[dict, int]) -> tuple[Episode, np.ndarray]:
    """(Episode, cooperative [A] bool per episode column) of seed, state only."""
    synthetic, seed = args
    world_kw, _ = draw_world(synthetic, seed)
    world_kw = {k: tuple(v) if isinstance(v, list) else v for k, v in world_kw.items()}
    rec = _CoopRecorder()
    ep = run_episode(WorldConfig(**world_kw), seed, rec)
    rec.note()  # the last frame, recorded after the last step
    # to_episode's columns are the sorted unique ids
    return ep, np.array([rec.coop.get(i, False) for i in sorted(rec.ids)])


def window_features(ep: Episode, coop: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every window of an episode -> ego+route features [W, De], agent slots [W, AGENTS, 15]
    (the last column: cooperative), targets [W, 8, 2] (the expert's future, t0 frame)."""
    cfg = WindowConfig(max_agents=AGENTS, route_points=40, route_spacing=3.0)
    grid = BevGrid(-WIDE_HALF, WIDE_HALF, -WIDE_HALF, WIDE_HALF, 1.0)
    steps = np.arange(0, ep.num_steps, step_ratio(ep.dt, 1.0 / FRAME_HZ))
    ego_f, agent_f, target = [], [], []
    for k in window_t0_frames(steps, ep.num_steps, ep.dt, cfg):
        g = window_geometry(ep, int(steps[k]), cfg, grid)
        past, route = g["ego_past"], g["route"][:, ::4]
        ego_f.append(
            np.concatenate(
                [
                    past[:, 0] / 20.0,
                    past[:, 1] / 5.0,
                    past[:, 2] / 0.2,
                    [g["ego_speed"] / 20.0],
                    np.eye(3)[int(g["command"])],
                    route[..., 0].ravel() / 100.0,
                    route[..., 1].ravel() / 10.0,
                ]
            )
        )
        agent_f.append(_agent_slots(g, coop[_selected(ep, int(steps[k]), grid)]))
        target.append(g["ego_future"][:, :2])
    return np.array(ego_f, np.float32), np.array(agent_f, np.float32), np.array(target, np.float32)


def _selected(ep: Episode, step: int, grid: BevGrid) -> np.ndarray:
    """The episode columns window_geometry keeps at ``step`` (nearest first), padded to AGENTS."""
    pose = ep.states[step, 0, :3].astype(np.float64)
    xy = to_frame(pose, ep.states[step, :, :2].astype(np.float64))
    sel = select_agents(xy, ep.valid[step], grid, 2.0, AGENTS)
    return np.pad(sel, (0, AGENTS - len(sel)))


IS_VEHICLE, VALID, COOP = 12, 13, 14  # columns of an agent slot
NODES = 8  # model.max_actors: the actor nodes INMP plans with


def _agent_slots(g: dict, coop: np.ndarray) -> np.ndarray:
    """[AGENTS, 15]: x, y (/32), cos, sin yaw, vx, vy (/20), the last 1.5 s of motion (three
    past positions relative to now, x then y, /10), vehicle flag, valid, cooperative."""
    b, past, ok = g["agent_boxes"], g["agent_past"], g["agent_valid"]
    rel = (past[:, -4:-1, :2] - past[:, -1:, :2]) / 10.0
    rel = np.where(g["agent_past_valid"][:, -4:-1, None], rel, 0.0)
    vehicle = (g["agent_cls"] == VEHICLE)[:, None]
    out = np.concatenate(
        [
            b[:, :2] / 32.0,
            np.cos(b[:, 4:5]),
            np.sin(b[:, 4:5]),
            b[:, 5:7] / 20.0,
            rel[:, :, 0],
            rel[:, :, 1],
            vehicle,
            ok[:, None],
            coop[:, None] & vehicle,
        ],
        -1,
    )
    return np.where(ok[:, None], out, 0.0)


def arm_inputs(ego: np.ndarray, agents: np.ndarray, arm: str) -> np.ndarray:
    """The flat input [W, D] of one information set (ARMS)."""
    if arm in ("status", "route"):
        ego = ego.copy()
        ego[:, ROUTE if arm == "status" else PAST] = 0.0
    if arm in ("status", "route", "ego"):
        return ego
    a = agents.copy()
    if arm in ("grid", "nodes"):
        inside = (np.abs(a[..., 0]) * 32.0 < GRID_HALF + 2.0) & (
            np.abs(a[..., 1]) * 32.0 < GRID_HALF + 2.0
        )
        a = np.where(inside[..., None] & (a[..., VALID : VALID + 1] > 0), a, 0.0)
        order = np.argsort(~(a[..., VALID] > 0), axis=1, kind="stable")
        a = np.take_along_axis(a, order[..., None], 1)
    if arm == "nodes":
        a[:, NODES:] = 0.0
        a[..., 6:12] = 0.0
    if arm != "coop":
        a[..., COOP] = 0.0
    return np.concatenate([ego, a.reshape(len(a), -1)], 1)


class Policy(nn.Module):
    """x [B, D] -> modes [B, M, 8, 2] (m) and their logits [B, M]."""

    def __init__(self, d: int, modes: int, hidden: int = 256) -> None:
        super().__init__()
        self.modes = modes
        self.net = nn.Sequential(
            nn.Linear(d, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, modes * 17),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(x).view(len(x), self.modes, 17)
        return out[..., :16].reshape(len(x), self.modes, 8, 2) * 10.0, out[..., 16]


def fit(x: np.ndarray, y: np.ndarray, dev: np.ndarray, modes: int, steps: int, seed: int) -> Policy:
    """Adam on the mean waypoint L2 (winner-take-all over modes + CE on the winner), the
    cosine-decayed lr 1e-3; returns the weights of the step with the least dev L2 @4 s."""
    torch.manual_seed(seed)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    tr, dv = np.flatnonzero(~dev), np.flatnonzero(dev)
    net = Policy(x.shape[1], modes)
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    best, state = np.inf, None
    for step in range(steps):
        idx = torch.from_numpy(tr)[torch.randint(len(tr), (256,), generator=gen)]
        traj, logit = net(xt[idx])
        ade = (traj - yt[idx, None]).norm(dim=-1).mean(-1)  # [B, M]
        win = ade.argmin(1)
        loss = ade.gather(1, win[:, None]).mean() + nn.functional.cross_entropy(logit, win)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 99 or step == steps - 1:
            e = evaluate(net, x[dv], y[dv])[0].mean()
            if e < best:
                best, state = e, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(state)
    return net


@torch.no_grad()
def evaluate(net: Policy, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """L2 @4 s [W] of the argmax mode, and of the best mode (the min over modes)."""
    traj, logit = net.eval()(torch.from_numpy(x))
    net.train()
    fde = (traj[:, :, -1] - torch.from_numpy(y)[:, None, -1]).norm(dim=-1)  # [W, M]
    return fde.gather(1, logit.argmax(1)[:, None])[:, 0].numpy(), fde.min(1).values.numpy()


def bootstrap(per_window: np.ndarray, episode: np.ndarray, reps: int = 2000) -> tuple[float, float]:
    """95 % percentile interval of the mean over windows, resampling whole val episodes."""
    rng = np.random.default_rng(0)
    eps = np.unique(episode)
    groups = [per_window[episode == e] for e in eps]
    means = [
        np.concatenate([groups[i] for i in rng.integers(len(eps), size=len(eps))]).mean()
        for _ in range(reps)
    ]
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def load(synthetic: dict, seeds: list[int], cache: Path, workers: int) -> dict[str, np.ndarray]:
    """Features of every window of ``seeds`` (cached per seed under ``cache``)."""
    cache.mkdir(parents=True, exist_ok=True)
    todo = [s for s in seeds if not (cache / f"{s}.npz").exists()]
    with Pool(workers) as pool:
        for s, (ep, coop) in zip(todo, pool.imap(rollout, [(synthetic, s) for s in todo])):
            e, a, t = window_features(ep, coop)
            np.savez(cache / f"{s}.npz", ego=e, agents=a, target=t)
    parts = {k: [] for k in ("ego", "agents", "target", "episode")}
    for s in seeds:
        z = np.load(cache / f"{s}.npz")
        if len(z["target"]) == 0:  # an episode shorter than one window
            continue
        for k in ("ego", "agents", "target"):
            parts[k].append(z[k])
        parts["episode"].append(np.full(len(z["target"]), s))
    return {k: np.concatenate(v) for k, v in parts.items()}


def synthetic_config() -> dict:
    """``data.synthetic`` of the main job's data config (its worlds, weights and splits)."""
    return yaml.safe_load((conf_dir() / "data" / "synthetic.yaml").read_text())["synthetic"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--more", type=int, default=720, help="extra train episodes (seeds 80..)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--modes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=".cache/inmp/plan_ceiling")
    ap.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    synthetic = synthetic_config()
    base = split_seeds(synthetic["splits"], "train")
    more = list(range(base[-1] + 1, base[-1] + 1 + args.more))
    t = time.perf_counter()
    val = load(synthetic, split_seeds(synthetic["splits"], "val"), Path(args.cache), args.workers)
    train_all = load(synthetic, base + more, Path(args.cache), args.workers)
    print(
        f"rollouts + features {time.perf_counter() - t:.0f} s; val {len(val['target'])} "
        f"windows of {len(np.unique(val['episode']))} episodes"
    )
    v0 = val["ego"][:, SPEED] * 20.0
    cv = np.hypot(val["target"][:, -1, 0] - 4.0 * v0, val["target"][:, -1, 1])
    lo, hi = bootstrap(cv, val["episode"])
    print(f"{'SDV constant velocity':<34} plan L2 @4 s {cv.mean():6.3f} m [{lo:.3f}, {hi:.3f}]")
    sizes = {"80": np.isin(train_all["episode"], base), f"{len(base) + len(more)}": None}
    for arm in args.arms:
        xv = arm_inputs(val["ego"], val["agents"], arm)
        for size, keep in sizes.items():
            sel = np.ones(len(train_all["target"]), bool) if keep is None else keep
            x = arm_inputs(train_all["ego"][sel], train_all["agents"][sel], arm)
            y, ep = train_all["target"][sel], train_all["episode"][sel]
            dev = np.isin(ep, np.unique(ep)[::10])
            for modes in sorted({1, args.modes}):
                arg, best = [], []
                for seed in range(args.seeds):
                    net = fit(x, y, dev, modes, args.steps, seed)
                    a, b = evaluate(net, xv, val["target"])
                    arg.append(a)
                    best.append(b)
                per = np.mean(arg, 0)
                lo, hi = bootstrap(per, val["episode"])
                means = [a.mean() for a in arg]
                name = f"{arm}, {size} ep, M={modes}"
                line = (
                    f"{name:<34} plan L2 @4 s {np.mean(means):6.3f} m "
                    f"(seeds {min(means):.3f}-{max(means):.3f}) [{lo:.3f}, {hi:.3f}]"
                )
                if modes > 1:
                    line += f"; min over modes {np.mean([b.mean() for b in best]):.3f} m"
                print(line, flush=True)


if __name__ == "__main__":
    main()
