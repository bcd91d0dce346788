"""Honest statistics for convergence reports: binomial intervals, paired tests, bootstrap."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats as _st

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k / n (95 % by default): scipy's
    ``binomtest(...).proportion_ci("wilson")``; other levels by the closed form."""
    if n <= 0:
        return (math.nan, math.nan)
    if z == Z95:
        ci = _st.binomtest(int(k), int(n)).proportion_ci(0.95, "wilson")
        return (float(ci.low), float(ci.high))
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval for k / n, from the beta quantiles: the closed form of
    what scipy's ``proportion_ci("exact")`` finds by root-finding (to about 1e-12)."""
    lo = 0.0 if k == 0 else float(_st.beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(_st.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return (lo, hi)


def rule_of_three(n: int) -> float:
    """Approximate 95 % upper bound on a failure rate after n trials with no failure."""
    return 3.0 / n


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b and c."""
    if b + c == 0:
        return 1.0
    return float(min(1.0, 2 * _st.binom.cdf(min(b, c), b + c, 0.5)))


def mcnemar_log10(b: int, c: int) -> float:
    """log10 of the two-sided exact McNemar p-value (finite where the p-value underflows)."""
    if b + c == 0:
        return 0.0
    from scipy.special import gammaln, logsumexp

    n, k = b + c, min(b, c)
    i = np.arange(k + 1)
    log_cdf = float(logsumexp(gammaln(n + 1) - gammaln(i + 1) - gammaln(n - i + 1))) - n * math.log(2)
    return min(0.0, (math.log(2) + log_cdf) / math.log(10))


def format_p(log10_p: float) -> str:
    """``p = 0.032``, ``p = 3.2e-12``, or ``p < 1e-300 (log10 p = -412.3)`` where a float64 would print 0."""
    if log10_p > -300:
        p = 10.0**log10_p
        return f"p = {p:.3g}" if p >= 1e-3 else f"p = {p:.2e}"
    return f"p < 1e-300 (log10 p = {log10_p:.1f})"


def bootstrap_ci(x, stat=np.median, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` (NaN-free input; inf allowed for medians).
    Resamples are drawn in blocks of about 1e7 values, so memory stays bounded for large n."""
    x = np.asarray(x, float)
    if x.size == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    block = max(1, 10_000_000 // x.size)
    boots = np.concatenate(
        [stat(x[rng.integers(0, x.size, size=(min(block, n_boot - i), x.size))], axis=1) for i in range(0, n_boot, block)]
    )
    a = (1 - level) / 2
    q = lambda p: float(np.quantile(boots, p, method="inverted_cdf"))  # no interpolation: inf-safe  # noqa: E731
    return (q(a), q(1 - a))


def wilson_half_width(p: float, n: float, z: float = Z95) -> float:
    """Half-width of the Wilson interval at an observed rate ``p`` after ``n`` draws."""
    return z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)


def n_for_half_width(half_width: float, p: float = 0.5, z: float = Z95) -> int:
    """The fewest draws whose 95 % Wilson interval around a rate ``p`` has a half-width of at
    most ``half_width`` (the interval the report prints). Unlike the normal approximation
    ``z^2 p (1 - p) / h^2`` this stays right near 0 and 1, where that formula asks for far
    too few draws (at p = 0.001 and h = 0.01: 39 instead of 208)."""
    if not 1e-6 <= half_width <= 0.5:  # math.isnan fails both bounds too
        raise ValueError(f"--half-width: must be in [1e-6, 0.5] (a half-width of a proportion), got {half_width}")
    if not 0 <= p <= 1:
        raise ValueError(f"--p: must be in [0, 1], got {p}")
    lo, hi = 1, 1
    while wilson_half_width(p, hi, z) > half_width:
        lo, hi = hi, hi * 2
    while lo < hi:  # the half-width decreases with n
        mid = (lo + hi) // 2
        if wilson_half_width(p, mid, z) <= half_width:
            hi = mid
        else:
            lo = mid + 1
    return hi


def median_ci(x, level: float = 0.95, seed: int = 0, bootstrap_max_n: int = 20_000) -> tuple[float, float, str]:
    """95 % interval for the median: percentile bootstrap up to ``bootstrap_max_n`` values; above
    that, the exact distribution-free order-statistic interval ``[x_(j), x_(k)]`` with j, k the
    Binomial(n, 1/2) quantiles (what the bootstrap converges to, at O(n log n) instead of
    2000 resamples of n). Returns ``(low, high, method)``."""
    x = np.sort(np.asarray(x, float))
    n = x.size
    if n <= bootstrap_max_n:
        return (*bootstrap_ci(x, seed=seed, level=level), "bootstrap")
    a = (1 - level) / 2
    j = int(_st.binom.ppf(a, n, 0.5))
    k = int(_st.binom.isf(a, n, 0.5))
    return (float(x[max(j - 1, 0)]), float(x[min(k, n - 1)]), "order statistics")


def holm_log10(log10_p) -> np.ndarray:
    """Holm's step-down adjustment of m p-values, on log10 (exact McNemar p-values underflow a
    float64 for large samples): with the p-values sorted ascending, ``p_adj(i) = max_{j <= i}
    min(1, (m - j + 1) p(j))`` (1-based j). Controls the family-wise error rate at alpha for
    any dependence between the tests."""
    lp = np.asarray(log10_p, float)
    m = lp.size
    order = np.argsort(lp, kind="stable")
    adj = np.minimum(0.0, lp[order] + np.log10(m - np.arange(m)))
    adj = np.maximum.accumulate(adj)
    out = np.empty(m)
    out[order] = adj
    return out


def confidence_sequence(k, n, alpha: float = 0.05, a: float = 0.5, b: float = 0.5):
    """A time-uniform 1 - alpha confidence sequence for a Bernoulli rate after ``k`` successes
    in ``n`` draws (Robbins' beta-binomial mixture): ``{p : p^k (1-p)^(n-k) >= alpha B(k + a,
    n - k + b) / B(a, b)}``, an interval around ``k / n``. For every p the mixture of likelihood
    ratios ``B(k + a, n - k + b) / (B(a, b) p^k (1 - p)^(n - k))`` is a nonnegative martingale
    with mean 1, so by Ville's inequality the true rate leaves the band at *some* n with
    probability at most alpha: the band may be checked after every chunk and the sweep stopped
    as soon as it is narrow enough. (Jeffreys' a = b = 1/2; adapts to p, unlike a
    variance-free Hoeffding band.) Returns ``(low, high)`` (arrays for array input)."""
    from scipy.special import betaln

    k, n = np.broadcast_arrays(np.asarray(k, float), np.asarray(n, float))
    thresh = math.log(alpha) + betaln(k + a, n - k + b) - betaln(a, b)
    phat = np.where(n > 0, k / np.maximum(n, 1.0), 0.5)

    def loglik(p):
        p = np.clip(p, 1e-300, 1 - 1e-16)
        return np.where(k > 0, k * np.log(p), 0.0) + np.where(n - k > 0, (n - k) * np.log1p(-p), 0.0)

    def edge(lo, hi, inside_at_hi):
        for _ in range(60):  # bisection: [lo, hi] brackets the crossing
            mid = 0.5 * (lo + hi)
            ok = loglik(mid) >= thresh
            lo, hi = (np.where(ok, lo, mid), np.where(ok, mid, hi)) if inside_at_hi else (np.where(ok, mid, lo), np.where(ok, hi, mid))
        return lo, hi

    low = np.where(loglik(np.zeros_like(phat)) >= thresh, 0.0, edge(np.zeros_like(phat), phat.copy(), True)[1])
    high = np.where(loglik(np.ones_like(phat)) >= thresh, 1.0, edge(phat.copy(), np.ones_like(phat), False)[0])
    return low, high


def cs_half_width(k, n, alpha: float = 0.05):
    lo, hi = confidence_sequence(k, n, alpha)
    return (hi - lo) / 2


def sequential_runs(half_width: float, p: float, batch: int = 64, runs: int = 2000, max_n: int = 1_000_000, seed=0):
    """``runs`` simulated sequential runs on a Bernoulli(``p``) simulator, checked after every
    ``batch`` draws and stopped by the confidence-sequence rule (or ``max_n``): their ``(k, n)``
    at the stop. ``seed``: an int or a NumPy generator."""
    rng = np.random.default_rng(seed)
    k, n = np.zeros(runs), np.zeros(runs)
    active = np.ones(runs, bool)
    while active.any():
        k[active] += rng.binomial(batch, p, active.sum())
        n[active] += batch
        active &= ~((cs_half_width(k, n) <= half_width) | (n >= max_n))
    return k, n


def sequential_stop_n(half_width: float, p: float, batch: int = 64, runs: int = 2000, max_n: int = 1_000_000, seed: int = 0) -> float:
    """Median number of draws at which the confidence-sequence rule (checked every ``batch``
    draws) stops for a true rate ``p``, over ``runs`` simulated sequential runs."""
    return float(np.median(sequential_runs(half_width, p, batch, runs, max_n, seed)[1]))


def median_confidence_sequence(x, alpha: float = 0.05):
    """A time-uniform 1 - alpha confidence sequence for the median of a continuous metric from
    its ``n`` values so far: the values ``m`` for which 1/2 lies in the rate's confidence
    sequence of ``#{x_i <= m}`` (at the true median that count is Binomial(n, 1/2), so the band
    covers it at every n at once). Returns ``(low, high)`` order statistics (inf when the band
    is not yet bounded)."""
    x = np.sort(np.asarray(x, float))
    n = x.size
    if n == 0:
        return -math.inf, math.inf
    k = np.arange(n + 1)
    lo, hi = confidence_sequence(k, np.full(n + 1, n), alpha)
    ok = np.flatnonzero((lo <= 0.5) & (0.5 <= hi))  # counts k with 1/2 inside the band
    # m is in the set iff #{x <= m} is an accepted count: between the order statistics
    low = x[ok[0] - 1] if ok[0] > 0 else -math.inf
    high = x[ok[-1]] if ok[-1] < n else math.inf
    return float(low), float(high)
