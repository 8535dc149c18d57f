"""The planner (paper §3.3 eq. 10-13, §4.3): pick tau_0* = argmin over the SDV candidates of

    f_I(tau_0)  = E_a(tau_0) + E_g(tau_0)
                  + sum_{i, tau_i} p(tau_i | tau_0) [E_a(tau_i) + E_s(tau_0, tau_i)]
    f_NI(tau_0) = the same with the unconditioned marginals p(tau_i)

f_I (interactive, INMP) lets the SDV expect the actors to react to its plan; f_NI
(non-interactive, NINMP) does not. Beyond the paper, ``yield_prob`` pi hedges f_I: the expectation
runs over pi p(tau_i | tau_0) + (1 - pi) p(tau_i), i.e. an actor reacts to the plan with
probability pi and keeps its unconditioned behaviour otherwise (pi = 1 is f_I, pi = 0 is f_NI's
cost). Learned conditionals are optimistic: an actor whose E_a barely prefers one candidate gives
way to any plan for free, so f_I alone expects every car to yield. ``safety_weight`` lambda (also
beyond the paper) scales E_s(tau_0, tau_i) in the SDV's cost only, lambda > 1 making the plan
risk-averse; the marginals and conditionals keep the learned E_s, so what the SDV expects of the
actors does not change (1: the paper's cost). Actor-actor safety terms are
left out of the cost (as in the paper, after Liu et al. 2021) but do shape the marginals through
LBP. The marginals come from ``inmp.model.lbp`` on the joint with unary E_a (+ E_g on node 0)
and pairwise E_s.

Decoding (beyond the paper): at temperature 0 tau_0* is the argmin of the cost and each actor's
prediction its argmax, as the paper. ``plan_mbr`` / ``prediction_mbr`` T > 0 take the
minimum-Bayes-risk candidate instead, the one of least expected mean waypoint displacement,
argmin_k sum_j q_j D(tau_k, tau_j), under q = softmax(-cost / T) for the SDV and q ∝ p^(1/T) of
the prediction probabilities p for an actor (T > 1 flattens an overconfident p). An L2 metric
rewards the expected trajectory, which the mode of a spread distribution is not; a plan that
averages a merge and a yield is, in closed loop, neither (docs/results.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from inmp.model.lbp import conditional_marginals, lbp

MODES = ("interactive", "non_interactive")


@dataclass
class PlanOutput:
    """ego_index [B] int64: tau_0*; cost [B, K]: f_I or f_NI per SDV candidate;
    marginals [B, V, K] and pair_marginals [B, V, V, K, K] (None if not asked for):
    unconditioned LBP (what L_P trains);
    conditionals [B, K, N, K]: p(tau_i | tau_0), mixed with p(tau_i) when yield_prob < 1
    (interactive mode only, else None);
    prediction_probs [B, N, K]: the actor distributions the plan used (p(tau_i | tau_0*) or
    p(tau_i)); predictions [B, N] int64: their argmax (-1 for invalid actors);
    chosen [B, V] int64: ego_index followed by predictions (tau* of eq. 18)."""

    ego_index: torch.Tensor
    cost: torch.Tensor
    marginals: torch.Tensor
    pair_marginals: torch.Tensor | None
    conditionals: torch.Tensor | None
    prediction_probs: torch.Tensor
    predictions: torch.Tensor
    chosen: torch.Tensor


def plan(
    E_a: torch.Tensor,
    E_s: torch.Tensor,
    E_g: torch.Tensor,
    valid: torch.Tensor,
    mode: str = "interactive",
    iters: int = 5,
    damping: float = 0.5,
    chunk: int | None = None,
    conditional: str = "clamped",
    pairs: bool = True,
    yield_prob: float = 1.0,
    safety_weight: float = 1.0,
    plan_mbr: float = 0.0,
    prediction_mbr: float = 0.0,
    cand: torch.Tensor | None = None,
) -> PlanOutput:
    """E_a [B, V, K], E_s [B, V, V, K, K], E_g [B, K], valid [B, V] bool (node 0, the SDV, must
    be valid) -> PlanOutput. ``mode``: "interactive" (f_I) or "non_interactive" (f_NI).
    ``plan_mbr`` / ``prediction_mbr``: T of the module docstring's decoding of tau_0* / the
    predictions (0: argmin / argmax); T > 0 needs the candidates ``cand`` [B, V, K, F, >= 2].
    ``conditional``: "clamped" (full clamped LBP) or "frozen" (approximation, see
    ``conditional_marginals``); ``pairs=False`` skips the pair marginals (inference only;
    L_P needs them); ``yield_prob`` (interactive only): pi, ``safety_weight``: lambda of the
    module docstring."""
    if not 0.0 <= yield_prob <= 1.0:
        raise ValueError(f"plan: planner.yield_prob must lie in [0, 1], got {yield_prob}")
    if safety_weight < 0:
        raise ValueError(f"plan: planner.safety_weight must be >= 0, got {safety_weight}")
    for key, T in (("plan_mbr", plan_mbr), ("prediction_mbr", prediction_mbr)):
        if T < 0 or (T > 0 and cand is None):
            raise ValueError(f"plan: {key}={T} must be >= 0, and > 0 needs cand")
    if mode not in MODES:
        raise ValueError(f"plan: mode must be one of {MODES}, got {mode!r}")
    B, V, K = E_a.shape
    if E_g.shape != (B, K):
        raise ValueError(f"plan: E_g must be [B, K] = {(B, K)}, got {tuple(E_g.shape)}")
    if valid.shape != (B, V) or not bool(valid[:, 0].all()):
        raise ValueError(
            "plan: valid must be bool [B, V] with node 0 (the SDV) valid in every sample"
        )
    unary = E_a.clone()
    unary[:, 0] = unary[:, 0] + E_g
    marg, pair = lbp(unary, E_s, valid, iters, damping, pairs)
    actor_cost = E_a[:, None, 1:] + safety_weight * E_s[:, 0, 1:].transpose(1, 2)  # [B, K0, N, K]
    if mode == "interactive":
        # No loss differentiates the cost (tau_0* is an argmin): the K clamped LBP runs need
        # no autograd graph, which in training is most of their time and memory.
        with torch.no_grad():
            cond = conditional_marginals(unary, E_s, valid, iters, damping, chunk, conditional)
            if yield_prob < 1.0:
                cond = yield_prob * cond + (1.0 - yield_prob) * marg[:, None, 1:]
        expect = (cond * actor_cost).sum((-1, -2))
    else:
        cond = None
        expect = (marg[:, None, 1:] * actor_cost).sum((-1, -2))
    cost = E_a[:, 0] + E_g + expect
    if plan_mbr > 0:
        q = torch.softmax(-cost.detach() / plan_mbr, -1)
        ego = min_bayes_risk(q, cand[:, 0, ..., :2])
    else:
        ego = cost.argmin(-1)
    probs = cond[torch.arange(B), ego] if cond is not None else marg[:, 1:]
    pred = point_predictions(probs, valid, prediction_mbr, cand)
    return PlanOutput(
        ego_index=ego,
        cost=cost,
        marginals=marg,
        pair_marginals=pair,
        conditionals=cond,
        prediction_probs=probs,
        predictions=pred,
        chosen=torch.cat([ego[:, None], pred], 1),
    )


def point_predictions(
    probs: torch.Tensor, valid: torch.Tensor, prediction_mbr: float, cand: torch.Tensor | None
) -> torch.Tensor:
    """The actors' distributions probs [B, N, K], valid [B, 1 + N] -> [B, N] int64: each
    actor's argmax, or at ``prediction_mbr`` T > 0 its minimum-Bayes-risk candidate under
    q ∝ probs^(1/T) (needs cand [B, 1 + N, K, F, >= 2]); -1 for invalid actors."""
    if prediction_mbr > 0:
        q = torch.softmax(probs.detach().clamp_min(1e-30).log() / prediction_mbr, -1)
        best = min_bayes_risk(q, cand[:, 1:, ..., :2])
    else:
        best = probs.argmax(-1)
    return torch.where(valid[:, 1:], best, torch.full_like(best, -1))


@torch.no_grad()
def min_bayes_risk(q: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
    """q [..., K] probabilities over candidates traj [..., K, F, 2] -> [...] int64: the candidate
    k of least sum_j q_j D(traj_k, traj_j), D the mean waypoint L2 distance."""
    D = torch.linalg.vector_norm(traj[..., :, None, :, :] - traj[..., None, :, :, :], dim=-1)
    return (D.mean(-1) * q[..., None, :]).sum(-1).argmin(-1)


class Planner:
    """Configured ``plan`` (for Hydra): Planner(mode, iters, ...)(E_a, E_s, E_g, valid)."""

    def __init__(
        self,
        mode: str = "interactive",
        iters: int = 5,
        damping: float = 0.5,
        chunk: int | None = None,
        conditional: str = "clamped",
        yield_prob: float = 1.0,
        safety_weight: float = 1.0,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"Planner: mode must be one of {MODES}, got {mode!r}")
        self.kw = dict(
            mode=mode,
            iters=iters,
            damping=damping,
            chunk=chunk,
            conditional=conditional,
            yield_prob=yield_prob,
            safety_weight=safety_weight,
        )

    def __call__(
        self,
        E_a: torch.Tensor,
        E_s: torch.Tensor,
        E_g: torch.Tensor,
        valid: torch.Tensor,
        pairs: bool = True,
    ) -> PlanOutput:
        return plan(E_a, E_s, E_g, valid, pairs=pairs, **self.kw)
