"""Building a config dataclass from a config group's node: every field, nothing else."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TypeVar

T = TypeVar("T")


def from_node(cls: type[T], node: Mapping, group: str, example: str) -> T:
    """``cls(**node)``, after a ValueError naming the unknown and the missing fields of the
    ``group`` node and the file to compare with (``example``)."""
    names = {f.name for f in dataclasses.fields(cls)}
    extra, missing = set(node) - names, names - set(node)
    if extra or missing:
        raise ValueError(
            f"{group}: unknown fields {sorted(extra)}, missing fields {sorted(missing)}; "
            f"compare with {example}"
        )
    return cls(**dict(node))
