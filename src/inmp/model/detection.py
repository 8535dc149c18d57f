"""Single-shot BEV detection (paper §3.2): anchors, the detection header, targets, decoding.

Given the BEV feature map F_b [B, C, X, Y] (``inmp.core.grid`` layout), every BEV cell carries A
anchors (default: a vehicle 1.9 x 4.5 m at yaw 0 and 90 deg, a pedestrian 0.7 x 0.7 m). Two
convolutional branches (SSD, as the paper) predict per anchor the class distribution C over
(background, vehicle, pedestrian) and the regression state S (8 components, coded as in
``inmp.model.boxes``). Anchors are labelled by rotated BEV IoU with the ground-truth agents
(``assign_targets``); detections come from softmax scores, decoding and class-wise rotated NMS
(``detect``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from inmp import BACKGROUND, PEDESTRIAN, VEHICLE
from inmp.core.grid import BevGrid
from inmp.model.boxes import REG_DIM, decode_boxes, encode_boxes, rotated_iou_pairs, rotated_nms

NUM_CLASSES = 3  # background, vehicle, pedestrian (ids from inmp)


@dataclass(frozen=True)
class AnchorConfig:
    """Anchor shapes and IoU thresholds for label assignment.

    sizes: per anchor (w, l, yaw) in metres / radians; A = len(sizes).
    pos_iou / neg_iou: thresholds per foreground class, ordered (VEHICLE, PEDESTRIAN). An anchor
        is positive (class of its best GT) if its best IoU >= pos_iou[class] or if it is the best
        anchor of some GT, background if best IoU < neg_iou[class], ignored (-1) in between.
        Small objects get lower thresholds: at 0.5 m cells a pedestrian rarely reaches 0.5 IoU.
    vel_scale: velocities are regressed as v / vel_scale (use the same value in ``detect``).
    vel_relative: regress the velocity relative to the SDV's, (v - (v_sdv, 0)) / vel_scale, and
        add the SDV's back on decoding (``InmpNet.detect``); the head then also gets the SDV's
        speed as an input channel (``InmpNet.heads``: F_b does not carry it). Beyond the paper:
        the relative velocity is what the unwarped past maps show (``temporal_frames``).
    """

    sizes: tuple[tuple[float, float, float], ...] = (
        (1.9, 4.5, 0.0),
        (1.9, 4.5, math.pi / 2),
        (0.7, 0.7, 0.0),
    )
    pos_iou: tuple[float, float] = (0.5, 0.3)
    neg_iou: tuple[float, float] = (0.35, 0.15)
    vel_scale: float = 1.0
    vel_relative: bool = False

    def __post_init__(self) -> None:
        # Hydra hands over lists; freeze them into tuples of floats.
        sizes = tuple(tuple(float(v) for v in s) for s in self.sizes)
        if not sizes or any(len(s) != 3 or s[0] <= 0 or s[1] <= 0 for s in sizes):
            raise ValueError(
                f"AnchorConfig.sizes must be a non-empty list of (w>0, l>0, yaw), got {self.sizes}"
            )
        object.__setattr__(self, "sizes", sizes)
        for name in ("pos_iou", "neg_iou"):
            v = tuple(float(t) for t in getattr(self, name))
            if len(v) != NUM_CLASSES - 1:
                raise ValueError(
                    f"AnchorConfig.{name} needs one value per class (vehicle, pedestrian), got {v}"
                )
            object.__setattr__(self, name, v)
        if any(n > p for n, p in zip(self.neg_iou, self.pos_iou)):
            raise ValueError(
                f"AnchorConfig: neg_iou {self.neg_iou} must not exceed pos_iou {self.pos_iou}"
            )
        if self.vel_scale <= 0:
            raise ValueError(f"AnchorConfig.vel_scale must be > 0, got {self.vel_scale}")

    @property
    def num_anchors(self) -> int:
        return len(self.sizes)


def make_anchors(
    grid: BevGrid, cfg: AnchorConfig = AnchorConfig(), device: torch.device | str | None = None
) -> torch.Tensor:
    """Anchors at every BEV cell centre. Returns [X, Y, A, 5] float32 (x, y, w, l, yaw)."""
    xs, ys = (torch.as_tensor(c, dtype=torch.float32, device=device) for c in grid.cell_centres())
    sizes = torch.tensor(cfg.sizes, dtype=torch.float32, device=device)  # [A, 3]
    nx, ny, na = len(xs), len(ys), len(sizes)
    return torch.cat(
        (
            xs[:, None, None, None].expand(nx, ny, na, 1),
            ys[None, :, None, None].expand(nx, ny, na, 1),
            sizes[None, None].expand(nx, ny, na, 3),
        ),
        -1,
    )


class DetectionHead(nn.Module):
    """The two convolutional branches on F_b (paper §3.2, after SSD).

    Each branch is conv3x3 -> ReLU -> conv3x3. The classification prior is set so every anchor
    starts at background probability ``1 - prior`` (focal-loss style), which keeps the
    background-dominated loss small and stable at the first steps.
    forward(F_b [B, in_ch, X, Y]) -> (cls_logits [B, X, Y, A, num_classes], reg [B, X, Y, A, 8]).
    """

    def __init__(
        self,
        in_ch: int,
        num_anchors: int,
        num_classes: int = NUM_CLASSES,
        hidden: int = 64,
        prior: float = 0.01,
    ) -> None:
        super().__init__()
        self.num_anchors, self.num_classes = num_anchors, num_classes

        def branch(out: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(in_ch, hidden, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(hidden, out, 3, padding=1),
            )

        self.cls = branch(num_anchors * num_classes)
        self.reg = branch(num_anchors * REG_DIM)
        last = self.cls[-1]
        nn.init.normal_(last.weight, std=0.01)
        fg = math.log(prior / (num_classes - 1))
        bias = torch.full((num_anchors, num_classes), fg)
        bias[:, BACKGROUND] = math.log(1 - prior)
        with torch.no_grad():
            last.bias.copy_(bias.flatten())
        nn.init.normal_(self.reg[-1].weight, std=0.01)
        nn.init.zeros_(self.reg[-1].bias)

    def forward(self, f_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if f_b.dim() != 4:
            raise ValueError(f"DetectionHead expects F_b [B, C, X, Y], got {tuple(f_b.shape)}")
        b, _, x, y = f_b.shape
        cls = self.cls(f_b).permute(0, 2, 3, 1).reshape(b, x, y, self.num_anchors, self.num_classes)
        reg = self.reg(f_b).permute(0, 2, 3, 1).reshape(b, x, y, self.num_anchors, REG_DIM)
        return cls, reg


class Targets(NamedTuple):
    """Per-anchor training targets.

    labels: [B, X, Y, A] int64: class id (0 background), -1 ignore.
    reg_targets: [B, X, Y, A, 8] encoded GT box of the matched agent (zero where label <= 0).
    matched: [B, X, Y, A] int64 index into the N agents of the best-IoU (or forced) GT, -1 none.
    """

    labels: torch.Tensor
    reg_targets: torch.Tensor
    matched: torch.Tensor


def _candidate_pairs(
    anchors: torch.Tensor, gt_boxes: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """(b, n, flat anchor index) of pairs whose circumscribed circles overlap.

    A separable per-axis window around each GT keeps this O(N * window) instead of O(N * XYA).
    """
    nx, ny, na, _ = anchors.shape
    xs, ys = anchors[:, 0, 0, 0], anchors[0, :, 0, 1]
    r_anc = 0.5 * torch.hypot(anchors[0, 0, :, 2], anchors[0, 0, :, 3])  # [A]
    r_gt = 0.5 * torch.hypot(gt_boxes[..., 2], gt_boxes[..., 3])  # [B, N]
    reach = (r_gt + r_anc.max())[..., None]
    mx = (xs - gt_boxes[..., 0:1]).abs() < reach  # [B, N, X]
    my = (ys - gt_boxes[..., 1:2]).abs() < reach  # [B, N, Y]
    b, n, i, j = (mx[..., :, None] & my[..., None, :] & valid[..., None, None]).nonzero(
        as_tuple=True
    )
    a = torch.arange(na, device=anchors.device).repeat(len(b))
    b, n, i, j = (t.repeat_interleave(na) for t in (b, n, i, j))
    d = torch.hypot(xs[i] - gt_boxes[b, n, 0], ys[j] - gt_boxes[b, n, 1])
    keep = d < r_gt[b, n] + r_anc[a]
    b, n, i, j, a = b[keep], n[keep], i[keep], j[keep], a[keep]
    return b, n, (i * ny + j) * na + a


def _check_gt(gt_boxes: torch.Tensor, gt_cls: torch.Tensor, gt_valid: torch.Tensor) -> None:
    if gt_boxes.dim() != 3 or gt_boxes.shape[-1] != 7:
        raise ValueError(
            f"gt_boxes must be [B, N, 7] (x, y, w, l, yaw, vx, vy), got {tuple(gt_boxes.shape)}"
        )
    for name, t in (("gt_cls", gt_cls), ("gt_valid", gt_valid)):
        if t.shape != gt_boxes.shape[:2]:
            raise ValueError(
                f"{name} must be [B, N] = {tuple(gt_boxes.shape[:2])}, got {tuple(t.shape)}"
            )


def assign_targets(
    anchors: torch.Tensor,
    gt_boxes: torch.Tensor,
    gt_cls: torch.Tensor,
    gt_valid: torch.Tensor,
    cfg: AnchorConfig = AnchorConfig(),
) -> Targets:
    """Label anchors by rotated BEV IoU with the GT agents (rules in ``AnchorConfig``).

    anchors: [X, Y, A, 5] from ``make_anchors``; gt_boxes: [B, N, 7]; gt_cls: [B, N] int64
    (VEHICLE / PEDESTRIAN, 0 padding); gt_valid: [B, N] bool. Rows that are invalid or of
    class 0 are skipped. IoU is only computed for anchor-GT pairs whose circumscribed circles
    overlap; all others have IoU 0. Ties go to the lowest GT / anchor index (deterministic).
    """
    _check_gt(gt_boxes, gt_cls, gt_valid)
    if anchors.dim() != 4 or anchors.shape[-1] < 5:
        raise ValueError(
            f"anchors must be [X, Y, A, 5] from make_anchors, got {tuple(anchors.shape)}"
        )
    nb, ng = gt_cls.shape
    nx, ny, na, _ = anchors.shape
    n_anc = nx * ny * na
    dev = anchors.device
    gt_boxes = gt_boxes.to(anchors.dtype)
    gt_cls = gt_cls.long()
    valid = gt_valid.bool() & ((gt_cls == VEHICLE) | (gt_cls == PEDESTRIAN))
    flat_anchors = anchors.reshape(n_anc, -1)

    b, n, k = _candidate_pairs(anchors, gt_boxes, valid)
    iou = rotated_iou_pairs(flat_anchors[k], gt_boxes[b, n])
    g_anchor = b * n_anc + k  # anchor index over the batch
    g_gt = b * ng + n  # GT index over the batch

    best = torch.zeros(nb * n_anc, dtype=iou.dtype, device=dev).scatter_reduce(
        0, g_anchor, iou, "amax"
    )
    is_best = (iou > 0) & (iou == best[g_anchor])
    matched = torch.full((nb * n_anc,), ng, dtype=torch.long, device=dev)
    matched = matched.scatter_reduce(0, g_anchor[is_best], n[is_best], "amin")

    # Every GT keeps its best anchor, even below pos_iou.
    gt_best = torch.zeros(nb * ng, dtype=iou.dtype, device=dev).scatter_reduce(0, g_gt, iou, "amax")
    is_gbest = (iou > 0) & (iou == gt_best[g_gt])
    sentinel = nb * n_anc
    forced = torch.full((nb * ng,), sentinel, dtype=torch.long, device=dev)
    forced = forced.scatter_reduce(0, g_gt[is_gbest], g_anchor[is_gbest], "amin")
    has = forced < sentinel
    owner = torch.full((nb * n_anc,), nb * ng, dtype=torch.long, device=dev)
    owner = owner.scatter_reduce(0, forced[has], torch.nonzero(has).squeeze(1), "amin")
    is_forced = owner < nb * ng
    matched = torch.where(is_forced, owner % max(ng, 1), matched)

    batch_of = torch.arange(nb, device=dev).repeat_interleave(n_anc)
    # Unmatched anchors read class 0 from an appended padding column.
    cls = torch.cat((gt_cls, gt_cls.new_zeros(nb, 1)), 1)[batch_of, matched]
    matched = torch.where(matched < ng, matched, torch.full_like(matched, -1))
    pos_thr = torch.tensor((math.inf,) + cfg.pos_iou, dtype=iou.dtype, device=dev)[cls]
    neg_thr = torch.tensor((math.inf,) + cfg.neg_iou, dtype=iou.dtype, device=dev)[cls]
    labels = torch.where(best >= pos_thr, cls, torch.where(best < neg_thr, 0, -1))
    labels = torch.where(is_forced, cls, labels)  # class 0 (no match) has infinite thresholds

    reg_targets = torch.zeros(nb * n_anc, REG_DIM, dtype=anchors.dtype, device=dev)
    pos = (labels > 0).nonzero().squeeze(1)
    reg_targets[pos] = encode_boxes(
        gt_boxes[batch_of[pos], matched[pos]], flat_anchors[pos % n_anc], cfg.vel_scale
    )
    shape = (nb, nx, ny, na)
    return Targets(labels.view(shape), reg_targets.view(*shape, REG_DIM), matched.view(shape))


@dataclass
class Detections:
    """NMS output, padded to D = max_det per sample, by descending score.

    boxes: [B, D, 7] (x, y, w, l, yaw, vx, vy); scores: [B, D]; cls: [B, D] int64 (VEHICLE /
    PEDESTRIAN, 0 for padding); valid: [B, D] bool.
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    cls: torch.Tensor
    valid: torch.Tensor

    @classmethod
    def of_sample(cls, boxes, scores, classes, device=None) -> Detections:
        """One sample's detections (B = 1) from rows: boxes [n, 7], scores [n], classes [n]
        (arrays or tensors). D = max(n, 1): an empty sample keeps non-empty shapes."""
        n, d = len(boxes), max(len(boxes), 1)
        out = Detections(
            torch.zeros(1, d, 7, device=device),
            torch.zeros(1, d, device=device),
            torch.zeros(1, d, dtype=torch.long, device=device),
            torch.zeros(1, d, dtype=torch.bool, device=device),
        )
        if n:
            out.boxes[0, :n] = torch.as_tensor(boxes).to(out.boxes)
            out.scores[0, :n] = torch.as_tensor(scores).to(out.scores)
            out.cls[0, :n] = torch.as_tensor(classes).to(out.cls)
            out.valid[0, :n] = True
        return out


