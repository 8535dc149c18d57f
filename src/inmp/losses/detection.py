"""Detection losses L_O = L_OC + L_OR (paper §3.2, eqs. 5-6).

Shapes: B batch, X x Y BEV cells, A anchors per cell, K classes (background, vehicle,
pedestrian), 8 regression components (coding in ``inmp.model.boxes``). ``labels`` come from
``inmp.model.detection.assign_targets``: class id per anchor, 0 background, -1 ignore.
Both losses are normalised by the number of positive anchors in the batch (at least 1), so
their scale does not depend on the grid size.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# SECOND / PointPillars smooth-L1 transition (sigma = 3): close to L1 beyond 0.11.
SL1_BETA = 1.0 / 9.0


def check_head_outputs(
    cls_logits: torch.Tensor | None, reg: torch.Tensor | None, labels: torch.Tensor
) -> None:
    """Raise ValueError unless cls_logits [*L, K] / reg [*L, 8] match labels [*L] = [B, X, Y, A]."""
    if labels.dim() != 4 or labels.dtype != torch.long:
        raise ValueError(
            f"labels must be int64 [B, X, Y, A], got {labels.dtype} {tuple(labels.shape)}"
        )
    if cls_logits is not None and cls_logits.shape[:-1] != labels.shape:
        raise ValueError(
            f"cls_logits must be [B, X, Y, A, K] = {tuple(labels.shape)} + (K,), "
            f"got {tuple(cls_logits.shape)}"
        )
    if reg is not None and (reg.shape[:-1] != labels.shape or reg.shape[-1] != 8):
        raise ValueError(
            f"reg must be [B, X, Y, A, 8] with labels {tuple(labels.shape)}, got {tuple(reg.shape)}"
        )


def num_positives(labels: torch.Tensor) -> torch.Tensor:
    """Number of positive anchors in the batch, at least 1 (the loss normaliser)."""
    return (labels > 0).sum().clamp(min=1).to(torch.float32)


def _hard_negatives(
    neg_loss: torch.Tensor, is_neg: torch.Tensor, num_pos: torch.Tensor, ratio: float
) -> torch.Tensor:
    """Mask [B, M] of the ``ratio * max(pos_b, 1)`` highest-loss negatives of each sample (SSD)."""
    k = (ratio * num_pos.clamp(min=1)).long().clamp(max=neg_loss.shape[1])  # [B]
    kmax = int(k.max())
    if kmax == 0:
        return torch.zeros_like(is_neg)
    scores = torch.where(is_neg, neg_loss.detach(), torch.full_like(neg_loss, -1.0))
    top = torch.topk(scores, kmax, dim=1).indices
    keep = torch.arange(kmax, device=k.device)[None] < k[:, None]
    mask = torch.zeros_like(is_neg)
    mask.scatter_(1, top, keep)
    return mask & is_neg


def l_oc(
    cls_logits: torch.Tensor, labels: torch.Tensor, neg_ratio: float | None = 3.0
) -> torch.Tensor:
    """L_OC (eq. 5): cross-entropy H(C_hat, C) of anchor class logits against assigned labels.

    cls_logits: [B, X, Y, A, K]; labels: [B, X, Y, A] int64 (-1 ignored).
    neg_ratio: background dominates (~all of 200 x 200 x A anchors), so by default only the
        ``neg_ratio`` x (positives of the sample, at least 1) hardest background anchors of each
        sample enter the loss (SSD's hard-negative mining); None uses every non-ignored anchor.
    Returns a scalar: summed CE over the selected anchors / number of positives (>= 1).
    """
    check_head_outputs(cls_logits, None, labels)
    nb = labels.shape[0]
    ce = F.cross_entropy(
        cls_logits.reshape(-1, cls_logits.shape[-1]).float(),
        labels.reshape(-1).clamp(min=0),
        reduction="none",
    ).view(nb, -1)
    lab = labels.view(nb, -1)
    is_pos, is_neg = lab > 0, lab == 0
    if neg_ratio is None:
        use = is_pos | is_neg
    else:
        use = is_pos | _hard_negatives(ce, is_neg, is_pos.sum(1), neg_ratio)
    return (ce * use).sum() / num_positives(labels)


def l_oc_focal(
    cls_logits: torch.Tensor, labels: torch.Tensor, gamma: float = 2.0, alpha: float = 0.25
) -> torch.Tensor:
    """L_OC as the softmax focal loss (RetinaNet, arXiv 1708.02002) over every non-ignored anchor:
    sum of -a_t (1 - p_t)^gamma log p_t / number of positives (>= 1), a_t = ``alpha`` for
    foreground anchors and 1 - ``alpha`` for background.

    Why not hard-negative mining here: the easy background anchors never enter that loss, so
    nothing holds their scores down while the shared features move. Measured on the 700-step
    main job: every anchor ended at a vehicle probability of 0.24-0.28 (the top 64 boxes of a
    frame all passed score_thresh 0.2: 54 phantoms per closed-loop replan; at 0.3 recall 1.5 %).
    cls_logits [B, X, Y, A, K], labels [B, X, Y, A] int64 (-1 ignored) -> scalar.
    """
    check_head_outputs(cls_logits, None, labels)
    if gamma < 0 or not 0.0 < alpha < 1.0:
        raise ValueError(
            f"loss.focal_gamma must be >= 0 and loss.focal_alpha in (0, 1); got {gamma}, {alpha}"
        )
    logp = F.log_softmax(cls_logits.float(), -1)
    lab = labels.clamp(min=0)
    logp_t = logp.gather(-1, lab[..., None]).squeeze(-1)
    a_t = torch.where(lab > 0, torch.full_like(logp_t, alpha), torch.full_like(logp_t, 1.0 - alpha))
    fl = -a_t * (1.0 - logp_t.exp()).pow(gamma) * logp_t
    return torch.where(labels >= 0, fl, torch.zeros_like(fl)).sum() / num_positives(labels)


def smooth_l1_positive(
    pred: torch.Tensor,
    target: torch.Tensor,
    labels: torch.Tensor,
    beta: float = SL1_BETA,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Sum over the 8 components and the positive anchors of SL1(target, pred) [* weight],
    / positives.

    pred, target, weight: [B, X, Y, A, 8]; labels: [B, X, Y, A]. Returns a scalar.
    """
    pos = labels > 0
    sl1 = F.smooth_l1_loss(pred[pos].float(), target[pos].float(), reduction="none", beta=beta)
    if weight is not None:
        sl1 = sl1 * weight[pos]
    return sl1.sum() / num_positives(labels)


def l_or(
    reg: torch.Tensor, reg_targets: torch.Tensor, labels: torch.Tensor, beta: float = SL1_BETA
) -> torch.Tensor:
    """L_OR (eq. 6): sum_k SL1(S_hat_k, S_k) over the 8 regression components, positive anchors.

    reg, reg_targets: [B, X, Y, A, 8]; labels: [B, X, Y, A]. Returns a scalar / positives.
    """
    check_head_outputs(None, reg, labels)
    if reg_targets.shape != reg.shape:
        raise ValueError(
            f"reg_targets must match reg {tuple(reg.shape)}, got {tuple(reg_targets.shape)}"
        )
    return smooth_l1_positive(reg, reg_targets, labels, beta)
