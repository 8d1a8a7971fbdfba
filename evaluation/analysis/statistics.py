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
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=LEVEL, method="wilson")
    return float(ci.low), float(ci.high)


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
    from scipy.stats import binom

    d = np.sort(np.asarray(d, dtype=float))
    n = d.size
    j = int(binom.ppf((1 - LEVEL) / 2, n, 0.5)) if n else 0  # smallest j: cdf(j) >= 2.5%
    if n and binom.cdf(j, n, 0.5) > (1 - LEVEL) / 2:
        j -= 1  # now P(Bin <= j) <= 2.5%: the interval is [d_(j+1), d_(n-j)] (1-based)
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
    from scipy import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ties and zeros: scipy falls back to the normal approx.
        res = stats.wilcoxon(d, alternative=alternative, method=method)
    return TestResult(float(res.statistic), float(res.pvalue))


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
