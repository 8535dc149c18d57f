"""The environment of ``python -m inmp.train`` / ``inmp.evaluate`` subprocesses in the tests."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository: ``tests.helpers`` imports from it


def clean_env(root: Path, **extra: str) -> dict[str, str]:
    """This process's environment without wandb / DDP variables, with the outputs, the data cache
    and HOME under ``root``, one OpenMP thread, Hydra's full errors and unbuffered output; then
    ``extra``."""
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("WANDB", "LOCAL_RANK", "MASTER_"))
    }
    env.update(
        INMP_OUTPUT_ROOT=str(root / "outputs"),
        INMP_CACHE_DIR=str(root / "cache"),
        OMP_NUM_THREADS="1",
        HYDRA_FULL_ERROR="1",
        PYTHONUNBUFFERED="1",
        HOME=str(root),
    )
    env.update(extra)
    return env


def pythonpath() -> str:
    """PYTHONPATH for a subprocess that imports ``tests.helpers`` (e.g. a ``_target_`` of
    ``tests.helpers.fault_inject``): the repository first, then this process's PYTHONPATH."""
    rest = os.environ.get("PYTHONPATH")
    return os.pathsep.join([str(ROOT), rest] if rest else [str(ROOT)])
