"""LBP (inmp.model.lbp) against brute-force enumeration of all K^V joint assignments.

Measured (float64, K=4, pairwise energies ~ U(0, scale), 16 random graphs each, 5 sweeps,
damping 0.5; max abs error vs enumeration):
  V=2: exact (<= 1e-15) — a tree; the undamped first sweep lands on the fixed point.
  V=3, scale 0.5: marginals 1.9e-4, pair marginals 1.3e-3;  scale 2.0: 4.9e-3 / 2.0e-2
  V=4, scale 0.5: marginals 3.3e-4, pair marginals 1.4e-3;  scale 2.0: 6.3e-3 / 1.9e-2
  V=5, scale 0.5: marginals 6.0e-4, pair marginals 3.2e-3
Conditionals p(tau_i | tau_0): clamping the SDV leaves the actor graph, so 1 or 2 actors are
exact (<= 1e-15); 3 actors (V=4) at scale 0.5: 1.5e-4, scale 2.0: 5.5e-3. The conditionals are
the FULL clamped LBP (actor-actor messages included; no approximation) by default, so the
planner's only error is LBP's own loopiness. Tolerance used below for weak coupling (scale
0.5): 1e-2.

The optional "frozen" approximation (actor-actor messages from the unconditioned LBP, not
re-run per SDV candidate), max abs error vs the full clamped LBP, same 16 graphs:
  V=3 (2 actors): 5.2e-3 at scale 0.5, 7.1e-2 at scale 2.0
  V=4 (3 actors): 5.8e-3 / 9.4e-2;  V=5 (4 actors): 7.9e-3 / 1.1e-1
It is exact when the actors do not interact with each other.
"""

import pytest
import torch

from inmp.model.lbp import conditional_marginals, exact_marginals, lbp

LOOPY_TOL = 1e-2


