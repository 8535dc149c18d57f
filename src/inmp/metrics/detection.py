"""Object-detection AP at BEV centre-distance thresholds, nuScenes style (paper §4.2, Table 1).

The paper reports AP_vehicle, AP_pedestrian and their mean (mAP) at the 1 m threshold. The
algorithm is nuscenes-devkit's ``accumulate`` + ``calc_ap`` with ``center_distance``:

1. Per class, all predictions over the dataset are sorted by score (descending; ties broken
   by the later prediction first, as the devkit's ``sorted(...)[::-1]`` does when samples are
   inserted in sample-id order).
2. Each prediction in turn is matched to the nearest not-yet-matched GT box of the same class
   in the same sample; it is a true positive when that BEV centre distance is < threshold.
3. Precision / recall over the sorted list, precision interpolated at the 101 recall points
   0, 0.01, ..., 1 exactly as ``np.interp(..., right=0)`` does.
4. AP = mean over the recall points above ``min_recall`` (the devkit drops the min-recall bin
   itself: indices ``round(100 * min_recall) + 1 ...``) of max(precision - min_precision, 0),
   divided by (1 - min_precision).

Unlike the devkit (which returns 0), a class without any GT box gets AP = NaN and is left
out of mAP, so a split that lacks pedestrians does not halve mAP.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torchmetrics import Metric

from inmp import CLASS_NAMES, PEDESTRIAN, VEHICLE
from inmp.metrics._common import MetricInputError, argsort_desc, check_shape, dist_rank_world

# Columns of the flat per-box state tables.
_PRED_COLS = ("sample", "index", "cls", "score", "x", "y")
_GT_COLS = ("sample", "index", "cls", "x", "y")


def greedy_match(
    pred_xy: torch.Tensor,
    pred_cls: torch.Tensor,
    pred_ok: torch.Tensor,
    gt_xy: torch.Tensor,
    gt_cls: torch.Tensor,
    gt_ok: torch.Tensor,
    threshold: float,
) -> torch.Tensor:
    """Greedy one-to-one matching of predictions to GT in each of S samples.

    Predictions are visited along K in the given order (callers sort by score first); each
    takes the nearest untaken valid GT of its own class (first index on equal distance) when
    the BEV centre distance is < ``threshold``. Classes never interact, so all are matched in
    one pass.

    pred_xy [S, K, 2], pred_cls [S, K], pred_ok [S, K] bool,
    gt_xy [S, N, 2], gt_cls [S, N], gt_ok [S, N] bool -> [S, K] long GT index, -1 if unmatched.
    """
    S, K = pred_ok.shape
    match = torch.full((S, K), -1, dtype=torch.long, device=pred_xy.device)
    if gt_xy.shape[1] == 0:
        return match
    taken = ~gt_ok.clone()
    for k in range(K):
        rows = pred_ok[:, k].nonzero().squeeze(1)
        if rows.numel() == 0:
            continue
        diff = gt_xy[rows] - pred_xy[rows, k, None]
        # sqrt of the explicit sum of squares, as the devkit's np.linalg.norm, not hypot.
        d = (diff * diff).sum(-1).sqrt()
        blocked = taken[rows] | (gt_cls[rows] != pred_cls[rows, k, None])
        dmin, j = d.masked_fill(blocked, math.inf).min(dim=1)
        hit = dmin < threshold
        match[rows[hit], k] = j[hit]
        taken[rows[hit], j[hit]] = True
    return match


def interp_like_numpy(
    x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor, right: float
) -> torch.Tensor:
    """``np.interp(x, xp, fp, right=right)`` for non-decreasing ``xp`` with repeated values.

    Repeats matter: the recall curve is flat across false positives, and numpy takes the
    *last* point with xp[j] <= x (so the lowest precision of a flat run at exact hits).
    """
    L = xp.numel()
    j = torch.searchsorted(xp, x, right=True) - 1
    jl = j.clamp(0, max(L - 2, 0))
    jr = (jl + 1).clamp(max=L - 1)
    denom = xp[jr] - xp[jl]
    slope = (fp[jr] - fp[jl]) / torch.where(denom > 0, denom, torch.ones_like(denom))
    out = slope * (x - xp[jl]) + fp[jl]
    jc = j.clamp(0, L - 1)
    out = torch.where((j == L - 1) | (xp[jc] == x), fp[jc], out)
    out = torch.where(j < 0, fp[0], out)
    return torch.where(x > xp[-1], torch.full_like(out, right), out)


def average_precision(
    tp: torch.Tensor, num_gt: int, min_recall: float = 0.1, min_precision: float = 0.1
) -> float:
    """nuScenes AP from the TP flags of one class's predictions in descending-score order.

    tp: [M] bool. num_gt: the class's GT count. NaN when num_gt == 0, 0 without any TP.
    """
    if num_gt == 0:
        return math.nan
    if tp.numel() == 0 or not bool(tp.any()):
        return 0.0
    tpc = tp.double().cumsum(0)
    fpc = (~tp).double().cumsum(0)
    prec = tpc / (fpc + tpc)
    rec = tpc / float(num_gt)
    grid = torch.arange(101, dtype=torch.float64, device=tp.device) * (1.0 / 100)  # np.linspace
    grid[-1] = 1.0
    p = interp_like_numpy(grid, rec, prec, right=0.0)[round(100 * min_recall) + 1 :]
    return float((p - min_precision).clamp(min=0).mean()) / (1.0 - min_precision)


def _pad_by_sample(
    sample: torch.Tensor, num_samples: int
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Slot of each row in a [S, Kmax] table, rows kept in their current order within a sample.

    sample: [M] dense sample index -> (row index [M], column index [M], Kmax).
    """
    order = sample.argsort(stable=True)
    counts = torch.bincount(sample, minlength=num_samples)
    starts = counts.cumsum(0) - counts
    col = torch.empty_like(sample)
    col[order] = torch.arange(sample.numel(), device=sample.device) - starts[sample[order]]
    return sample, col, int(counts.max()) if sample.numel() else 0


