"""The main job's report card: each target of the model that learns, its value and its floor.

``python -m inmp.train`` ends with this table (``runner``), from the final validation metrics
(open loop, val split) and, when ``final_eval.closed_loop_episodes > 0``, from a closed-loop
evaluation of the trained checkpoint on held-out seeds (``inmp.evaluate``, its ``eval.json``).
A target is "met", "MISSED" or "n/a" (not measured). The ego-status-only baseline needs a run
of its own, ``python -m inmp.train experiment=ego_mlp``: its closed-loop SR is taken from the
newest such run in the same runs folder that was evaluated on the same closed-loop seeds
(``baseline_metrics``), or from ``--baseline <its run dir>``.

``python -m inmp.targets <run dir> [--markdown] [--out FILE]`` prints (or writes) the same
report of a finished run from its ``metrics.json`` and ``eval.json``: the generated tables of
``docs/`` come from it.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Target:
    """``key`` compared with ``bound`` (a number) or ``factor`` x the metric ``relative_to``;
    ``floors``: metric keys printed beside it. ``higher``: the metric must be >= the bound."""

    name: str
    key: str
    higher: bool
    bound: float | None = None
    relative_to: str | None = None
    factor: float = 1.0
    floors: tuple[str, ...] = ()


# Keys of the open-loop validation metrics (no "val/" prefix) and of eval.json's closed loop.
TARGETS = (
    Target("closed loop SR (dense merge)", "SR", True, bound=0.60, floors=("SR_lo", "SR_hi")),
    Target("closed loop collision rate", "collision_rate", False, bound=0.10),
    Target(
        "SR above the ego-status MLP", "SR", True, relative_to="ego_mlp/SR", floors=("ego_mlp/SR",)
    ),
    Target(
        "plan L2@4s (m)",
        "plan_L2@4.0s",
        False,
        bound=3.0,
        floors=(
            "ego_cv_L2@4.0s",
            "ego_random_cand_L2@4.0s",
            "ego_best_cand_L2@4.0s",
            "gt_actor_plan_L2@4.0s",
        ),
    ),
    Target(
        "SDV candidates: best L2@4s (m)",
        "ego_best_cand_L2@4.0s",
        False,
        bound=1.5,
        floors=("ego_random_cand_L2@4.0s",),
    ),
    Target(
        "prediction L2@4s, matched (m)",
        "L2@4.0s",
        False,
        relative_to="cv_L2@4.0s",
        factor=0.9,
        floors=("cv_L2@4.0s", "cv_gt_L2@4.0s", "best_cand_L2@4.0s", "random_cand_L2@4.0s"),
    ),
    Target(
        "  the same, marginal mean (m)",
        "mean_L2@4.0s",
        False,
        relative_to="cv_L2@4.0s",
        factor=0.9,
    ),
    Target(
        "prediction L2@4s, GT actors (m)",
        "gt_actor_L2@4.0s",
        False,
        relative_to="gt_actor_cv_gt_L2@4.0s",
        floors=(
            "gt_actor_cv_gt_L2@4.0s",
            "gt_actor_best_cand_L2@4.0s",
            "gt_actor_random_cand_L2@4.0s",
        ),
    ),
    Target(
        "  the same, marginal mean (m)",
        "gt_actor_mean_L2@4.0s",
        False,
        relative_to="gt_actor_cv_gt_L2@4.0s",
    ),
    Target("vehicle AP@2m", "AP_vehicle@2.0", True, bound=0.50),
    Target("vehicle AP@1m", "AP_vehicle@1.0", True, bound=0.25),
)


def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def check(target: Target, metrics: dict) -> tuple[float, float, str]:
    """(value, threshold, verdict) of one target on a flat metric dict."""
    value = _num(metrics.get(target.key))
    if target.relative_to is not None:
        threshold = target.factor * _num(metrics.get(target.relative_to))
    else:
        threshold = float(target.bound)
    if math.isnan(value) or math.isnan(threshold):
        return value, threshold, "n/a"
    ok = value >= threshold if target.higher else value <= threshold
    return value, threshold, "met" if ok else "MISSED"


def _rows(metrics: dict, targets: tuple[Target, ...]):
    """Per target: (target, value, ">=" | "<=", threshold, verdict, its floors as text)."""
    for t in targets:
        value, threshold, verdict = check(t, metrics)
        floors = ", ".join(f"{k} {_num(metrics.get(k)):.3f}" for k in t.floors)
        yield t, value, ">=" if t.higher else "<=", threshold, verdict, floors


def report(metrics: dict, targets: tuple[Target, ...] = TARGETS) -> list[str]:
    """One line per target: name, value, the threshold it needs, the verdict, its floors."""
    return [
        f"{t.name:<34} {value:8.3f}  needs {rel} {threshold:7.3f}  {verdict:<6}"
        + (f"  [{floors}]" if floors else "")
        for t, value, rel, threshold, verdict, floors in _rows(metrics, targets)
    ]


def merge_metrics(validation: dict, closed_loop: dict | None) -> dict:
    """Validation metrics (``val/`` prefix dropped) and closed-loop metrics in one dict."""
    out = {k[4:] if k.startswith("val/") else k: v for k, v in validation.items()}
    out.update(closed_loop or {})
    return out


def markdown(metrics: dict, targets: tuple[Target, ...] = TARGETS) -> list[str]:
    """The report as a Markdown table: target | value | needs | verdict | floors."""
    return ["| target | value | needs | verdict | floors |", "|---|---|---|---|---|"] + [
        f"| {t.name.strip()} | {value:.3f} | {rel} {threshold:.3f} | {verdict} | {floors} |"
        for t, value, rel, threshold, verdict, floors in _rows(metrics, targets)
    ]


def run_metrics(run_dir: Path) -> dict:
    """A finished run's validation metrics (``metrics.json``) merged with its final
    evaluation (``eval.json``, when there is one)."""
    record = Path(run_dir) / "metrics.json"
    if not record.is_file():
        raise FileNotFoundError(f"{record} is missing: pass the run dir of a finished training run")
    validation = json.loads(record.read_text()).get("metrics") or {}
    ev = Path(run_dir) / "eval.json"
    closed = json.loads(ev.read_text()).get("metrics") if ev.is_file() else None
    return merge_metrics(validation, closed)


# experiment name of a baseline run -> the metric key its closed-loop SR fills
BASELINES = {"ego_mlp": "ego_mlp/SR"}


def _closed_loop_record(run_dir: Path) -> dict | None:
    ev = Path(run_dir) / "eval.json"
    if not ev.is_file():
        return None
    try:
        rec = json.loads(ev.read_text())
    except json.JSONDecodeError:
        return None
    return rec if rec.get("status") == "completed" and rec.get("seeds") else None


def baseline_metrics(run_dir: Path, explicit: list[Path] | None = None) -> dict:
    """The baselines' closed-loop SR for ``run_dir``'s targets: ``{"ego_mlp/SR": ...,
    "ego_mlp/run": its dir}``. ``explicit`` run dirs must be finished baseline runs evaluated on
    this run's seeds (else ValueError); without them, the newest sibling run of each baseline
    (same parent; run dirs are ``<start time>_<experiment>``, so only those named after a
    baseline are read) evaluated on the same seeds. Nothing found: {} (the target stays n/a)."""
    own = _closed_loop_record(run_dir)
    if own is None:
        return {}
    siblings = (
        d
        for d in sorted(Path(run_dir).parent.iterdir(), reverse=True)
        if d.is_dir() and d != Path(run_dir) and d.name.endswith(tuple(f"_{b}" for b in BASELINES))
    )
    found: dict = {}
    for d in explicit or siblings:
        rec = _closed_loop_record(d) or {}
        key = BASELINES.get(rec.get("experiment"))
        sr = (rec.get("metrics") or {}).get("SR")
        if key is None or sr is None:
            problem = f"not a finished run of {sorted(BASELINES)} with an eval.json"
        elif rec["seeds"] != own["seeds"]:
            problem = (
                f"was evaluated on other closed-loop seeds than {run_dir}: evaluate it on the "
                "same ones (inmp.evaluate closed_loop.seed_start=...)"
            )
        else:
            problem = None
        if problem and explicit:
            raise ValueError(f"--baseline {d}: {problem}")
        if not problem and key not in found:
            found[key], found[key.replace("/SR", "/run")] = sr, str(d)
    return found


def main(argv: list[str] | None = None) -> None:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m inmp.targets", description=__doc__)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--markdown", action="store_true", help="a Markdown table")
    ap.add_argument("--out", type=Path, help="write to this file instead of printing")
    ap.add_argument(
        "--baseline",
        type=Path,
        action="append",
        help="run dir of an ego_mlp run evaluated on the same seeds (default: the newest sibling)",
    )
    args = ap.parse_args(argv)
    m = run_metrics(args.run_dir) | baseline_metrics(args.run_dir, args.baseline)
    text = "\n".join(markdown(m) if args.markdown else report(m)) + "\n"
    if args.out:
        args.out.write_text(text)
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
