"""Config checks of a training job, before any work starts: every bad value gets one error
that names the key and the fix.

- ``check_config``: stage, distillation toggles, flow, batch size vs world size.
- ``check_config_values``: numbers given as text (``trainer.max_steps=abc``) are rejected
  naming the key, before Lightning fails on them with a bare ``TypeError``.
- ``check_resume``: resuming a checkpoint with a config that changes what is being trained
  (model, data, loss, planner, seed, stage) is refused, naming every key that differs.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from inmp.jobs.legacy import upgrade
from inmp.jobs.schema import SCHEMAS, typed
from inmp.jobs.sdv_config import check_sdv_prior
from inmp.lit import STAGES
from inmp.lit.optim import OptimConfig
from inmp.losses.config import LossConfig

log = logging.getLogger(__name__)

DISTILL_TOGGLES = ("do", "dp", "df")
# conf/ lives at the top of the repository (the project layout), not inside the package
_REPO_CONF = Path(__file__).resolve().parents[3] / "conf"


def conf_dir() -> Path:
    """The config tree: ``$INMP_CONF_DIR``, else the repository's ``conf/`` beside ``src/``.

    A non-editable ``pip install .`` copies the package without conf/; it then fails here,
    naming the fix, instead of inside Hydra."""
    env = os.environ.get("INMP_CONF_DIR")
    path = Path(env).expanduser() if env else _REPO_CONF
    if not (path / "train.yaml").is_file():
        raise ConfigError(
            f"no inmp config tree at {path} (train.yaml missing): install the repository "
            "editable (pip install -e .) so that its conf/ is found, or set INMP_CONF_DIR to a "
            "copy of the repository's conf/"
        )
    return path


class ConfigError(ValueError):
    """A config value that cannot work; the message names the key and the fix."""


def group_config(group: str, name: str, overrides: dict | None = None) -> dict:
    """``conf/<group>/<name>.yaml`` of a group with a schema (``SCHEMAS``) as a plain dict,
    ``overrides`` (nested, e.g. ``{"bev": {"use_flow": True}}``) merged on, checked by the
    group's schema: what ``python -m inmp.train model=<name>`` composes, without Hydra."""
    node = OmegaConf.load(conf_dir() / group / f"{name}.yaml")
    node.pop("defaults", None)
    cfg = typed(OmegaConf.merge(node, overrides or {}), SCHEMAS[group], group)
    return OmegaConf.to_container(cfg, resolve=True)


def check_config(cfg: DictConfig) -> None:
    """Reject configs that cannot mean anything, before any work starts."""
    check_config_values(cfg, ConfigError)
    for node, schema in SCHEMAS.items():
        try:
            typed(cfg[node], schema, node)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    try:  # the choices and ranges the types cannot say
        LossConfig.of(OmegaConf.to_container(cfg.loss, resolve=True))
        OptimConfig.of(OmegaConf.to_container(cfg.optim, resolve=True))
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if cfg.stage not in STAGES:
        raise ConfigError(
            f"stage={cfg.stage!r} is unknown; use one of {STAGES} (set by experiment=...)"
        )
    if cfg.stage == "teacher":
        on = [t for t in DISTILL_TOGGLES if cfg.loss.get(t)]
        if on:
            raise ConfigError(
                f"loss.{on[0]}=true is a distillation term, but experiment={cfg.experiment_name} "
                "trains the teacher (INMP-T), which has no teacher to distil from. Drop the "
                f"override, or use experiment=inmp_s to train a distilled student."
            )
        if not cfg.model.bev.use_flow or not cfg.data.get("flow", False):
            raise ConfigError(
                "the teacher needs optical flow: set model.bev.use_flow=true and data.flow=true"
            )
    if cfg.stage == "student" and distills(cfg) and cfg.teacher.ckpt is None:
        raise ConfigError(
            "this student has distillation terms on (loss.do/dp/df) but teacher.ckpt=null; set "
            "teacher.ckpt=auto (train or reuse one) or a TeacherModule checkpoint path, or use "
            "experiment=inmp_s_nd for a student without distillation"
        )
    if cfg.stage == "student" and cfg.teacher.get("init_student") and not distills(cfg):
        raise ConfigError(
            "teacher.init_student=true starts the student from its teacher's weights, but no "
            "distillation term is on (loss.do/dp/df), so no teacher is loaded: set "
            "teacher.init_student=false (as experiment=inmp_s_nd and ablation=a do)"
        )
    devices = num_devices(OmegaConf.to_container(cfg.trainer, resolve=True))
    world = devices * int(cfg.trainer.get("num_nodes", 1) or 1)
    if int(cfg.data.batch_size) % world:
        raise ConfigError(
            f"data.batch_size={cfg.data.batch_size} is the global batch size and must divide by "
            f"the world size {world} (trainer.devices x trainer.num_nodes); "
            f"use a multiple of {world}"
        )
    if distills(cfg) and not cfg.data.get("flow", False):
        raise ConfigError("distillation runs the teacher, which needs flow: set data.flow=true")
    _check_baseline_inputs(cfg)
    check_sdv_prior(cfg, ConfigError)


