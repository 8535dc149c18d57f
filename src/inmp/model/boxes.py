"""BEV box geometry for detection (paper §3.2): rotated IoU, rotated NMS, box coding.

Boxes are ``inmp.core.boxes.BOX_FIELDS`` ``(x, y, w, l, yaw, vx, vy)`` in the ego frame
(metres, x forward, y left, yaw counter-clockwise from +x); ``w`` is across the heading, ``l``
along it. Functions that only need the footprint read the first five fields, so ``[..., 5]``
anchors work too; corners and the overlap test are ``inmp.core.boxes``'.

Rotated IoU is exact: the intersection of two convex quadrilaterals is found by
Sutherland-Hodgman clipping, vectorised over pairs with fixed-size vertex buffers (a convex
4-gon clipped by 4 half-planes has at most 8 vertices), and its area by the shoelace formula.

Box coding (SECOND / PointPillars style), 8 regression components per anchor
``a = (xa, ya, wa, la, yaw_a)`` with diagonal ``da = sqrt(wa^2 + la^2)``::

    dx = (x - xa) / da        dy = (y - ya) / da
    dw = log(w / wa)          dl = log(l / la)
    s  = sin(yaw - yaw_a)     c  = cos(yaw - yaw_a)
    vx' = vx / vel_scale      vy' = vy / vel_scale

Decoding inverts it with ``yaw = yaw_a + atan2(s, c)`` wrapped to [-pi, pi).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from inmp.core.boxes import box_corners

REG_DIM = 8
# A 4-gon clipped by 4 half-planes gains at most one vertex per clip.
_MAX_VERTS = 8
# Distance (m) within which a vertex counts as on the clip line: absorbs float round-off
# so that the inside/outside pattern stays contiguous, as it is for exact convex geometry.
_EPS = 1e-5
# exp() of a regressed log-size is clamped so an untrained head cannot overflow.
_MAX_LOG_RATIO = math.log(1000.0 / 16.0)


def _check_boxes(boxes: torch.Tensor, name: str, min_dim: int = 5) -> None:
    if not isinstance(boxes, torch.Tensor) or boxes.dim() < 1 or boxes.shape[-1] < min_dim:
        shape = tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__
        raise ValueError(
            f"{name} must be a tensor [..., >={min_dim}] of (x, y, w, l, yaw, ...), got {shape}"
        )


def polygon_area(poly: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Shoelace area of counter-clockwise polygons with ``n`` leading valid vertices.

    poly: [M, K, 2]; n: [M] int64. Returns [M] (positive for CCW).
    """
    k = torch.arange(poly.shape[1], device=poly.device)
    nxt = torch.where(k[None] + 1 < n[:, None], k[None] + 1, torch.zeros_like(k[None]))
    q = torch.gather(poly, 1, nxt[..., None].expand(-1, -1, 2))
    cross = poly[..., 0] * q[..., 1] - poly[..., 1] * q[..., 0]
    return 0.5 * torch.where(k[None] < n[:, None], cross, torch.zeros_like(cross)).sum(1)


