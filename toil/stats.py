"""The statistics every reported number carries: intervals on a success rate, a paired test.

- `wilson_interval`: the Wilson score interval of a binomial proportion (95% by default). It
  stays inside [0, 1] and is honest at 0/n and n/n, where the normal approximation is not.
- `mcnemar_exact`: the exact (binomial) McNemar test of two methods run on the same instances:
  only the discordant pairs (one succeeded, the other failed) carry information, and under the
  null hypothesis each falls either way with probability 1/2. Two-sided.
- `clopper_pearson_lower`: the one-sided exact lower confidence bound on a success probability,
  for a loop that certifies its own result.
"""

from __future__ import annotations

import numpy as np
from scipy import stats


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """[lo, hi] of the Wilson score interval for `successes` out of `n`."""
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, {n}], got {successes}")
    z = stats.norm.ppf(0.5 + confidence / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, float(centre - half))
    hi = 1.0 if successes == n else min(1.0, float(centre + half))
    return lo, hi


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided exact McNemar p-value for paired boolean outcomes `a` and `b` (same instances)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes must have the same shape, got {a.shape} and {b.shape}")
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = only_a + only_b
    if n == 0:
        return 1.0
    return float(min(1.0, 2 * stats.binom.cdf(min(only_a, only_b), n, 0.5)))


def clopper_pearson_lower(successes: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact lower bound: P(true rate >= bound) >= `confidence`."""
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if successes <= 0:
        return 0.0
    return float(stats.beta.ppf(1 - confidence, successes, n - successes + 1))


def success_summary(outcomes) -> dict:
    """success_rate, n_success, n_test and the Wilson 95% interval of one method's outcomes."""
    outcomes = np.asarray(outcomes, bool)
    k, n = int(outcomes.sum()), len(outcomes)
    return {"success_rate": k / n, "n_success": k, "n_test": n, "success_ci": list(wilson_interval(k, n))}


def format_rate(k: int, n: int) -> str:
    """`0.96 [0.87, 0.99] (48/50)`: the rate, its Wilson 95% interval, the counts."""
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}] ({k}/{n})"


def format_p(p: float | None) -> str:
    if p is None:
        return "-"
    return f"{p:.2g}" if p >= 1e-4 else "<1e-4"
