"""Distillation losses of the optical-flow paradigm (paper §3.4): L_DOC, L_DOR, L_DF.

Superscript T is the teacher (INMP-T, with optical flow), S the student (INMP-S). The teacher
is frozen: every function detaches the teacher's tensors itself, so no gradient reaches it even
if the caller forgets ``torch.no_grad``. L_DP (eq. 18) lives with the planning losses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from inmp.losses.detection import SL1_BETA, check_head_outputs, smooth_l1_positive


def l_doc(
    cls_student: torch.Tensor,
    cls_teacher: torch.Tensor,
    temperature: float = 1.0,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_DOC (eq. 16): soft-label cross-entropy H(C^T, C^S) (Hinton et al.).

    cls_student, cls_teacher: logits [B, X, Y, A, K]; mask: optional [B, X, Y, A] bool of the
    anchors to distil (default all). With temperature T both distributions are softmax(z / T)
    and the loss is scaled by T^2 (Hinton) so its gradient scale does not depend on T.
    Returns a scalar: mean over the (masked) anchors of -sum_k p^T_k log p^S_k.
    """
    if cls_student.shape != cls_teacher.shape:
        raise ValueError(
            f"l_doc: student {tuple(cls_student.shape)} and teacher {tuple(cls_teacher.shape)} "
            "logits differ"
        )
    if temperature <= 0:
        raise ValueError(f"l_doc: temperature must be > 0, got {temperature}")
    p_t = (cls_teacher.detach().float() / temperature).softmax(-1)
    log_p_s = (cls_student.float() / temperature).log_softmax(-1)
    ce = -(p_t * log_p_s).sum(-1)
    if mask is not None:
        if mask.shape != ce.shape:
            raise ValueError(f"l_doc: mask must be {tuple(ce.shape)}, got {tuple(mask.shape)}")
        ce = ce[mask.bool()]
    if ce.numel() == 0:
        return cls_student.sum() * 0.0
    return ce.mean() * temperature**2


def l_dor(
    reg_student: torch.Tensor,
    reg_teacher: torch.Tensor,
    reg_targets: torch.Tensor,
    labels: torch.Tensor,
    beta: float = SL1_BETA,
) -> torch.Tensor:
    """L_DOR (eq. 17): smooth L1 towards the teacher only where the teacher is closer to GT.

    For every positive anchor and component k: SL1(S^T_k, S^S_k) if |S_hat_k - S^S_k| >
    |S_hat_k - S^T_k|, else 0. Once the student beats the teacher on a component it is no
    longer pulled towards it (Chen et al. 2017's bounded regression loss).
    reg_student, reg_teacher, reg_targets: [B, X, Y, A, 8]; labels: [B, X, Y, A] (positives > 0).
    Returns a scalar: sum over components and positive anchors / number of positives (>= 1).
    """
    check_head_outputs(None, reg_student, labels)
    for name, t in (("reg_teacher", reg_teacher), ("reg_targets", reg_targets)):
        if t.shape != reg_student.shape:
            raise ValueError(
                f"l_dor: {name} must match reg_student {tuple(reg_student.shape)}, "
                f"got {tuple(t.shape)}"
            )
    teacher = reg_teacher.detach()
    worse = ((reg_targets - reg_student).abs() > (reg_targets - teacher).abs()).to(
        reg_student.dtype
    )
    return smooth_l1_positive(reg_student, teacher, labels, beta, weight=worse.detach())


def l_df(f_b_student: torch.Tensor, f_b_teacher: torch.Tensor) -> torch.Tensor:
    """L_DF (eq. 19): L1 distance between the BEV feature maps F_b^T and F_b^S (hint learning).

    f_b_student, f_b_teacher: [B, C, X, Y]. The paper writes the L1 norm; we take its mean over
    elements so the weight lambda_DF does not depend on the map size. Returns a scalar.
    """
    if f_b_student.shape != f_b_teacher.shape:
        raise ValueError(
            f"l_df: F_b^S {tuple(f_b_student.shape)} and F_b^T {tuple(f_b_teacher.shape)} differ"
        )
    return F.l1_loss(f_b_student.float(), f_b_teacher.detach().float())
