"""Closed-loop results: one driver's metrics, and two drivers paired on the same episodes.

``closed_loop_metrics(episodes)``: SR (with its 95 % Wilson interval SR_lo / SR_hi), RL,
failure rates and planning times of one driver.

A paired comparison drives two *arms* on identical episode seeds (checked after the run, not
assumed) and compares their per-episode success (``inmp.metrics.paired``):

- a network checkpoint: A = ``interactive`` (f_I), B = ``non_interactive`` (f_NI), the same
  weights, perception, candidates (seeded per run) and worlds; only the planner's cost differs;
- the privileged experts: A = ``expert``, B = ``expert_ni`` (``ExpertDriver(interactive=False)``).

``run_paired(compare_arms(PolicySpec("expert")), [WorldConfig()], seeds)`` is the Python way
to the expert pair; ``python -m inmp.evaluate ... closed_loop.compare_modes=true`` the CLI one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from inmp.closed_loop.episodes import run_closed_loop
from inmp.closed_loop.modes import PLANNER_MODES
from inmp.closed_loop.policies import PolicySpec
from inmp.metrics.paired import mcnemar_exact, paired_bootstrap_diff, wilson_interval
from inmp.world.sim import WorldConfig

EXPERT_ARMS = ("expert", "expert_ni")
PAIRED_SCALARS = (
    "SR_A",
    "SR_B",
    "SR_diff",
    "SR_diff_lo",
    "SR_diff_hi",
    "b",
    "c",
    "p_value",
    "collision_rate_A",
    "collision_rate_B",
)


def closed_loop_metrics(episodes: list[dict]) -> dict:
    """SR (+ Wilson 95 % SR_lo / SR_hi), RL, failure rates, time median / p90
    (``ClosedLoopStats``) and the network / flow time medians over episode records."""
    from inmp.metrics.closed_loop import ClosedLoopStats

    stats = ClosedLoopStats()
    stats.update(episodes)
    out = {k: float(v) for k, v in stats.compute().items()}
    out["episodes"] = int(out["episodes"])
    out["SR_lo"], out["SR_hi"] = wilson_interval(
        sum(bool(e["success"]) for e in episodes), len(episodes)
    )
    for key in ("net", "flow"):
        times = [t for e in episodes for t in e[f"{key}_times"]]
        out[f"{key}_time_median"] = float(np.median(times)) if times else None
    return out


def compare_arms(spec: PolicySpec) -> list[tuple[str, PolicySpec]]:
    """The (label, spec) arms A, B of a paired comparison built from ``spec``: a network in both
    planner modes (its perception kept), or expert vs expert_ni for ``expert`` / ``expert_ni``."""
    if spec.kind == "network":
        if spec.planner_mode is not None:
            raise ValueError(
                f"planner_mode={spec.planner_mode} conflicts with closed_loop."
                "compare_modes=true, which drives both planner modes; use "
                "planner_mode=null"
            )
        return [(m, replace(spec, planner_mode=m)) for m in PLANNER_MODES]
    if spec.kind in EXPERT_ARMS:
        return [(k, replace(spec, kind=k)) for k in EXPERT_ARMS]
    raise ValueError(
        f"closed_loop.compare_modes=true: {spec.kind} has no interactive / "
        "non-interactive counterpart; compare a network checkpoint (f_I vs f_NI) "
        "or ckpt=expert (expert vs expert_ni)"
    )


def check_same_episodes(episodes: dict[str, list[dict]], seeds: Sequence[int]) -> None:
    """Raise AssertionError unless every arm drove exactly ``seeds``, in order, in the same
    worlds: the paired statistics are meaningless otherwise."""
    seeds = [int(s) for s in seeds]
    for label, eps in episodes.items():
        got = [int(e["seed"]) for e in eps]
        if got != seeds:
            raise AssertionError(
                f"paired comparison: arm {label} drove seeds {got}, expected {seeds}"
            )
    worlds = {label: [e["world"] for e in eps] for label, eps in episodes.items()}
    first = next(iter(worlds.values()))
    for label, w in worlds.items():
        if w != first:
            raise AssertionError(f"paired comparison: arm {label} drove other world configs")


def paired_result(
    episodes: dict[str, list[dict]],
    seeds: Sequence[int],
    n_boot: int = 10000,
    seed: int = 0,
    level: float = 0.95,
) -> dict:
    """The paired statistics of two arms {A label: episodes, B label: episodes} on ``seeds``.

    Returns {"A", "B" (labels), "seeds", "success_A", "success_B" (per-episode 0 / 1 in seed
    order), "n", "both", "neither", "b" (only A succeeded), "c" (only B succeeded),
    "p_value" (exact McNemar, two-sided), "SR_A", "SR_B", "SR_diff" (SR_A - SR_B),
    "SR_diff_lo", "SR_diff_hi" (paired bootstrap percentile interval at ``level``),
    "collision_rate_A", "collision_rate_B", "n_boot", "boot_seed", "level", "test"}."""
    if len(episodes) != 2:
        raise ValueError(f"a paired comparison needs exactly 2 arms, got {list(episodes)}")
    check_same_episodes(episodes, seeds)
    (la, ea), (lb, eb) = episodes.items()
    sa, sb = [int(e["success"]) for e in ea], [int(e["success"]) for e in eb]
    mc = mcnemar_exact(sa, sb)
    diff, lo, hi = paired_bootstrap_diff(sa, sb, int(n_boot), int(seed), float(level))
    return {
        "A": la,
        "B": lb,
        "seeds": [int(s) for s in seeds],
        "success_A": sa,
        "success_B": sb,
        **mc,
        "SR_A": float(np.mean(sa)),
        "SR_B": float(np.mean(sb)),
        "SR_diff": diff,
        "SR_diff_lo": lo,
        "SR_diff_hi": hi,
        "collision_rate_A": float(np.mean([bool(e["collision"]) for e in ea])),
        "collision_rate_B": float(np.mean([bool(e["collision"]) for e in eb])),
        "n_boot": int(n_boot),
        "boot_seed": int(seed),
        "level": float(level),
        "test": "McNemar exact two-sided (binomial on b + c); interval: paired bootstrap "
        "percentile over episodes",
    }


def run_paired(
    arms: list[tuple[str, PolicySpec]],
    world_cfgs: Sequence[WorldConfig],
    seeds: Sequence[int],
    workers: int = 1,
    max_steps: int | None = None,
    video_seed: int | None = None,
    video_dir: str | Path = ".",
    video_suffix: str = "",
    n_boot: int = 10000,
    boot_seed: int = 0,
    level: float = 0.95,
) -> dict:
    """Drive each arm on the same ``seeds`` (one ``run_closed_loop`` each) and pair them.

    Returns {"arms": {label: {"perception", "planner_mode", "metrics"}}, "paired":
    ``paired_result``, "episodes": every arm's records, each with its "arm", "metrics": the flat
    ``<label>/<metric>`` and ``paired/<stat>`` scalars}. The video_seed episode of an arm goes
    to ``episode_<seed><video_suffix>_<label>.mp4``."""
    by_arm: dict[str, list[dict]] = {}
    for label, spec in arms:
        by_arm[label] = run_closed_loop(
            spec,
            world_cfgs,
            seeds,
            workers,
            max_steps,
            video_seed,
            video_dir,
            f"{video_suffix}_{label}",
        )
    paired = paired_result(by_arm, seeds, n_boot, boot_seed, level)
    out: dict = {"arms": {}, "paired": paired, "episodes": [], "metrics": {}}
    for label, eps in by_arm.items():
        m = closed_loop_metrics(eps)
        out["arms"][label] = {
            "perception": eps[0]["perception"],
            "planner_mode": eps[0]["planner_mode"],
            "metrics": m,
        }
        out["episodes"] += [{**e, "arm": label} for e in eps]
        out["metrics"].update({f"{label}/{k}": v for k, v in m.items()})
    out["metrics"].update({f"paired/{k}": paired[k] for k in PAIRED_SCALARS})
    return out
