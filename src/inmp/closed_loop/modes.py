"""Evaluation modes of a learned planner: what it perceives and which planner cost it uses.

- perception: ``learned`` (the network's own detections, the benchmark) | ``gt`` (the GT
  agents' exact present state, futures unknown: separates planning from detection errors);
- planner mode: ``None`` (the checkpoint's own, ``planner.mode`` of its training config) |
  ``interactive`` (f_I, eq. 13) | ``non_interactive`` (f_NI): the inference-time cost only, so
  one checkpoint can be driven both ways.

``output_suffix`` turns a mode into the file-name suffix of ``inmp.evaluate``'s results, so
results of different modes never overwrite each other (``eval.json`` is the default mode).
Light on purpose (no torch import): ``inmp.evaluate`` checks its config with it up front.
"""

from __future__ import annotations

PERCEPTIONS = ("learned", "gt")
PLANNER_MODES = ("interactive", "non_interactive")


def check_perception(value) -> str:
    """``value`` if it is one of PERCEPTIONS, else one ValueError naming the key."""
    if value not in PERCEPTIONS:
        raise ValueError(
            f"perception={value!r} must be one of {PERCEPTIONS} (learned: the "
            "network's detections; gt: the GT agents' present state, no future)"
        )
    return str(value)


def check_planner_mode(value) -> str | None:
    """``value`` if it is None or one of PLANNER_MODES, else one ValueError naming the key."""
    if value is not None and value not in PLANNER_MODES:
        raise ValueError(
            f"planner_mode={value!r} must be null (the checkpoint's own) or one of {PLANNER_MODES}"
        )
    return None if value is None else str(value)


def output_suffix(
    perception: str = "learned", planner_mode: str | None = None, paired: bool = False
) -> str:
    """File-name suffix of a mode: "" for learned perception with the checkpoint's own planner;
    then ``_gt``, ``_interactive`` / ``_non_interactive`` and ``_paired`` (both modes), in that
    order, e.g. ``eval_gt_non_interactive.json``, ``eval_paired.json``."""
    parts = ["gt"] if check_perception(perception) == "gt" else []
    mode = check_planner_mode(planner_mode)
    if mode is not None:
        parts.append(mode)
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
