"""The run record: ``metrics.json`` in every job dir (what ``inmp.report.results`` reads back).

Keys: ``status`` (completed | failed), ``error``, ``metrics`` (final validation / test numbers),
``world_size``, ``seed``, ``overrides`` (the job's Hydra overrides), ``sweep``, ``job_num``,
``experiment``, ``stage``, ``config`` (resolved), ``git_commit``, ``git_dirty``, ``versions``,
``machine`` (``machine_info``: a fresh main job on another machine trained other weights from
the same seed and data, so the CPU and its kernels, AVX2 or AVX-512, are recorded beside the
versions).
"""

from __future__ import annotations

import json
import platform
import subprocess
from importlib import metadata
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

RECORD_FILE = "metrics.json"
_PACKAGES = (
    "inmp",
    "torch",
    "torchvision",
    "lightning",
    "hydra-core",
    "torchmetrics",
    "timm",
    "numpy",
    "highway-env",
    "gymnasium",
    "opencv-python-headless",
    "wandb",
    "nuscenes-devkit",
)


def git_state(root: str | Path) -> tuple[str | None, bool | None]:
    """(commit sha, dirty?) of the repository at ``root``; (None, None) outside git."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = (
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=root,
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
            != ""
        )
        return sha, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


def package_versions() -> dict[str, str | None]:
    """Versions of python and of the packages a run record names (None: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for p in _PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def machine_info() -> dict[str, str | int | None]:
    """The CPU (model name, the instruction set torch's kernels use), torch's threads and the
    GPU if any: what bitwise reproducibility depends on beside the seed and the versions."""
    import torch

    name = platform.processor() or None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": name,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def read_record(run_dir: str | Path, name: str = RECORD_FILE) -> dict:
    """The json record ``run_dir/<name>`` (``metrics.json``, ``eval.json``, ...) written by
    ``write_record``; {} when it is absent, unreadable or not a json object."""
    try:
        rec = json.loads((Path(run_dir) / name).read_text())
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


def is_completed(path: str | Path) -> bool:
    """Does the json record at ``path`` (``metrics.json``, ``eval.json``) say completed?"""
    path = Path(path)
    return read_record(path.parent, path.name).get("status") == "completed"


def write_record(
    out: Path,
    cfg: DictConfig,
    metrics: dict,
    world_size: int,
    status: str,
    error: str | None = None,
    extra: dict | None = None,
    name: str | Path = RECORD_FILE,
) -> Path:
    """Write ``out/<name>`` (``metrics.json``) atomically: a half-written record is never read
    back. ``extra`` adds keys (a failure's ``traceback``)."""
    info = cfg.get("run_info") or {}
    sha, dirty = git_state(cfg.paths.get("root_dir", "."))
    try:  # a failure record must be written even when the config is what failed
        config = OmegaConf.to_container(cfg, resolve=True)
    except Exception:  # noqa: BLE001
        config = OmegaConf.to_container(cfg, resolve=False)
    try:
        seed = int(cfg.seed)
    except (TypeError, ValueError):
        seed = cfg.get("seed")
    rec = {
        "status": status,
        "error": error,
        "metrics": metrics,
        "world_size": int(world_size),
        "seed": seed,
        "experiment": cfg.get("experiment_name"),
        "stage": cfg.get("stage"),
        "overrides": list(info.get("overrides") or []),
        "sweep": info.get("sweep"),
        "job_num": info.get("job_num"),
        "config": config,
        "git_commit": sha,
        "git_dirty": dirty,
        "versions": package_versions(),
        "machine": machine_info(),
        **(extra or {}),
    }
    path = Path(out) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rec, indent=2, default=str))
    tmp.replace(path)
    return path
