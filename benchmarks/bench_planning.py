"""Planning latency (paper §3.3): sampler + E_a + E_s + E_g + LBP + conditionals + f_I.

B=1, N=16 actors (V=17), K=100, F=8, a small F_b. Prints per-stage ms (median of --reps runs
after a warm-up), the total, the peak RSS increase, and the conditionals' float32-vs-float64
difference (the default conditionals are the full clamped LBP, so there is no approximation
error to report; LBP's loopy error is measured against enumeration in tests/test_lbp.py), and
the time and error (vs the full clamped LBP) of the optional "frozen" conditionals.

    python benchmarks/bench_planning.py [--reps 5] [--spread 30] [--threads 2]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from inmp.core.grid import BevGrid
from inmp.model.energy import SafetyEnergy, UnaryEnergy
from inmp.model.goal import goal_energy
from inmp.model.lbp import conditional_marginals, lbp
from inmp.model.planner import plan
from inmp.model.sampler import TrajectorySampler


def scene(N: int, spread: float, seed: int):
    g = torch.Generator().manual_seed(seed)
    V = N + 1
    state = torch.zeros(1, V, 4)
    state[0, 1:, :2] = (torch.rand(N, 2, generator=g) * 2 - 1) * spread
    state[0, 1:, 2] = (torch.rand(N, generator=g) * 2 - 1) * 3.14
    state[0, :, 3] = torch.rand(V, generator=g) * 12
    size = torch.tensor([1.8, 4.5]).expand(1, V, 2).contiguous()
    route = torch.stack([torch.linspace(0, 60, 31), torch.zeros(31)], -1)[None]
    return state, size, torch.ones(1, V, dtype=torch.bool), route, g


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, default=16)
    ap.add_argument("--K", type=int, default=100)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument(
        "--spread", type=float, default=30.0, help="actors uniform in +-spread m (smaller = denser)"
    )
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--bev-ch", type=int, default=32)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    grid = BevGrid()
    state, size, valid, route, g = scene(args.N, args.spread, 0)
    sampler = TrajectorySampler(num_candidates=args.K, future=8)
    unary_net = UnaryEnergy(args.bev_ch, grid, F=8, hidden=128).eval()
    safety = SafetyEnergy(d_safe=1.0)
    F_b = torch.randn(1, args.bev_ch, *grid.shape)

    def run(times: dict[str, list[float]] | None):
        out = {}

        def stage(name, fn):
            t0 = time.perf_counter()
            out[name] = fn()
            if times is not None:
                times.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)

        stage("sampler", lambda: sampler.sample(state, torch.Generator().manual_seed(1)))
        cand = out["sampler"]
        stage("E_a (MLP over F_b)", lambda: unary_net(F_b, cand))
        stage("E_s (safety)", lambda: safety(cand, size, valid))
        stage("E_g (goal)", lambda: goal_energy(cand[:, 0], route))
        stage(
            "LBP + conditionals + f_I",
            lambda: plan(
                out["E_a (MLP over F_b)"],
                out["E_s (safety)"],
                out["E_g (goal)"],
                valid,
                pairs=False,
            ),
        )
        return out

    with torch.no_grad():
        base = rss_mb()
        out = run(None)
        times: dict[str, list[float]] = {}
        for _ in range(args.reps):
            run(times)
        peak = rss_mb() - base
        E_a, E_s, E_g = out["E_a (MLP over F_b)"], out["E_s (safety)"], out["E_g (goal)"]
        unary = E_a.clone()
        unary[:, 0] += E_g
        split: dict[str, list[float]] = {}
        for _ in range(args.reps):
            t0 = time.perf_counter()
            lbp(unary, E_s, valid)
            t1 = time.perf_counter()
            c32 = conditional_marginals(unary, E_s, valid)
            t2 = time.perf_counter()
            frozen = conditional_marginals(unary, E_s, valid, method="frozen")
            t3 = time.perf_counter()
            split.setdefault("  of which LBP (unconditioned)", []).append((t1 - t0) * 1e3)
            split.setdefault("  of which conditionals (clamped LBP)", []).append((t2 - t1) * 1e3)
            split.setdefault("  [option] frozen conditionals", []).append((t3 - t2) * 1e3)
        c64 = conditional_marginals(unary.double(), E_s.double(), valid)
        pm_t = []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            lbp(unary, E_s, valid, pairs=True)
            pm_t.append((time.perf_counter() - t0) * 1e3)
    interacting = int((E_s.abs().amax((-1, -2)) > 0).sum().item()) // 2
    print(
        f"B=1 N={args.N} K={args.K} F=8 F_b={args.bev_ch}x{grid.nx}x{grid.ny} "
        f"threads={torch.get_num_threads()} spread=+-{args.spread} m, "
        f"interacting node pairs {interacting}/{(args.N + 1) * args.N // 2}"
    )
    total = 0.0
    for name, ts in times.items():
        med = statistics.median(ts)
        total += med
        print(f"{name:40s} {med:8.1f} ms")
        if name.startswith("LBP"):
            for sub, st in split.items():
                print(f"{sub:40s} {statistics.median(st):8.1f} ms")
    print(f"{'total':40s} {total:8.1f} ms")
    print(f"peak RSS increase {peak:.0f} MB")
    print(f"LBP with pair marginals (training) {statistics.median(pm_t):.1f} ms")
    print(
        f"conditionals fp32 vs fp64 max abs diff {(c32.double() - c64).abs().max().item():.2e} "
        "(full clamped LBP, no approximation)"
    )
    print(
        "[option] frozen conditionals vs full clamped LBP: max abs diff "
        f"{(frozen - c32).abs().max().item():.2e}"
    )


if __name__ == "__main__":
    main()
