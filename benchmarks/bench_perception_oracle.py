"""Which perception error makes a checkpoint collide? Closed loop with one error oracled away.

The network's own detections (learned perception) are corrected, at every replan, with the
world's true vehicles before the planner sees them; everything else is the benchmark's. A GT
vehicle (in the BEV grid) matches the nearest untaken vehicle detection within 2 m. Modes:
- none: the detections as they are (= learned perception; the reference);
- nofp: vehicle detections no GT vehicle matched are dropped (no phantoms);
- fill: GT vehicles no detection matched are added with their exact box (no misses);
- pos: matched detections take the GT centre, size and yaw (keep their velocity);
- vel: matched detections take the GT velocity;
- all: the four at once, which must drive as ``perception=gt`` does (a check of the set).

Prints per mode SR / collisions / timeouts with Wilson 95 % intervals and McNemar's exact test
against ``none`` on the same seeds (default dense merge, hedged f_I as the checkpoint's
defaults). About 5 s per episode on 2 CPU cores.

    python benchmarks/bench_perception_oracle.py --ckpt RUN/checkpoints/last.ckpt \
        [--seed-start 32000] [--episodes 40] [--modes none fill vel pos nofp all]
"""

from __future__ import annotations

import argparse

import numpy as np

import inmp
from inmp.closed_loop.episodes import drive
from inmp.closed_loop.policies import PolicySpec
from inmp.closed_loop.tracking import world_to_ego
from inmp.metrics.paired import mcnemar_exact, wilson_interval
from inmp.model.detection import Detections
from inmp.world.sim import World, WorldConfig

MODES = ("none", "nofp", "fill", "pos", "vel", "all")
MATCH_M = 2.0


def gt_vehicles(world: World, half: float = 32.0) -> np.ndarray:
    """The world's vehicles but the SDV as boxes [G, 7] (x, y, w, l, yaw, vx, vy), SDV frame."""
    ag = world.agents()
    keep = (ag["ids"] != 0) & (ag["cls"] == inmp.VEHICLE)
    st, size = ag["states"][keep], ag["size"][keep]
    boxes = np.c_[st[:, :2], size[:, 1], size[:, 0], st[:, 2], st[:, 3:5]]
    g = world_to_ego(boxes, world.ego_state()[:3])
    return g[(np.abs(g[:, 0]) < half) & (np.abs(g[:, 1]) < half)]


def correct(d: Detections, g: np.ndarray, mode: str) -> Detections:
    """One sample's detections ``d`` with ``mode``'s errors replaced by the GT boxes ``g``."""
    v = d.valid[0].cpu().numpy()
    b = d.boxes[0].double().cpu().numpy()[v].copy()
    s, c = d.scores[0].cpu().numpy()[v].copy(), d.cls[0].cpu().numpy()[v].copy()
    veh = np.flatnonzero(c == inmp.VEHICLE)
    taken: set[int] = set()
    matched = np.zeros(len(g), bool)
    for i in range(len(g)):
        dist = np.hypot(b[veh, 0] - g[i, 0], b[veh, 1] - g[i, 1])
        for j in np.argsort(dist):
            if dist[j] >= MATCH_M:
                break
            k = int(veh[j])
            if k in taken:
                continue
            taken.add(k)
            matched[i] = True
            if mode in ("vel", "all"):
                b[k, 5:7] = g[i, 5:7]
            if mode in ("pos", "all"):
                b[k, :5] = g[i, :5]
            break
    if mode in ("nofp", "all"):
        keep = np.array([k in taken or c[k] != inmp.VEHICLE for k in range(len(b))], bool)
        b, s, c = b[keep], s[keep], c[keep]
    if mode in ("fill", "all"):
        miss = g[~matched]
        b, s = np.r_[b, miss], np.r_[s, np.ones(len(miss))]
        c = np.r_[c, np.full(len(miss), inmp.VEHICLE)]
    return Detections.of_sample(b, s, c, d.boxes.device)


def episode(ckpt: str, seed: int, mode: str) -> dict:
    """One closed-loop episode with ``mode``'s oracle between the detector and the planner."""
    policy = PolicySpec("network", ckpt=ckpt, perception="tracked")()
    world = World(WorldConfig(), seed)

    def oracle(d: Detections) -> Detections:
        return d if mode == "none" else correct(d, gt_vehicles(world), mode)

    # the planner's own threshold, so that "none" plans against exactly its learned detections
    oracle.birth_score = float(policy.module.net.detection_cfg["score_thresh"])
    policy._tracked = lambda pose, t: {"tracker": oracle}
    r = drive(world, policy)
    return {k: bool(r[k]) for k in ("success", "collision", "timeout")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--seed-start", type=int, default=32000)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    args = ap.parse_args()
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    modes = ["none"] + [m for m in args.modes if m != "none"]
    print(f"{args.ckpt}: {len(seeds)} episodes, seeds {seeds[0]}..{seeds[-1]}")
    ref = None
    for mode in modes:
        rows = [episode(args.ckpt, s, mode) for s in seeds]
        sr = np.array([r["success"] for r in rows])
        lo, hi = wilson_interval(int(sr.sum()), len(rows))
        line = (
            f"{mode:>5}: SR {sr.mean():.3f} [{lo:.3f}, {hi:.3f}]  collisions "
            f"{np.mean([r['collision'] for r in rows]):.3f}  timeouts "
            f"{np.mean([r['timeout'] for r in rows]):.3f}"
        )
        if ref is None:
            ref = sr
        else:
            t = mcnemar_exact(sr, ref)
            line += f"  vs none: only {mode} {t['b']}, only none {t['c']}, p {t['p_value']:.3f}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
