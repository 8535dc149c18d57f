"""Input checks and small tensor helpers shared by the metric modules."""

from __future__ import annotations

import torch


class MetricInputError(ValueError):
    """A metric got an input of the wrong shape; the message names the argument and the fix."""


def check_shape(name: str, t: torch.Tensor, dims: tuple, bound: dict[str, int]) -> None:
    """Check ``t`` against ``dims`` (ints exact, letters bound on first sight in ``bound``).

    A trailing ``"+"`` in ``dims`` allows any size >= the given int on the last axis
    (e.g. boxes with 7 fields of which only x, y are read), written as ``(..., "2+")``.
    """
    if not isinstance(t, torch.Tensor):
        raise MetricInputError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(dims):
        raise MetricInputError(f"{name} has shape {tuple(t.shape)}; expected dims {dims}")
    for d, n in zip(dims, t.shape):
        if isinstance(d, int):
            ok, exp = n == d, str(d)
        elif d.endswith("+"):
            ok, exp = n >= int(d[:-1]), f">= {d[:-1]}"
        else:
            ok, exp = bound.setdefault(d, int(n)) == n, f"{d}={bound[d]}"
        if not ok:
            raise MetricInputError(
                f"{name} has shape {tuple(t.shape)}: axis {d} is {n}, expected {exp}"
            )


def argsort_desc(*keys: torch.Tensor) -> torch.Tensor:
    """Indices that sort the last axis by ``keys`` descending, most significant key first.

    Ties on every key keep no particular order; callers pass a unique last key (an index).
    """
    idx = torch.arange(keys[0].shape[-1], device=keys[0].device).expand_as(keys[0])
    for key in reversed(keys):
        order = key.gather(-1, idx).argsort(dim=-1, descending=True, stable=True)
        idx = idx.gather(-1, order)
    return idx


def dist_rank_world() -> tuple[int, int]:
    """(rank, world size) of the default process group, (0, 1) without one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def horizon_name(step: int, dt: float) -> str:
    """Key suffix for future step ``step`` (0-based): t = (step + 1) * dt seconds."""
    return f"{(step + 1) * dt:.1f}s"
