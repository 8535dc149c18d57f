"""Planner f_I / f_NI (eq. 13, §4.3) and the planning losses L_P (eq. 14), L_DP (eq. 18).

The merge scene is the paper's showcase in miniature: the SDV can merge now (colliding unless
the car in the target lane yields) or stay (high goal cost). f_I expects the yield conditioned
on the merge and merges; f_NI sees the unconditioned marginal, which favours keep-speed, and
stays.
"""

import math

import pytest
import torch

from inmp.losses.planning import (
    chosen_distance,
    distill_planning_loss,
    planning_loss,
    soft_planning_loss,
)
from inmp.model.energy import SafetyEnergy
from inmp.model.lbp import exact_marginals, lbp
from inmp.model.planner import Planner, min_bayes_risk, plan

VEH = [1.8, 4.5]
T = torch.arange(1, 9, dtype=torch.float64) * 0.5


def traj(x, y, start):
    """[F, 3] from waypoints, yaw along the motion from ``start`` (x, y)."""
    dx = torch.diff(x, prepend=torch.tensor([start[0]], dtype=x.dtype))
    dy = torch.diff(y, prepend=torch.tensor([start[1]], dtype=y.dtype))
    return torch.stack([x, y, torch.atan2(dy, dx)], -1)


def merge_scene():
    """SDV candidates: 0 merge now (to y=3.5 in 2 s), 1 stay at 10 m/s, 2 stay at 9 m/s.
    Other car (left lane, 4 m behind): 0 keep 10 m/s, 1 yield (brake 3 m/s^2)."""
    ego = torch.stack(
        [
            traj(10 * T, 3.5 * torch.clamp(T / 2, max=1.0), (0, 0)),
            traj(10 * T, 0 * T, (0, 0)),
            traj(9 * T, 0 * T, (0, 0)),
        ]
    )
    yield_x = (
        -4
        + 10 * torch.minimum(T, torch.tensor(10 / 3))
        - 1.5 * torch.minimum(T, torch.tensor(10 / 3)) ** 2
    )
    other = torch.stack(
        [traj(-4 + 10 * T, 3.5 + 0 * T, (-4, 3.5)), traj(yield_x, 3.5 + 0 * T, (-4, 3.5))]
    )
    other = torch.cat([other, other[-1:]])  # K = 3 for both nodes: a duplicate yield slot
    cand = torch.stack([ego, other])[None]  # [1, 2, 3, 8, 3]
    E_s = SafetyEnergy(d_safe=0.2, w_collision=10.0, w_distance=1e-3)
    coll, _ = E_s.terms(
        cand, torch.tensor([[VEH, VEH]], dtype=torch.float64), torch.ones(1, 2, dtype=torch.bool)
    )
    pair = E_s(
        cand, torch.tensor([[VEH, VEH]], dtype=torch.float64), torch.ones(1, 2, dtype=torch.bool)
    ).detach()
    E_a = torch.tensor(
        [[[0.0, 0.0, 0.0], [0.0, 2.0, 1e3]]], dtype=torch.float64
    )  # slot 2 of the car: impossible
    E_g = torch.tensor([[0.0, 2.1, 2.1]], dtype=torch.float64)
    return cand, coll, E_a, pair, E_g


def test_merge_scene_geometry():
    _, coll, _, pair, _ = merge_scene()
    # Only merge + keep-speed collides.
    assert coll[0, 0, 1, 0, 0] == 1 and coll[0, 0, 1].sum() == 1
    assert pair[0, 0, 1, 0, 0] >= 10.0 and pair[0, 0, 1, 0, 1:].abs().max() < 1e-6
    assert pair[0, 0, 1, 1:].abs().max() < 1e-6


