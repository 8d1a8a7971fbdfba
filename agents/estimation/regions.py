"""Credible regions of the posterior over ``theta = (m, l)`` (paper Section 6.2).

Two kinds, both at credible level ``l`` with *joint* posterior mass ``>= l`` over the two
parameters:

- ``"eti"``, equal tails: a box whose two per-axis intervals trim the *same* tail mass
  ``tau`` from each end of each marginal, with ``tau`` the largest trimming that leaves
  joint mass ``>= l`` (exact, from one sort; not Bonferroni). The per-axis level is thus
  ``l' = 1 - 2 tau >= l``, chosen from the particles. Returned as a :class:`BoxRegion`.
- ``"hpd"``, highest posterior density: a binned weighted Gaussian KDE on a grid over the
  cloud; the region is the set of grid cells whose density is ``>= t``, with ``t`` the
  density at which the particles sorted by density accumulate mass ``l``. Returned as a
  :class:`HPDRegion`, a union of closed grid cells.

Every region is also a finite union of closed boxes (:meth:`CredibleRegion.boxes`) and can
say whether it covers given boxes (:meth:`CredibleRegion.covers`); ``A.is_subset_of(B)``
is ``B.covers(*A.boxes())``, which is exact for boxes and for unions of grid cells, so the
forward-shrinking rule of eq. (14) never accepts a region that sticks out of ``A_{k-1}``.
"""

from __future__ import annotations

import abc
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.estimation.kernels import cloud_mass, eti_box, readonly, weighted_moments
from riskmpc.jit import jit

REGION_KINDS = ("eti", "hpd")
_BAD_CLOUD = "particles must be finite and weights finite, >= 0, with a positive sum"


def weighted_quantile(values: NDArray[np.float64], weights: NDArray[np.float64],
                      q: ArrayLike) -> NDArray[np.float64]:
    """Smallest value whose cumulative weight reaches ``q`` (the inverse weighted CDF).

    Args:
        values: ``(N,)``; weights: ``(N,)`` normalised; q: levels in ``[0, 1]``, any shape.

    Returns:
        Quantiles with the shape of ``q``.
    """
    q = np.asarray(q, dtype=float)
    if not np.all((q >= 0.0) & (q <= 1.0)):
        raise ValueError(f"quantile levels must lie in [0, 1], got {q}")
    order = np.argsort(values, kind="stable")
    cdf = np.cumsum(weights[order])
    idx = np.minimum(np.searchsorted(cdf, q * (1.0 - 1e-12), side="left"), values.shape[0] - 1)
    return values[order][idx]


class CredibleRegion(abc.ABC):
    """A subset of the parameter space ``theta = (m, l)`` [kg, m]; ``level`` its credible level."""

    level: float | None

    @abc.abstractmethod
    def contains(self, theta: ArrayLike) -> NDArray[np.bool_]:
        """Whether each ``theta (..., 2)`` lies in the region; shape ``(...)``."""

    @abc.abstractmethod
    def boxes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Closed boxes ``(lows (K, 2), highs (K, 2))`` whose union is the region."""

    @abc.abstractmethod
    def covers(self, lows: NDArray[np.float64], highs: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether each closed box ``[lows[k], highs[k]]`` lies inside the region; ``(K,)``."""

    @abc.abstractmethod
    def scenarios(self, n: int) -> NDArray[np.float64]:
        """At most ``n`` representative points ``(S, 2)`` of the region, all inside it.

        Deterministic for a given region; meant for the inner sup of the risk-averse MPC.
        """

    @property
    @abc.abstractmethod
    def diameter(self) -> float:
        """``sup ||t1 - t2||_2`` over the region, in the mixed units of theta."""

    @abc.abstractmethod
    def restricted_to(self, other: CredibleRegion) -> CredibleRegion | None:
        """A region inside both this one and ``other`` (their intersection for two boxes;
        the member cells covered by ``other`` for an HPD region), None if that is empty."""

    def bounding_box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Smallest axis-aligned box ``(low (2,), high (2,))`` holding the region."""
        lows, highs = self.boxes()
        return lows.min(axis=0), highs.max(axis=0)

    def is_subset_of(self, other: CredibleRegion) -> bool:
        """Whether this region lies inside ``other`` (exact for boxes and grid cells)."""
        return bool(np.all(other.covers(*self.boxes())))

    @property
    def radius(self) -> float:
        """Half the diameter: the paper's ``eps`` of a region (Section 6.2)."""
        return 0.5 * self.diameter


