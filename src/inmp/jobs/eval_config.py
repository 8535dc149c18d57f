"""The checked settings of ``python -m inmp.evaluate`` (``conf/evaluate.yaml``): modes, the
perception / planner / inference modes, the targets they apply to, the closed-loop worlds and
held-out seeds; each bad key gets one ``EvaluationError`` that names it and the fix."""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import DictConfig, OmegaConf

from inmp.closed_loop.modes import (
    PLANNER_MODES,
    check_inference,
    check_perception,
    check_planner_mode,
    output_suffix,
)
from inmp.jobs.eval_logging import MODES as WANDB_MODES

MODES = ("open_loop", "closed_loop")
REFERENCES = ("expert", "expert_ni", "lane_keep")  # closed-loop reference drivers, no checkpoint
REFERENCE_PLANNER = {"expert": "interactive", "expert_ni": "non_interactive", "lane_keep": None}
SPLITS = ("val", "test")


class EvaluationError(ValueError):
    """An evaluation config that cannot work; the message names the key and the fix."""


# --- config checks ---------------------------------------------------------------------------
def wandb_mode(cfg: DictConfig) -> str:
    """``cfg.wandb`` as auto | on | off (YAML reads a bare on / off as a bool)."""
    mode = cfg.get("wandb", "auto")
    mode = {True: "on", False: "off"}.get(mode, mode) if isinstance(mode, bool) else str(mode)
    if mode not in WANDB_MODES:
        raise EvaluationError(
            f"wandb={mode} must be one of {WANDB_MODES} (auto: log to wandb when "
            "the checkpoint's training run did)"
        )
    return mode


def eval_modes(cfg: DictConfig) -> list[str]:
    """The checked ``eval.modes`` of an evaluation config (one of ``MODES`` each)."""
    modes = list(cfg.eval.modes)
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise EvaluationError(
            f"eval.modes={modes} must be a non-empty subset of {MODES}; use "
            "eval=open_loop, eval=closed_loop or eval=all"
        )
    return modes


@dataclass(frozen=True)
class EvalSettings:
    """The checked evaluation modes of a config (see the module docstring)."""

    perception: str  # learned | gt
    planner_mode: str | None  # None: the checkpoint's own
    compare: bool  # closed_loop.compare_modes: both planner modes, paired
    output_name: str  # the result file's name in each out dir
    video_suffix: str  # "" in the default mode, else e.g. "_gt" (episode_<seed>_gt.mp4)
    inference: tuple[tuple[str, float], ...] = ()  # sorted inference overrides


def eval_settings(cfg: DictConfig, modes: list[str]) -> EvalSettings:
    """perception, planner_mode, closed_loop.compare_modes / paired and output_name of ``cfg``;
    one EvaluationError naming the key and its valid values for a bad one."""
    try:
        perception = check_perception(cfg.get("perception", "learned"))
        planner_mode = check_planner_mode(cfg.get("planner_mode"))
        raw = cfg.get("inference")
        inference = check_inference(
            OmegaConf.to_container(raw, resolve=True) if isinstance(raw, DictConfig) else raw
        )
    except ValueError as exc:
        raise EvaluationError(str(exc)) from None
    cl = cfg.closed_loop
    compare = cl.get("compare_modes", False)
    if not isinstance(compare, bool):
        raise EvaluationError(f"closed_loop.compare_modes={compare!r} must be true or false")
    if compare:
        if planner_mode is not None:
            raise EvaluationError(
                f"planner_mode={planner_mode} conflicts with closed_loop."
                "compare_modes=true, which drives both planner modes "
                f"{PLANNER_MODES}; use planner_mode=null"
            )
        if modes != ["closed_loop"]:
            raise EvaluationError(
                "closed_loop.compare_modes=true pairs closed-loop episodes; use eval=closed_loop"
            )
        pb = cl.get("paired") or {}
        if int(pb.get("n_boot", 10000)) < 1 or not 0.0 < float(pb.get("level", 0.95)) < 1.0:
            raise EvaluationError(
                f"closed_loop.paired={dict(pb)} needs n_boot >= 1 and "
                "0 < level < 1, e.g. {n_boot: 10000, seed: 0, level: 0.95}"
            )
    suffix = output_suffix(perception, planner_mode, inference=inference)
    name = (
        cfg.get("output_name")
        or f"eval{output_suffix(perception, planner_mode, compare, inference)}.json"
    )
    return EvalSettings(perception, planner_mode, compare, str(name), suffix, inference)