def test_interactive_merges_non_interactive_stays():
    _, _, E_a, E_s, E_g = merge_scene()
    valid = torch.ones(1, 2, dtype=torch.bool)
    fi = plan(E_a, E_s, E_g, valid, mode="interactive")
    fni = plan(E_a, E_s, E_g, valid, mode="non_interactive")
    assert fi.ego_index.item() == 0  # merge: the other car is expected to yield to it
    assert fi.predictions.item() == 1
    assert fi.conditionals[0, 0, 0, 1] > 0.99  # p(yield | merge)
    assert fni.ego_index.item() in (1, 2)  # stay: merging looks dangerous
    assert fni.marginals[0, 1, 0] > 0.5 and fni.predictions.item() == 0  # p(keep) > p(yield)
    assert fni.conditionals is None
    # The costs are eq. 13 with the exact conditionals / marginals (a 2-node graph).
    bm, _, bc = exact_marginals(E_a + torch.stack([E_g, 0 * E_g], 1), E_s, valid)
    act = E_a[:, None, 1:] + E_s[:, 0, 1:].transpose(1, 2)
    torch.testing.assert_close(fi.cost, E_a[:, 0] + E_g + (bc * act).sum((-1, -2)))
    torch.testing.assert_close(fni.cost, E_a[:, 0] + E_g + (bm[:, None, 1:] * act).sum((-1, -2)))
    assert fi.cost[0, 0] < fi.cost[0, 1:].min() and fni.cost[0, 0] > fni.cost[0, 1:].min()


def test_yield_prob_hedges_f_i_with_f_ni_and_changes_the_merge_decision():
    """pi = P(an actor reacts to the plan): cost(pi) = pi f_I + (1 - pi) f_NI exactly (the
    expectation is linear in the actor distribution); below pi ~0.92 the merge no longer pays."""
    _, _, E_a, E_s, E_g = merge_scene()
    valid = torch.ones(1, 2, dtype=torch.bool)
    fi = plan(E_a, E_s, E_g, valid, mode="interactive")
    fni = plan(E_a, E_s, E_g, valid, mode="non_interactive")
    for pi in (0.0, 0.2, 0.5, 1.0):
        out = plan(E_a, E_s, E_g, valid, mode="interactive", yield_prob=pi)
        torch.testing.assert_close(out.cost, pi * fi.cost + (1 - pi) * fni.cost)
        torch.testing.assert_close(
            out.conditionals.sum(-1), torch.ones_like(out.conditionals[..., 0])
        )
    assert plan(E_a, E_s, E_g, valid, mode="interactive", yield_prob=0.2).ego_index.item() in (1, 2)
    assert (
        plan(E_a, E_s, E_g, valid, mode="interactive", yield_prob=0.95).ego_index.item() == 0
    )  # crossover at pi ~0.92
    with pytest.raises(ValueError, match="yield_prob"):
        plan(E_a, E_s, E_g, valid, yield_prob=1.5)


def test_safety_weight_scales_only_the_sdv_cost_terms():
    """lambda scales E_s(tau_0, tau_i) in the cost, nothing else: cost(lambda) is affine in
    lambda with slope sum p(tau_i | tau_0) E_s(tau_0, tau_i), the marginals and conditionals do
    not move, and a large lambda turns the hedged planner away from the risky merge."""
    _, _, E_a, E_s, E_g = merge_scene()
    valid = torch.ones(1, 2, dtype=torch.bool)
    for mode in ("interactive", "non_interactive"):
        base = plan(E_a, E_s, E_g, valid, mode=mode, yield_prob=0.95)
        probs = base.conditionals if mode == "interactive" else base.marginals[:, None, 1:]
        slope = (probs * E_s[:, 0, 1:].transpose(1, 2)).sum((-1, -2))
        for lam in (0.0, 0.5, 3.0):
            out = plan(E_a, E_s, E_g, valid, mode=mode, yield_prob=0.95, safety_weight=lam)
            torch.testing.assert_close(out.cost, base.cost + (lam - 1.0) * slope)
            torch.testing.assert_close(out.marginals, base.marginals)
            if mode == "interactive":
                torch.testing.assert_close(out.conditionals, base.conditionals)
    risky = plan(E_a, E_s, E_g, valid, mode="interactive", yield_prob=0.95)
    careful = plan(E_a, E_s, E_g, valid, mode="interactive", yield_prob=0.95, safety_weight=3.0)
    assert risky.ego_index.item() == 0 and careful.ego_index.item() in (1, 2)
    with pytest.raises(ValueError, match="safety_weight"):
        plan(E_a, E_s, E_g, valid, safety_weight=-1.0)


def random_energies(B, V, K, seed):
    g = torch.Generator().manual_seed(seed)
    E_a = torch.randn(B, V, K, dtype=torch.float64, generator=g)
    P = torch.rand(B, V, V, K, K, dtype=torch.float64, generator=g) * 2
    P = (
        0.5
        * (P + P.transpose(1, 2).transpose(-1, -2))
        * (1 - torch.eye(V, dtype=torch.float64))[None, :, :, None, None]
    )
    return E_a, P, torch.rand(B, K, dtype=torch.float64, generator=g)


