"""DAgger for the SDV's cheap energies: windows of the SDV's own closed-loop states, labelled
with the privileged expert's future from each of them.

Why: fitted on the expert's windows, E_m + E_h (``bench_route_prior.py``) reach 3.2 m plan L2
@4 s alone and buy 0.5-1.8 m in INMP-S's cost, but every variant costs 17-28 points of
closed-loop SR at 32 cars, as collisions in the merge zone: the terms learned the speed the
expert keeps on the ramp, and the expert's windows never show the states a faster SDV reaches
(closing on a main-lane car it cannot merge in front of). DAgger (Ross et al., AISTATS 2011)
aggregates exactly those states: the SDV with the terms drives, and at every planning step a
copy of the world is handed to the expert for the window's future (4 s), which is the label.
The SDV's node, route, past and GT actors then come from ``window_geometry`` as in a stored
window, so ``bench_route_prior.py fit`` trains on the aggregate unchanged:

    python benchmarks/bench_dagger.py rollout --ckpt run_em.ckpt --seeds 52000 80 --out dag.pt
    python benchmarks/bench_dagger.py merge tr.pt dag.pt --out tr_dag.pt
    python benchmarks/bench_route_prior.py fit --train tr_dag.pt --val va.pt --history \\
        --stream --gaps --out em_dag.pt

(the measured variants, with ``collect --detections`` / ``fit --actors det``, are in
docs/results.md, "DAgger for the SDV's cheap energies"; the best, ``fit --actors det --hidden
128 --steps 6000 --follow-route`` with the SDV's candidates along its route, in "The SDV's
candidates along its route"). The rollout also keeps, per window, the actor nodes the SDV
planned against (``det_*``: its detections). ``merge`` ignores ``follow_route`` in the parts'
sampler configs (the fit chooses it); any other difference of the SDV's prior is refused.

``--dart SIGMA_ACC SIGMA_STEER TAU LO HI`` collects DART windows instead (``NoisyExpert``: the
expert in control with noisy actions and a desired speed offset by U(LO, HI), the checkpoint's
SDV beside it for its detections only; measured: they do not replace the learner's windows,
docs/results.md, "DART windows").

``--vehicles`` cycles the traffic density over the episodes (default 28 32: the closed loop's
default and its dense setting); ``--label-hz`` labels every n-th plan only (the expert's 4-s
world copy is the rollout's cost). The seeds must be held out of the checkpoint's data splits
and of every evaluation seed set (checked against the splits; the evaluation sets are yours).
The labeller, the rollout and the merge are the package's (``inmp.closed_loop.dagger``), which
the training job's ``sdv_prior`` stage runs once per main job with the student itself driving
(docs/results.md, "One DAgger iteration of the student itself"); this is their command line,
with DART beside them (beyond the paper).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from inmp.closed_loop.dagger import (
    label_every,
    labelled_episode,
    merge_windows,
    network_episode,
    rollout_windows,
)
from inmp.closed_loop.policies import Policy
from inmp.world.expert import ExpertDriver
from inmp.world.sim import World

# the expert's gap acceptance (``ExpertDriver``), which ``NoisyExpert``'s ``gaps`` scales
GAP_KEYS = ("min_gap", "front_headway", "rear_headway", "coop_rear_headway", "ttc_min")


class NoisyExpert(Policy):
    """DART (Laskey et al., CoRL 2017): the expert drives with AR(1) noise on its actions
    (acceleration [m/s^2], steering [rad]; correlation time ``tau`` [s], drawn from the
    episode's seed; ``speed`` (lo, hi): its desired speed offset by U(lo, hi) m/s per episode),
    so the SDV visits the states around the expert's path that a learned policy drifts into
    (faster, slower, off centre) without a learned policy in control; the labels are the clean
    expert's futures from those states (``expert_future``). ``gaps`` (lo, hi): the gap
    acceptance's minimum gap, headways and time-to-collision scaled by U(lo, hi) per episode (a
    DART of the merge decision: the careless merger is 0). ``perceiver``: a network policy run
    beside it at every step, its plan discarded, for the detections (``last``) and ``module``
    the ``Labeller`` reads."""

    name = "dart"

    def __init__(
        self,
        sigma: tuple[float, float],
        tau: float,
        speed: tuple[float, float] = (0.0, 0.0),
        perceiver=None,
        gaps: tuple[float, float] = (1.0, 1.0),
    ):
        self.sigma, self.tau, self.speed = np.asarray(sigma, float), float(tau), speed
        self.gaps = gaps
        self.perceiver = perceiver

    def __getattr__(self, name: str):  # module, data_cfg, last: the perceiver's
        if name == "perceiver":
            raise AttributeError(name)
        return getattr(self.perceiver, name)

    def reset(self, world: World) -> None:
        super().reset(world)
        if self.perceiver is not None:
            self.perceiver.reset(world)
        self.driver = ExpertDriver(world)
        self.rng = np.random.default_rng([int(world.seed), 5107])
        self.driver.v0 += self.rng.uniform(*self.speed)
        # a stream of its own: the action noise of a seed does not depend on ``gaps``
        f = np.random.default_rng([int(world.seed), 5108]).uniform(*self.gaps)
        for k in GAP_KEYS:
            setattr(self.driver, k, f * getattr(self.driver, k))
        self.rho = float(np.exp(-world.dt / self.tau))
        self.noise = self.rng.normal(size=2) * self.sigma  # stationary from the first step

    def act(self, world: World) -> tuple[float, float]:
        if self.perceiver is not None:
            self.perceiver.act(world)
        acc, steer = self.driver.act()
        kick = self.rng.normal(size=2) * self.sigma * np.sqrt(1.0 - self.rho**2)
        self.noise = self.rho * self.noise + kick
        return acc + float(self.noise[0]), steer + float(self.noise[1])


def _dart_episode(
    ckpt: str,
    world_cfg,
    seed: int,
    replan_hz: float,
    label_hz: float,
    dart: tuple[float, ...],
    gaps: tuple[float, float] = (1.0, 1.0),
) -> tuple[dict, dict]:
    """One episode of a ``NoisyExpert`` (``dart`` = (sigma_acc, sigma_steer, tau, speed_lo,
    speed_hi), its gap acceptance scaled by U(``gaps``)) with the checkpoint's SDV perceiving."""
    from inmp.closed_loop.episodes import _policy
    from inmp.closed_loop.policies import PolicySpec

    net = _policy(PolicySpec(kind="network", ckpt=ckpt, replan_hz=replan_hz))
    policy = NoisyExpert(dart[:2], dart[2], dart[3:], perceiver=net, gaps=gaps)
    return labelled_episode(policy, world_cfg, seed, replan_hz, label_hz)