def random_graph(B, V, K, scale, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(B, V, K, dtype=dtype, generator=g)
    P = torch.rand(B, V, V, K, K, dtype=dtype, generator=g) * scale
    P = 0.5 * (P + P.transpose(1, 2).transpose(-1, -2))
    P = P * (1 - torch.eye(V, dtype=dtype))[None, :, :, None, None]
    return u, P, torch.ones(B, V, dtype=torch.bool)


def test_enumerator_matches_closed_form_joint():
    u, P, val = random_graph(1, 2, 3, 2.0, 0)
    joint = torch.exp(-u[0, 0][:, None] - u[0, 1][None] - P[0, 0, 1])
    joint = joint / joint.sum()
    m, pm, cond = exact_marginals(u, P, val)
    torch.testing.assert_close(m[0, 0], joint.sum(1))
    torch.testing.assert_close(m[0, 1], joint.sum(0))
    torch.testing.assert_close(pm[0, 0, 1], joint)
    torch.testing.assert_close(pm[0, 1, 0], joint.T)
    torch.testing.assert_close(cond[0, :, 0], joint / joint.sum(1, keepdim=True))


@pytest.mark.parametrize("iters", [1, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_two_nodes_exact(iters, dtype):
    u, P, val = random_graph(3, 2, 5, 3.0, 1, dtype)
    m, pm = lbp(u, P, val, iters=iters, damping=0.5)
    bm, bpm, _ = exact_marginals(u.double(), P.double(), val)
    assert m.shape == (3, 2, 5) and pm.shape == (3, 2, 2, 5, 5)
    assert (m.double() - bm).abs().max() <= 1e-5
    assert (pm.double() - bpm).abs().max() <= 1e-5
    assert torch.all(pm[:, 0, 0] == 0)  # the diagonal is not a pair


@pytest.mark.parametrize("V", [3, 4])
def test_loopy_weak_coupling_close_and_converges(V):
    u, P, val = random_graph(8, V, 4, 0.5, 2)
    bm, bpm, _ = exact_marginals(u, P, val)
    m, pm = lbp(u, P, val, iters=5)
    assert (m - bm).abs().max() < LOOPY_TOL
    assert (pm - bpm).abs().max() < LOOPY_TOL
    # Successive iteration counts approach a fixed point.
    steps = [lbp(u, P, val, iters=n)[0] for n in range(1, 13)]
    deltas = [(b - a).abs().max().item() for a, b in zip(steps, steps[1:])]
    assert deltas[-1] < 1e-2 * deltas[0]
    assert all(b <= a * 1.01 + 1e-12 for a, b in zip(deltas[1:], deltas[2:]))
    assert (steps[-1] - bm).abs().max() < LOOPY_TOL


def test_strong_coupling_differs_from_exact():
    """The test can fail: on a loopy graph with strong coupling LBP is not exact."""
    u, P, val = random_graph(8, 3, 4, 3.0, 3)
    bm, _, _ = exact_marginals(u, P, val)
    assert (lbp(u, P, val, iters=20)[0] - bm).abs().max() > 1e-3


@pytest.mark.parametrize("V", [2, 3])
def test_conditionals_exact_for_one_and_two_actors(V):
    u, P, val = random_graph(4, V, 4, 3.0, 4)
    _, _, bc = exact_marginals(u, P, val)
    c = conditional_marginals(u, P, val, iters=5)
    assert c.shape == (4, 4, V - 1, 4)
    assert (c - bc).abs().max() <= 1e-10


def test_conditionals_three_actors_within_loopy_tolerance_and_chunking():
    u, P, val = random_graph(4, 4, 4, 0.5, 5)
    _, _, bc = exact_marginals(u, P, val)
    c = conditional_marginals(u, P, val, iters=5)
    assert (c - bc).abs().max() < LOOPY_TOL
    torch.testing.assert_close(conditional_marginals(u, P, val, iters=5, chunk=3), c)


def test_frozen_conditionals_exact_without_actor_coupling_and_close_when_weak():
    u, P, val = random_graph(4, 4, 4, 2.0, 10)
    P[:, 1:, 1:] = 0  # actors interact only with the SDV
    _, _, bc = exact_marginals(u, P, val)
    assert (conditional_marginals(u, P, val, method="frozen") - bc).abs().max() <= 1e-10
    u, P, val = random_graph(16, 4, 4, 0.5, 0)
    err = (
        (conditional_marginals(u, P, val, method="frozen") - conditional_marginals(u, P, val))
        .abs()
        .max()
    )
    assert 1e-4 < err < 2e-2  # an approximation, and a close one under weak coupling
    with pytest.raises(ValueError, match="method"):
        conditional_marginals(u, P, val, method="mean_field")


def test_conditional_differs_from_unconditioned():
    u, P, val = random_graph(1, 3, 4, 3.0, 6)
    bm, _, _ = exact_marginals(u, P, val)
    c = conditional_marginals(u, P, val)
    assert (c[0] - bm[0, None, 1:]).abs().max() > 1e-2
    # Averaging the (here exact) conditionals over p(tau_0) gives back the marginal.
    torch.testing.assert_close(torch.einsum("k,kix->ix", bm[0, 0], c[0]), bm[0, 1:])


def test_gradcheck():
    u, P, val = random_graph(1, 3, 3, 1.0, 7)
    u.requires_grad_(True)
    P.requires_grad_(True)

    def f(u, P):
        m, pm = lbp(u, P, val, iters=3)
        return m, pm, conditional_marginals(u, P, val, iters=3)

    assert torch.autograd.gradcheck(f, (u, P))


def test_invalid_nodes_do_not_change_the_others():
    u, P, val = random_graph(2, 4, 4, 2.0, 8)
    val[:, 2] = False
    keep = [0, 1, 3]
    m, pm = lbp(u, P, val, iters=6)
    m3, pm3 = lbp(u[:, keep], P[:, keep][:, :, keep], torch.ones(2, 3, dtype=torch.bool), iters=6)
    torch.testing.assert_close(m[:, keep], m3)
    torch.testing.assert_close(pm[:, keep][:, :, keep], pm3)
    assert torch.all(m[:, 2] == 0) and torch.all(pm[:, 2] == 0) and torch.all(pm[:, :, 2] == 0)
    c = conditional_marginals(u, P, val)
    c3 = conditional_marginals(
        u[:, keep], P[:, keep][:, :, keep], torch.ones(2, 3, dtype=torch.bool)
    )
    torch.testing.assert_close(c[:, :, [0, 2]], c3)
    assert torch.all(c[:, :, 1] == 0)


def test_huge_energies_take_the_exact_fallback():
    """Energies of hundreds underflow the exp-domain product; the log-sum-exp fallback keeps
    fp32 LBP equal to fp64 enumeration."""
    u, P, val = random_graph(2, 3, 4, 400.0, 9, torch.float32)
    _, _, bc = exact_marginals(u.double(), P.double(), val)
    c = conditional_marginals(u, P, val)
    assert torch.isfinite(c).all()
    assert (c.double() - bc).abs().max() < 1e-4
    m, _ = lbp(u[:, :2], P[:, :2, :2], val[:, :2])
    bm, _, _ = exact_marginals(u[:, :2].double(), P[:, :2, :2].double(), val[:, :2])
    assert (m.double() - bm).abs().max() < 1e-4


def test_bad_shapes_raise():
    u, P, val = random_graph(1, 3, 4, 1.0, 0)
    with pytest.raises(ValueError, match="pairwise"):
        lbp(u, P[:, :2], val)
    with pytest.raises(ValueError, match="valid"):
        lbp(u, P, val.float())
    with pytest.raises(ValueError, match="damping"):
        lbp(u, P, val, damping=1.0)
