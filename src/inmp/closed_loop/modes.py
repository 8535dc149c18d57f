"""Evaluation modes of a learned planner: what it perceives and which planner cost it uses.

- perception: ``learned`` (the network's own detections, the benchmark) | ``gt`` (the GT
  agents' exact present state, futures unknown: separates planning from detection errors) |
  ``tracked`` (the network's detections through ``inmp.closed_loop.tracking.BevTracker``);
- planner mode: ``None`` (the checkpoint's own, ``planner.mode`` of its training config) |
  ``interactive`` (f_I, eq. 13) | ``non_interactive`` (f_NI): the inference-time cost only, so
  one checkpoint can be driven both ways;
- inference overrides (``inference.yield_prob=0.5 inference.score_thresh=0.3``):
  knobs of a trained INMP net that change no weight — the planner's yield_prob (f_I hedged
  with f_NI, ``inmp.model.planner``), its safety_weight (E_s in the SDV's cost), the detection
  score threshold, the fixed eval-mode w_g of E_g, E_r's w_r and E_s's eval-mode margins
  d_safe / d_lon / d_actors — so one checkpoint can be probed at other operating points.

``output_suffix`` turns a mode into the file-name suffix of ``inmp.evaluate``'s results, so
results of different modes never overwrite each other (``eval.json`` is the default mode).
Light on purpose (no torch import): ``inmp.evaluate`` checks its config with it up front.
"""

from __future__ import annotations

PERCEPTIONS = ("learned", "gt", "tracked")
PLANNER_MODES = ("interactive", "non_interactive")
INFERENCE_KEYS = (
    "yield_prob",
    "score_thresh",
    "goal_weight",
    "safety_weight",
    "drivable_weight",
    "drivable_margin",
    "drivable_lane_width",
    "d_safe",
    "d_lon",
    "d_actors",
    "dead_end_length",
    "dead_end_cost",
    "progress_weight",
    "plan_mbr",
    "prediction_mbr",
    "keep_speed_prob",
)
_IN_RANGE = (
    "yield_prob",
    "score_thresh",
    "dead_end_length",
    "keep_speed_prob",
)  # checked one by one below
_NON_NEGATIVE = tuple(k for k in INFERENCE_KEYS if k not in _IN_RANGE)


def check_perception(value) -> str:
    """``value`` if it is one of PERCEPTIONS, else one ValueError naming the key."""
    if value not in PERCEPTIONS:
        raise ValueError(
            f"perception={value!r} must be one of {PERCEPTIONS} (learned: the "
            "network's detections; gt: the GT agents' present state, no future; tracked: the "
            "network's detections through a BEV tracker over replans)"
        )
    return str(value)


def check_planner_mode(value) -> str | None:
    """``value`` if it is None or one of PLANNER_MODES, else one ValueError naming the key."""
    if value is not None and value not in PLANNER_MODES:
        raise ValueError(
            f"planner_mode={value!r} must be null (the checkpoint's own) or one of {PLANNER_MODES}"
        )
    return None if value is None else str(value)


def check_inference(overrides) -> tuple[tuple[str, float], ...]:
    """Sorted (key, value) pairs of an ``inference`` mapping (None / empty / null values: none),
    one ValueError naming the key for an unknown key or a value that is not a number in range."""
    items = {k: v for k, v in dict(overrides or {}).items() if v is not None}
    unknown = sorted(set(items) - set(INFERENCE_KEYS))
    if unknown:
        raise ValueError(
            f"inference.{unknown[0]} is unknown; the inference overrides are {INFERENCE_KEYS}"
        )
    out = []
    for key in sorted(items):
        try:
            value = float(items[key])
        except (TypeError, ValueError):
            raise ValueError(f"inference.{key}={items[key]!r} must be a number") from None
        if (
            (key in ("yield_prob", "keep_speed_prob") and not 0.0 <= value <= 1.0)
            or (key == "score_thresh" and not 0.0 <= value < 1.0)
            or (key in _NON_NEGATIVE and value < 0)
            or (key == "dead_end_length" and value <= 0)
        ):
            raise ValueError(
                f"inference.{key}={value} is out of range (yield_prob, keep_speed_prob and "
                f"score_thresh in [0, 1], dead_end_length > 0, {', '.join(_NON_NEGATIVE)} >= 0)"
            )
        out.append((key, value))
    return tuple(out)


def apply_inference(module, overrides) -> dict[str, float]:
    """Set the inference overrides on ``module.net`` (an InmpNet); returns them as a dict.
    ValueError for a non-empty override on a module without an INMP net (the baselines)."""
    items = dict(check_inference(overrides))
    if not items:
        return {}
    net = getattr(module, "net", None)
    if not callable(getattr(net, "set_inference", None)):
        raise ValueError(
            f"inference={items} needs an INMP checkpoint (teacher / student); "
            f"{type(module).__name__} has no planner, detector or E_g to set"
        )
    net.set_inference(**items)
    return items


def output_suffix(
    perception: str = "learned",
    planner_mode: str | None = None,
    paired: bool = False,
    inference=None,
) -> str:
    """File-name suffix of a mode: "" for learned perception with the checkpoint's own planner;
    then ``_gt``, ``_interactive`` / ``_non_interactive``, one ``_<key><value>`` per inference
    override and ``_paired`` (both modes), in that order, e.g. ``eval_gt_non_interactive.json``,
    ``eval_yield_prob0.5_paired.json``."""
    perception = check_perception(perception)
    parts = [perception] if perception != "learned" else []
    mode = check_planner_mode(planner_mode)
    if mode is not None:
        parts.append(mode)
    parts += [f"{k}{v:g}" for k, v in check_inference(inference)]
    if paired:
        parts.append("paired")
    return "".join(f"_{p}" for p in parts)


def apply_planner_mode(module, mode: str | None) -> str | None:
    """Set ``module``'s planner mode (None: leave the checkpoint's own); returns the mode in
    effect (None for a module without planner modes, i.e. the CIL / VTP / ego-MLP baselines).

    Raises ValueError for a non-null ``mode`` on a module whose ``net`` has no
    ``set_planner_mode`` (the baselines plan without actors, so there is no f_I / f_NI)."""
    mode = check_planner_mode(mode)
    net = getattr(module, "net", None)
    if mode is not None:
        if not callable(getattr(net, "set_planner_mode", None)):
            raise ValueError(
                f"planner_mode={mode} needs an INMP checkpoint (teacher / student); "
                f"{type(module).__name__} has no interactive / non-interactive "
                "planner (baselines plan without actors): use planner_mode=null"
            )
        net.set_planner_mode(mode)
    cfg = getattr(net, "planner_cfg", None)
    return cfg.get("mode") if isinstance(cfg, dict) else None