def check_target(ckpt: str, stage: str | None, st: EvalSettings) -> None:
    """The modes ``st`` make sense for ``ckpt`` (a reference) or a checkpoint of ``stage``."""
    if ckpt in REFERENCES:
        if st.perception != "learned" or st.planner_mode is not None or st.inference:
            raise EvaluationError(
                f"ckpt={ckpt} is a privileged reference driver (it reads the "
                "world's true state): perception / planner_mode / inference "
                "apply to checkpoints only; leave perception=learned "
                "planner_mode=null and inference.* null (ckpt=expert_ni is the "
                "non-interactive expert)"
            )
        if st.compare and ckpt == "lane_keep":
            raise EvaluationError(
                "closed_loop.compare_modes=true: lane_keep has no "
                "non-interactive counterpart; use ckpt=expert (expert vs "
                "expert_ni) or a network checkpoint (f_I vs f_NI)"
            )
    elif stage == "baseline" and st.inference:
        raise EvaluationError(
            f"inference={dict(st.inference)} needs an INMP checkpoint (teacher / "
            f"student); ckpt={ckpt} is a baseline with no planner, detector "
            "or E_g: leave inference.* null"
        )
    elif stage == "baseline" and (st.planner_mode is not None or st.compare):
        key = (
            f"planner_mode={st.planner_mode}"
            if st.planner_mode
            else "closed_loop.compare_modes=true"
        )
        raise EvaluationError(
            f"{key} needs an INMP checkpoint (teacher / student); ckpt={ckpt} is "
            "a baseline (CIL / VTP / ego-MLP), which plans without actors and "
            "has no interactive / non-interactive planner: use planner_mode=null "
            "closed_loop.compare_modes=false"
        )


def planner_mode_in_effect(ckpt: str, train_cfg: dict | None, st: EvalSettings) -> str | None:
    """The planner mode a (non-paired) evaluation drives with; None where there is none."""
    if st.compare:
        return None  # per arm, in the record's "arms"
    if ckpt in REFERENCES:
        return REFERENCE_PLANNER[ckpt]
    if train_cfg.get("stage") == "baseline":
        return None
    return st.planner_mode or (train_cfg.get("planner") or {}).get("mode")


def trained_route_lanes(train_cfg: dict | None) -> bool:
    """Whether a checkpoint planned on routes of lanes in training: every world of its
    synthetic data config set ``route_lanes`` (False for nuScenes data and the references)."""
    data = (train_cfg or {}).get("data") or {}
    worlds = (data.get("synthetic") or {}).get("worlds") or []
    return (
        data.get("source", "synthetic") == "synthetic"
        and bool(worlds)
        and all(bool(w.get("route_lanes", False)) for w in worlds)
    )


def world_configs(cl: DictConfig, train_cfg: dict | None = None) -> list:
    """The closed-loop WorldConfigs, one clear error per bad scenario entry. The route the
    planner gets follows ``closed_loop.route_lanes`` (null: the checkpoint's training worlds',
    so a net trained on routes of lanes is not driven on the fixed route; a scenario's own
    ``route_lanes`` wins)."""
    from inmp.world.sim import WorldConfig

    lanes = cl.get("route_lanes")
    lanes = trained_route_lanes(train_cfg) if lanes is None else bool(lanes)

    scenarios = OmegaConf.to_container(cl.scenarios, resolve=True) if cl.scenarios else []
    if not scenarios:
        raise EvaluationError(
            "closed_loop.scenarios is empty; give a list of WorldConfig kwargs, "
            "e.g. closed_loop.scenarios=[{scenario:merge}]"
        )
    out = []
    for i, d in enumerate(scenarios):
        if not isinstance(d, dict):
            raise EvaluationError(
                f"closed_loop.scenarios[{i}]={d!r} must be a mapping of "
                "WorldConfig fields, e.g. {scenario: merge}"
            )
        if cl.duration_s is not None:
            d = {**d, "duration_s": float(cl.duration_s)}
        d = {"route_lanes": lanes, **d}
        try:
            w = WorldConfig.from_dict(d)
        except (ValueError, TypeError) as exc:
            raise EvaluationError(f"closed_loop.scenarios[{i}]: {exc}") from None
        every = w.sim_hz / float(cl.replan_hz)
        if cl.replan_hz <= 0 or abs(every - round(every)) > 1e-6:
            raise EvaluationError(
                f"closed_loop.replan_hz={cl.replan_hz} must divide the "
                f"simulation rate sim_hz={w.sim_hz} (e.g. 2, 5 or 10)"
            )
        out.append(w)
    return out


def episode_seeds(cl: DictConfig, train_cfg: dict | None) -> list[int]:
    """Held-out closed-loop seeds; overlapping any data split of the checkpoint is an error."""
    if int(cl.episodes) < 1:
        raise EvaluationError(f"closed_loop.episodes={cl.episodes} must be >= 1")
    seeds = list(range(int(cl.seed_start), int(cl.seed_start) + int(cl.episodes)))
    data = (train_cfg or {}).get("data") or {}
    if data.get("source", "synthetic") == "synthetic":
        from inmp.data.datamodule import split_seeds

        splits = (data.get("synthetic") or {}).get("splits") or {}
        for name in splits:
            if set(seeds) & set(split_seeds(splits, name)):
                raise EvaluationError(
                    f"closed_loop seeds {seeds[0]}..{seeds[-1]} overlap the checkpoint's "
                    f"data.synthetic.splits.{name}={list(splits[name])}; use held-out seeds, "
                    "e.g. closed_loop.seed_start=30000"
                )
    return seeds
