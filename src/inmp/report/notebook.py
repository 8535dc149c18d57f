"""What the qualitative notebook needs to get pictures (``inmp.report.figures``) out of a results
dir: the newest checkpoint, the module it holds, a validation batch of the checkpoint's data
config, and the closed-loop episode videos of each experiment.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from inmp.core.sample import collate


def find_episode_video(root: str | Path) -> Path | None:
    """The newest closed-loop episode video (``inmp.evaluate``'s ``episode_<seed>.mp4``) under
    root."""
    videos = list(Path(root).rglob("episode_*.mp4"))
    return max(videos, key=lambda p: p.stat().st_mtime) if videos else None


def episode_videos(root: str | Path) -> dict[int, dict[str, Path]]:
    """{episode seed: {experiment: the newest video of it}} of the ``episode_<seed>.mp4`` files
    under root; the experiment is read from the record beside the video (metrics.json, else an
    evaluate json). For comparing drivers on the same episode (the paper's Fig. 5)."""
    out: dict[int, dict[str, Path]] = {}
    for video in sorted(Path(root).rglob("episode_*.mp4"), key=lambda p: p.stat().st_mtime):
        try:
            seed = int(video.stem.split("_", 1)[1])
        except ValueError:
            continue
        exp = _experiment_beside(video.parent)
        if exp is not None and not _is_variant_only(video.parent):
            out.setdefault(seed, {})[exp] = video
    return out


def _run_record(run_dir: Path) -> dict:
    """A run dir's training record (metrics.json); {} when it has none or it is unreadable."""
    try:
        rec = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


def _is_variant_only(run_dir: Path) -> bool:
    """A Table 4 (b)-(d) job: it records experiment inmp_s but is not the paper's INMP-S."""
    from inmp.report.results import variant_of
    from inmp.report.tables import VARIANT_EXPERIMENT

    v = variant_of(_run_record(run_dir).get("overrides"))
    return v is not None and v not in VARIANT_EXPERIMENT


def _experiment_beside(run_dir: Path) -> str | None:
    """The experiment of a run dir's training record, else of an evaluate json beside it."""
    exp = _run_record(run_dir).get("experiment")
    if exp:
        return str(exp)
    for record in sorted(run_dir.glob("eval*.json")):
        try:
            exp = json.loads(record.read_text()).get("experiment")
        except (OSError, ValueError, AttributeError):
            continue
        if exp:
            return str(exp)
    return None


def find_checkpoint(
    root: str | Path, stages: tuple[str, ...] = ("student", "teacher"), prefer: str | None = None
) -> Path | None:
    """A checkpoint under ``root`` of a run whose stage is in ``stages`` (a sweep that also
    trained baselines still shows an INMP); runs of experiment ``prefer`` first (not a Table 4
    (b)-(d) job, which records inmp_s too); then the newest best-*, else the newest other;
    never crash.ckpt."""
    from inmp.jobs.checkpoint import run_dir_of

    def preferred(ckpt: Path) -> bool:
        run = run_dir_of(ckpt)
        return (
            prefer is not None and _experiment_beside(run) == prefer and not _is_variant_only(run)
        )

    ckpts = [p for p in Path(root).rglob("*.ckpt") if p.name != "crash.ckpt"]
    ckpts.sort(
        key=lambda p: (preferred(p), p.name.startswith("best"), p.stat().st_mtime), reverse=True
    )
    return next((p for p in ckpts if checkpoint_stage(p) in stages), None)


def checkpoint_stage(ckpt: Path) -> str | None:
    """The ``stage`` of a checkpoint: from its run dir's record when there is one (cheap), else
    from the checkpoint's hyper-parameters."""
    from inmp.jobs.checkpoint import CheckpointError, read_checkpoint, run_dir_of

    stage = _run_record(run_dir_of(ckpt)).get("stage")
    if stage:
        return stage
    try:
        return read_checkpoint(ckpt)["hyper_parameters"]["cfg"]["stage"]
    except CheckpointError:  # unreadable or foreign: not one we can draw
        return None


def load_module(ckpt: str | Path):
    """TeacherModule / StudentModule of a checkpoint, in eval mode on CPU. A distilled student is
    loaded without its teacher (planning does not need it)."""
    from inmp.jobs.checkpoint import read_checkpoint
    from inmp.lit.modules import StudentModule, TeacherModule

    cfg = read_checkpoint(ckpt)["hyper_parameters"]["cfg"]
    stage = cfg.get("stage")
    if stage not in ("teacher", "student"):
        raise ValueError(
            f"load_module: {ckpt} is a stage={stage!r} checkpoint; only teacher / "
            "student checkpoints have plan()"
        )
    if stage == "teacher":
        return TeacherModule.load_from_checkpoint(ckpt, map_location="cpu").eval()
    cfg = copy.deepcopy(cfg)
    cfg["loss"].update({t: False for t in ("do", "dp", "df")})
    return StudentModule.load_from_checkpoint(ckpt, map_location="cpu", cfg=cfg).eval()


def small_data_config(data_cfg: dict, batch_size: int = 2) -> dict:
    """A copy of a data config that reads one validation episode in-process (no workers), so a
    notebook only generates (or loads) that episode."""
    d = copy.deepcopy(data_cfg)
    d.update(batch_size=batch_size, num_workers=0, persistent_workers=False)
    splits = (d.get("synthetic") or {}).get("splits")
    if splits and "val" in splits:
        d["synthetic"]["splits"] = {"val": [splits["val"][0], 1]}
    return d


def validation_batch(data_cfg: dict, size: int = 2, scan: int = 16):
    """(datamodule, Batch of the ``size`` validation windows with the most agents among ``scan``
    evenly spaced ones) of a data config, built with ``hydra.utils.instantiate``."""
    from hydra.utils import instantiate

    dm = instantiate(small_data_config(data_cfg, size), _convert_="all")
    dm.prepare_data()
    dm.setup("validate")
    ds = dm.datasets["val"]
    picks = [ds[int(i)] for i in np.unique(np.linspace(0, len(ds) - 1, min(scan, len(ds))).round())]
    picks.sort(key=lambda s: -int(s.agent_valid.sum()))
    return dm, collate(picks[:size])


def data_config_from_runs(root: str | Path) -> dict | None:
    """The data config (resolved) of the newest completed training record under ``root``."""
    from inmp.jobs.record import RECORD_FILE
    from inmp.report.results import find_run_dirs

    best: tuple[float, dict] | None = None
    for d in find_run_dirs(root):
        path = d / RECORD_FILE
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        data = (rec.get("config") or {}).get("data")
        if (
            rec.get("status") == "completed"
            and data
            and (best is None or path.stat().st_mtime > best[0])
        ):
            best = (path.stat().st_mtime, data)
    return None if best is None else best[1]


def default_data_config(name: str = "synthetic_tiny") -> dict:
    """``conf/data/<name>.yaml`` resolved, episodes cached under $INMP_CACHE_DIR (or ~/.cache/inmp),
    without flow (no model to feed: ground truth only)."""
    import os

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    from inmp.jobs.config import conf_dir

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"data={name}"])
    with open_dict(cfg):
        cfg.paths.cache_dir = os.environ.get(
            "INMP_CACHE_DIR", str(Path("~/.cache/inmp").expanduser())
        )
    return {**OmegaConf.to_container(cfg.data, resolve=True), "flow": False}
