"""``python -m inmp.evaluate ckpt=PATH eval=open_loop|closed_loop|all``: evaluate checkpoints.

- open loop: the ``open_loop.split`` (val | test) of the checkpoint's own data config through
  the module's validation step (``OpenLoopMetrics`` for INMP-T / INMP-S: AP, mAP, L2, cv_L2,
  minMSD, plan_L2, plan_collision_rate; baselines: planning metrics only);
- closed loop (paper §4.3): ``closed_loop.episodes`` episodes on held-out seeds with the
  checkpoint as a ``NetworkPolicy`` (``inmp.closed_loop``) -> SR, RL, failure rates and the
  inference time per planning step (total, network, flow).

``ckpt`` is a .ckpt, a run dir (its best checkpoint, else last), a sweep dir (every job) or a
closed-loop reference: ``expert`` (the privileged ExpertDriver), ``expert_ni`` (the same,
``interactive=False``: treats every car as non-cooperative) or ``lane_keep``.

Modes of a learned planner (``inmp.closed_loop.modes``), closed loop:
- ``perception=learned|gt|tracked``: its own detections (the benchmark), the GT agents'
  present state (no future), or its detections through a BEV tracker over replans
  (``inmp.closed_loop.tracking``); open loop only records it (validation already logs the
  GT-actor metrics);
- ``planner_mode=null|interactive|non_interactive``: the checkpoint's own planner or f_I / f_NI
  set after loading (open and closed loop; an error for the baselines, which have none);
- ``inference.<key>=...`` for a key of ``modes.INFERENCE_KEYS``: inference knobs of the trained
  net (``modes.apply_inference``: f_I's hedge pi, the detection threshold, the fixed eval-mode
  w_g, E_r's w_r, E_s's eval-mode margins d_safe / d_lon / d_actors), open and closed loop;
  INMP checkpoints only;
- ``closed_loop.compare_modes=true`` (eval=closed_loop): both planner modes on identical seeds
  (ckpt=expert: expert vs expert_ni), paired (``inmp.closed_loop.compare``): per-arm metrics,
  per-episode success, McNemar's exact p and a paired bootstrap interval of SR_A - SR_B.

Each result goes to ``output_name`` in the checkpoint's run dir (references: the Hydra output
dir); null: ``eval<suffix>.json``, suffix ``_gt`` / ``_interactive`` / ``_non_interactive`` /
``_paired`` for the non-default modes (``modes.output_suffix``), so modes never overwrite each
other and ``eval.json`` (which ``inmp.report.results`` reads) stays the default mode; a
completed result of other closed-loop seeds is moved aside to ``<name>.seeds<a>-<b>.json``
(``keep_other_seeds``), never overwritten. Fields:
{"status", "error", "kind", "ckpt", "experiment", "perception", "planner_mode" (in effect; a
paired record: null, see "arms"), "metrics", "episodes", "seeds", "config"} and, paired,
"arms" {label: {"perception", "planner_mode", "metrics"}} and "paired" (``paired_result``);
metric keys carry no "val/" prefix (paired: ``<arm>/<metric>``, ``paired/<stat>``).
``wandb=auto|on|off``: also a wandb run beside the training run (``inmp.jobs.eval_logging``).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from inmp.closed_loop.modes import apply_inference, apply_planner_mode
from inmp.jobs.checkpoint import module_from_checkpoint, read_checkpoint, resolve_targets
from inmp.jobs.config import conf_dir
from inmp.jobs.eval_config import (
    MODES,
    REFERENCES,
    SPLITS,
    EvalSettings,
    EvaluationError,
    check_target,
    episode_seeds,
    eval_modes,
    eval_settings,
    planner_mode_in_effect,
    wandb_mode,
    world_configs,
)
from inmp.jobs.eval_logging import log_evaluation, wants_wandb
from inmp.jobs.record import is_completed, read_record

TABLE_KEYS = (
    "SR",
    "RL",
    "collision_rate",
    "time_median",
    "net_time_median",
    "mAP@1.0",
    "L2",
    "minMSD",
    "plan_L2@4.0s",
)


def keep_other_seeds(path: Path, seeds: list[int] | None) -> Path | None:
    """A completed result at ``path`` of other closed-loop seeds than ``seeds`` moves aside to
    ``<name>.seeds<first>-<last>.json`` instead of being overwritten (the same checkpoint and
    modes on another seed range is another measurement); returns where it went, or None."""
    old = read_record(path.parent, path.name)
    if not seeds or old.get("status") != "completed" or old.get("seeds") in (None, list(seeds)):
        return None
    first, last = old["seeds"][0], old["seeds"][-1]
    aside = path.with_name(f"{path.stem}.seeds{first}-{last}.json")
    path.replace(aside)
    print(f"[inmp.evaluate] {path.name} held seeds {first}..{last}: kept as {aside}", flush=True)
    return aside


# --- the two evaluations -------------------------------------------------------------------
def open_loop_metrics(module, train_cfg: dict, ol: DictConfig, device: str, root: Path) -> dict:
    """Validation metrics of ``module`` on a split of its own data config (no "val/" prefix)."""
    import lightning as L
    from hydra.utils import instantiate

    if ol.split not in SPLITS:
        raise EvaluationError(f"open_loop.split={ol.split!r} must be one of {SPLITS}")
    data = {
        **train_cfg["data"],
        "batch_size": int(ol.batch_size),
        "num_workers": int(ol.num_workers),
        "persistent_workers": False,
    }
    if ol.cache_dir:
        data["cache_dir"] = str(ol.cache_dir)
    dm = instantiate(data, _convert_="all")
    dm.prepare_data()
    dm.setup("validate" if ol.split == "val" else "test")
    loader = dm.val_dataloader() if ol.split == "val" else dm.test_dataloader()
    trainer = L.Trainer(
        accelerator="cpu" if device == "cpu" else "gpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        limit_val_batches=ol.limit_batches or 1.0,
        default_root_dir=str(root),
    )
    res = trainer.validate(module, dataloaders=loader, verbose=False)
    return {k.removeprefix("val/"): float(v) for k, v in (res[0] if res else {}).items()}


def _clean(x):
    """NaN -> None recursively, so eval.json is strict JSON."""
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


def evaluate_target(
    cfg: DictConfig, ckpt: str, out_dir: Path, modes: list[str], st: EvalSettings | None = None
) -> dict:
    """Evaluate one checkpoint (or reference driver) and write ``out_dir/<st.output_name>``."""
    st = st or eval_settings(cfg, modes)
    cl = cfg.closed_loop
    reference = ckpt in REFERENCES
    loaded = None if reference else read_checkpoint(ckpt)
    train_cfg = None if reference else loaded["hyper_parameters"]["cfg"]
    if reference and modes == ["open_loop"]:
        raise EvaluationError(
            f"ckpt={ckpt} is a closed-loop reference driver without open-loop "
            "metrics; use eval=closed_loop"
        )
    check_target(ckpt, None if reference else train_cfg["stage"], st)
    worlds = world_configs(cl, train_cfg) if "closed_loop" in modes else []
    seeds = episode_seeds(cl, train_cfg) if "closed_loop" in modes else []
    rec = {
        "status": "failed",
        "error": None,
        "kind": ckpt if reference else train_cfg["stage"],
        "ckpt": ckpt if reference else str(Path(ckpt).resolve()),
        "experiment": ckpt if reference else train_cfg.get("experiment_name"),
        "perception": "privileged" if reference else st.perception,
        "planner_mode": planner_mode_in_effect(ckpt, train_cfg, st),
        "metrics": {},
        "episodes": [],
        "seeds": seeds,
        "config": {
            "modes": modes,
            "device": cfg.device,
            "perception": st.perception,
            "planner_mode": st.planner_mode,
            "output_name": st.output_name,
            "inference": dict(st.inference),
            **{k: OmegaConf.to_container(cfg[k], resolve=True) for k in MODES},
        },
    }
    path = out_dir / st.output_name
    try:
        if "open_loop" in modes and not reference:
            module = module_from_checkpoint(loaded, cfg.device)
            apply_planner_mode(module, st.planner_mode)
            apply_inference(module, st.inference)
            rec["metrics"].update(
                open_loop_metrics(module, train_cfg, cfg.open_loop, cfg.device, out_dir)
            )
            del module
        del loaded  # closed-loop workers load the checkpoint themselves
        if "closed_loop" in modes:
            res = _closed_loop(cfg, ckpt, st, worlds, seeds, out_dir)
            rec["metrics"].update(res.pop("metrics"))  # beside the open-loop ones
            rec.update(res)
        rec["status"] = "completed"
    except Exception as exc:
        rec["error"] = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        out_dir.mkdir(parents=True, exist_ok=True)
        if rec["status"] != "completed" and is_completed(path):
            # a failed rerun must not replace a good result: it goes beside it
            path = path.with_name(f"{path.stem}.failed.json")
            print(
                f"[inmp.evaluate] {out_dir / st.output_name} is kept; this failure is recorded "
                f"in {path}",
                flush=True,
            )
        if rec["status"] == "completed":
            keep_other_seeds(path, rec.get("seeds"))
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(_clean(rec), indent=1, default=str))
        tmp.replace(path)
    if wants_wandb(wandb_mode(cfg), train_cfg):
        try:  # the evaluation is done and written: a dashboard problem must not undo it
            print(
                f"[inmp.evaluate] wandb run: {log_evaluation(_clean(rec), train_cfg, out_dir)}",
                flush=True,
            )
        except Exception as exc:  # noqa: BLE001
            warnings.warn(
                f"{path} is written, but logging it to wandb failed: {type(exc).__name__}: {exc}",
                stacklevel=2,
            )
    return rec


def _closed_loop(
    cfg: DictConfig, ckpt: str, st: EvalSettings, worlds: list, seeds: list[int], out_dir: Path
) -> dict:
    """The closed-loop part of a record: {"metrics", "episodes"} (+ "arms", "paired")."""
    from inmp.closed_loop.compare import closed_loop_metrics, compare_arms, run_paired
    from inmp.closed_loop.episodes import run_closed_loop
    from inmp.closed_loop.policies import PolicySpec

    cl = cfg.closed_loop
    reference = ckpt in REFERENCES
    tracker = (
        tuple(sorted(OmegaConf.to_container(cl.tracker, resolve=True).items()))
        if cl.tracker
        else ()
    )
    spec = PolicySpec(
        ckpt if reference else "network",
        None if reference else str(ckpt),
        float(cl.replan_hz),
        tuple(cl.weathers) if cl.weathers else None,
        tracker,
        str(cfg.device),
        perception="learned" if reference else st.perception,
        planner_mode=None if reference else st.planner_mode,
        inference=() if reference else st.inference,
        streaming=bool(cl.get("streaming", True)),
        warmup_s=float(cl.get("warmup_s") or 0.0),
    )
    max_steps = int(cl.max_steps) if cl.max_steps else None
    if not st.compare:
        episodes = run_closed_loop(
            spec, worlds, seeds, int(cl.workers), max_steps, cl.video_seed, out_dir, st.video_suffix
        )
        return {"metrics": closed_loop_metrics(episodes), "episodes": episodes}
    pb = cl.get("paired") or {}
    res = run_paired(
        compare_arms(spec),
        worlds,
        seeds,
        int(cl.workers),
        max_steps,
        cl.video_seed,
        out_dir,
        st.video_suffix,
        int(pb.get("n_boot", 10000)),
        int(pb.get("seed", 0)),
        float(pb.get("level", 0.95)),
    )
    return {
        "metrics": res["metrics"],
        "episodes": res["episodes"],
        "arms": res["arms"],
        "paired": res["paired"],
    }


def _table_rows(rec: dict) -> list[tuple[str, dict]]:
    """(experiment label, metrics) rows of a record: one per arm of a paired record."""
    if rec.get("arms"):
        return [
            (f"{rec['experiment']}[{label}]", arm["metrics"]) for label, arm in rec["arms"].items()
        ]
    cfg = rec.get("config") or {}  # only the modes asked for: the default mode stays unlabelled
    modes = [m for m in (cfg.get("perception"), cfg.get("planner_mode")) if m and m != "learned"]
    return [
        (
            f"{rec['experiment']}[{','.join(modes)}]" if modes else str(rec["experiment"]),
            rec["metrics"],
        )
    ]


def print_table(records: list[dict]) -> None:
    """One row per evaluated checkpoint (per arm, paired), the headline metrics as columns
    ("-": undefined); then one line per paired comparison."""
    records = [_clean(r) for r in records]
    rows_m = [
        (label, str(r["kind"]), r["status"], m) for r in records for label, m in _table_rows(r)
    ]
    keys = [k for k in TABLE_KEYS if any(m.get(k) is not None for *_, m in rows_m)]
    head = ["experiment", "kind", "status"] + keys
    rows = [
        [label, kind, status] + [("-" if m.get(k) is None else f"{m[k]:.4g}") for k in keys]
        for label, kind, status, m in rows_m
    ]
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    for line in [head] + rows:
        print("[inmp.evaluate] " + "  ".join(c.ljust(w) for c, w in zip(line, widths)), flush=True)
    for r in records:
        if p := r.get("paired"):
            print(
                f"[inmp.evaluate] {r['experiment']} paired on {p['n']} seeds: SR {p['A']} "
                f"{p['SR_A']:.3f} vs {p['B']} {p['SR_B']:.3f}, diff {p['SR_diff']:+.3f} "
                f"[{p['SR_diff_lo']:+.3f}, {p['SR_diff_hi']:+.3f}] ({100 * p['level']:.0f} % "
                f"paired bootstrap), only {p['A']} b={p['b']}, only {p['B']} c={p['c']}, "
                f"McNemar exact p={p['p_value']:.4g}",
                flush=True,
            )


def evaluate(cfg: DictConfig, output_dir: Path) -> list[dict]:
    """Evaluate ``cfg.ckpt`` (every job of a sweep dir); returns the records written."""
    modes = eval_modes(cfg)
    wandb_mode(cfg)
    st = eval_settings(cfg, modes)
    if cfg.ckpt is None or str(cfg.ckpt) == "":
        raise EvaluationError(
            "ckpt is required: ckpt=<.ckpt | run dir | sweep dir | " + " | ".join(REFERENCES) + ">"
        )
    spec = str(cfg.ckpt)
    errors: list[str] = []  # a sweep: one bad job must not hide the others
    targets = (
        [(spec, output_dir)]
        if spec in REFERENCES
        else [(str(c), d) for c, d in resolve_targets(spec, skipped=errors)]
    )
    total = len(targets) + len(errors)
    records = []
    for ckpt, out_dir in targets:
        print(f"[inmp.evaluate] {ckpt} -> {out_dir / st.output_name}", flush=True)
        if total == 1:
            records.append(evaluate_target(cfg, ckpt, out_dir, modes, st))
            continue
        try:  # a sweep: one bad job must not hide the others
            records.append(evaluate_target(cfg, ckpt, out_dir, modes, st))
        except Exception as exc:
            errors.append(f"{ckpt}: {type(exc).__name__}: {exc}")
    if records:
        print_table(records)
    if errors:
        raise EvaluationError(f"{len(errors)} of {total} evaluations failed:\n" + "\n".join(errors))
    return records


@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="evaluate")
def main(cfg: DictConfig) -> None:
    """Hydra entry of ``python -m inmp.evaluate``."""
    from hydra.core.hydra_config import HydraConfig

    evaluate(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