class DetectionAP(Metric):
    """Per-class nuScenes AP and mAP at BEV centre-distance thresholds (see module docstring).

    Args:
        thresholds: centre-distance thresholds in metres (1.0 is the paper's).
        classes: class ids to evaluate (names from ``inmp.CLASS_NAMES``).
        min_recall, min_precision: the devkit's 0.1 / 0.1.

    Sample ids: every box row carries the id of its sample, and ids must be unique over the
    whole dataset and over DDP ranks. Pass ``sample_ids`` [B] to ``update`` (e.g. a dataset
    index), or leave it out to get ``rank + world_size * running_count`` (unique as long as
    every update of this metric leaves ``sample_ids`` out). Do not mix the two.

    Call ``update`` at least once on every rank before ``compute`` under DDP (an empty batch
    is fine): torchmetrics fills a never-updated list state with a 1-D float32 tensor that
    cannot be gathered beside the float64 tables.

    compute() -> {"AP_vehicle@1.0", "AP_pedestrian@1.0", "mAP@1.0", ...} float64 scalars,
    one triple per threshold; a class without GT gives NaN and is left out of mAP (mAP is NaN
    only when no class has GT).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(
        self,
        thresholds: Sequence[float] = (1.0,),
        classes: Sequence[int] = (VEHICLE, PEDESTRIAN),
        min_recall: float = 0.1,
        min_precision: float = 0.1,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if not thresholds or any(t <= 0 for t in thresholds):
            raise ValueError(f"DetectionAP: thresholds must be positive metres, got {thresholds}")
        if not (0 <= min_precision < 1 and 0 <= min_recall <= 1):
            raise ValueError("DetectionAP: need 0 <= min_precision < 1 and 0 <= min_recall <= 1")
        self.thresholds = tuple(float(t) for t in thresholds)
        self.classes = tuple(int(c) for c in classes)
        self.min_recall, self.min_precision = min_recall, min_precision
        self.add_state("preds", default=[], dist_reduce_fx="cat")  # [M, 6] float64, _PRED_COLS
        self.add_state("gts", default=[], dist_reduce_fx="cat")  # [G, 5] float64, _GT_COLS
        self._auto_count = 0

    def update(
        self,
        pred_boxes: torch.Tensor,
        pred_scores: torch.Tensor,
        pred_cls: torch.Tensor,
        pred_valid: torch.Tensor,
        gt_boxes: torch.Tensor,
        gt_cls: torch.Tensor,
        gt_valid: torch.Tensor,
        sample_ids: torch.Tensor | None = None,
    ) -> None:
        """pred_boxes [B, D, 7+] (x, y, ... in the sample's frame), pred_scores [B, D],
        pred_cls [B, D], pred_valid [B, D] bool, gt_boxes [B, N, 7+], gt_cls [B, N],
        gt_valid [B, N] bool, sample_ids [B] int (optional, see class docstring)."""
        b: dict[str, int] = {}
        check_shape("pred_boxes", pred_boxes, ("B", "D", "2+"), b)
        check_shape("pred_scores", pred_scores, ("B", "D"), b)
        check_shape("pred_cls", pred_cls, ("B", "D"), b)
        check_shape("pred_valid", pred_valid, ("B", "D"), b)
        check_shape("gt_boxes", gt_boxes, ("B", "N", "2+"), b)
        check_shape("gt_cls", gt_cls, ("B", "N"), b)
        check_shape("gt_valid", gt_valid, ("B", "N"), b)
        B = b["B"]
        if sample_ids is None:
            rank, world = dist_rank_world()
            sample_ids = rank + world * (self._auto_count + torch.arange(B, device=self.device))
            self._auto_count += B
        else:
            check_shape("sample_ids", sample_ids, ("B",), b)
        sid = sample_ids.to(self.device, torch.float64)
        self.preds.append(self._rows(sid, pred_valid, pred_cls, pred_boxes, pred_scores))
        self.gts.append(self._rows(sid, gt_valid, gt_cls, gt_boxes, None))

    def _rows(self, sid, valid, cls, boxes, scores) -> torch.Tensor:
        """Flatten the valid entries of a [B, X] batch into float64 rows (_PRED_COLS / _GT_COLS)."""
        bi, xi = valid.to(torch.bool).nonzero(as_tuple=True)
        cols = [sid.to(boxes.device)[bi], xi.double(), cls[bi, xi].double()]
        if scores is not None:
            cols.append(scores[bi, xi].double())
        cols += [boxes[bi, xi, 0].double(), boxes[bi, xi, 1].double()]
        return torch.stack(cols, dim=1).to(self.device)

    def reset(self) -> None:
        super().reset()
        self._auto_count = 0

    def compute(self) -> dict[str, torch.Tensor]:
        preds = _table(self.preds, len(_PRED_COLS), self.device)
        gts = _table(self.gts, len(_GT_COLS), self.device)
        _, sample = torch.unique(torch.cat([preds[:, 0], gts[:, 0]]), return_inverse=True)
        S = int(sample.max()) + 1 if sample.numel() else 0
        p_sample, g_sample = sample[: len(preds)], sample[len(preds) :]

        # Global processing order: score desc, then (sample id, detection index) desc.
        order = argsort_desc(preds[:, 3], preds[:, 0], preds[:, 1])
        preds, p_sample = preds[order], p_sample[order]
        p_row, p_col, K = _pad_by_sample(p_sample, S)
        g_order = argsort_desc(-gts[:, 1])  # GT by index ascending: first index wins ties
        gts, g_sample = gts[g_order], g_sample[g_order]
        g_row, g_col, N = _pad_by_sample(g_sample, S)

        pxy = preds.new_zeros(S, K, 2)
        pxy[p_row, p_col] = preds[:, 4:6]
        pcls = preds.new_full((S, K), -1.0)
        pcls[p_row, p_col] = preds[:, 2]
        pok = torch.zeros(S, K, dtype=torch.bool, device=preds.device)
        pok[p_row, p_col] = True
        gxy = gts.new_zeros(S, N, 2)
        gxy[g_row, g_col] = gts[:, 3:5]
        gcls = gts.new_full((S, N), -2.0)
        gcls[g_row, g_col] = gts[:, 2]
        gok = torch.zeros(S, N, dtype=torch.bool, device=gts.device)
        gok[g_row, g_col] = True

        out: dict[str, torch.Tensor] = {}
        for th in self.thresholds:
            tag = f"{th:.1f}" if round(th, 1) == th else f"{th:g}"  # 1.0 -> "1.0", 0.25 -> "0.25"
            tp = greedy_match(pxy, pcls, pok, gxy, gcls, gok, th)[p_row, p_col] >= 0
            aps = []
            for c in self.classes:
                ap = average_precision(
                    tp[preds[:, 2] == c],
                    int((gts[:, 2] == c).sum()),
                    self.min_recall,
                    self.min_precision,
                )
                out[f"AP_{CLASS_NAMES.get(c, str(c))}@{tag}"] = torch.tensor(
                    ap, dtype=torch.float64
                )
                aps.append(ap)
            present = [a for a in aps if not math.isnan(a)]
            m = sum(present) / len(present) if present else math.nan
            out[f"mAP@{tag}"] = torch.tensor(m, dtype=torch.float64)
        return out


def _table(state: list | torch.Tensor, ncols: int, device: torch.device) -> torch.Tensor:
    """A cat state as one [rows, ncols] float64 tensor (a list before sync, a tensor after)."""
    if isinstance(state, list):
        state = (
            torch.cat(state) if state else torch.zeros(0, ncols, dtype=torch.float64, device=device)
        )
    if state.dim() != 2 or state.shape[1] != ncols:
        raise MetricInputError(
            f"DetectionAP state has shape {tuple(state.shape)}; expected [rows, {ncols}] — "
            "call update at least once on every DDP rank before compute"
        )
    return state