@jit
def _box_grid(low, high, n):
    """Points ``(S, 2)`` of the box ``[low, high]``: a ``k x k`` grid (``k = floor(sqrt n)``)
    with its corners, plus the centre when ``k`` is even and ``n > k^2``; the centre alone
    for ``n < 4``. Distinct and sorted by ``(m, l)``; every grid axis ends on the box's
    bounds exactly, so the corners are inside."""
    if n < 4:
        out = np.empty((1, 2))
        out[0, 0] = 0.5 * (low[0] + high[0])
        out[0, 1] = 0.5 * (low[1] + high[1])
        return out
    k = int(math.floor(math.sqrt(n)))
    while (k + 1) * (k + 1) <= n:  # sqrt rounding at perfect squares
        k += 1
    while k * k > n:
        k -= 1
    extra = 1 if k % 2 == 0 and n > k * k else 0
    points = np.empty((k * k + extra, 2))
    for i in range(k):
        for j in range(k):
            points[i * k + j, 0] = low[0] + i * (high[0] - low[0]) / (k - 1) if i < k - 1 else high[0]
            points[i * k + j, 1] = low[1] + j * (high[1] - low[1]) / (k - 1) if j < k - 1 else high[1]
    if extra:
        points[k * k, 0] = 0.5 * (low[0] + high[0])
        points[k * k, 1] = 0.5 * (low[1] + high[1])
    for i in range(1, points.shape[0]):  # insertion sort by (m, l): few points, nearly sorted
        m, l = points[i, 0], points[i, 1]
        j = i - 1
        while j >= 0 and (points[j, 0] > m or (points[j, 0] == m and points[j, 1] > l)):
            points[j + 1, 0], points[j + 1, 1] = points[j, 0], points[j, 1]
            j -= 1
        points[j + 1, 0], points[j + 1, 1] = m, l
    kept = 1
    for i in range(1, points.shape[0]):  # drop repeats (a box flat along an axis)
        if points[i, 0] != points[kept - 1, 0] or points[i, 1] != points[kept - 1, 1]:
            points[kept, 0], points[kept, 1] = points[i, 0], points[i, 1]
            kept += 1
    return points[:kept].copy()


class BoxRegion(CredibleRegion):
    """The closed axis-aligned box ``[low, high]`` (the ETI region, or a fixed tube).

    Args:
        low, high: corners, shape ``(2,)`` [kg, m], finite, ``low <= high``.
        level: the credible level it was built for, or None (e.g. a pre-defined tube).
    """

    def __init__(self, low: ArrayLike, high: ArrayLike, level: float | None = None) -> None:
        corners = np.array([low, high], dtype=float)
        if corners.shape != (2, 2):
            raise ValueError(f"low and high must have shape (2,), got {np.shape(low)}, "
                             f"{np.shape(high)}")
        (l0, l1), (h0, h1) = corners.tolist()
        if not math.isfinite(l0 + l1 + h0 + h1):
            raise ValueError(f"box corners must be finite, got low={low!s}, high={high!s}")
        if l0 > h0 or l1 > h1:
            raise ValueError(f"box is inverted: need low <= high per axis, got {low!s}, {high!s}")
        corners.flags.writeable = False
        self.low, self.high, self.level = corners[0], corners[1], level

    @classmethod
    def _from_box(cls, box: NDArray[np.float64], level: float | None) -> BoxRegion:
        """The region of a ``box (2, 2)`` already known to be finite and ordered (kernels'
        output), without the constructor's checks; takes ownership of ``box``."""
        region = cls.__new__(cls)
        box.flags.writeable = False
        region.low, region.high, region.level = box[0], box[1], level
        return region

    def __repr__(self) -> str:
        return f"BoxRegion(low={self.low.tolist()}, high={self.high.tolist()}, level={self.level})"

    def contains(self, theta: ArrayLike) -> NDArray[np.bool_]:
        theta = np.asarray(theta, dtype=float)
        return np.all((theta >= self.low) & (theta <= self.high), axis=-1)

    def boxes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.low[None, :], self.high[None, :]

    def bounding_box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.low, self.high

    def covers(self, lows: NDArray[np.float64], highs: NDArray[np.float64]) -> NDArray[np.bool_]:
        return np.all((lows >= self.low) & (highs <= self.high), axis=-1)

    def is_subset_of(self, other: CredibleRegion) -> bool:
        if isinstance(other, BoxRegion):  # the common case, without array overhead
            (a0, a1), (b0, b1) = self.low.tolist(), self.high.tolist()
            (c0, c1), (d0, d1) = other.low.tolist(), other.high.tolist()
            return a0 >= c0 and a1 >= c1 and b0 <= d0 and b1 <= d1
        return super().is_subset_of(other)

    def restricted_to(self, other: CredibleRegion) -> BoxRegion | None:
        if not isinstance(other, BoxRegion):
            raise ValueError("a box can only be restricted to another BoxRegion; build both "
                             "regions with the same kind")
        low, high = np.maximum(self.low, other.low), np.minimum(self.high, other.high)
        return BoxRegion(low, high, self.level) if np.all(low <= high) else None

    def scenarios(self, n: int) -> NDArray[np.float64]:
        """Corners, edge points and centre: a ``k x k`` grid with ``k = floor(sqrt(n))``
        (corners for ``n = 4``, corners + edge midpoints + centre for ``n = 9``), plus the
        centre when ``k`` is even and room is left; the centre alone for ``n < 4``."""
        return _box_grid(self.low, self.high, _positive_int(n))

    @property
    def diameter(self) -> float:
        (l0, l1), (h0, h1) = self.low.tolist(), self.high.tolist()
        return math.hypot(h0 - l0, h1 - l1)


