"""Loopy belief propagation over the prediction-planning graph (paper §3.3).

The joint p(T) ∝ prod_i psi_i(tau_i) prod_{i<j} psi_ij(tau_i, tau_j) with log psi_i = -E_unary[i]
and log psi_ij = -E_pair[i, j] lives on the fully connected graph of the V = N+1 nodes (node 0
the SDV). Sum-product messages, log space, synchronous and damped:

    h_{i->j}(x_i) = -E_i(x_i) + sum_{k != i, j} m_{k->i}(x_i)
    m_{i->j}(x_j) = log sum_{x_i} exp(h_{i->j}(x_i) - E_ij(x_i, x_j))
    m <- (1 - damping) * m_new + damping * m_old       (the first sweep is undamped: the
                                                        uniform start holds nothing to keep)

so on a tree (e.g. 2 nodes) one sweep reaches the exact fixed point and damping keeps it.
Messages are kept up to an additive constant per message (constants cancel in every belief).
The log-sum-exp over x_i is evaluated as a matrix product in the exp domain, shifted by the
max of h and the column min of E so nothing overflows; rows whose sum underflows (the shifted
terms all below ~1e-30) fall back to the exact log-sum-exp. Messages to or from invalid nodes
are uniform (constant over x), so they change nothing; invalid nodes get zero beliefs.

Conditionals p(tau_i | tau_0) clamp the SDV to each of its K candidates in turn — its pairwise
term becomes an extra unary -E_0i(k, x_i) on every actor — and run LBP over the actors, batched
over the K ego candidates. This full clamped LBP (actor-actor messages included) is the
default; it costs one batched matrix product per sweep. A cheaper "frozen" approximation
(actor-actor messages taken from the unconditioned LBP) is available.
"""

from __future__ import annotations

import torch

_TINY = 1e-30


def _check_schedule(iters: int, damping: float) -> None:
    if iters < 1 or not 0.0 <= damping < 1.0:
        raise ValueError(f"lbp: need iters >= 1 and damping in [0, 1); got {iters}, {damping}")


def _check(unary: torch.Tensor, pairwise: torch.Tensor, valid: torch.Tensor) -> None:
    if unary.dim() != 3:
        raise ValueError(f"lbp: unary must be [B, V, K], got {tuple(unary.shape)}")
    B, V, K = unary.shape
    if pairwise.shape != (B, V, V, K, K):
        raise ValueError(
            f"lbp: pairwise must be [B, V, V, K, K] = {(B, V, V, K, K)}, "
            f"got {tuple(pairwise.shape)}"
        )
    if valid.shape != (B, V) or valid.dtype != torch.bool:
        raise ValueError(
            f"lbp: valid must be bool [B, V] = {(B, V)}, got {valid.dtype} {tuple(valid.shape)}"
        )


class _PairKernel:
    """exp(-(E_ij - colmin_ij)) for all node pairs, built once and reused every sweep.

    pairwise [B, V, V, K, K], valid [B, V]; shared by the R problems of a batch (the clamped SDV
    candidates). Pairs with an invalid node and the diagonal get E = 0, so their messages are
    constant over x_j: uniform, which leaves every belief unchanged.
    """

    def __init__(self, pairwise: torch.Tensor, valid: torch.Tensor) -> None:
        B, V, _, K, _ = pairwise.shape
        ok = (
            valid[:, :, None]
            & valid[:, None]
            & ~torch.eye(V, dtype=torch.bool, device=valid.device)
        )
        self.E = torch.where(ok[..., None, None], pairwise, torch.zeros_like(pairwise))
        self.colmin = self.E.amin(-2)[:, :, :, None, :]  # [B, V, V, 1, K]: min over x_i
        self.psi = torch.exp(-(self.E - self.colmin)).reshape(B * V * V, K, K)
        self.shape = (B, V, K)

    def message(self, h: torch.Tensor, inplace: bool) -> torch.Tensor:
        """h [B, V(i), V(j), R, K(x_i)] -> log sum_{x_i} exp(h - E_ij), up to a constant per row,
        as [B, V(i), V(j), R, K(x_j)]. ``inplace`` (no autograd) reuses the temporaries."""
        B, V, K = self.shape
        R = h.shape[3]
        shifted = h - h.amax(-1, keepdim=True)
        w = shifted.exp_() if inplace else torch.exp(shifted)
        s = torch.bmm(w.view(B * V * V, R, K), self.psi).view(B, V, V, R, K)
        if bool(s.amin() >= _TINY):
            return s.log_().sub_(self.colmin) if inplace else torch.log(s) - self.colmin
        out = torch.log(s.clamp_min(_TINY)) - self.colmin
        bad = s < _TINY
        idx = bad.any(-1).nonzero(as_tuple=True)  # (b, i, j, r) rows to redo exactly
        hb = h[idx] - h[idx].amax(-1, keepdim=True)  # same per-row constant as the fast path
        exact = torch.logsumexp(hb[..., :, None] - self.E[idx[0], idx[1], idx[2]], dim=-2)
        return out.index_put(idx, torch.where(bad[idx], exact, out[idx]))