def shift_velocity(boxes: torch.Tensor, speed: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """boxes [B, M, 7] with ``speed`` [B] added to vx of the valid rows: the SDV's velocity
    (ego frame, along +x) in or out of ``AnchorConfig.vel_relative``'s relative coding."""
    add = torch.zeros_like(boxes)
    add[..., 5] = speed.to(boxes.dtype)[:, None]
    return boxes + add * valid[..., None]


@torch.no_grad()
def detect(
    cls_logits: torch.Tensor,
    reg: torch.Tensor,
    anchors: torch.Tensor,
    score_thresh: float = 0.3,
    nms_iou: float = 0.2,
    max_det: int = 100,
    pre_nms_topk: int = 1000,
    vel_scale: float = 1.0,
) -> Detections:
    """Decode head outputs into boxes: softmax scores, top-k, class-wise rotated NMS.

    cls_logits: [B, X, Y, A, K]; reg: [B, X, Y, A, 8]; anchors: [X, Y, A, 5]. Each
    (anchor, foreground class) pair with probability >= score_thresh is a candidate; the
    ``pre_nms_topk`` best per sample go to NMS (IoU > nms_iou suppresses, same class only).
    """
    if cls_logits.dim() != 5 or reg.shape[:4] != cls_logits.shape[:4] or reg.shape[-1] != REG_DIM:
        raise ValueError(
            f"detect: cls_logits [B, X, Y, A, K] and reg [B, X, Y, A, 8] must agree, "
            f"got {tuple(cls_logits.shape)} and {tuple(reg.shape)}"
        )
    if anchors.shape[:3] != cls_logits.shape[1:4]:
        raise ValueError(
            f"detect: anchors {tuple(anchors.shape)} do not match the head grid "
            f"{tuple(cls_logits.shape[1:4])}"
        )
    nb, k = cls_logits.shape[0], cls_logits.shape[-1]
    prob = cls_logits.float().softmax(-1).reshape(nb, -1, k)[..., 1:]  # [B, XYA, K-1]
    reg = reg.reshape(nb, -1, REG_DIM)
    flat_anchors = anchors.reshape(-1, anchors.shape[-1])
    dev = cls_logits.device
    out = Detections(
        boxes=torch.zeros(nb, max_det, 7, device=dev),
        scores=torch.zeros(nb, max_det, device=dev),
        cls=torch.zeros(nb, max_det, dtype=torch.long, device=dev),
        valid=torch.zeros(nb, max_det, dtype=torch.bool, device=dev),
    )
    for bi in range(nb):
        p = prob[bi].flatten()
        top = torch.topk(p, min(pre_nms_topk, p.numel())).indices
        top = top[p[top] >= score_thresh]
        anchor_idx, cls = top // (k - 1), top % (k - 1) + 1
        boxes = decode_boxes(
            reg[bi, anchor_idx].float(), flat_anchors[anchor_idx].float(), vel_scale
        )
        keep = rotated_nms(boxes, p[top], nms_iou, labels=cls)[:max_det]
        d = len(keep)
        out.boxes[bi, :d] = boxes[keep]
        out.scores[bi, :d] = p[top][keep]
        out.cls[bi, :d] = cls[keep]
        out.valid[bi, :d] = True
    return out