class HPDRegion(CredibleRegion):
    """A highest-density region: the member cells of a regular grid over theta.

    Args:
        origin: lower corner of the grid ``(2,)``; cell: cell size ``(2,)`` [kg, m].
        members: ``(G0, G1)`` bool, the cells whose density is ``>= threshold``.
        density: ``(G0, G1)`` the estimated posterior density per cell [1/(kg m)].
        threshold: the density level ``t`` of the region; level: its credible level.
    """

    level: float  # always set (a box may have none)

    def __init__(self, origin: NDArray[np.float64], cell: NDArray[np.float64],
                 members: NDArray[np.bool_], density: NDArray[np.float64], threshold: float,
                 level: float) -> None:
        if not members.any():
            raise ValueError("an HPD region needs at least one member cell")
        self.origin, self.cell, self.members = origin, cell, members
        self.density, self.threshold, self.level = density, float(threshold), level
        # summed-area table: members in cells [i0, i1) x [j0, j1) in O(1)
        self._sat = np.pad(np.cumsum(np.cumsum(members, axis=0), axis=1), ((1, 0), (1, 0)))
        ii, jj = np.nonzero(members)
        self._cells = np.stack([ii, jj], axis=-1)

    def __repr__(self) -> str:
        low, high = self.bounding_box()
        return (f"HPDRegion(level={self.level}, cells={len(self._cells)}, "
                f"bounding_box=({low.tolist()}, {high.tolist()}))")

    def _cell_lows(self, cells: NDArray[np.intp]) -> NDArray[np.float64]:
        return self.origin + cells * self.cell

    def contains(self, theta: ArrayLike) -> NDArray[np.bool_]:
        theta = np.asarray(theta, dtype=float)
        shape = np.array(self.members.shape)
        rel = (theta - self.origin) / self.cell
        inside = np.all((rel >= 0.0) & (rel <= shape), axis=-1)
        idx = np.clip(np.floor(np.nan_to_num(rel)).astype(np.intp), 0, shape - 1)
        return inside & self.members[idx[..., 0], idx[..., 1]]

    def boxes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        lows = self._cell_lows(self._cells)
        return lows, lows + self.cell

    def covers(self, lows: NDArray[np.float64], highs: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Exact up to round-off: a box is covered iff it lies in the grid and every grid
        cell it overlaps by more than 1e-6 of a cell is a member."""
        tol = 1e-6
        shape = np.array(self.members.shape)
        a = (lows - self.origin) / self.cell
        b = (highs - self.origin) / self.cell
        in_grid = np.all((a >= -tol) & (b <= shape + tol), axis=-1)
        i0 = np.clip(np.floor(a + tol).astype(np.intp), 0, shape)
        i1 = np.clip(np.ceil(b - tol).astype(np.intp), 0, shape)
        i1 = np.maximum(i1, np.minimum(i0 + 1, shape))  # a degenerate box still needs its cell
        sat = self._sat
        count = (sat[i1[:, 0], i1[:, 1]] - sat[i0[:, 0], i1[:, 1]]
                 - sat[i1[:, 0], i0[:, 1]] + sat[i0[:, 0], i0[:, 1]])
        return in_grid & (count == np.prod(i1 - i0, axis=-1))

    def restricted_to(self, other: CredibleRegion) -> HPDRegion | None:
        lows, highs = self.boxes()
        keep = other.covers(lows, highs)
        if not keep.any():
            return None
        members = np.zeros_like(self.members)
        members[self._cells[keep, 0], self._cells[keep, 1]] = True
        return HPDRegion(self.origin, self.cell, members, self.density, self.threshold,
                         self.level)

    def _hull_candidates(self, inset: float = 0.0) -> NDArray[np.float64]:
        """Corners of the first and last member cell of every grid row (the convex hull of
        the union of cells is spanned by them), moved ``inset`` cells towards the cell's
        centre."""
        ii, jj = self._cells[:, 0], self._cells[:, 1]
        rows = np.unique(ii)
        first = np.array([jj[ii == r].min() for r in rows])
        last = np.array([jj[ii == r].max() for r in rows])
        lows = self._cell_lows(np.concatenate([np.stack([rows, first], -1),
                                               np.stack([rows, last], -1)]))
        offsets = np.array([[0, 0], [1, 1], [1, 0], [0, 1]]) * (1 - 2 * inset) + inset
        return (lows[None, :, :] + offsets[:, None, :] * self.cell).reshape(-1, 2)

    @property
    def diameter(self) -> float:
        pts = self._hull_candidates()
        diff = pts[:, None, :] - pts[None, :, :]
        return float(np.sqrt(np.max(np.sum(diff * diff, axis=-1))))

    def scenarios(self, n: int) -> NDArray[np.float64]:
        """The centre of the densest cell, then for ``n - 1`` directions evenly spread on
        the circle (in coordinates scaled by the bounding box) the region's farthest point
        along it (a hull corner, moved 1e-6 of a cell inwards so that :meth:`contains`
        holds): the mode and the extreme points."""
        n = _positive_int(n)
        dens = self.density[self._cells[:, 0], self._cells[:, 1]]
        points = [self._cell_lows(self._cells[np.argmax(dens)]) + 0.5 * self.cell]
        if n > 1:
            corners = self._hull_candidates(inset=1e-6)
            low, high = self.bounding_box()
            scaled = (corners - 0.5 * (low + high)) / np.maximum(high - low, 1e-300)
            angles = 2.0 * np.pi * np.arange(n - 1) / (n - 1)  # libm's cos / sin, not SIMD
            dirs = np.array([[math.cos(a), math.sin(a)] for a in angles.tolist()]).reshape(-1, 2)
            along = scaled[:, 0, None] * dirs[:, 0] + scaled[:, 1, None] * dirs[:, 1]  # no BLAS
            points += list(corners[np.argmax(along, axis=0)])
        distinct = np.array(points)
        _, first = np.unique(distinct, axis=0, return_index=True)
        return distinct[np.sort(first)]


#: the default credible level of the library's regions and of eq. 14's sets (and of
#: ``FilterConfig.credible_level``); the time-uniform set's promise is another number,
#: :data:`riskmpc.agents.estimation.grid.DEFAULT_COVERAGE`
DEFAULT_LEVEL = 0.9


def check_level(level: float) -> float:
    """``level`` as a float in (0, 1); else ValueError naming it."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    return float(level)


def _positive_int(n: int) -> int:
    if int(n) != n or n < 1:
        raise ValueError(f"the number of scenarios must be a positive integer, got {n!r}")
    return int(n)


def _hpd_region(particles: NDArray[np.float64], weights: NDArray[np.float64], level: float,
                support: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
                bins: int) -> HPDRegion:
    """Binned weighted Gaussian KDE (Scott's bandwidth on the effective sample size) on a
    ``bins x bins`` grid over the cloud padded by 3 bandwidths, cut to ``support`` (default:
    the particles' bounding box, so the region stays where the particles are)."""
    live = weights > 0
    pts, w = particles[live], weights[live]
    n_eff = 1.0 / np.sum(w * w)
    mean, cov = weighted_moments(pts, w)
    std = np.sqrt(np.diag(cov))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    scale = np.maximum(np.maximum(hi - lo, std), 1e-6 * np.maximum(np.abs(mean), 1.0))
    bandwidth = np.maximum(std, 0.1 * scale) * n_eff ** (-1.0 / 6.0)
    pad_lo, pad_hi = lo - 3.0 * bandwidth, hi + 3.0 * bandwidth
    if support is None:  # the particles' range: the region cannot leave their support
        support = (lo, hi)
    lo, hi = np.maximum(pad_lo, support[0]), np.minimum(pad_hi, support[1])
    flat = hi <= lo  # an axis on which every particle sits at one value
    lo, hi = np.where(flat, pad_lo, lo), np.where(flat, pad_hi, hi)
    from scipy import ndimage  # here: the ETI path need not import it (~0.1 s per worker)

    cell = (hi - lo) / bins
    idx = np.clip(np.floor((pts - lo) / cell).astype(np.intp), 0, bins - 1)
    hist = np.bincount(idx[:, 0] * bins + idx[:, 1], weights=w, minlength=bins * bins)
    density = ndimage.gaussian_filter(hist.reshape(bins, bins), sigma=bandwidth / cell,
                                      mode="constant", truncate=3.0)
    density *= 1.0 / (density.sum() * np.prod(cell))
    at_particles = density[idx[:, 0], idx[:, 1]]
    order = np.argsort(-at_particles)
    k = min(int(np.searchsorted(np.cumsum(w[order]), level - 1e-12)), len(w) - 1)
    threshold = at_particles[order[k]]
    return HPDRegion(lo, cell, density >= threshold, density, threshold, level)


def credible_region(particles: ArrayLike, weights: ArrayLike, level: float = DEFAULT_LEVEL,
                    kind: str = "eti", *, support: tuple[ArrayLike, ArrayLike] | None = None,
                    bins: int = 32) -> CredibleRegion:
    """The level-``level`` credible region of the weighted cloud (paper Section 6.2).

    Args:
        particles: ``(N, 2)`` [kg, m]. weights: ``(N,)`` non-negative (normalised here).
        level: credible level ``l`` in ``(0, 1)``; the region's joint particle mass is ``>= l``.
        kind: ``"eti"`` (a :class:`BoxRegion`) or ``"hpd"`` (an :class:`HPDRegion`).
        support: ``(low (2,), high (2,))`` the prior box; the HPD grid is cut to it
            (default: to the particles' bounding box).
        bins: HPD grid cells per axis.
    """
    pts = readonly(np.asarray(particles, dtype=float))  # one compiled kernel signature
    w = readonly(np.asarray(weights, dtype=float))
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] == 0:
        raise ValueError(f"particles must have shape (N, 2) with N >= 1, got {pts.shape}")
    if w.shape != pts.shape[:1]:
        raise ValueError(f"weights must have shape ({pts.shape[0]},), got {w.shape}")
    check_level(level)
    if kind == "eti":
        box = np.empty((2, 2))
        total = eti_box(pts, w, float(level), box)  # validates the cloud as it goes
        if total > 0 and abs(total - 1.0) > 1e-9:
            total = eti_box(pts, readonly(w / total), float(level), box)
        if not total > 0:
            raise ValueError(_BAD_CLOUD)
        return BoxRegion._from_box(box, level)
    if kind == "hpd":
        total = cloud_mass(pts, w)
        if not total > 0:
            raise ValueError(_BAD_CLOUD)
        if int(bins) != bins or bins < 2:
            raise ValueError(f"bins must be an integer >= 2, got {bins!r}")
        sup = None if support is None else (np.asarray(support[0], dtype=float),
                                            np.asarray(support[1], dtype=float))
        return _hpd_region(pts, w if abs(total - 1.0) <= 1e-9 else w / total, level, sup,
                           int(bins))
    raise ValueError(f"unknown credible-region kind {kind!r}; choose one of {REGION_KINDS}")
