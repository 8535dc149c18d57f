"""Embedded world benchmark: simulator speed and expert vs naive success rates.

Prints, measured side by side in this process:
- steps/s (one 0.1 s agent step) of inmp.world.World with zero control and with the expert,
  next to highway-env's own merge-v0 stepped at the same rates (10 Hz policy, 20 Hz physics);
- success rate of ExpertDriver, of its non-interactive copy (``interactive=False``: it treats
  every car as non-cooperative), of a careless merger (the expert with gap acceptance switched
  off) and of LaneKeepingPolicy over --episodes seeds from --seed-start, side by side, with
  Wilson 95 % intervals and the paired discordant counts of the two experts. On the default
  merge cooperative cars yield only to a merger that commits, so the expert that counts on
  them must beat the non-interactive one clearly, and the careless merger collides. "unsafe": a
  follower was forced to brake harder than 4.5 m/s^2 (not a failure).

    python benchmarks/bench_world.py --episodes 40 [--seed-start 30000] [--scenario merge]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from inmp.metrics.paired import wilson_interval
from inmp.world.expert import (
    CarelessMerger,
    ExpertDriver,
    LaneKeepingPolicy,
    NonInteractiveExpert,
)
from inmp.world.rollout import run_episode
from inmp.world.sim import World, WorldConfig


def steps_per_s(cfg: WorldConfig, steps: int, expert: bool) -> float:
    world = World(cfg, seed=0)
    driver = ExpertDriver(world) if expert else None
    t0 = time.perf_counter()
    for _ in range(steps):
        world.step(*(driver.act() if driver else (0.0, 0.0)))
    return steps / (time.perf_counter() - t0)


def highway_env_steps_per_s(steps: int) -> float:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    env = gym.make("merge-v0", config={"simulation_frequency": 20, "policy_frequency": 10})
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(1)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def success_rate(cfg: WorldConfig, seeds: range, policy) -> dict:
    infos = [run_episode(cfg, s, policy=policy).info for s in seeds]
    return {
        k: float(np.mean([i[k] for i in infos]))
        for k in ("success", "collision", "offroad", "timeout", "unsafe")
    } | {
        "steps": float(np.mean([i["steps"] for i in infos])),
        "per_episode": [bool(i["success"]) for i in infos],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--scenario", default="merge")
    ap.add_argument("--steps", type=int, default=150, help="steps for the speed measurement")
    args = ap.parse_args()
    cfg = WorldConfig(scenario=args.scenario)
    base = highway_env_steps_per_s(args.steps)
    ours = steps_per_s(WorldConfig(scenario=args.scenario, duration_s=1e9), args.steps, False)
    ours_e = steps_per_s(WorldConfig(scenario=args.scenario, duration_s=1e9), args.steps, True)
    print(f"highway-env merge-v0: {base:7.1f} steps/s")
    print(f"inmp World (zero control): {ours:7.1f} steps/s  ({ours / base:.2f}x merge-v0)")
    print(f"inmp World + expert:       {ours_e:7.1f} steps/s  ({ours_e / base:.2f}x merge-v0)")
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    print(f"{args.scenario}: {args.episodes} episodes each, seeds {seeds[0]}..{seeds[-1]}")
    runs = {}
    for name, pol in (
        ("expert", None),
        ("expert_ni", NonInteractiveExpert),
        ("careless merger", CarelessMerger),
        ("lane keeping", LaneKeepingPolicy),
    ):
        r = runs[name] = success_rate(cfg, seeds, pol)
        lo, hi = wilson_interval(sum(r["per_episode"]), len(seeds))
        print(
            f"{name:>15}: SR {r['success']:.3f} [{lo:.3f}, {hi:.3f}]  collision "
            f"{r['collision']:.3f}  offroad {r['offroad']:.3f}  timeout {r['timeout']:.3f}  "
            f"unsafe {r['unsafe']:.3f}  mean steps {r['steps']:.0f}",
            flush=True,
        )
    a, b = (np.array(runs[k]["per_episode"]) for k in ("expert", "expert_ni"))
    print(
        f"expert vs expert_ni, same seeds: only expert {int((a & ~b).sum())}, only "
        f"expert_ni {int((~a & b).sum())} (discordant pairs)"
    )


if __name__ == "__main__":
    main()
