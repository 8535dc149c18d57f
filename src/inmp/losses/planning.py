"""Planning losses: L_P (paper eq. 14) and its distillation form L_DP (eq. 18).

L_P(T_hat, T) = sum_i H(p_hat(tau_i), p(tau_i)) + sum_{i<j} H(p_hat(tau_i, tau_j), p(tau_i, tau_j))

cross-entropies of the LBP marginals p (and pairwise marginals) against targets p_hat, each sum
normalised by its number of terms (valid nodes, valid unordered pairs). Beyond the paper,
``ego_weight`` (``loss.p_ego_weight``) counts the SDV's node term as that many actors': with up
to N = 8 actors the plain mean gives the plan a ninth of the node loss. Targets are either

- hard: the GT candidate index per node. U(tau_hat), the candidates near the GT, is excluded
  as in Liu et al. 2021: with U' = U minus the GT itself, the marginal is renormalised over the
  candidates outside U' before taking -log of the GT's mass,
      H_i = -log p_i(gt_i) + log sum_{x not in U'_i} p_i(x),
  and for a pair the excluded joint assignments are those with x_i in U'_i or x_j in U'_j.
  So near-GT candidates are neither pushed down nor counted as competitors.
- soft: teacher marginals q (distillation): H = -sum_x q(x) log p(x), no exclusion.
- distance-aware (``p_target: soft``): q_i(x) = softmax_x(-D(x, tau_hat_i) / T) over node i's
  candidates, D the mean L2 waypoint distance, and q_ij = q_i q_j for pairs. The GT as the only
  positive teaches "GT vs the rest", but at inference the GT is not among the candidates; these
  targets teach the ranking of the *sampled* candidates by their distance to the GT.

L_DP = L_P(T^T, T^S) (soft, teacher detached) in the samples where the student's chosen
trajectories are further from the GT than the teacher's,
sum_i D(tau_hat_i, tau_i^{S*}) > sum_i D(tau_hat_i, tau_i^{T*}), else 0; D is the mean L2
waypoint distance and tau* is the plan for the SDV and the most likely candidate for actors.
"""

from __future__ import annotations

import torch

from inmp.model.sampler import trajectory_distance

_TINY = 1e-30


def _log(p: torch.Tensor) -> torch.Tensor:
    return torch.log(p.clamp_min(_TINY))


def _upper(V: int, device: torch.device) -> torch.Tensor:
    return torch.triu(torch.ones(V, V, dtype=torch.bool, device=device), 1)


def _reduce(
    node: torch.Tensor,
    node_ok: torch.Tensor,
    pair: torch.Tensor,
    pair_ok: torch.Tensor,
    reduction: str,
    ego_weight: float = 1.0,
) -> torch.Tensor:
    """node [B, V], pair [B, V, V] per-term losses with their masks -> scalar or [B]. The node
    terms are a weighted mean, the SDV's (node 0) counting ``ego_weight`` actors."""
    if not ego_weight > 0:
        raise ValueError(f"loss.p_ego_weight={ego_weight} must be > 0")
    w = node_ok.to(node.dtype)
    w[:, 0] *= ego_weight
    node = torch.where(node_ok, node, torch.zeros_like(node)) * w
    pair = torch.where(pair_ok, pair, torch.zeros_like(pair))
    if reduction == "mean":
        return node.sum() / w.sum().clamp_min(_TINY) + pair.sum() / pair_ok.sum().clamp_min(1)
    if reduction == "none":
        n = node.sum(1) / w.sum(1).clamp_min(_TINY)
        return n + pair.sum((1, 2)) / pair_ok.sum((1, 2)).clamp_min(1)
    raise ValueError(f"planning loss: reduction must be 'mean' or 'none', got {reduction!r}")


def planning_loss(
    marginals: torch.Tensor,
    pair_marginals: torch.Tensor,
    valid: torch.Tensor,
    target_index: torch.Tensor,
    U_mask: torch.Tensor | None = None,
    reduction: str = "mean",
    ego_weight: float = 1.0,
) -> torch.Tensor:
    """L_P with hard targets.

    marginals [B, V, K], pair_marginals [B, V, V, K, K] (from ``lbp``), valid [B, V] bool,
    target_index [B, V] int64 (the GT candidate, -1 for nodes without a GT), U_mask [B, V, K]
    bool (U(tau_hat) from ``insert_ground_truth``; may include the GT) -> scalar ('mean') or
    per-sample [B] ('none'). ``ego_weight``: the SDV's node term counts as that many actors'
    (1: the paper's plain mean).
    """
    B, V, K = marginals.shape
    if target_index.shape != (B, V) or target_index.dtype != torch.int64:
        raise ValueError(
            f"planning_loss: target_index must be int64 [B, V] = {(B, V)}, "
            f"got {target_index.dtype} {tuple(target_index.shape)}"
        )
    has = valid & (target_index >= 0)
    tgt = target_index.clamp_min(0)
    onehot = torch.nn.functional.one_hot(tgt, K).bool()
    keep = ~(U_mask & ~onehot) if U_mask is not None else torch.ones_like(onehot)
    p_gt = marginals.gather(-1, tgt[..., None]).squeeze(-1)
    node = -_log(p_gt) + _log((marginals * keep).sum(-1))
    # Pairs: the GT pair's mass, renormalised over assignments with neither side in U'.
    bi = torch.arange(B, device=tgt.device)[:, None, None]
    ii = torch.arange(V, device=tgt.device)
    pj = pair_marginals[
        bi, ii[None, :, None], ii[None, None, :], tgt[:, :, None], tgt[:, None, :]
    ]  # [B, V, V]
    keep_pair = keep[:, :, None, :, None] & keep[:, None, :, None, :]
    pair = -_log(pj) + _log((pair_marginals * keep_pair).sum((-1, -2)))
    pair_ok = has[:, :, None] & has[:, None] & _upper(V, tgt.device)
    return _reduce(node, has, pair, pair_ok, reduction, ego_weight)


