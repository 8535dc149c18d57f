"""The intervals of the paper tables (``inmp.report.tables``): the 95 % Student-t interval of a
mean over runs, the Wilson interval of a rate pooled over episodes, and a percentile bootstrap of
a ratio pooled over per-episode pairs."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

# t_{0.975, df} for df = 1..30; above, the Cornish-Fisher expansion (error < 1e-5 at df = 30).
_T975 = (
    12.706205,
    4.302653,
    3.182446,
    2.776445,
    2.570582,
    2.446912,
    2.364624,
    2.306004,
    2.262157,
    2.228139,
    2.200985,
    2.178813,
    2.160369,
    2.144787,
    2.131450,
    2.119905,
    2.109816,
    2.100922,
    2.093024,
    2.085963,
    2.079614,
    2.073873,
    2.068658,
    2.063899,
    2.059539,
    2.055529,
    2.051831,
    2.048407,
    2.045230,
    2.042272,
)
_Z975 = 1.959963984540054


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` >= 1 degrees of freedom."""
    if df < 1:
        raise ValueError(f"t_quantile_975: df={df} must be >= 1 (need at least 2 runs)")
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    return z + g1 / df + g2 / df**2 + g3 / df**3


def mean_ci(values) -> tuple[float, float, int]:
    """(mean, 95 % t-interval half-width, n) of the finite values; NaN half-width for n < 2."""
    v = np.asarray(pd.to_numeric(pd.Series(values, dtype=object), errors="coerce"), float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return math.nan, math.nan, 0
    if n == 1:
        return float(v[0]), math.nan, 1
    return float(v.mean()), t_quantile_975(n - 1) * float(v.std(ddof=1)) / math.sqrt(n), n


def pooled_rate(rates, episodes) -> tuple[float, float, float, int]:
    """(K / N, Wilson 95 % lo, hi, N) of per-run rates over their episode counts, pooled."""
    from inmp.metrics.paired import wilson_interval

    r = np.asarray(pd.to_numeric(pd.Series(rates, dtype=object), errors="coerce"), float)
    n = np.asarray(pd.to_numeric(pd.Series(episodes, dtype=object), errors="coerce"), float)
    ok = np.isfinite(r) & np.isfinite(n) & (n > 0)
    N = int(n[ok].sum())
    if N == 0:
        return math.nan, math.nan, math.nan, 0
    K = int(np.round(r[ok] * n[ok]).sum())
    lo, hi = wilson_interval(K, N)
    return K / N, lo, hi, N


def pooled_ratio_bootstrap(
    per_run, n_boot: int = 2000, seed: int = 0
) -> tuple[float, float, float, int]:
    """(sum a / sum b, 95 % percentile-bootstrap lo, hi, episodes) of per-episode (a, b) pairs
    pooled over runs (RL: a = time on the route, b = driving time); NaN if any run lacks them."""
    runs = list(per_run)
    if not runs or any(not isinstance(x, (list, tuple)) or not len(x) for x in runs):
        return math.nan, math.nan, math.nan, 0
    ab = np.asarray([pair for x in runs for pair in x], float)  # [episodes, 2]
    if ab[:, 1].sum() <= 0:
        return math.nan, math.nan, math.nan, len(ab)
    idx = np.random.default_rng(seed).integers(0, len(ab), (n_boot, len(ab)))
    boot = ab[idx, 0].sum(1) / np.maximum(ab[idx, 1].sum(1), 1e-12)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return float(ab[:, 0].sum() / ab[:, 1].sum()), float(lo), float(hi), len(ab)