def rollout(args: argparse.Namespace) -> None:
    from omegaconf import OmegaConf

    from inmp.jobs.checkpoint import load_module
    from inmp.jobs.eval_config import episode_seeds, world_configs

    _, cfg = load_module(args.ckpt)
    first, count = args.seeds
    cl = OmegaConf.create(
        {
            "scenarios": [{"scenario": "merge", "vehicles": v} for v in args.vehicles],
            "duration_s": None,
            "replan_hz": args.replan_hz,
            "route_lanes": None,
            "episodes": count,
            "seed_start": first,
        }
    )
    worlds, seeds = world_configs(cl, cfg), episode_seeds(cl, cfg)
    if not args.dart and tuple(args.dart_gaps) != (1.0, 1.0):
        raise SystemExit("rollout: --dart-gaps scales the noisy expert's gaps: add --dart")
    label_hz = args.label_hz or args.replan_hz
    try:
        label_every(float(worlds[0].sim_hz), args.replan_hz, label_hz)
    except ValueError as err:
        raise SystemExit(f"rollout: --label-hz / --replan-hz: {err}") from None
    base = [
        (args.ckpt, worlds[i % len(worlds)], s, args.replan_hz, label_hz)
        for i, s in enumerate(seeds)
    ]
    if args.dart:
        dart, gaps = tuple(args.dart), tuple(args.dart_gaps)
        recs, d = rollout_windows([(*j, dart, gaps) for j in base], args.workers, _dart_episode)
    else:
        recs, d = rollout_windows(base, args.workers, network_episode)
    model = cfg["model"]
    d["meta"] = {"sampler": model["sampler"], "num_past": model["bev"]["num_past"]}
    torch.save(d, args.out)
    sr = np.mean([r["success"] for r in recs])
    coll = np.mean([r["collision"] for r in recs])
    print(f"{len(recs)} episodes: SR {sr:.3f}, collisions {coll:.3f}")
    print(f"{len(d['state'])} labelled windows -> {args.out}")


def merge(args: argparse.Namespace) -> None:
    """The windows of several collect / rollout files in one (their samplers must agree)."""
    ds = [torch.load(p, weights_only=False) for p in args.parts]
    try:
        out = merge_windows(ds)
    except ValueError as err:
        raise SystemExit(f"merge: {args.parts}: {err}") from None
    torch.save(out, args.out)
    print(f"{[len(d['state']) for d in ds]} windows -> {len(out['state'])} in {args.out}")


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("rollout")
    r.add_argument("--ckpt", required=True)
    r.add_argument("--seeds", type=int, nargs=2, metavar=("FIRST", "COUNT"), required=True)
    r.add_argument("--vehicles", type=int, nargs="+", default=[28, 32])
    r.add_argument("--replan-hz", type=float, default=2.0)
    r.add_argument(
        "--label-hz",
        type=float,
        default=None,
        help="labelled windows per second (a divisor of --replan-hz; default: every plan)",
    )
    r.add_argument("--workers", type=int, default=2)
    r.add_argument(
        "--dart",
        type=float,
        nargs=5,
        metavar=("SIGMA_ACC", "SIGMA_STEER", "TAU", "SPEED_LO", "SPEED_HI"),
        help="the expert with AR(1) action noise and its desired speed offset by U(lo, hi) "
        "drives, --ckpt's SDV only perceives (DART)",
    )
    r.add_argument(
        "--dart-gaps",
        type=float,
        nargs=2,
        default=(1.0, 1.0),
        metavar=("LO", "HI"),
        help="--dart: the expert's gap acceptance scaled by U(LO, HI) per episode",
    )
    r.add_argument("--out", required=True)
    m = sub.add_parser("merge")
    m.add_argument("parts", nargs="+")
    m.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(2)
    {"rollout": rollout, "merge": merge}[args.cmd](args)


if __name__ == "__main__":
    main()