def test_plan_matches_enumeration_with_two_actors_and_masks_invalid():
    E_a, E_s, E_g = random_energies(2, 4, 3, 0)
    valid = torch.tensor([[True, True, True, False], [True, False, True, True]])
    out = Planner("interactive")(E_a, E_s, E_g, valid)
    unary = E_a.clone()
    unary[:, 0] += E_g
    _, _, bc = exact_marginals(unary, E_s, valid)  # 2 valid actors: clamped LBP is exact
    act = E_a[:, None, 1:] + E_s[:, 0, 1:].transpose(1, 2)
    ref = E_a[:, 0] + E_g + (bc * act).sum((-1, -2))
    torch.testing.assert_close(out.cost, ref)
    torch.testing.assert_close(out.ego_index, ref.argmin(-1))
    assert out.predictions[0, 2] == -1 and out.predictions[1, 0] == -1
    assert out.chosen.shape == (2, 4) and torch.equal(out.chosen[:, 0], out.ego_index)
    assert out.marginals.shape == (2, 4, 3) and out.pair_marginals.shape == (2, 4, 4, 3, 3)
    # Options: the frozen conditionals and skipping the pair marginals (inference).
    fast = plan(E_a, E_s, E_g, valid, conditional="frozen", pairs=False)
    assert fast.pair_marginals is None and fast.conditionals.shape == out.conditionals.shape
    torch.testing.assert_close(fast.marginals, out.marginals)
    with pytest.raises(ValueError, match="mode"):
        plan(E_a, E_s, E_g, valid, mode="interactve")
    with pytest.raises(ValueError, match="SDV"):
        plan(E_a, E_s, E_g, valid & torch.tensor([False, True, True, True]))


# ---------------------------------------------------------------- L_P and L_DP


def one_hot_marginals(idx, K):
    """Marginals and pair marginals of the point mass on the joint assignment idx [B, V]."""
    m = torch.nn.functional.one_hot(idx, K).double()
    pm = m[:, :, None, :, None] * m[:, None, :, None, :]
    V = idx.shape[1]
    return m, pm * (1 - torch.eye(V, dtype=torch.float64))[None, :, :, None, None]


def test_planning_loss_zero_at_gt_and_log_k_when_uniform():
    B, V, K = 2, 3, 5
    tgt = torch.zeros(B, V, dtype=torch.int64)
    valid = torch.ones(B, V, dtype=torch.bool)
    m, pm = one_hot_marginals(tgt, K)
    assert planning_loss(m, pm, valid, tgt).item() == pytest.approx(0.0, abs=1e-12)
    u = torch.full((B, V, K), 1 / K, dtype=torch.float64)
    pu = torch.full((B, V, V, K, K), 1 / K**2, dtype=torch.float64)
    assert planning_loss(u, pu, valid, tgt).item() == pytest.approx(math.log(K) + math.log(K**2))
    # U(tau_hat) = {0, 1, 2}: two near-GT candidates leave the normalisation.
    U = torch.zeros(B, V, K, dtype=torch.bool)
    U[..., :3] = True
    assert planning_loss(u, pu, valid, tgt, U).item() == pytest.approx(math.log(3) + math.log(9))
    # Nodes without a GT (-1) or invalid ones are skipped, not counted as zeros.
    t2 = tgt.clone()
    t2[:, 2] = -1
    v2 = valid.clone()
    v2[:, 1] = False
    assert planning_loss(u, pu, v2, t2).item() == pytest.approx(math.log(K))  # one node, no pair