def _run(unary: torch.Tensor, kernel: _PairKernel, iters: int, damping: float) -> torch.Tensor:
    """Messages after ``iters`` sweeps, receiver-major: M[b, j, i, r, x_j] = m_{i->j}(x_j);
    unary [B, V, R, K]. (Receiver-major keeps h and the sums contiguous.)"""
    B, V, R, K = unary.shape
    inplace = not (torch.is_grad_enabled() and (unary.requires_grad or kernel.psi.requires_grad))
    M = unary.new_zeros(B, V, V, R, K)
    for it in range(iters):
        belief = M.sum(2) - unary  # [B, V, R, K]: all incoming messages into each node
        h = belief[:, :, None] - M  # h[i, j] = b_i - m_{j->i} = b_i - M[i, j]
        new = kernel.message(h, inplace).transpose(1, 2)
        M = new.contiguous() if it == 0 else torch.lerp(M, new, 1.0 - damping)
    return M


def _beliefs(unary: torch.Tensor, M: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """unary [B, V, R, K], messages M [B, V, V, R, K], valid [B, V] -> marginals [B, V, R, K]."""
    p = torch.softmax(M.sum(2) - unary, -1)
    return torch.where(valid[:, :, None, None], p, torch.zeros_like(p))


def lbp(
    unary: torch.Tensor,
    pairwise: torch.Tensor,
    valid: torch.Tensor,
    iters: int = 5,
    damping: float = 0.5,
    pairs: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Marginals of p(T) ∝ exp(-sum_i unary_i - sum_{i<j} pairwise_ij).

    unary [B, V, K], pairwise [B, V, V, K, K] (symmetric: pairwise[i, j, a, b] =
    pairwise[j, i, b, a]; the diagonal is ignored), valid [B, V] bool ->
    (marginals [B, V, K], pair_marginals [B, V, V, K, K], or None when ``pairs`` is False);
    rows of invalid nodes, pairs with an invalid node and the diagonal are zero. Differentiable.
    """
    _check(unary, pairwise, valid)
    _check_schedule(iters, damping)
    B, V, K = unary.shape
    u = unary[:, :, None]
    m = _run(u, _PairKernel(pairwise, valid), iters, damping)
    marg = _beliefs(u, m, valid)[:, :, 0]
    if not pairs:
        return marg, None
    M = m[:, :, :, 0]
    h = (M.sum(2) - unary)[:, :, None] - M  # h_{i->j}(x_i): [B, V(i), V(j), K]
    logp = h[..., :, None] + h.transpose(1, 2)[..., None, :] - pairwise
    pm = torch.softmax(logp.reshape(B, V, V, K * K), -1).view(B, V, V, K, K)
    ok = valid[:, :, None] & valid[:, None] & ~torch.eye(V, dtype=torch.bool, device=unary.device)
    pm = torch.where(ok[..., None, None], pm, torch.zeros_like(pm))
    return marg, pm


def conditional_marginals(
    unary: torch.Tensor,
    pairwise: torch.Tensor,
    valid: torch.Tensor,
    iters: int = 5,
    damping: float = 0.5,
    chunk: int | None = None,
    method: str = "clamped",
) -> torch.Tensor:
    """p(tau_i | tau_0 = k) for every SDV candidate k: -> [B, K0, N, K] (i = actors 1..N).

    Same inputs as ``lbp``. ``method``:
    - "clamped" (default, the paper's model): for each k the SDV is clamped
      (unary_i += pairwise[0, i, k, :]) and LBP runs on the actors with their pairwise terms,
      all K0 problems in one batch; ``chunk`` bounds how many ego candidates go through at
      once (memory ~ chunk * N^2 * K).
    - "frozen" (approximation, ~K0 times cheaper): the actor-actor messages are those of the
      unconditioned LBP and are not re-run per SDV candidate:
      p(tau_i | k) ∝ exp(-unary_i - pairwise[0, i, k]) * prod_{j >= 1, j != i} m_{j->i}.
      Exact without actor-actor coupling; its error otherwise is measured in tests/test_lbp.py.
    Rows of invalid actors are zero.
    """
    _check(unary, pairwise, valid)
    _check_schedule(iters, damping)
    B, V, K = unary.shape
    N = V - 1
    if N == 0:
        return unary.new_zeros(B, K, 0, K)
    if method == "frozen":
        M = _run(unary[:, :, None], _PairKernel(pairwise, valid), iters, damping)[:, :, :, 0]
        incoming = M[:, 1:, 1:].sum(2)  # [B, N, K]: messages from the other actors only
        logit = (incoming - unary[:, 1:])[:, None] - pairwise[:, 0, 1:].transpose(
            1, 2
        )  # [B, K0, N, K]
        p = torch.softmax(logit, -1)
        return torch.where(valid[:, None, 1:, None], p, torch.zeros_like(p))
    if method != "clamped":
        raise ValueError(
            f"conditional_marginals: method must be 'clamped' or 'frozen', got {method!r}"
        )
    kernel = _PairKernel(pairwise[:, 1:, 1:], valid[:, 1:])
    chunk = K if chunk is None else max(1, int(chunk))
    out = []
    for s in range(0, K, chunk):
        u = unary[:, 1:, None] + pairwise[:, 0, 1:, s : s + chunk]  # [B, N, R, K]: SDV clamped
        m = _run(u, kernel, iters, damping)
        out.append(_beliefs(u, m, valid[:, 1:]).transpose(1, 2))
    return torch.cat(out, 1)


def exact_marginals(
    unary: torch.Tensor, pairwise: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference by enumerating all K^V' joint assignments of the valid nodes (tiny graphs only).

    Same inputs as ``lbp`` (one sample at a time is enumerated) -> (marginals [B, V, K],
    pair_marginals [B, V, V, K, K], conditionals [B, K, N, K] = p(tau_i | tau_0)), zero where
    ``lbp`` / ``conditional_marginals`` are zero.
    """
    _check(unary, pairwise, valid)
    B, V, K = unary.shape
    marg = unary.new_zeros(B, V, K)
    pm = unary.new_zeros(B, V, V, K, K)
    cond = unary.new_zeros(B, K, V - 1, K)
    for b in range(B):
        nodes = valid[b].nonzero().flatten().tolist()
        if not nodes:
            continue
        if K ** len(nodes) > 1 << 22:
            raise ValueError(
                f"exact_marginals: K^V = {K}^{len(nodes)} is too many assignments to enumerate"
            )
        grids = torch.cartesian_prod(*[torch.arange(K, device=unary.device)] * len(nodes)).reshape(
            -1, len(nodes)
        )
        e = unary.new_zeros(grids.shape[0])
        for a, i in enumerate(nodes):
            e = e + unary[b, i, grids[:, a]]
            for c in range(a + 1, len(nodes)):
                e = e + pairwise[b, i, nodes[c], grids[:, a], grids[:, c]]
        p = torch.softmax(-e, 0)
        for a, i in enumerate(nodes):
            marg[b, i] = marg[b, i].index_add(0, grids[:, a], p)
            for c, j in enumerate(nodes):
                if c != a:
                    flat = pm[b, i, j].flatten().index_add(0, grids[:, a] * K + grids[:, c], p)
                    pm[b, i, j] = flat.view(K, K)
        if nodes and nodes[0] == 0:
            for j in nodes[1:]:
                cond[b, :, j - 1] = pm[b, 0, j] / marg[b, 0][:, None].clamp_min(
                    torch.finfo(marg.dtype).tiny
                )
    return marg, pm, cond
