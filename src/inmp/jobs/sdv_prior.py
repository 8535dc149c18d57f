"""The ``sdv_prior`` stage of a single training run: after the student, its SDV's cheap
energies (E_m + E_h, ``inmp.jobs.sdv_fit``) are fitted on the expert's train windows and on one
DAgger iteration of the student's own closed-loop states (``inmp.closed_loop.dagger``), then
attached to its weights as ``checkpoints/sdv_prior.ckpt``, which the run dir then stands for
(``inmp.jobs.checkpoint.last_or_best``) and the final evaluation reads.

Why: the student's learned SDV cost stays at 4.6-5.6 m plan L2 @4 s, while the same energies
fitted on the expert's windows alone reach ~3.0 m but collide in a third of the closed-loop
episodes (they never saw the states a learned SDV drifts into); one DAgger iteration of the
student itself, 40 episodes at 32 cars labelled at 1 Hz, keeps its closed loop (docs/results.md,
"One DAgger iteration of the student itself"). Steps, each timed in ``sdv_prior.json``:
``collect`` the train (and val) windows with the student's own detections, ``rollout`` the
student on held-out seeds with the expert's labels, ``fit``, ``attach``.
Needs the embedded world (the rollouts drive it): on nuScenes the stage is skipped, said once.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from inmp.jobs import sdv_fit
from inmp.jobs.checkpoint import SDV_PRIOR_CKPT, load_module, read_checkpoint
from inmp.jobs.sdv_config import FitConfig, check_sdv_prior, embedded

RECORD = "sdv_prior.json"


def split_datamodule(cfg: dict, split: str, batch_size: int, num_workers: int = 2):
    """A checkpoint's datamodule (its training ``cfg``) set up to serve the ``split`` episodes
    as its val loader, in order."""
    from hydra.utils import instantiate

    syn = cfg["data"]["synthetic"]
    data = {**cfg["data"], "batch_size": batch_size, "num_workers": num_workers}
    data["persistent_workers"] = False
    data["synthetic"] = {**syn, "splits": {**syn["splits"], "val": syn["splits"][split]}}
    dm = instantiate(data, _convert_="all")
    dm.prepare_data()
    dm.setup("validate")
    return dm


def _rollout_jobs(sp: DictConfig, ckpt: Path, train_cfg: dict) -> list[tuple]:
    from inmp.closed_loop.dagger import label_every
    from inmp.jobs.eval_config import episode_seeds, world_configs

    r = sp.rollout
    cl = OmegaConf.create(
        {
            "scenarios": [{"scenario": "merge", "vehicles": int(v)} for v in r.vehicles],
            "duration_s": r.get("duration_s"),
            "replan_hz": float(r.replan_hz),
            "route_lanes": None,
            "episodes": int(r.episodes),
            "seed_start": int(r.seed_start),
        }
    )
    worlds, seeds = world_configs(cl, train_cfg), episode_seeds(cl, train_cfg)
    label_every(worlds[0].sim_hz, float(r.replan_hz), float(r.label_hz))
    hz = (float(r.replan_hz), float(r.label_hz))
    return [(str(ckpt), worlds[i % len(worlds)], s, *hz) for i, s in enumerate(seeds)]


def run_sdv_prior(cfg: DictConfig, out: Path) -> Path | None:
    """The stage on run dir ``out`` (its ``checkpoints/last.ckpt``); the attached checkpoint, or
    None when ``sdv_prior.enabled`` is false. Prints and records each step's time; a failure is
    recorded in ``sdv_prior.json`` and raised as one error that says how to rerun the stage (the
    student's checkpoint is untouched)."""
    try:
        return _run(cfg, out)
    except Exception as exc:
        (out / RECORD).write_text(json.dumps({"status": "failed", "error": repr(exc)}, indent=1))
        raise RuntimeError(
            f"sdv_prior failed ({type(exc).__name__}: {exc}); the student's "
            f"checkpoints/last.ckpt is complete: rerun the stage alone with `python -m "
            f"inmp.sdv_prior {out}`, or evaluate the student with `python -m inmp.evaluate "
            f"ckpt={out / 'checkpoints' / 'last.ckpt'}`"
        ) from exc


def _run(cfg: DictConfig, out: Path) -> Path | None:
    from inmp.closed_loop.dagger import merge_windows, rollout_windows

    sp = cfg.get("sdv_prior") or {}
    if not sp.get("enabled"):
        return None
    if not embedded(cfg):
        print(
            f"[inmp] sdv_prior: skipped: its DAgger rollouts drive the embedded world, and "
            f"data.source={cfg.data.source} has no closed loop (sdv_prior=none silences this)",
            flush=True,
        )
        return None
    check_sdv_prior(cfg, ValueError)
    last = out / "checkpoints" / "last.ckpt"
    rec: dict = {"ckpt": str(last), "config": OmegaConf.to_container(sp, resolve=True)}
    times: dict[str, float] = {}

    def say(msg: str) -> None:
        print(f"[inmp] sdv_prior: {msg}", flush=True)

    t = time.perf_counter()
    module, train_cfg = load_module(str(last))
    bs, nw = int(sp.collect.batch_size), int(sp.collect.num_workers)
    meta = sdv_fit.windows_meta(train_cfg)
    windows = {}
    for split in ("train", "val") if sp.collect.val else ("train",):
        dm = split_datamodule(train_cfg, split, bs, nw)
        windows[split] = sdv_fit.collect(module, dm, detections=True) | {"meta": meta}
    times["collect"] = time.perf_counter() - t
    say(f"{len(windows['train']['state'])} train windows with the student's detections")

    t = time.perf_counter()
    jobs = _rollout_jobs(sp, last, train_cfg)
    recs, dag = rollout_windows(jobs, int(sp.rollout.workers))
    dag["meta"] = meta
    times["rollout"] = time.perf_counter() - t
    sr = sum(r["success"] for r in recs) / len(recs)
    coll = sum(r["collision"] for r in recs) / len(recs)
    rec["rollout"] = {"episodes": len(recs), "SR": sr, "collision_rate": coll}
    rec["rollout"]["windows"] = len(dag["state"])
    say(
        f"DAgger: {len(recs)} episodes (SR {sr:.3f}, collisions {coll:.3f}), "
        f"{len(dag['state'])} labelled windows"
    )

    t = time.perf_counter()
    fc = FitConfig(**OmegaConf.to_container(sp.fit, resolve=True))
    prior = sdv_fit.fit(fc, merge_windows([windows["train"], dag]), windows.get("val"), log=say)
    times["fit"] = time.perf_counter() - t
    rec["fit_val"] = prior["val"]

    ck = torch.load(last, weights_only=False, map_location="cpu")
    sdv_fit.attach(ck, prior, float(sp.scale))
    dest = out / "checkpoints" / SDV_PRIOR_CKPT
    torch.save(ck, dest)
    torch.save(prior, out / "checkpoints" / "sdv_prior_terms.pt")
    rec |= {"out": str(dest), "seconds": times}
    (out / RECORD).write_text(json.dumps(rec, indent=1, default=str))
    say(f"-> {dest} ({', '.join(f'{k} {v:.0f} s' for k, v in times.items())})")
    return dest


def stage_config(run_dir: Path, overrides: list[str]) -> DictConfig:
    """The training config of run dir ``run_dir``'s ``last.ckpt`` with ``conf/sdv_prior/dagger``
    enabled (its own ``sdv_prior`` where it has one), then ``overrides`` (``key=value``, dotted
    under ``sdv_prior.``)."""
    from inmp.jobs.config import conf_dir

    last = run_dir / "checkpoints" / "last.ckpt"
    if not last.is_file():
        raise SystemExit(f"{run_dir} has no checkpoints/last.ckpt: give a finished run dir")
    cfg = OmegaConf.create(read_checkpoint(last)["hyper_parameters"]["cfg"])
    group = OmegaConf.load(conf_dir() / "sdv_prior" / "dagger.yaml")
    own = cfg.get("sdv_prior") if (cfg.get("sdv_prior") or {}).get("rollout") else {}
    cfg.sdv_prior = OmegaConf.merge(group, own or {}, {"enabled": True})
    for o in overrides:
        key, sep, value = o.partition("=")
        if not sep or not key.startswith("sdv_prior."):
            raise SystemExit(
                f"override {o!r}: give sdv_prior.<key>=<value>, e.g. sdv_prior.scale=3"
            )
        if OmegaConf.select(cfg, key) is None:
            raise SystemExit(f"override {o!r}: {key} is not a key of conf/sdv_prior/dagger.yaml")
        OmegaConf.update(cfg, key, OmegaConf.create(f"v: {value}").v)  # YAML-typed
    return cfg


def main(argv: list[str] | None = None) -> None:
    """``python -m inmp.sdv_prior RUN_DIR [sdv_prior.key=value ...]``: the stage on a finished
    run (e.g. one trained with ``sdv_prior=none``, or a sweep's job); then evaluate the run dir
    with ``inmp.evaluate``, which now stands for the attached checkpoint."""
    import argparse

    from inmp.jobs.config import ConfigError

    ap = argparse.ArgumentParser(prog="python -m inmp.sdv_prior", description=main.__doc__)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    cfg = stage_config(args.run_dir, args.overrides)
    try:
        check_sdv_prior(cfg, ConfigError)
    except ConfigError as err:
        raise SystemExit(str(err)) from None
    run_sdv_prior(cfg, args.run_dir)
