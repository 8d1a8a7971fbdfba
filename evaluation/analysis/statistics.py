"""Interval estimates and tests that respect each metric's range.

Plain functions of arrays; the report decides what to apply them to:

- :func:`mean_interval`: the 95% interval of a mean, inside the metric's range: Wilson for
  a fraction (0/1 outcomes), a seeded BCa bootstrap for the rest (Student t below
  :data:`MIN_BOOTSTRAP` values, where a bootstrap has too few distinct resamples), clipped
  to ``[low, high]``.
- :func:`median_interval`: the distribution-free 95% interval of a median from order
  statistics (the sign-test interval), used for the median paired difference.
- :func:`signed_rank`: the paired Wilcoxon signed-rank test, two- or one-sided.
- :func:`spread_greater_paired`: a one-sided paired spread test (the signed-rank test of
  the paired absolute deviations from each sample's median).
- :func:`holm`: Holm's step-down adjustment of a family of p-values.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

LEVEL = 0.95
ALPHA = 0.05
MIN_BOOTSTRAP = 10      # values; below this the mean's interval is Student t
BOOTSTRAP_RESAMPLES = 9999
#: values the bootstrap holds at once (resamples x episodes; SciPy's ``batch``): memory
#: about 8 MB whatever the run's size, the same intervals as one batch (same random stream)
BOOTSTRAP_BATCH_VALUES = 2**20
BOOTSTRAP_SEED = 0      # the same data always give the same interval
MIN_PAIRS = 6           # below this a two-sided signed-rank test cannot reach p < 0.05


@dataclass(frozen=True)
class Interval:
    """A 95% interval ``[low, high]`` and how it was computed (``method``)."""

    low: float
    high: float
    method: str


NO_INTERVAL = Interval(math.nan, math.nan, "none")


def mean_interval(x: ArrayLike, kind: str, low: float = 0.0, high: float = math.inf
                  ) -> Interval:
    """95% interval of the mean of the finite values ``x``, clipped to ``[low, high]``.

    ``kind`` is ``"fraction"`` (values 0/1: the Wilson score interval of the proportion)
    or anything else (BCa bootstrap of the mean, seeded; t-interval below
    :data:`MIN_BOOTSTRAP` values; ``[c, c]`` when every value is ``c``).
    """
    values = np.asarray(x, dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0 or (values.size == 1 and kind != "fraction"):
        return NO_INTERVAL
    if kind == "fraction":
        lo, hi, method = *_wilson(int(np.count_nonzero(values)), values.size), "Wilson"
    elif np.all(values == values[0]):
        lo = hi = float(values[0])
        method = "constant"
    elif values.size < MIN_BOOTSTRAP:
        lo, hi, method = *_t_interval(values), "t"
    else:
        lo, hi, method = *_bootstrap_mean(values), "BCa bootstrap"
    return Interval(min(max(lo, low), high), min(max(hi, low), high), method)


def _wilson(k: int, n: int) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials, without continuity correction:
    SciPy's ``binomtest(k, n).proportion_ci(method="wilson")`` (Newcombe 1998, the same
    operations in the same order, hence the same bits), without importing ``scipy.stats``
    (about 0.6 s per process)."""
    from scipy.special import ndtri

    p = k / n
    z = float(ndtri(0.5 + 0.5 * LEVEL))
    denom = 2 * (n + z**2)
    center = (2 * n * p + z**2) / denom
    delta = z / denom * math.sqrt(4 * n * p * (1 - p) + z**2)
    return (0.0 if k == 0 else center - delta), (1.0 if k == n else center + delta)


