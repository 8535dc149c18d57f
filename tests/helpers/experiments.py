"""The experiments the tests parametrize over: every ``conf/experiment/*.yaml``."""

from __future__ import annotations

import yaml

from inmp.runner import CONF_DIR


def experiments(stage: str | None = None) -> list[str]:
    """The names of ``conf/experiment/*.yaml``, sorted; with ``stage``, those of that stage
    (teacher | student | baseline) only."""
    paths = sorted((CONF_DIR / "experiment").glob("*.yaml"))
    if not paths:
        raise FileNotFoundError(f"no experiment configs under {CONF_DIR / 'experiment'}")
    return [
        p.stem for p in paths if stage is None or yaml.safe_load(p.read_text())["stage"] == stage
    ]
