"""The model, planner, loss and optim config groups as structured configs, generated from the
constructors.

One source for every field: the signatures in ``inmp.model`` (and the LossConfig / OptimConfig
dataclasses). ``signature_schema`` turns a
constructor (or function) into a dataclass whose fields are its arguments, all required, so that

- ``conf/{model,planner,loss,optim}/*.yaml`` must hold every field (``_schema`` first in
  their defaults list; a missing one fails when the job starts, naming the field);
- a misspelt key fails at composition (``python -m inmp.train model.sampler.num_candiates=8``);
- ``build_net`` is ``hydra.utils.instantiate`` of the ``model`` node: ``_target_`` nodes (InmpNet,
  BevConfig, BevGrid, AnchorConfig, TrajectorySampler) are built, the rest (``unary``, ``safety``,
  ``detection``, the planner group) are keyword arguments that InmpNet passes on.

Arguments that InmpNet derives itself (the BEV channels and grid of E_a, the sampler's F and dt)
are not fields. Checkpoints written before this layout are upgraded on load
(``inmp.jobs.legacy``).
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import MISSING, DictConfig, OmegaConf

from inmp.core.grid import BevGrid
from inmp.lit.optim import OptimConfig
from inmp.losses.config import LossConfig
from inmp.model.bev import BevConfig
from inmp.model.detection import AnchorConfig, detect
from inmp.model.ego_history import EgoHistoryEnergy
from inmp.model.energy import SafetyEnergy, UnaryEnergy
from inmp.model.goal import GoalEnergy
from inmp.model.inmp import InmpNet
from inmp.model.interaction import InteractionEnergy
from inmp.model.planner import plan
from inmp.model.route_ahead import RouteAheadEnergy
from inmp.model.sampler import TrajectorySampler

_PRIMITIVES = (int, float, str, bool)


def _field_type(hint: Any) -> Any:
    """An annotation OmegaConf can validate: primitives and Optional[primitive] as they are,
    everything else (tuples, dicts, tensors) as Any (their constructors check them)."""
    if hint in _PRIMITIVES:
        return hint
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and rest[0] in _PRIMITIVES:
            return Optional[rest[0]]  # noqa: UP045 (OmegaConf reads typing.Optional)
    return Any


def parameters(fn: Callable) -> list[inspect.Parameter]:
    """The named arguments of ``fn`` (a class: of its ``__init__``, less ``self``)."""
    init = fn.__init__ if inspect.isclass(fn) else fn
    return [
        p
        for p in inspect.signature(init).parameters.values()
        if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    ]


def signature_schema(
    fn: Callable,
    name: str,
    exclude: tuple[str, ...] = (),
    target: bool = False,
    nested: Mapping[str, type] | None = None,
) -> type:
    """A dataclass with one required field per argument of ``fn`` (a class: its ``__init__``),
    less ``exclude``; ``nested`` gives the schema of a field; ``target`` adds ``_target_``."""
    nested = dict(nested or {})
    hints = typing.get_type_hints(fn.__init__ if inspect.isclass(fn) else fn)
    fields: list[tuple] = []
    if target:
        path = f"{fn.__module__}.{fn.__qualname__}"
        fields.append(("_target_", str, dataclasses.field(default=path)))
    for p in parameters(fn):
        if p.name in exclude:
            continue
        if p.name in nested:
            sub = nested.pop(p.name)
            fields.append((p.name, sub, dataclasses.field(default_factory=sub)))
        else:
            fields.append((p.name, _field_type(hints.get(p.name, Any)), MISSING))
    if nested:
        raise ValueError(f"signature_schema({name}): {sorted(nested)} are not arguments of {fn}")
    cls = dataclasses.make_dataclass(name, fields)
    cls.__module__ = __name__  # pickled by reference (launchers ship configs to other processes)
    return cls


GridSchema = signature_schema(BevGrid, "GridSchema", target=True)
BevSchema = signature_schema(BevConfig, "BevSchema", target=True, nested={"grid": GridSchema})
AnchorSchema = signature_schema(AnchorConfig, "AnchorSchema", target=True)
SamplerSchema = signature_schema(TrajectorySampler, "SamplerSchema", target=True)
UnarySchema = signature_schema(UnaryEnergy, "UnarySchema", exclude=("bev_ch", "grid", "F", "dt"))
SafetySchema = signature_schema(SafetyEnergy, "SafetySchema", exclude=("dt",))
InteractionSchema = signature_schema(InteractionEnergy, "InteractionSchema", exclude=("F",))
EgoHistorySchema = signature_schema(EgoHistoryEnergy, "EgoHistorySchema", exclude=("F", "T", "dt"))
RouteAheadSchema = signature_schema(RouteAheadEnergy, "RouteAheadSchema", exclude=("F", "dt"))
GoalSchema = signature_schema(GoalEnergy, "GoalSchema", exclude=("w_goal", "eval_weight"))
DetectionSchema = signature_schema(
    detect, "DetectionSchema", exclude=("cls_logits", "reg", "anchors", "vel_scale")
)
PlannerSchema = signature_schema(
    plan,
    "PlannerSchema",
    exclude=("E_a", "E_s", "E_g", "valid", "plan_mbr", "prediction_mbr", "cand"),
)
ModelSchema = signature_schema(
    InmpNet,
    "ModelSchema",
    exclude=("planner",),
    target=True,
    nested={
        "bev": BevSchema,
        "anchors": AnchorSchema,
        "sampler": SamplerSchema,
        "unary": UnarySchema,
        "safety": SafetySchema,
        "interaction": InteractionSchema,
        "ego_history": EgoHistorySchema,
        "route_ahead": RouteAheadSchema,
        "goal": GoalSchema,
        "detection": DetectionSchema,
    },
)
LossSchema = signature_schema(LossConfig, "LossSchema")
OptimSchema = signature_schema(OptimConfig, "OptimSchema")
SCHEMAS = {
    "model": ModelSchema,
    "planner": PlannerSchema,
    "loss": LossSchema,
    "optim": OptimSchema,
}


def register() -> None:
    """``<group>/_schema`` in Hydra's ConfigStore for each group of ``SCHEMAS`` (idempotent);
    the group files list ``_schema`` first in their defaults."""
    cs = ConfigStore.instance()
    for group, schema in SCHEMAS.items():
        cs.store(group=group, name="_schema", node=schema)


_COMPLETE = {
    "model": "conf/model/cpu.yaml",
    "planner": "conf/planner/interactive.yaml",
    "loss": "conf/loss/default.yaml",
    "optim": "conf/optim/adam.yaml",
}


def typed(node: Mapping | DictConfig, schema: type, where: str) -> DictConfig:
    """``node`` merged onto ``schema``: a ValueError naming the first unknown, missing or
    ill-typed field of ``where`` (a key of ``SCHEMAS``) and the fix."""
    if isinstance(node, DictConfig):  # typed by another schema object (e.g. after a pickle)
        node = OmegaConf.to_container(node, resolve=True)
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(schema), node)
        OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except Exception as err:  # omegaconf's errors name the key; say where it came from
        key = getattr(err, "full_key", "") or ""
        what = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ValueError(
            f"{where}{'.' + key if key else ''}: {what}. The {where} config must hold exactly "
            f"the arguments of its constructor, no more, no fewer: compare with "
            f"{_COMPLETE.get(where, 'conf/' + where)}"
        ) from None
    return cfg


def build(node: Mapping | DictConfig, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate(node, **kwargs)`` (plain containers passed on); a constructor's
    ValueError stays a ValueError (Hydra wraps it), its message first."""
    try:
        return instantiate(node, **kwargs, _convert_="all")
    except InstantiationException as err:
        cause = err.__cause__
        if isinstance(cause, ValueError):
            raise ValueError(
                f"{cause} (building {node.get('_target_', 'a config node')})"
            ) from None
        raise


def build_net(model: Mapping | DictConfig, planner: Mapping | DictConfig) -> InmpNet:
    """InmpNet from the ``model`` and ``planner`` config groups (validated by their schemas)."""
    m = typed(model, ModelSchema, "model")
    p = OmegaConf.to_container(typed(planner, PlannerSchema, "planner"), resolve=True)
    return build(m, planner=p)


register()

__all__ = [
    "SCHEMAS",
    "LossSchema",
    "ModelSchema",
    "OptimSchema",
    "PlannerSchema",
    "build",
    "build_net",
    "parameters",
    "register",
    "signature_schema",
    "typed",
]