def _t_interval(x: np.ndarray) -> tuple[float, float]:
    from scipy.special import stdtrit

    half = float(stdtrit(x.size - 1, 0.5 + LEVEL / 2)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return float(x.mean()) - half, float(x.mean()) + half


def _bootstrap_mean(x: np.ndarray) -> tuple[float, float]:
    from scipy.stats import bootstrap

    def run(method: str) -> tuple[float, float]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # BCa on near-degenerate data: NaN, handled below
            res = bootstrap((x,), np.mean, confidence_level=LEVEL, method=method,
                            n_resamples=BOOTSTRAP_RESAMPLES, vectorized=True,
                            batch=max(1, BOOTSTRAP_BATCH_VALUES // x.size),
                            rng=np.random.default_rng(BOOTSTRAP_SEED))
        return float(res.confidence_interval.low), float(res.confidence_interval.high)

    lo, hi = run("BCa")
    if not (math.isfinite(lo) and math.isfinite(hi)):
        lo, hi = run("percentile")
    return lo, hi


def median_interval(d: ArrayLike) -> Interval:
    """Distribution-free 95% interval of the median of ``d``: ``[d_(j), d_(n+1-j)]`` of the
    sorted values with the largest j such that P(Binomial(n, 1/2) <= j - 1) <= 2.5%
    (coverage >= 95% for any continuous distribution; none for n < 6)."""
    from scipy.special import bdtr  # the binomial cdf (scipy.stats.binom.cdf computes it)

    d = np.sort(np.asarray(d, dtype=float))
    n = d.size
    # the largest j with P(Bin <= j) <= 2.5% (the cdf increases strictly): the interval is
    # [d_(j+1), d_(n-j)] (1-based); -1 when even P(Bin = 0) is above 2.5%
    j = int(np.count_nonzero(bdtr(np.arange(n + 1), n, 0.5) <= (1 - LEVEL) / 2)) - 1
    if j < 0:
        return NO_INTERVAL
    return Interval(float(d[j]), float(d[n - 1 - j]), "order statistics")


@dataclass(frozen=True)
class TestResult:
    """A test's statistic and p-value; both None when it was not run (``note`` says why)."""

    statistic: float | None
    p_value: float | None
    note: str = ""


def signed_rank(d: ArrayLike, alternative: str = "two-sided", method: str = "auto") -> TestResult:
    """Wilcoxon signed-rank test of the paired differences ``d`` (median 0 under H0);
    ``alternative`` ``"less"``: d tends to be negative, ``"greater"``: positive; ``method``
    is SciPy's (``"auto"``: exact for small samples; ``"approx"``: the normal
    approximation, fast also for the tied samples of a bootstrap)."""
    d = np.asarray(d, dtype=float)
    if d.size < MIN_PAIRS:
        return TestResult(None, None, f"not run: {d.size} paired episodes, need >= {MIN_PAIRS}")
    if np.all(d == 0):
        return TestResult(None, None, "not run: identical on every episode")
    if method == "approx":
        return _signed_rank_normal(d, alternative)
    from scipy import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ties and zeros: scipy falls back to the normal approx.
        res = stats.wilcoxon(d, alternative=alternative, method=method)
    return TestResult(float(res.statistic), float(res.pvalue))


def _signed_rank_normal(d: np.ndarray, alternative: str) -> TestResult:
    """The signed-rank test's normal approximation without continuity correction, zeros
    dropped, ties by average ranks with the variance's tie correction: SciPy's
    ``wilcoxon(d, method="asymptotic")`` (the same operations in the same order, hence the
    same bits) at a fraction of its cost per call (the claims' bootstrap runs it thousands
    of times). The ranks and their sums are exact in floating point (halves of integers)."""
    from scipy.special import ndtr

    nonzero = d[d != 0]
    order = np.argsort(np.abs(nonzero), kind="stable")
    a = np.abs(nonzero)[order]  # sorted |d|
    count = float(a.size)
    starts = np.flatnonzero(np.r_[True, a[1:] != a[:-1]])
    ties = np.diff(np.r_[starts, a.size]).astype(float)  # the sizes of the groups of equal |d|
    ranks = np.empty(a.size)
    ranks[order] = np.repeat(starts + 1 + (ties - 1) / 2, ties.astype(int))  # average ranks
    positive = nonzero > 0
    r_plus, r_minus = float(ranks[positive].sum()), float(ranks[~positive].sum())
    mean = count * (count + 1.0) * 0.25
    var = count * (count + 1.0) * (2.0 * count + 1.0)
    se = math.sqrt((var - float(np.sum(ties**3 - ties)) / 2) / 24)
    z = (r_plus - mean) / se
    if alternative == "less":
        p = float(ndtr(z))
    elif alternative == "greater":
        p = float(ndtr(-z))
    else:
        p = 2 * float(ndtr(-abs(z)))
    return TestResult(min(r_plus, r_minus) if alternative == "two-sided" else r_plus, p)


def spread_greater_paired(x: ArrayLike, y: ArrayLike, method: str = "auto") -> TestResult:
    """One-sided paired test that ``x`` is more spread out than ``y`` on the same episodes:
    the Wilcoxon signed-rank test (:func:`signed_rank`, ``"greater"``) of the paired
    differences of the absolute deviations from each sample's median,
    ``|x_i - med x| - |y_i - med y|`` (the Brown-Forsythe idea, paired: common random
    numbers make the two samples dependent, which an unpaired test ignores)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples must have one shape, got {x.shape} and {y.shape}")
    return signed_rank(np.abs(x - np.median(x)) - np.abs(y - np.median(y)), "greater", method) \
        if x.size else TestResult(None, None, "not run: no paired episodes")


def holm(p_values: list[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values, in the input order; None entries (tests not
    run) are left out of the family and stay None.

    With the m p-values sorted, p_(1) <= ... <= p_(m), the adjusted value is
    ``max_{j <= i} min(1, (m - j + 1) * p_(j))``; rejecting where it is < alpha controls the
    family-wise error rate at alpha.
    """
    present = [(p, i) for i, p in enumerate(p_values) if p is not None]
    out: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(present)):
        running = max(running, min(1.0, (len(present) - rank) * p))
        out[i] = running
    return out
