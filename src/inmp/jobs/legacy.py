"""Configs of checkpoints written before the model group became the constructors' arguments
(``inmp.jobs.schema``; run records and checkpoints up to commit 4bdf42d), upgraded on load so
that old weights keep loading and evaluating.

The renames (old key -> new key), all else unchanged:

- ``model.{image_size, grid, num_past, map_channels, use_flow}`` -> ``model.bev.*``;
- ``model.preset`` (a name for BevConfig overrides kept in code) -> every ``model.bev`` field
  written out (the frozen presets below);
- ``model.energy_hidden`` -> ``model.unary.hidden``;
- ``model.sampler.{num_candidates, future}`` keep their names (now TrajectorySampler's);
- ``planner.{lbp_iters, lbp_damping}`` -> ``planner.{iters, damping}``;
- fields the old code filled from defaults (model, planner, loss and optim) are written out
  with those defaults.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

from inmp.jobs.schema import parameters
from inmp.model.bev import BevConfig
from inmp.model.detection import AnchorConfig, detect
from inmp.model.energy import SafetyEnergy, UnaryEnergy
from inmp.model.planner import plan
from inmp.model.sampler import TrajectorySampler

# The old ``inmp.model.bev.BEV_PRESETS`` (overrides of the BevConfig defaults), frozen.
_TINY = dict(
    depth=[2.0, 26.0, 2.0],
    stride=8,
    context_channels=8,
    fuse_channels=16,
    bev_channels=16,
    map_feature_channels=8,
    map_stride=2,
    image_backbone="mobilenetv3_small_050",
    flow_backbone="mobilenetv3_small_050",
    map_backbone="mobilenetv3_small_050",
)
_CPU = dict(
    depth=[2.0, 34.0, 1.0],
    stride=8,
    context_channels=32,
    fuse_channels=64,
    bev_channels=48,
    map_feature_channels=16,
    map_stride=2,
    image_backbone="mobilenetv3_small_100",
    flow_backbone="mobilenetv3_small_050",
    map_backbone="mobilenetv3_small_050",
)
_PRESETS = {"tiny": _TINY, "cpu": _CPU, "paper": {}}
# What the old build_inmp / InmpNet filled in when a key was absent.
_OLD_DETECTION = {"score_thresh": 0.3, "nms_iou": 0.2, "max_det": 64}
_OLD_TOP = {
    "use_flow": False,
    "num_past": 5,
    "map_channels": 4,
    "head_hidden": 64,
    "energy_hidden": 128,
    "max_actors": 8,
    "gt_threshold": 1.0,
    "goal_weight": 1.0,
    "eval_goal_weight": None,
    "drivable_weight": 0.0,
}
# What the old loss / optimiser code read with .get(key, default).
_OLD_LOSS = {
    "do": False,
    "dp": False,
    "df": False,
    "p_target": "hard",
    "p_temperature": 1.0,
    "lambda_depth": 0.0,
    "cls_loss": "hard_negative",
    "focal_gamma": 2.0,
    "focal_alpha": 0.25,
    "neg_pos_ratio": 3.0,
    "distill_temperature": 1.0,
}
_OLD_OPTIM = {"weight_decay": 0.0, "scheduler": "none", "warmup_steps": 0}
# Keys added after the schema layout, with the value that reproduces the older runs.
_ADDED = {
    "model": {
        "occupancy_hidden": 0,
        "ego_history": {
            "hidden": 0,
            "lon_scale": 5.0,
            "lat_scale": 2.0,
            "yaw_scale": 0.2,
            "lateral": True,
        },
        "eval_plan_mbr": 0.0,
        "eval_prediction_mbr": 0.0,
        "interaction": {
            "hidden": 0,
            "reach": 25.0,
            "lon_scale": 20.0,
            "lat_scale": 4.0,
            "speed_scale": 10.0,
        },
        "route_ahead": {
            "hidden": 0,
            "lat_scale": 2.0,
            "length_scale": 50.0,
            "lon_scale": 5.0,
            "yaw_scale": 0.2,
            "speed_scale": 20.0,
            "stream": False,
            "gaps": False,
        },
        "drivable_margin": 0.0,
        "drivable_lane_width": 0.0,
        "bev": {"temporal_frames": "world"},
        "anchors": {"vel_relative": False},
        "unary": {"node_feature": False},
        "safety": {"eval_d_safe": None, "eval_d_lon": None, "eval_d_actors": None},
        "goal": {"dead_end_length": 60.0, "dead_end_cost": 0.0, "eval_progress_weight": 0.0},
        "sampler": {"eval_keep_speed_prob": None},
    },
    "loss": {
        "lambda_occ": 0.0,
        "p_ego_weight": 1.0,
        "node_noise": [0.0, 0.0, 0.0, 0.0],
        "node_noise_prob": 0.0,
    },
}


def _fill(cfg: dict, new: dict) -> dict:
    """``cfg`` with the keys of ``new`` it lacks, nested dicts filled the same way."""
    out = {**new, **cfg}
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            out[k] = _fill(cfg[k], v)
    return out


_BEV_TOP = ("image_size", "grid", "num_past", "map_channels", "use_flow")


def _defaults(fn: Callable, exclude: tuple[str, ...] = ()) -> dict:
    """The default of every argument of ``fn`` (a class: its ``__init__``) that has one."""
    return {
        p.name: _plain(p.default)
        for p in parameters(fn)
        if p.default is not p.empty and p.name not in exclude
    }


def _plain(v):
    """Tuples as lists (the YAML form)."""
    return [_plain(x) for x in v] if isinstance(v, (tuple, list)) else v


def is_legacy(model: dict) -> bool:
    """Whether a model config has the old layout (a ``preset``, or BEV fields at the top)."""
    return "preset" in model or any(k in model for k in _BEV_TOP)


def upgrade_model(old: dict) -> dict:
    """The new ``model`` config of an old one (see the module docstring)."""
    old = {**_OLD_TOP, **copy.deepcopy(old)}
    preset = old.pop("preset", "paper")
    if preset not in _PRESETS:
        raise ValueError(f"legacy model.preset={preset!r}: one of {sorted(_PRESETS)} expected")
    bev = {
        **_defaults(BevConfig, ("grid",)),
        **_PRESETS[preset],
        **{k: old.pop(k) for k in _BEV_TOP if k in old},
        **(old.pop("bev", None) or {}),
    }
    bev["grid"] = {"_target_": "inmp.core.grid.BevGrid", **bev["grid"]}
    sampler = {**_defaults(TrajectorySampler), **(old.pop("sampler", None) or {})}
    sampler.setdefault("num_candidates", 30)
    new = {
        "_target_": "inmp.model.inmp.InmpNet",
        "bev": {"_target_": "inmp.model.bev.BevConfig", **bev},
        "anchors": {
            "_target_": "inmp.model.detection.AnchorConfig",
            **_defaults(AnchorConfig),
            **(old.pop("anchors", None) or {}),
        },
        "sampler": {"_target_": "inmp.model.sampler.TrajectorySampler", **sampler},
        "unary": {
            **_defaults(UnaryEnergy, ("F", "dt")),
            "hidden": old.pop("energy_hidden"),
            **(old.pop("unary", None) or {}),
        },
        "safety": {**_defaults(SafetyEnergy, ("dt",)), **(old.pop("safety", None) or {})},
        "detection": {
            **_defaults(detect, ("vel_scale",)),
            **_OLD_DETECTION,
            **(old.pop("detection", None) or {}),
        },
        **old,
    }
    return _fill(new, _ADDED["model"])


def upgrade_planner(old: dict) -> dict:
    """The new ``planner`` config of an old one (``lbp_*`` renamed, defaults written out)."""
    old = copy.deepcopy(old)
    for a, b in (("lbp_iters", "iters"), ("lbp_damping", "damping")):
        if a in old:
            old[b] = old.pop(a)
    return {**_defaults(plan, ("plan_mbr", "prediction_mbr", "cand")), "chunk": None, **old}


def _added(cfg: dict) -> dict:
    """``cfg`` with the groups' later keys (``_ADDED``) filled in where they are absent."""
    out = {**cfg, **{g: _fill(cfg[g], new) for g, new in _ADDED.items() if g in cfg}}
    return cfg if out == cfg else out


def upgrade(cfg: dict) -> dict:
    """A whole run config: ``model`` and ``planner`` upgraded if they are of the old layout,
    then the fields that ``loss`` and ``optim`` lacked filled with the old code's defaults,
    and the keys added since (``_ADDED``) with the values older runs had."""
    if "model" not in cfg or not is_legacy(cfg["model"]):
        return _added(cfg)
    out = dict(cfg)
    out["model"] = upgrade_model(cfg["model"])
    if "planner" in cfg:
        out["planner"] = upgrade_planner(cfg["planner"])
    for group, old in (("loss", _OLD_LOSS), ("optim", _OLD_OPTIM)):
        if group in cfg:
            out[group] = {**old, **cfg[group]}
    return _added(out)