def test_planning_loss_ignores_candidates_in_U():
    B, V, K = 1, 3, 6
    g = torch.Generator().manual_seed(0)
    unary = torch.randn(B, V, K, dtype=torch.float64, generator=g, requires_grad=True)
    pair = torch.rand(B, V, V, K, K, dtype=torch.float64, generator=g)
    pair = 0.5 * (pair + pair.transpose(1, 2).transpose(-1, -2))
    valid = torch.ones(B, V, dtype=torch.bool)
    tgt = torch.tensor([[0, 2, 4]])
    U = torch.zeros(B, V, K, dtype=torch.bool)
    U[0, 0, [0, 1]] = True
    U[0, 1, [2, 3, 5]] = True
    # Node terms: with marginals = softmax(logits) the gradient on U' logits is exactly zero.
    logits = torch.randn(B, V, K, dtype=torch.float64, generator=g, requires_grad=True)
    m = torch.softmax(logits, -1)
    zero_pairs = torch.zeros(B, V, V, K, K, dtype=torch.float64)
    planning_loss(m, zero_pairs, valid, tgt, U).backward()
    Up = U & ~torch.nn.functional.one_hot(tgt, K).bool()
    assert logits.grad[Up].abs().max() < 1e-12 and logits.grad[~Up].abs().min() > 1e-6
    # Through LBP: gradients reach the energies; moving mass inside U' leaves the loss.
    mm, pm = lbp(unary, pair, valid, iters=4)
    loss = planning_loss(mm, pm, valid, tgt, U)
    loss.backward()
    assert torch.isfinite(unary.grad).all() and unary.grad.abs().sum() > 0
    shuffled = mm.detach().clone()
    shuffled[0, 1, 3], shuffled[0, 1, 5] = mm[0, 1, 5].item(), mm[0, 1, 3].item()
    node_only = planning_loss(shuffled, zero_pairs + 1.0, valid, tgt, U)
    assert node_only.item() == pytest.approx(
        planning_loss(mm.detach(), zero_pairs + 1.0, valid, tgt, U).item()
    )


def test_ego_weight_counts_the_sdv_node_as_that_many_actors():
    # Two samples, three nodes; node terms by hand: H = -log p(target). Sample 0 has every node,
    # sample 1 lacks node 2. Pair marginals are zero off the GT pair (their term is unchanged).
    B, V, K = 2, 3, 4
    tgt = torch.tensor([[0, 1, 2], [3, 0, 1]])
    valid = torch.tensor([[True, True, True], [True, True, False]])
    p_gt = torch.tensor([[0.5, 0.25, 0.125], [0.2, 0.4, 0.9]], dtype=torch.float64)
    m = torch.zeros(B, V, K, dtype=torch.float64)
    m.scatter_(-1, tgt[..., None], p_gt[..., None])
    m = m + (1 - m.sum(-1, keepdim=True)) / (K - 1) * (1 - torch.nn.functional.one_hot(tgt, K))
    _, pm = one_hot_marginals(tgt, K)
    H = -p_gt.log()
    for w in (1.0, 3.0, 0.5):
        node = (w * (H[0, 0] + H[1, 0]) + H[0, 1] + H[0, 2] + H[1, 1]) / (2 * w + 3)
        got = planning_loss(m, pm, valid, tgt, ego_weight=w).item()
        assert got == pytest.approx(node.item(), rel=1e-9)
        per = planning_loss(m, pm, valid, tgt, reduction="none", ego_weight=w)
        want = [(w * H[0, 0] + H[0, 1] + H[0, 2]) / (w + 2), (w * H[1, 0] + H[1, 1]) / (w + 1)]
        assert per.tolist() == pytest.approx([x.item() for x in want], rel=1e-9)
    # the soft form weighs the same way (one-hot targets: the same cross-entropies)
    q, qp = one_hot_marginals(tgt, K)
    got = soft_planning_loss(m, pm, q, qp, valid, ego_weight=3.0).item()
    assert got == pytest.approx(planning_loss(m, pm, valid, tgt, ego_weight=3.0).item(), rel=1e-9)
    with pytest.raises(ValueError, match="p_ego_weight"):
        planning_loss(m, pm, valid, tgt, ego_weight=0.0)


def test_soft_planning_loss_is_minimal_at_the_teacher():
    B, V, K = 1, 3, 4
    E_a, P, _ = random_energies(B, V, K, 1)
    valid = torch.ones(B, V, dtype=torch.bool)
    q, qp = lbp(E_a, P, valid)
    at_q = soft_planning_loss(q, qp, q, qp, valid).item()
    for s in range(3):
        g = torch.Generator().manual_seed(s)
        p, pp = lbp(E_a + 0.3 * torch.randn(B, V, K, dtype=torch.float64, generator=g), P, valid)
        assert soft_planning_loss(p, pp, q, qp, valid).item() > at_q