def _check_baseline_inputs(cfg: DictConfig) -> None:
    """Blank cameras only for a planner that reads none; no route where it is the future."""
    base = cfg.get("baseline") or {}
    camera_free = cfg.stage == "baseline" and base.get("name") == "ego_mlp"
    if not cfg.data.get("images", True) and not camera_free:
        raise ConfigError(
            f"data.images=false serves blank cameras, but experiment={cfg.experiment_name} "
            "reads them; only experiment=ego_mlp reads none: drop data.images=false"
        )
    if camera_free and base.get("route") and cfg.data.get("source") == "nuscenes":
        raise ConfigError(
            "baseline.route=true on nuScenes: its route is the ego's own future path "
            "(inmp.data.nuscenes), so the MLP would read its target; set baseline.route=false"
        )


def distills(cfg: DictConfig) -> bool:
    """Is this a student job with a distillation term (loss.do / dp / df) on?"""
    return cfg.stage == "student" and any(bool(cfg.loss.get(t)) for t in DISTILL_TOGGLES)


def num_devices(tcfg: dict) -> int:
    """How many devices ``trainer.devices`` (int, list or auto) asks for."""
    d = tcfg.get("devices", 1)
    if isinstance(d, int):
        return d if d > 0 else max(torch.cuda.device_count(), 1)
    if isinstance(d, (list, tuple)):
        return len(d)
    return 2 if str(d) == "auto" and torch.cuda.device_count() > 1 else 1


# --- config value checks --------------------------------------------------------------------

# keys Lightning / the data module read as numbers; given as text they fail deep inside with a
# TypeError that names no key
_INT_KEYS = (
    "seed",
    "trainer.max_steps",
    "trainer.max_epochs",
    "trainer.min_steps",
    "trainer.log_every_n_steps",
    "trainer.accumulate_grad_batches",
    "trainer.num_nodes",
    "trainer.check_val_every_n_epoch",
    "data.batch_size",
    "data.num_workers",
    "optim.warmup_steps",
)
_NUMBER_KEYS = (
    "trainer.val_check_interval",
    "trainer.limit_train_batches",
    "trainer.limit_val_batches",
    "trainer.gradient_clip_val",
    "optim.lr",
    "optim.weight_decay",
)


def check_config_values(cfg: DictConfig, error: type[Exception] = ValueError) -> None:
    """Raise ``error`` naming the first key whose value is not a number where one is needed."""
    for key in _INT_KEYS + _NUMBER_KEYS:
        value = OmegaConf.select(cfg, key, default=None)
        if value is None:
            continue
        ok = isinstance(value, int) if key in _INT_KEYS else isinstance(value, (int, float))
        if not ok or isinstance(value, bool):
            kind = "an integer" if key in _INT_KEYS else "a number"
            raise error(
                f"{key}={value!r} must be {kind} (e.g. {key}="
                f"{OmegaConf.select(_EXAMPLES, key, default=1)})"
            )


_EXAMPLES = OmegaConf.create(
    {
        "trainer": {"max_steps": 700, "val_check_interval": 50},
        "optim": {"lr": 1.0e-3},
        "data": {"batch_size": 4},
    }
)


# --- resuming a checkpoint with a changed config ------------------------------------------

