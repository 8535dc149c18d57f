"""The experiments the tests parametrize over: every ``conf/experiment/*.yaml``."""

from __future__ import annotations

import yaml

from inmp.jobs.config import conf_dir


def experiments(stage: str | None = None) -> list[str]:
    """The names of ``conf/experiment/*.yaml``, sorted; with ``stage``, those of that stage
    (teacher | student | baseline) only."""
    paths = sorted((conf_dir() / "experiment").glob("*.yaml"))
    if not paths:
        raise FileNotFoundError(f"no experiment configs under {conf_dir() / 'experiment'}")
    return [
        p.stem for p in paths if stage is None or yaml.safe_load(p.read_text())["stage"] == stage
    ]