def _clip_halfplane(
    poly: torch.Tensor, n: torch.Tensor, a: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One Sutherland-Hodgman step: keep the part of each polygon left of the line a -> b.

    poly: [M, K, 2] with n [M] valid vertices; a, b: [M, 2]. Returns ([M, K, 2], n [M]).
    """
    m, kmax, _ = poly.shape
    k = torch.arange(kmax, device=poly.device)[None].expand(m, -1)
    prev_idx = torch.where(k == 0, (n - 1).clamp(min=0)[:, None], k - 1)
    prev = torch.gather(poly, 1, prev_idx[..., None].expand(-1, -1, 2))
    e = (b - a)[:, None]
    tol = _EPS * e.norm(dim=-1)

    def side(p: torch.Tensor) -> torch.Tensor:  # signed distance x |e|, > 0 on the left
        return e[..., 0] * (p[..., 1] - a[:, None, 1]) - e[..., 1] * (p[..., 0] - a[:, None, 0])

    d_cur, d_prev = side(poly), side(prev)
    in_cur, in_prev = d_cur >= -tol, d_prev >= -tol
    valid = k < n[:, None]
    denom = d_prev - d_cur
    t = (d_prev / torch.where(denom.abs() > 0, denom, torch.ones_like(denom))).clamp(0, 1)
    inter = prev + t[..., None] * (poly - prev)
    cand = torch.stack((inter, poly), 2).reshape(m, 2 * kmax, 2)
    emit = torch.stack((valid & (in_cur != in_prev), valid & in_cur), 2).reshape(m, 2 * kmax)
    pos = torch.where(
        emit, emit.long().cumsum(1) - 1, torch.full_like(emit, kmax, dtype=torch.long)
    )
    pos = pos.clamp(max=kmax)  # overflow (only under degenerate round-off) goes to the dump slot
    out = poly.new_zeros(m, kmax + 1, 2)
    out.scatter_(1, pos[..., None].expand(-1, -1, 2), cand)
    return out[:, :kmax], emit.sum(1).clamp(max=kmax)


def convex_intersection_area(pa: torch.Tensor, pb: torch.Tensor) -> torch.Tensor:
    """Area of the intersection of convex CCW quadrilaterals, pairwise.

    pa, pb: [M, 4, 2]. Returns [M].
    """
    m = pa.shape[0]
    poly = pa.new_zeros(m, _MAX_VERTS, 2)
    poly[:, :4] = pa
    n = torch.full((m,), 4, dtype=torch.long, device=pa.device)
    for e in range(4):
        poly, n = _clip_halfplane(poly, n, pb[:, e], pb[:, (e + 1) % 4])
    return polygon_area(poly, n).clamp(min=0)


def rotated_iou_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact BEV IoU of box a[m] with box b[m].

    a, b: [M, >=5] (x, y, w, l, yaw, ...). Returns [M] in [0, 1].
    """
    _check_boxes(a, "a")
    _check_boxes(b, "b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"rotated_iou_pairs: a has {a.shape[0]} boxes, b has {b.shape[0]}")
    # Centre on a's box: small coordinates keep the float32 clipping accurate.
    origin = torch.zeros_like(a[:, :5])
    origin[:, :2] = a[:, :2]
    inter = convex_intersection_area(box_corners(a[:, :5] - origin), box_corners(b[:, :5] - origin))
    area_a = a[:, 2] * a[:, 3]
    area_b = b[:, 2] * b[:, 3]
    union = (area_a + area_b - inter).clamp(min=torch.finfo(a.dtype).tiny)
    return (inter / union).clamp(0, 1)


def circles_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Whether the circumscribed circles of a[i] and b[j] overlap (necessary for IoU > 0).

    a: [N, >=5], b: [K, >=5]. Returns [N, K] bool.
    """
    ra = 0.5 * torch.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * torch.hypot(b[:, 2], b[:, 3])
    return torch.cdist(a[:, :2], b[:, :2]) < ra[:, None] + rb[None]


def rotated_iou_matrix(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact BEV IoU of every a[i] with every b[j]; only circle-overlapping pairs are clipped.

    a: [N, >=5], b: [K, >=5]. Returns [N, K].
    """
    _check_boxes(a, "a")
    _check_boxes(b, "b")
    out = a.new_zeros(a.shape[0], b.shape[0])
    i, j = circles_overlap(a, b).nonzero(as_tuple=True)
    if i.numel():
        out[i, j] = rotated_iou_pairs(a[i], b[j])
    return out


def rotated_nms(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_thresh: float,
    labels: torch.Tensor | None = None,
) -> torch.Tensor:
    """Greedy NMS with exact rotated BEV IoU; class-wise when ``labels`` is given.

    Visits boxes by descending score and drops every later box whose IoU with a kept box of the
    same label exceeds ``iou_thresh``. The IoU matrix of all candidates is computed at once;
    only the O(N) greedy sweep runs sequentially (on CPU, over a bool matrix).
    boxes: [N, >=5]; scores: [N]; labels: [N] int or None.
    Returns kept indices into ``boxes`` [K] int64, by descending score.
    """
    _check_boxes(boxes, "boxes")
    if scores.shape != boxes.shape[:1]:
        raise ValueError(f"rotated_nms: scores {tuple(scores.shape)} must be [{boxes.shape[0]}]")
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.sort(scores, descending=True, stable=True).indices
    b = boxes[order]
    suppress = rotated_iou_matrix(b, b) > iou_thresh
    if labels is not None:
        lab = labels[order]
        suppress &= lab[:, None] == lab[None]
    sup = suppress.cpu().numpy()
    removed = np.zeros(len(sup), dtype=bool)
    keep = []
    for i in range(len(sup)):
        if not removed[i]:
            keep.append(i)
            removed |= sup[i]
    return order[torch.as_tensor(keep, dtype=torch.long, device=boxes.device)]


def encode_boxes(
    boxes: torch.Tensor, anchors: torch.Tensor, vel_scale: float = 1.0
) -> torch.Tensor:
    """Regression targets of ``boxes`` relative to ``anchors`` (encoding in the module docstring).

    boxes: [..., 7]; anchors: [..., >=5] broadcastable. Returns [..., 8].
    """
    _check_boxes(boxes, "boxes", 7)
    _check_boxes(anchors, "anchors")
    xa, ya, wa, la, yaw_a = anchors[..., :5].unbind(-1)
    x, y, w, l, yaw, vx, vy = boxes[..., :7].unbind(-1)
    da = torch.hypot(wa, la)
    dyaw = yaw - yaw_a
    return torch.stack(
        (
            (x - xa) / da,
            (y - ya) / da,
            torch.log(w / wa),
            torch.log(l / la),
            torch.sin(dyaw),
            torch.cos(dyaw),
            vx / vel_scale,
            vy / vel_scale,
        ),
        -1,
    )


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angle wrapped to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def decode_boxes(reg: torch.Tensor, anchors: torch.Tensor, vel_scale: float = 1.0) -> torch.Tensor:
    """Inverse of :func:`encode_boxes`. reg: [..., 8]; anchors: [..., >=5]. Returns [..., 7]."""
    if reg.shape[-1] != REG_DIM:
        raise ValueError(
            f"reg must be [..., {REG_DIM}] (dx, dy, dw, dl, sin, cos, vx, vy), "
            f"got {tuple(reg.shape)}"
        )
    _check_boxes(anchors, "anchors")
    xa, ya, wa, la, yaw_a = anchors[..., :5].unbind(-1)
    dx, dy, dw, dl, s, c, vx, vy = reg.unbind(-1)
    da = torch.hypot(wa, la)
    return torch.stack(
        (
            xa + dx * da,
            ya + dy * da,
            wa * torch.exp(dw.clamp(max=_MAX_LOG_RATIO)),
            la * torch.exp(dl.clamp(max=_MAX_LOG_RATIO)),
            wrap_angle(yaw_a + torch.atan2(s, c)),
            vx * vel_scale,
            vy * vel_scale,
        ),
        -1,
    )