# what is being trained: changing one of these under an existing checkpoint is a different run
_IDENTITY_KEYS = ("stage", "experiment_name", "seed", "model", "planner", "loss", "data")
# data keys that change how batches are served or where they are read, not what is learned
# (as inmp.jobs.teacher and inmp.report.results treat them)
_SERVING_KEYS = (
    "data.batch_size",
    "data.num_workers",
    "data.cache_dir",
    "data.pin_memory",
    "data.persistent_workers",
    "data.synthetic.gen_workers",
    "data.synthetic.cache_size",
    "data.nuscenes.dataroot",
)
# model keys that act in eval mode only (validation, open and closed loop): they change no
# weight, so a resumed run and a teacher (inmp.jobs.teacher) ignore them
EVAL_ONLY_KEYS = (
    "model.eval_goal_weight",
    "model.drivable_weight",
    "model.drivable_margin",
    "model.drivable_lane_width",
    "model.safety.eval_d_safe",
    "model.safety.eval_d_lon",
    "model.safety.eval_d_actors",
    "model.goal.eval_progress_weight",
    "model.eval_plan_mbr",
    "model.eval_prediction_mbr",
    "model.sampler.eval_keep_speed_prob",
)


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def without_keys(d: dict, keys: tuple[str, ...]) -> dict:
    """A copy of the nested dict ``d`` less the dotted ``keys`` (relative to ``d``)."""
    out = dict(d)
    for key in keys:
        head, _, rest = key.partition(".")
        if rest and isinstance(out.get(head), dict):
            out[head] = without_keys(out[head], (rest,))
        elif not rest:
            out.pop(head, None)
    return out


def config_diff(old: dict, new: dict) -> dict[str, tuple[Any, Any]]:
    """Every dotted key whose value differs: ``{key: (old, new)}``; missing -> ``"<unset>"``."""
    fo, fn = flatten(old), flatten(new)
    return {
        k: (fo.get(k, "<unset>"), fn.get(k, "<unset>"))
        for k in sorted(set(fo) | set(fn))
        if fo.get(k, "<unset>") != fn.get(k, "<unset>")
    }


def _is_identity(key: str) -> bool:
    if any(key == s or key.startswith(s + ".") for s in _SERVING_KEYS + EVAL_ONLY_KEYS):
        return False
    return any(key == p or key.startswith(p + ".") for p in _IDENTITY_KEYS)


def check_resume(ckpt_path: str | Path, cfg: dict, error: type[Exception] = ValueError) -> dict:
    """Refuse to resume ``ckpt_path`` with a config that trains something else, naming every
    differing key; returns the other changed keys (optimiser, trainer, ...), which are allowed
    (e.g. a lower ``optim.lr`` after a NaN) and get logged."""
    try:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except (
        Exception
    ) as exc:  # truncated / damaged: Lightning would fail with a bare unpickling error
        raise error(
            f"ckpt_path={ckpt_path} cannot be read ({type(exc).__name__}: {exc}); the file "
            "is damaged: resume from another checkpoints/*.ckpt of the run (best-*, "
            "crash.ckpt) or start a new run dir"
        ) from exc
    old = upgrade((ckpt.get("hyper_parameters") or {}).get("cfg") or {})  # old model layout
    diff = config_diff(old, upgrade(cfg))  # keys added since: both sides at their old values
    bad = {k: v for k, v in diff.items() if _is_identity(k)}
    if bad:
        lines = [f"  {k}: {o!r} in the checkpoint, {n!r} now" for k, (o, n) in bad.items()]
        raise error(
            f"ckpt_path={ckpt_path} was trained with another config; resuming it would train a "
            f"different model into the same run. Differing keys:\n"
            + "\n".join(lines)
            + "\nDrop those overrides to continue this run, or start a new run dir "
            "(hydra.run.dir=...) without ckpt_path."
        )
    allowed = {
        k: v
        for k, v in diff.items()
        if not k.startswith(("paths.", "run_info.", "ckpt_path", "logger.", "teacher.ckpt"))
    }
    for k, (o, n) in allowed.items():
        log.warning("resuming %s with %s changed: %r -> %r", ckpt_path, k, o, n)
    return allowed
