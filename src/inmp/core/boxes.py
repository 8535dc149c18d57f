"""Oriented BEV boxes: the one field layout, footprint corners and the overlap test.

Every layer (world, data, model, metrics, figures) writes a box as ``BOX_FIELDS`` =
``(x, y, w, l, yaw, vx, vy)``: metres in the frame of its caller (ego at t0 for samples, the
world frame in the simulator), ``w`` across the heading, ``l`` along it, ``yaw``
counter-clockwise from +x. A function that needs only the footprint reads ``[..., :5]``, so
anchors and 5-field footprints pass as well.

The functions take numpy arrays or torch tensors and return the same kind (the simulator and
the renderer are numpy, the model and the metrics torch); the arithmetic is written once.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

BOX_FIELDS = ("x", "y", "w", "l", "yaw", "vx", "vy")
X, Y, W, L, YAW, VX, VY = range(len(BOX_FIELDS))

# Footprint corners in the box frame as (along, across) signs, counter-clockwise:
# front-right, front-left, rear-left, rear-right.
CORNER_SIGNS = ((1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0))

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def footprint(x, y, w, l, yaw) -> np.ndarray:  # noqa: E741 - l is the paper's length
    """Stack per-box components [...] (numpy) into footprints [..., 5] (x, y, w, l, yaw)."""
    return np.stack(np.broadcast_arrays(x, y, w, l, yaw), -1).astype(np.float64)


def to_frame(centre: Array, yaw: Array, local: Array) -> Array:
    """Points given in box frames -> the boxes' frame: ``centre + R(yaw) local``.

    centre [..., 2], yaw [...], local [..., K, 2] (x along the heading, y to its left)
    -> [..., K, 2]."""
    c, s = _cos(yaw)[..., None], _sin(yaw)[..., None]
    lx, ly = local[..., 0], local[..., 1]
    return _stack([centre[..., None, 0] + c * lx - s * ly, centre[..., None, 1] + s * lx + c * ly])


def box_corners(boxes: Array) -> Array:
    """Footprint corners in ``CORNER_SIGNS`` order (counter-clockwise, front-right first).

    boxes: [..., >=5] (x, y, w, l, yaw, ...) -> [..., 4, 2] (x, y)."""
    _check(boxes, "boxes")
    signs = _like(boxes, CORNER_SIGNS)  # [4, 2]
    half = _stack([boxes[..., L], boxes[..., W]])[..., None, :] / 2  # [..., 1, 2]
    return to_frame(boxes[..., :2], boxes[..., YAW], signs * half)


def boxes_overlap(a: Array, b: Array) -> Array:
    """Whether oriented footprints overlap (touching counts), by the separating-axis theorem.

    a, b: [..., >=5] (x, y, w, l, yaw, ...), broadcastable -> bool [...]. Two convex rectangles
    are disjoint iff their projections are disjoint on one of the four edge normals (each box's
    heading and its perpendicular)."""
    _check(a, "a")
    _check(b, "b")
    d = b[..., :2] - a[..., :2]
    ua, na = _frame(a)
    ub, nb = _frame(b)
    separated = None
    for axis in (ua, na, ub, nb):
        gap = abs((d * axis).sum(-1)) - _radius(a, ua, na, axis) - _radius(b, ub, nb, axis)
        separated = gap > 0 if separated is None else separated | (gap > 0)
    return ~separated


def _frame(box: Array) -> tuple[Array, Array]:
    """Unit heading u and left normal n of each box, [..., 2] each."""
    c, s = _cos(box[..., YAW]), _sin(box[..., YAW])
    return _stack([c, s]), _stack([-s, c])


def _radius(box: Array, u: Array, n: Array, axis: Array) -> Array:
    """Half-extent of each box projected on ``axis``."""
    return 0.5 * box[..., L] * abs((u * axis).sum(-1)) + 0.5 * box[..., W] * abs((n * axis).sum(-1))


def _check(boxes, name: str) -> None:
    if not isinstance(boxes, (np.ndarray, torch.Tensor)) or boxes.ndim < 1 or boxes.shape[-1] < 5:
        shape = tuple(boxes.shape) if hasattr(boxes, "shape") else type(boxes).__name__
        raise ValueError(
            f"{name} must be an array [..., >=5] of {BOX_FIELDS[:5]} (+ optional "
            f"{BOX_FIELDS[5:]}), got {shape}"
        )


def _cos(a):
    return torch.cos(a) if isinstance(a, torch.Tensor) else np.cos(a)


def _sin(a):
    return torch.sin(a) if isinstance(a, torch.Tensor) else np.sin(a)


def _stack(parts: list) -> Array:
    return torch.stack(parts, -1) if isinstance(parts[0], torch.Tensor) else np.stack(parts, -1)


def _like(ref: Array, values) -> Array:
    if isinstance(ref, torch.Tensor):
        return torch.as_tensor(values, dtype=ref.dtype, device=ref.device)
    return np.asarray(values, dtype=np.result_type(ref.dtype, np.float32))