def test_distill_planning_loss_gate_and_no_teacher_gradient():
    B, V, K = 2, 2, 3
    cand = torch.zeros(B, V, K, 8, 3, dtype=torch.float64)
    cand[..., 1] = torch.arange(K, dtype=torch.float64)[:, None]  # candidate k is k metres left
    gt = torch.zeros(B, V, 8, 3, dtype=torch.float64)  # GT = candidate 0
    gt_valid = torch.ones(B, V, dtype=torch.bool)
    valid = torch.ones(B, V, dtype=torch.bool)
    E_a, P, _ = random_energies(B, V, K, 2)
    student_u = E_a.clone().requires_grad_(True)
    teacher_u = (E_a + 1.0).requires_grad_(True)
    sm, spm = lbp(student_u, P, valid)
    tm, tpm = lbp(teacher_u, P, valid)
    teacher_choice = torch.tensor([[0, 0], [0, 2]])
    student_choice = torch.tensor(
        [[1, 0], [0, 1]]
    )  # sample 0: further than teacher; sample 1: closer
    torch.testing.assert_close(
        chosen_distance(cand, student_choice, gt, gt_valid),
        torch.tensor([1.0, 1.0], dtype=torch.float64),
    )
    loss = distill_planning_loss(
        sm, spm, tm, tpm, student_choice, teacher_choice, cand, gt, gt_valid, valid
    )
    per = soft_planning_loss(sm, spm, tm, tpm, valid, reduction="none")
    torch.testing.assert_close(loss, per[0] / 2)
    loss.backward()
    assert teacher_u.grad is None and student_u.grad[0].abs().sum() > 0
    assert student_u.grad[1].abs().max() == 0  # the gated-off sample gets nothing
    closer = distill_planning_loss(
        sm, spm, tm, tpm, teacher_choice, student_choice, cand, gt, gt_valid, valid
    )
    assert closer.item() == pytest.approx(per[1].item() / 2)
    none = distill_planning_loss(
        sm, spm, tm, tpm, teacher_choice, teacher_choice, cand, gt, gt_valid, valid
    )
    assert none.item() == 0.0


def test_distance_targets_are_a_softmax_of_the_distance_to_the_gt():
    from inmp.losses.planning import distance_targets

    F = 4
    t = torch.arange(1, F + 1, dtype=torch.float32)
    gt = torch.stack([t, torch.zeros(F), torch.zeros(F)], -1)  # along x
    # three candidates at constant lateral offsets 0, 1 and 3 m: D = 0, 1, 3
    cand = torch.stack([gt + torch.tensor([0.0, off, 0.0]) for off in (0.0, 1.0, 3.0)])
    cand = cand[None, None].expand(1, 2, 3, F, 3)
    gt_b = gt[None, None].expand(1, 2, F, 3)
    q, qp = distance_targets(cand, gt_b, torch.tensor([[True, False]]), temperature=2.0)
    w = torch.exp(-torch.tensor([0.0, 1.0, 3.0]) / 2.0)
    assert torch.allclose(q[0, 0], w / w.sum())
    assert torch.allclose(q[0, 1], torch.full((3,), 1 / 3))  # no GT: uniform
    assert torch.allclose(qp[0, 0, 1], torch.outer(q[0, 0], q[0, 1]))
    assert torch.allclose(qp.sum((-1, -2)), torch.ones(1, 2, 2))
    with pytest.raises(ValueError, match="p_temperature"):
        distance_targets(cand, gt_b, torch.tensor([[True, True]]), temperature=0.0)


def test_modes_share_the_trained_marginals_and_the_cost_carries_no_conditional_graph():
    # need_choice=False trains with f_NI: only valid if L_P's inputs are mode-independent
    E_a, E_s, E_g = random_energies(2, 4, 5, seed=3)
    valid = torch.ones(2, 4, dtype=torch.bool)
    E_a = E_a.clone().requires_grad_(True)
    p_i = plan(E_a, E_s, E_g, valid, mode="interactive")
    p_n = plan(E_a, E_s, E_g, valid, mode="non_interactive")
    assert torch.equal(p_i.marginals, p_n.marginals) and torch.equal(
        p_i.pair_marginals, p_n.pair_marginals
    )
    assert p_i.conditionals is not None and not p_i.conditionals.requires_grad
    assert p_i.marginals.requires_grad


