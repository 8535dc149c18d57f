"""Closed-loop references on the default merge scenario (paper §4.3): the privileged expert
(target SR >= 95 %) and the lane keeper (never merges, so it must fail), over held-out seeds.

    python benchmarks/bench_closed_loop.py [--episodes 40] [--workers 2] [--seed-start 30000]
"""

from __future__ import annotations

import argparse
import time

from inmp.closed_loop.compare import closed_loop_metrics
from inmp.closed_loop.episodes import run_closed_loop
from inmp.closed_loop.policies import PolicySpec
from inmp.world.sim import WorldConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed-start", type=int, default=30000)
    args = ap.parse_args()
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    print(f"default merge scenario, {args.episodes} episodes, seeds {seeds[0]}..{seeds[-1]}")
    for kind in ("expert", "lane_keep"):
        t = time.perf_counter()
        eps = run_closed_loop(PolicySpec(kind), [WorldConfig()], seeds, args.workers)
        m = closed_loop_metrics(eps)
        print(
            f"{kind:10s} SR {100 * m['SR']:6.2f} %  RL {100 * m['RL']:6.2f} %  collision "
            f"{100 * m['collision_rate']:5.1f} %  offroad {100 * m['offroad_rate']:5.1f} %  "
            f"timeout {100 * m['timeout_rate']:5.1f} %  episodes {m['episodes']}  "
            f"({time.perf_counter() - t:.0f} s wall)",
            flush=True,
        )


if __name__ == "__main__":
    main()
