"""Closed-loop SR of one checkpoint as a function of the goal-term weight w_g of E_g (and of the
detection score threshold the planner's actors must pass), side by side.

E_g's weight is learned (``GoalEnergy``, softplus, initialised by ``model.goal_weight``), but in
a few hundred CPU steps it barely moves (1.0 -> 0.96 in the 700-step main job) while E_a is still
noisy: the SDV then leaves the ramp in its bend instead of following the route. Hence
``model.eval_goal_weight`` (10 in the cpu preset): the fixed w_g of eval mode. This script
overrides the inference w_g (nothing is retrained; ``inmp.evaluate inference.goal_weight=...``
does the same for one operating point) and drives the same held-out seeds with each weight,
threshold, planner mode and yield_prob, printing SR (95 % Wilson interval), collision / off-road /
timeout rates and each arm's paired discordant counts against f_NI (else the first arm) with
McNemar's exact p.

    python benchmarks/bench_goal_weight.py --ckpt RUN/checkpoints/last.ckpt --weights 1,10 \
        --episodes 40 --seed-start 31000 [--thresholds 0,0.1] [--yield-probs 1,0.5]
        [--perception gt]

A lower score threshold trades missed cars (collisions) for phantom ones (timeouts).
"""

from __future__ import annotations

import argparse

import numpy as np

from inmp.closed_loop.episodes import run_closed_loop
from inmp.closed_loop.modes import check_inference
from inmp.closed_loop.policies import PolicySpec
from inmp.metrics.paired import mcnemar_exact, wilson_interval
from inmp.world.sim import WorldConfig


def spec(
    ckpt: str, weight: float, mode: str, score_thresh: float, yield_prob: float, perception: str
) -> PolicySpec:
    """The network policy with w_g set to ``weight`` and the detection score threshold to
    ``score_thresh`` (each <= 0: the checkpoint's own) and planner.yield_prob ``yield_prob``."""
    inference = {"yield_prob": yield_prob}
    if weight > 0:
        inference["goal_weight"] = weight
    if score_thresh > 0:
        inference["score_thresh"] = score_thresh
    return PolicySpec(
        "network",
        ckpt=ckpt,
        planner_mode=mode,
        perception=perception,
        inference=check_inference(inference),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument(
        "--weights",
        default="0,10",
        help="comma list; 0 = the checkpoint's own (its model.eval_goal_weight, "
        "else the learned w_g)",
    )
    ap.add_argument(
        "--thresholds",
        default="0",
        help="comma list of detection score thresholds; 0 = the checkpoint's own",
    )
    ap.add_argument("--modes", default="interactive,non_interactive")
    ap.add_argument(
        "--yield-probs",
        default="1",
        help="comma list of planner.yield_prob (f_I "
        "hedged with f_NI's marginals; 1 = the paper's f_I); interactive mode only",
    )
    ap.add_argument("--perception", default="learned", choices=("learned", "gt"))
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed-start", type=int, default=31000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    print(f"{args.ckpt}: dense merge, seeds {seeds[0]}..{seeds[-1]} (n={len(seeds)})")
    for w in (float(x) for x in args.weights.split(",")):
        for th in (float(x) for x in args.thresholds.split(",")):
            tag = f"w_g {'own' if w <= 0 else w:>4} thresh {'own' if th <= 0 else th:>4}"
            success = {}
            arms = [
                (m, float(y))
                for m in args.modes.split(",")
                for y in (args.yield_probs.split(",") if m == "interactive" else ["1"])
            ]
            for mode, y in arms:
                eps = run_closed_loop(
                    spec(args.ckpt, w, mode, th, y, args.perception),
                    [WorldConfig()],
                    seeds,
                    workers=args.workers,
                )
                mode = mode if mode != "interactive" or y == 1 else f"pi={y}"
                success[mode] = np.array([e["success"] for e in eps], bool)
                lo, hi = wilson_interval(int(success[mode].sum()), len(eps))
                rates = {
                    k: np.mean([e[k] for e in eps]) for k in ("collision", "offroad", "timeout")
                }
                print(
                    f"{tag} {mode:>15}: SR {success[mode].mean():.3f} [{lo:.3f}, {hi:.3f}]  "
                    + "  ".join(f"{k} {v:.3f}" for k, v in rates.items()),
                    flush=True,
                )
            # paired against f_NI when it ran, else against the first arm
            ref = "non_interactive" if "non_interactive" in success else next(iter(success))
            for arm in (a for a in success if a != ref):
                m = mcnemar_exact(success[arm], success[ref])
                print(f"{tag} {arm} vs {ref} paired: {m}")


if __name__ == "__main__":
    main()