def _lines(ends: list[float], F: int = 4) -> torch.Tensor:
    """Candidates [K, F, 3] that drift sideways at a constant rate to y = end at the last step."""
    t = torch.arange(1, F + 1, dtype=torch.float32) / F
    return torch.stack([torch.stack([10 * t, e * t, torch.zeros_like(t)], -1) for e in ends])


def test_min_bayes_risk_against_a_loop():
    torch.manual_seed(0)
    traj = torch.randn(3, 5, 4, 2)
    q = torch.softmax(torch.randn(3, 5), -1)
    got = min_bayes_risk(q, traj)
    for b in range(3):
        risk = [
            sum(
                float(q[b, j]) * float((traj[b, k] - traj[b, j]).norm(dim=-1).mean())
                for j in range(5)
            )
            for k in range(5)
        ]
        assert int(got[b]) == min(range(5), key=risk.__getitem__)


@pytest.mark.parametrize("mode", ["interactive", "non_interactive"])
def test_mbr_decoding_picks_the_candidate_of_least_expected_displacement(mode):
    """SDV candidates ending 0 / 5 / 10 m to the side with costs 0 / 0.5 / 0.2: argmin takes the
    first; with q = softmax(-cost) the expected displacements (mean over the 4 waypoints, 5/8 of
    the end offsets) are 0.625 (5 q_1 + 10 q_2), 0.625 (5 q_0 + 5 q_2), 0.625 (10 q_0 + 5 q_1)
    times 1 / sum(exp(-c)): 11.2, 9.1, 13.0 -> the middle one."""
    cand = torch.zeros(1, 2, 3, 4, 3)
    cand[0, 0] = _lines([0.0, 5.0, 10.0])
    cand[0, 1] = _lines([50.0, 51.0, 52.0])
    E_a = torch.zeros(1, 2, 3)
    E_a[0, 0] = torch.tensor([0.0, 0.5, 0.2])
    E_a[0, 1] = torch.tensor([0.0, 1.0, 0.05])  # actor: q = 0.43 / 0.16 / 0.41, mode 0
    E_s = torch.zeros(1, 2, 2, 3, 3)
    valid = torch.ones(1, 2, dtype=torch.bool)
    E_g = torch.zeros(1, 3)
    argmin = plan(E_a, E_s, E_g, valid, mode=mode)
    mbr = plan(E_a, E_s, E_g, valid, mode=mode, plan_mbr=1.0, prediction_mbr=1.0, cand=cand)
    assert int(argmin.ego_index) == 0 and int(mbr.ego_index) == 1
    assert torch.equal(mbr.cost, argmin.cost)  # decoding changes the choice, not the cost
    # the actor's ends 1 m apart: risks 0.98, 0.84, 1.02 (x 5/8) -> the middle one
    assert int(argmin.predictions[0, 0]) == 0 and int(mbr.predictions[0, 0]) == 1
    # a low temperature gives the argmin / argmax back
    cold = plan(E_a, E_s, E_g, valid, mode=mode, plan_mbr=1e-3, prediction_mbr=1e-3, cand=cand)
    assert int(cold.ego_index) == 0 and int(cold.predictions[0, 0]) == 0
    # T flattens the actors' p too: E_a 0 / 2 / 0.3 gives q = 0.53 / 0.07 / 0.39, risks 0.86,
    # 0.93, 1.14 at T 1 (the mode) and, at T 2 (q ∝ p^(1/2): 0.45 / 0.17 / 0.39), 0.94, 0.83,
    # 1.06 (the middle one)
    E_a[0, 1] = torch.tensor([0.0, 2.0, 0.3])
    t1 = plan(E_a, E_s, E_g, valid, mode=mode, prediction_mbr=1.0, cand=cand)
    t2 = plan(E_a, E_s, E_g, valid, mode=mode, prediction_mbr=2.0, cand=cand)
    assert int(t1.predictions[0, 0]) == 0 and int(t2.predictions[0, 0]) == 1
    assert int(t2.ego_index) == 0  # each temperature decodes its own nodes only
    for key in ("plan_mbr", "prediction_mbr"):
        with pytest.raises(ValueError, match=key):
            plan(E_a, E_s, E_g, valid, mode=mode, **{key: 1.0})
