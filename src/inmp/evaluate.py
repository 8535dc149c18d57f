"""``python -m inmp.evaluate ckpt=PATH eval=open_loop|closed_loop|all``: evaluate checkpoints.

- open loop: the ``open_loop.split`` (val | test) of the checkpoint's own data config through
  the module's validation step (``OpenLoopMetrics`` for INMP-T / INMP-S: AP, mAP, L2, cv_L2,
  minMSD, plan_L2, plan_collision_rate; baselines: planning metrics only);
- closed loop (paper §4.3): ``closed_loop.episodes`` episodes on held-out seeds with the
  checkpoint as a ``NetworkPolicy`` (``inmp.closed_loop``) -> SR, RL, failure rates and the
  inference time per planning step (total, network, flow).

``ckpt`` is a .ckpt, a run dir (its best checkpoint, else last), a sweep dir (every job) or
``expert`` / ``lane_keep`` (closed-loop references). Each result goes to ``eval.json`` in the
checkpoint's run dir (references: the Hydra output dir): {"status", "error", "kind", "ckpt",
"experiment", "metrics", "episodes", "seeds", "config"}; metric keys carry no "val/" prefix.
``wandb=auto|on|off``: also a wandb run beside the training run (``inmp.lit.eval_logging``).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from inmp.closed_loop.checkpoint import module_from_checkpoint, read_checkpoint, resolve_targets
from inmp.lit.eval_logging import MODES as WANDB_MODES
from inmp.lit.eval_logging import log_evaluation, wants_wandb
from inmp.runner import CONF_DIR

MODES = ("open_loop", "closed_loop")
REFERENCES = ("expert", "lane_keep")
SPLITS = ("val", "test")
TABLE_KEYS = ("SR", "RL", "collision_rate", "time_median", "net_time_median", "mAP@1.0", "L2",
              "minMSD", "plan_L2@4.0s")


class EvaluationError(ValueError):
    """An evaluation config that cannot work; the message names the key and the fix."""


# --- config checks ---------------------------------------------------------------------------
def wandb_mode(cfg: DictConfig) -> str:
    """``cfg.wandb`` as auto | on | off (YAML reads a bare on / off as a bool)."""
    mode = cfg.get("wandb", "auto")
    mode = {True: "on", False: "off"}.get(mode, mode) if isinstance(mode, bool) else str(mode)
    if mode not in WANDB_MODES:
        raise EvaluationError(f"wandb={mode} must be one of {WANDB_MODES} (auto: log to wandb when "
                              "the checkpoint's training run did)")
    return mode


def eval_modes(cfg: DictConfig) -> list[str]:
    modes = list(cfg.eval.modes)
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise EvaluationError(f"eval.modes={modes} must be a non-empty subset of {MODES}; use "
                              "eval=open_loop, eval=closed_loop or eval=all")
    return modes


def world_configs(cl: DictConfig) -> list:
    """The closed-loop WorldConfigs, one clear error per bad scenario entry."""
    from inmp.world.sim import WorldConfig

    scenarios = OmegaConf.to_container(cl.scenarios, resolve=True) if cl.scenarios else []
    if not scenarios:
        raise EvaluationError("closed_loop.scenarios is empty; give a list of WorldConfig kwargs, "
                              "e.g. closed_loop.scenarios=[{scenario:merge}]")
    out = []
    for i, d in enumerate(scenarios):
        if not isinstance(d, dict):
            raise EvaluationError(f"closed_loop.scenarios[{i}]={d!r} must be a mapping of "
                                  "WorldConfig fields, e.g. {scenario: merge}")
        if cl.duration_s is not None:
            d = {**d, "duration_s": float(cl.duration_s)}
        try:
            w = WorldConfig.from_dict(d)
        except (ValueError, TypeError) as exc:
            raise EvaluationError(f"closed_loop.scenarios[{i}]: {exc}") from None
        every = w.sim_hz / float(cl.replan_hz)
        if cl.replan_hz <= 0 or abs(every - round(every)) > 1e-6:
            raise EvaluationError(f"closed_loop.replan_hz={cl.replan_hz} must divide the "
                                  f"simulation rate sim_hz={w.sim_hz} (e.g. 2, 5 or 10)")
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
                    "e.g. closed_loop.seed_start=30000")
    return seeds


# --- the two evaluations -------------------------------------------------------------------
def open_loop_metrics(module, train_cfg: dict, ol: DictConfig, device: str, root: Path) -> dict:
    """Validation metrics of ``module`` on a split of its own data config (no "val/" prefix)."""
    import lightning as L
    from hydra.utils import instantiate

    if ol.split not in SPLITS:
        raise EvaluationError(f"open_loop.split={ol.split!r} must be one of {SPLITS}")
    data = {**train_cfg["data"], "batch_size": int(ol.batch_size),
            "num_workers": int(ol.num_workers), "persistent_workers": False}
    if ol.cache_dir:
        data["cache_dir"] = str(ol.cache_dir)
    dm = instantiate(data, _convert_="all")
    dm.prepare_data()
    dm.setup("validate" if ol.split == "val" else "test")
    loader = dm.val_dataloader() if ol.split == "val" else dm.test_dataloader()
    trainer = L.Trainer(accelerator="cpu" if device == "cpu" else "gpu", devices=1, logger=False,
                        enable_checkpointing=False, enable_model_summary=False,
                        limit_val_batches=ol.limit_batches or 1.0, default_root_dir=str(root))
    res = trainer.validate(module, dataloaders=loader, verbose=False)
    return {k.removeprefix("val/"): float(v) for k, v in (res[0] if res else {}).items()}


def closed_loop_metrics(episodes: list[dict]) -> dict:
    """SR, RL, failure rates, time median / p90 (``ClosedLoopStats``) + network / flow medians."""
    from inmp.metrics.closed_loop import ClosedLoopStats

    stats = ClosedLoopStats()
    stats.update(episodes)
    out = {k: float(v) for k, v in stats.compute().items()}
    out["episodes"] = int(out["episodes"])
    for key in ("net", "flow"):
        times = [t for e in episodes for t in e[f"{key}_times"]]
        out[f"{key}_time_median"] = float(np.median(times)) if times else None
    return out


def _clean(x):
    """NaN -> None recursively, so eval.json is strict JSON."""
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


def evaluate_target(cfg: DictConfig, ckpt: str, out_dir: Path, modes: list[str]) -> dict:
    """Evaluate one checkpoint (or reference driver) and write ``out_dir/<output_name>``."""
    from inmp.closed_loop.policies import PolicySpec
    from inmp.closed_loop.runner import run_closed_loop

    cl = cfg.closed_loop
    reference = ckpt in REFERENCES
    loaded = None if reference else read_checkpoint(ckpt)
    train_cfg = None if reference else loaded["hyper_parameters"]["cfg"]
    if reference and modes == ["open_loop"]:
        raise EvaluationError(f"ckpt={ckpt} is a closed-loop reference driver without open-loop "
                              "metrics; use eval=closed_loop")
    worlds = world_configs(cl) if "closed_loop" in modes else []
    seeds = episode_seeds(cl, train_cfg) if "closed_loop" in modes else []
    rec = {"status": "failed", "error": None, "kind": ckpt if reference else train_cfg["stage"],
           "ckpt": ckpt if reference else str(Path(ckpt).resolve()),
           "experiment": ckpt if reference else train_cfg.get("experiment_name"),
           "metrics": {}, "episodes": [], "seeds": seeds,
           "config": {"modes": modes, "device": cfg.device,
                      **{k: OmegaConf.to_container(cfg[k], resolve=True) for k in MODES}}}
    try:
        if "open_loop" in modes and not reference:
            module = module_from_checkpoint(loaded, cfg.device)
            rec["metrics"].update(open_loop_metrics(module, train_cfg, cfg.open_loop, cfg.device, out_dir))
            del module
        del loaded  # closed-loop workers load the checkpoint themselves
        if "closed_loop" in modes:
            tracker = tuple(sorted(OmegaConf.to_container(cl.tracker, resolve=True).items())) \
                if cl.tracker else ()
            spec = PolicySpec(ckpt if reference else "network", None if reference else str(ckpt),
                              float(cl.replan_hz), tuple(cl.weathers) if cl.weathers else None,
                              tracker, str(cfg.device))
            episodes = run_closed_loop(spec, worlds, seeds, int(cl.workers),
                                       int(cl.max_steps) if cl.max_steps else None,
                                       cl.video_seed, out_dir)
            rec["episodes"] = episodes
            rec["metrics"].update(closed_loop_metrics(episodes))
        rec["status"] = "completed"
    except Exception as exc:
        rec["error"] = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / str(cfg.output_name)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(_clean(rec), indent=1, default=str))
        tmp.replace(path)
    if wants_wandb(wandb_mode(cfg), train_cfg):
        try:  # the evaluation is done and written: a dashboard problem must not undo it
            print(f"[inmp.evaluate] wandb run: {log_evaluation(_clean(rec), train_cfg, out_dir)}", flush=True)
        except Exception as exc:  # noqa: BLE001
            warnings.warn(f"{path} is written, but logging it to wandb failed: {type(exc).__name__}: {exc}",
                          stacklevel=2)
    return rec


def print_table(records: list[dict]) -> None:
    """One row per evaluated checkpoint, the headline metrics as columns ("-": undefined)."""
    records = [_clean(r) for r in records]
    keys = [k for k in TABLE_KEYS if any(r["metrics"].get(k) is not None for r in records)]
    head = ["experiment", "kind", "status"] + keys
    rows = [[str(r["experiment"]), str(r["kind"]), r["status"]] +
            [("-" if r["metrics"].get(k) is None else f"{r['metrics'][k]:.4g}") for k in keys]
            for r in records]
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    for line in [head] + rows:
        print("[inmp.evaluate] " + "  ".join(c.ljust(w) for c, w in zip(line, widths)), flush=True)


def evaluate(cfg: DictConfig, output_dir: Path) -> list[dict]:
    """Evaluate ``cfg.ckpt`` (every job of a sweep dir); returns the records written."""
    modes = eval_modes(cfg)
    wandb_mode(cfg)
    if cfg.ckpt is None or str(cfg.ckpt) == "":
        raise EvaluationError("ckpt is required: ckpt=<.ckpt | run dir | sweep dir | expert | lane_keep>")
    spec = str(cfg.ckpt)
    targets = [(spec, output_dir)] if spec in REFERENCES else \
        [(str(c), d) for c, d in resolve_targets(spec)]
    records, errors = [], []
    for ckpt, out_dir in targets:
        print(f"[inmp.evaluate] {ckpt} -> {out_dir / str(cfg.output_name)}", flush=True)
        if len(targets) == 1:
            records.append(evaluate_target(cfg, ckpt, out_dir, modes))
            continue
        try:  # a sweep: one bad job must not hide the others
            records.append(evaluate_target(cfg, ckpt, out_dir, modes))
        except Exception as exc:
            errors.append(f"{ckpt}: {type(exc).__name__}: {exc}")
    if records:
        print_table(records)
    if errors:
        raise EvaluationError(f"{len(errors)} of {len(targets)} evaluations failed:\n" + "\n".join(errors))
    return records


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    evaluate(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
