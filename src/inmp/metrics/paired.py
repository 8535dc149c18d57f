"""Statistics for comparing two drivers on the same closed-loop episodes (plain numpy).

Closed-loop success is one Bernoulli outcome per episode. When two drivers (e.g. the
interactive planner f_I and the non-interactive f_NI of one checkpoint) drive the *same*
seeds, their outcomes are paired: most episodes are easy or hard for both, so a paired test
sees a difference that two independent rate intervals would bury.

- ``wilson_interval(k, n)``: the Wilson score interval of a single rate k / n (well behaved
  at 0 / n and n / n, unlike the normal interval, which collapses to a point there);
- ``mcnemar_exact(a, b)``: the exact McNemar test: under H0 (equal success probability) each
  discordant episode is A-only or B-only with probability 1/2, so the A-only count
  b ~ Binomial(b + c, 1/2); two-sided p = min(1, 2 P(X <= min(b, c)));
- ``paired_bootstrap_diff(a, b)``: SR_A - SR_B with a percentile bootstrap interval that
  resamples *episodes* (the same indices for both drivers, which keeps the pairing).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from inmp.metrics._common import MetricInputError

ArrayLike = Sequence[float] | np.ndarray


def _paired_vectors(a: ArrayLike, b: ArrayLike, binary: bool) -> tuple[np.ndarray, np.ndarray]:
    """a, b -> float64 arrays [n] of the same length n >= 1 (0 / 1 values when ``binary``)."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.ndim != 1 or y.ndim != 1 or len(x) != len(y) or len(x) == 0:
        raise MetricInputError(
            f"paired outcomes must be two 1-D vectors of the same length >= 1, "
            f"one entry per episode; got shapes {x.shape} and {y.shape}"
        )
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise MetricInputError("paired outcomes contain NaN or inf")
    if binary and not (np.isin(x, (0.0, 1.0)).all() and np.isin(y, (0.0, 1.0)).all()):
        raise MetricInputError("McNemar's test needs binary outcomes (success 0 / 1 per episode)")
    return x, y


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of the rate k / n; z = 1.96 gives 95 %.

    centre = (p + z^2 / 2n) / (1 + z^2 / n),
    half = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n).
    """
    if n < 1 or not 0 <= k <= n:
        raise MetricInputError(f"wilson_interval needs 0 <= k <= n and n >= 1, got k={k}, n={n}")
    p, z2 = k / n, z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # clipped: rounding can put an endpoint a hair outside [0, 1] at k = 0 or k = n
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(a: ArrayLike, b: ArrayLike) -> dict:
    """Exact two-sided McNemar test of paired binary outcomes a, b [n] (1 = success).

    Returns {"n": episodes, "both": both succeeded, "neither": both failed, "b": only A
    succeeded, "c": only B succeeded, "discordant": b + c, "p_value": two-sided exact p}
    (p = 1 without discordant episodes: nothing tells the drivers apart)."""
    x, y = _paired_vectors(a, b, binary=True)
    only_a, only_b = int(((x == 1) & (y == 0)).sum()), int(((x == 0) & (y == 1)).sum())
    m = only_a + only_b
    # exact integer tail; int / int true division stays correct where 0.5 ** m underflows
    tail = sum(math.comb(m, i) for i in range(min(only_a, only_b) + 1)) / 2**m if m else 1.0
    return {
        "n": len(x),
        "both": int(((x == 1) & (y == 1)).sum()),
        "neither": int(((x == 0) & (y == 0)).sum()),
        "b": only_a,
        "c": only_b,
        "discordant": m,
        "p_value": min(1.0, 2.0 * tail),
    }


def paired_bootstrap_diff(
    a: ArrayLike, b: ArrayLike, n_boot: int = 10000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """(mean(a) - mean(b), lo, hi): the paired percentile bootstrap interval at ``level``.

    a, b: [n] per-episode outcomes of the same episodes. Each of the ``n_boot`` resamples draws
    n episode indices with replacement (a numpy Generator seeded with ``seed``, so the interval
    is reproducible) and takes the difference of the means over the same indices."""
    x, y = _paired_vectors(a, b, binary=False)
    if n_boot < 1 or not 0.0 < level < 1.0:
        raise MetricInputError(
            f"paired_bootstrap_diff needs n_boot >= 1 and 0 < level < 1, got "
            f"n_boot={n_boot}, level={level}"
        )
    d = x - y
    rng = np.random.default_rng(seed)
    diffs = np.empty(n_boot)
    chunk = max(1, 2**20 // len(d))  # bounded memory: [chunk, n] indices at a time
    for s in range(0, n_boot, chunk):
        idx = rng.integers(0, len(d), (min(chunk, n_boot - s), len(d)))
        diffs[s : s + len(idx)] = d[idx].mean(1)
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(diffs, [alpha, 1.0 - alpha])
    return float(d.mean()), float(lo), float(hi)


__all__ = ["mcnemar_exact", "paired_bootstrap_diff", "wilson_interval"]