def soft_planning_loss(
    marginals: torch.Tensor,
    pair_marginals: torch.Tensor,
    target_marginals: torch.Tensor,
    target_pair_marginals: torch.Tensor,
    valid: torch.Tensor,
    reduction: str = "mean",
    ego_weight: float = 1.0,
) -> torch.Tensor:
    """L_P with soft targets (teacher marginals, detached): H(q, p) = -sum q log p over valid
    nodes and valid unordered pairs. Shapes and ``ego_weight`` as ``planning_loss``; targets
    like the inputs."""
    if (
        target_marginals.shape != marginals.shape
        or target_pair_marginals.shape != pair_marginals.shape
    ):
        raise ValueError(
            "soft_planning_loss: target marginals must have the shapes of the student's marginals"
        )
    q, qp = target_marginals.detach(), target_pair_marginals.detach()
    V = marginals.shape[1]
    node = -(q * _log(marginals)).sum(-1)
    pair = -(qp * _log(pair_marginals)).sum((-1, -2))
    pair_ok = valid[:, :, None] & valid[:, None] & _upper(V, valid.device)
    return _reduce(node, valid, pair, pair_ok, reduction, ego_weight)


def distance_targets(
    cand: torch.Tensor, gt: torch.Tensor, gt_valid: torch.Tensor, temperature: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance-aware targets (module docstring): cand [B, V, K, F, 3], gt [B, V, F, 3], gt_valid
    [B, V] -> (q [B, V, K], q_pair [B, V, V, K, K]); nodes without a GT get uniform rows (they
    are masked out of the loss by ``valid``)."""
    if temperature <= 0:
        raise ValueError(f"loss.p_temperature must be > 0 (metres), got {temperature}")
    d = trajectory_distance(cand, gt[:, :, None])
    q = torch.softmax(-d / temperature, -1)
    q = torch.where(gt_valid[..., None], q, torch.full_like(q, 1.0 / q.shape[-1]))
    return q.detach(), (q[:, :, None, :, None] * q[:, None, :, None, :]).detach()


def chosen_distance(
    cand: torch.Tensor, chosen: torch.Tensor, gt: torch.Tensor, gt_valid: torch.Tensor
) -> torch.Tensor:
    """sum_i D(tau_hat_i, tau_i*) per sample: cand [B, V, K, F, 3], chosen [B, V] int64
    (-1 = none), gt [B, V, F, 3], gt_valid [B, V] bool -> [B]."""
    B, V, K, F, C = cand.shape
    idx = chosen.clamp_min(0)[:, :, None, None, None].expand(B, V, 1, F, C)
    traj = cand.gather(2, idx).squeeze(2)
    d = trajectory_distance(traj, gt)
    ok = gt_valid & (chosen >= 0)
    return torch.where(ok, d, torch.zeros_like(d)).sum(1)


def distill_planning_loss(
    student_marginals: torch.Tensor,
    student_pair_marginals: torch.Tensor,
    teacher_marginals: torch.Tensor,
    teacher_pair_marginals: torch.Tensor,
    student_chosen: torch.Tensor,
    teacher_chosen: torch.Tensor,
    cand: torch.Tensor,
    gt: torch.Tensor,
    gt_valid: torch.Tensor,
    valid: torch.Tensor,
) -> torch.Tensor:
    """L_DP (eq. 18), averaged over the batch (samples where the student is as close to the
    GT as the teacher contribute 0). Teacher and student must score the SAME candidates
    ``cand`` [B, V, K, F, 3]; *_chosen [B, V] are ``PlanOutput.chosen``; gt [B, V, F, 3] with
    gt_valid [B, V]; valid [B, V] the nodes present for both."""
    with torch.no_grad():
        gate = chosen_distance(cand, student_chosen, gt, gt_valid) > chosen_distance(
            cand, teacher_chosen, gt, gt_valid
        )
    per = soft_planning_loss(
        student_marginals,
        student_pair_marginals,
        teacher_marginals,
        teacher_pair_marginals,
        valid,
        reduction="none",
    )
    return torch.where(gate, per, torch.zeros_like(per)).mean()
