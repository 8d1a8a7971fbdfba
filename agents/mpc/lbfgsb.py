"""L-BFGS-B in compiled code: the planner's bounded quasi-Newton solve as one call.

This is the algorithm of L-BFGS-B 3.0 (Byrd, Lu, Nocedal and Zhu 1995; Morales and
Nocedal 2011), the routine behind SciPy's ``minimize(method="L-BFGS-B")``, written for
numba so the whole solve (every iteration, line search and objective evaluation) runs
without returning to Python:

1. the generalized Cauchy point along the projected steepest-descent path, segment by
   segment over the sorted breakpoints, with the compact limited-memory matrix
   ``B = theta I - W M W^T``, ``W = [Y, theta S]`` (``_cauchy``, ``_bmv``, ``_formt``);
2. subspace minimisation over the variables free at that point (the direct primal method:
   ``B``'s reduced inverse by Sherman-Morrison-Woodbury, a 2m x 2m pivoted solve), the
   step projected onto the box and backtracked if that is not a descent direction
   (``_subspace``);
3. the Moré-Thuente line search (MINPACK-2 ``dcsrch``/``dcstep``, ``ftol = 1e-3``,
   ``gtol = 0.9``, ``xtol = 0.1``), at most ``maxls`` evaluations, the memory dropped and
   the iteration restarted when it fails;
4. the update of the correction pairs when ``s^T y > eps * |s^T g_old|``.

It stops as SciPy does: projected-gradient sup-norm ``<= gtol``, relative reduction
``(f_old - f) / max(|f_old|, |f|, 1) <= ftol``, ``maxiter`` iterations, or more than
``maxfun`` evaluations at the end of an iteration. Every reduction is a fixed-order loop
(no BLAS), so a result does not depend on the CPU's BLAS kernels.

The objective is the planner's (:func:`plan_objective`: the scenario costs of
:func:`riskmpc.agents.mpc.kernels.plan_costs` aggregated by
:func:`riskmpc.agents.mpc.aggregation.aggregate`), fixed at compile time because numba
caches a function that receives another function as an argument only per process. The
solver also keeps the best point it evaluated (paper eq. 20 needs it).

State lives in :class:`State` (plain arrays), so a solve can stop after any iteration and
go on (:func:`iterate` with a few iterations at a time: the planner's anytime mode).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from riskmpc.agents.mpc import kernels
from riskmpc.agents.mpc.aggregation import aggregate, temperature
from riskmpc.jit import jit

EPS = float(np.finfo(float).eps)
BIG = 1e10  # the line search's step bound without constraints (as L-BFGS-B's ``big``)

# ints[...] slots of a State
I_COL, I_HEAD, I_ITER, I_NFEV, I_STATUS = range(5)
# floats[...] slots of a State
F_VALUE, F_THETA, F_BEST, F_PGNORM = range(4)

#: why a solve stopped (``ints[I_STATUS]``); 0 while it runs
RUNNING, CONVERGED_GRADIENT, CONVERGED_VALUE, MAX_ITERATIONS, MAX_EVALUATIONS = 0, 1, 2, 3, 4
LINE_SEARCH_FAILED, NOT_FINITE = 5, 6
STATUS = {RUNNING: "running", CONVERGED_GRADIENT: "projected gradient <= gtol",
          CONVERGED_VALUE: "relative reduction <= ftol", MAX_ITERATIONS: "maxiter reached",
          MAX_EVALUATIONS: "maxfun exceeded", LINE_SEARCH_FAILED: "line search failed",
          NOT_FINITE: "objective not finite"}


class Problem(NamedTuple):
    """One planning objective: the arguments of :func:`plan_objective`.

    Attributes:
        x0: (4,) state [m, m/s, rad, rad/s]. thetas: (S, 2) scenarios [kg, m].
        weights: (kernels.N_WEIGHTS,) kernel weights. terminal_p: (S, 4, 4).
        scales: (S, 2) cost / constraint scales. grads: (S, N) scratch for the gradients.
        kind: the aggregator's code (0 mean, 1 smooth max, 2 smoothed CVaR).
        probabilities: (S,) scenario weights. tau: temperature [cost units]. alpha: CVaR tail.
    """

    x0: NDArray[np.float64]
    thetas: NDArray[np.float64]
    weights: NDArray[np.float64]
    terminal_p: NDArray[np.float64]
    scales: NDArray[np.float64]
    grads: NDArray[np.float64]
    kind: int
    probabilities: NDArray[np.float64]
    tau: float
    alpha: float


class State(NamedTuple):
    """A solve in progress (all arrays; ``n`` variables, ``m`` correction pairs).

    Attributes:
        x: (n,) iterate. g: (n,) its gradient. low, high: (n,) bounds (+-inf: none).
        s, y: (m, n) correction pairs, a ring buffer starting at ``ints[I_HEAD]``.
        sy: (m, m) ``s_i^T y_j`` and ss: (m, m) ``s_i^T s_j`` in age order (oldest first).
        chol: (m, m) upper Cholesky factor of ``theta SS + L D^-1 L^T``.
        best: (n,) best point evaluated. ints: (5,) counters (``I_*``). floats: (4,) (``F_*``).
    """

    x: NDArray[np.float64]
    g: NDArray[np.float64]
    low: NDArray[np.float64]
    high: NDArray[np.float64]
    s: NDArray[np.float64]
    y: NDArray[np.float64]
    sy: NDArray[np.float64]
    ss: NDArray[np.float64]
    chol: NDArray[np.float64]
    best: NDArray[np.float64]
    ints: NDArray[np.int64]
    floats: NDArray[np.float64]


@jit
def plan_objective(z, g, problem):
    """The planner's objective at plan ``z (N,)``; writes its gradient into ``g (N,)``."""
    x0, thetas, weights, terminal_p, scales, grads, kind, probabilities, tau, alpha = problem
    costs = kernels.plan_costs(x0, z, thetas, weights, terminal_p, grads, scales)
    value, grad = aggregate(kind, costs, grads, probabilities, tau, alpha)
    for i in range(z.shape[0]):
        g[i] = grad[i]
    return value


@jit(inline=True)
def _dot(a, b):
    total = 0.0
    for i in range(a.shape[0]):
        total += a[i] * b[i]
    return total


@jit
def _evaluate(z, g, problem, state):
    """Objective and gradient at ``z``; counts the evaluation and keeps the best point."""
    value = plan_objective(z, g, problem)
    state.ints[I_NFEV] += 1
    finite = math.isfinite(value)
    for i in range(g.shape[0]):
        if not math.isfinite(g[i]):
            finite = False
    if finite and value < state.floats[F_BEST]:
        state.floats[F_BEST] = value
        for i in range(z.shape[0]):
            state.best[i] = z[i]
    return value if finite else math.nan


@jit
def _projected_gradient_norm(x, g, low, high):
    """Sup-norm of the projected gradient (L-BFGS-B's ``projgr``)."""
    norm = 0.0
    for i in range(x.shape[0]):
        gi = g[i]
        if gi < 0.0:
            if math.isfinite(high[i]):
                gi = max(x[i] - high[i], gi)
        elif math.isfinite(low[i]):
            gi = min(x[i] - low[i], gi)
        norm = max(norm, abs(gi))
    return norm


@jit
def _formt(sy, ss, theta, col, chol):
    """Upper Cholesky factor of ``T = theta SS + L D^-1 L^T`` into ``chol``; 0, or the
    failing column + 1 if T is not positive definite (``formt`` with ``dpofa``)."""
    for i in range(col):
        for j in range(i, col):
            total = 0.0
            for k in range(i):
                total += sy[i, k] * sy[j, k] / sy[k, k]
            chol[i, j] = total + theta * ss[i, j]
    for j in range(col):
        total = 0.0
        for k in range(j):
            t = chol[k, j]
            for i in range(k):
                t -= chol[i, k] * chol[i, j]
            t /= chol[k, k]
            chol[k, j] = t
            total += t * t
        rest = chol[j, j] - total
        if rest <= 0.0:
            return j + 1
        chol[j, j] = math.sqrt(rest)
    return 0


@jit
def _bmv(sy, chol, col, v, out):
    """``out (2 col,) = M v`` for the middle matrix ``M`` of the compact form (``bmv``)."""
    if col == 0:
        return
    out[col] = v[col]
    for i in range(1, col):
        total = 0.0
        for k in range(i):
            total += sy[i, k] * v[k] / sy[k, k]
        out[col + i] = v[col + i] + total
    for i in range(col):  # solve chol^T p2 = p2
        t = out[col + i]
        for k in range(i):
            t -= chol[k, i] * out[col + k]
        out[col + i] = t / chol[i, i]
    for i in range(col):
        out[i] = v[i] / math.sqrt(sy[i, i])
    for i in range(col - 1, -1, -1):  # solve chol p2 = p2
        t = out[col + i]
        for k in range(i + 1, col):
            t -= chol[i, k] * out[col + k]
        out[col + i] = t / chol[i, i]
    for i in range(col):
        out[i] = -out[i] / math.sqrt(sy[i, i])
    for i in range(col):
        total = 0.0
        for k in range(i + 1, col):
            total += sy[k, i] * out[col + k] / sy[i, i]
        out[i] += total


@jit(inline=True)
def _w_row(state, col, theta, k, out):
    """Row ``k`` of ``W = [Y, theta S]`` in age order into ``out (2 col,)``."""
    m = state.s.shape[0]
    head = state.ints[I_HEAD]
    for j in range(col):
        slot = (head + j) % m
        out[j] = state.y[slot, k]
        out[col + j] = theta * state.s[slot, k]


@jit(inline=True)
def _view(state):
    """``(x, g, low, high, col, theta)`` of a :class:`State`."""
    return state.x, state.g, state.low, state.high, state.ints[I_COL], state.floats[F_THETA]


@jit
def _cauchy(state, xcp, c, free):
    """The generalized Cauchy point from ``state.x`` into ``xcp (n,)``, ``c (2m,) =
    W^T (xcp - x)``, and ``free (n,)`` True where the variable is free at it (``cauchy``).
    Returns False if the middle matrix is singular (the caller drops the memory)."""
    x, g, low, high, col, theta = _view(state)
    n, col2 = x.shape[0], 2 * col
    for i in range(n):
        xcp[i] = x[i]
    for j in range(col2):
        c[j] = 0.0
    if _projected_gradient_norm(x, g, low, high) <= 0.0:
        for i in range(n):
            free[i] = True
        return True
    d = np.zeros(n)
    t = np.empty(n)
    order = np.empty(n, dtype=np.int64)
    p = np.zeros(col2)
    v = np.zeros(col2)
    wbp = np.zeros(col2)
    n_break = 0
    f1 = 0.0
    bounded = True
    any_free = False
    for i in range(n):
        neg = -g[i]
        at_low = math.isfinite(low[i]) and x[i] - low[i] <= 0.0
        at_high = math.isfinite(high[i]) and high[i] - x[i] <= 0.0
        fixed = low[i] == high[i]
        active = fixed or (at_low and neg <= 0.0) or (at_high and neg >= 0.0)
        free[i] = not active
        if active or neg == 0.0:
            continue
        d[i] = neg
        f1 -= neg * neg
        _w_row(state, col, 1.0, i, wbp)
        for j in range(col):
            p[j] += wbp[j] * neg
            p[col + j] += wbp[col + j] * neg
        if neg < 0.0 and math.isfinite(low[i]):
            t[n_break] = (x[i] - low[i]) / (-neg)
            order[n_break] = i
            n_break += 1
        elif neg > 0.0 and math.isfinite(high[i]):
            t[n_break] = (high[i] - x[i]) / neg
            order[n_break] = i
            n_break += 1
        else:
            any_free = True
            bounded = False
    for j in range(col):
        p[col + j] *= theta
    if n_break == 0 and not any_free:
        return True
    f2 = -theta * f1
    f2_org = f2
    if col > 0:
        _bmv(state.sy, state.chol, col, p, v)
        f2 -= _dot(v, p)
    dtm = -f1 / f2
    tsum = 0.0
    left = n_break
    tj = 0.0
    fixed_all = False
    while left > 0:
        best = 0  # the next breakpoint: the smallest t among the first `left` entries
        for q in range(1, left):
            if t[q] < t[best]:
                best = q
        tj0 = tj
        tj = t[best]
        ibp = order[best]
        t[best], order[best] = t[left - 1], order[left - 1]
        left -= 1
        dt = tj - tj0
        if dtm < dt:
            break
        tsum += dt
        dibp = d[ibp]
        d[ibp] = 0.0
        if dibp > 0.0:
            zibp = high[ibp] - x[ibp]
            xcp[ibp] = high[ibp]
        else:
            zibp = low[ibp] - x[ibp]
            xcp[ibp] = low[ibp]
        free[ibp] = False
        if left == 0 and n_break == n:
            dtm = dt
            fixed_all = True
            break
        dibp2 = dibp * dibp
        f1 = f1 + dt * f2 + dibp2 - theta * dibp * zibp
        f2 = f2 - theta * dibp2
        if col > 0:
            for j in range(col2):
                c[j] += dt * p[j]
            _w_row(state, col, theta, ibp, wbp)
            _bmv(state.sy, state.chol, col, wbp, v)
            wmc = _dot(c[:col2], v)
            wmp = _dot(p, v)
            wmw = _dot(wbp, v)
            for j in range(col2):
                p[j] -= dibp * wbp[j]
            f1 += dibp * wmc
            f2 += 2.0 * dibp * wmp - dibp2 * wmw
        f2 = max(EPS * f2_org, f2)
        if left > 0:
            dtm = -f1 / f2
        elif bounded:
            dtm = 0.0
        else:
            dtm = -f1 / f2
    if not fixed_all:
        if dtm <= 0.0:
            dtm = 0.0
        tsum += dtm
        for i in range(n):
            xcp[i] += tsum * d[i]
    if col > 0:
        for j in range(col2):
            c[j] += dtm * p[j]
    return True


@jit
def _solve_dense(a, b):
    """Solve ``a (k, k) x = b (k,)`` in place by Gaussian elimination with partial
    pivoting; ``b`` becomes ``x``. Returns False for a singular ``a``."""
    k = a.shape[0]
    for col in range(k):
        pivot = col
        for r in range(col + 1, k):
            if abs(a[r, col]) > abs(a[pivot, col]):
                pivot = r
        if a[pivot, col] == 0.0 or not math.isfinite(a[pivot, col]):
            return False
        if pivot != col:
            for c in range(k):
                a[col, c], a[pivot, c] = a[pivot, c], a[col, c]
            b[col], b[pivot] = b[pivot], b[col]
        for r in range(col + 1, k):
            factor = a[r, col] / a[col, col]
            if factor != 0.0:
                for c in range(col, k):
                    a[r, c] -= factor * a[col, c]
                b[r] -= factor * b[col]
    for r in range(k - 1, -1, -1):
        total = b[r]
        for c in range(r + 1, k):
            total -= a[r, c] * b[c]
        b[r] = total / a[r, r]
    return True


@jit(inline=True)
def _box_step(x, d, low, high, step):
    """The largest ``t <= step`` with ``x + t d`` within ``[low, high]`` for one
    coordinate (0 if ``x`` already lies on or past the bound that ``d`` points to)."""
    if d < 0.0 and math.isfinite(low):
        room = low - x
        if room >= 0.0:
            return 0.0
        if d * step < room:
            return room / d
    elif d > 0.0 and math.isfinite(high):
        room = high - x
        if room <= 0.0:
            return 0.0
        if d * step > room:
            return room / d
    return step


@jit
def _subspace(state, xcp, c, free, z):
    """Subspace minimisation from the Cauchy point ``xcp`` over the ``free`` variables into
    ``z (n,)``: the reduced quasi-Newton step, projected onto the box, backtracked to the
    box if the projection is not a descent direction (``cmprlb`` + ``subsm``). Returns
    False if the reduced system is singular."""
    x, g, low, high, col, theta = _view(state)
    n, col2 = x.shape[0], 2 * col
    for i in range(n):
        z[i] = xcp[i]
    n_free = 0
    for i in range(n):
        if free[i]:
            n_free += 1
    if n_free == 0 or col == 0:
        return True
    index = np.empty(n_free, dtype=np.int64)
    q = 0
    for i in range(n):
        if free[i]:
            index[q] = i
            q += 1
    mc = np.zeros(col2)
    _bmv(state.sy, state.chol, col, c, mc)
    rows = np.empty((n_free, col2))
    r = np.empty(n_free)
    for q in range(n_free):
        k = index[q]
        _w_row(state, col, theta, k, rows[q])
        r[q] = -theta * (xcp[k] - x[k]) - g[k] + _dot(rows[q], mc)
    # the reduced inverse: r / theta + Zw (M^-1 - Zw^T Zw / theta)^-1 Zw^T r / theta^2
    inner = np.zeros((col2, col2))
    for i in range(col):
        inner[i, i] = -state.sy[i, i]
        for j in range(col):
            if i > j:
                inner[col + i, j] = state.sy[i, j]
                inner[j, col + i] = state.sy[i, j]
            inner[col + i, col + j] = theta * state.ss[min(i, j), max(i, j)]
    rhs = np.zeros(col2)
    for q in range(n_free):  # inner is symmetric: its upper triangle, mirrored below
        for a in range(col2):
            rhs[a] += rows[q, a] * r[q]
            for b in range(a, col2):
                inner[a, b] -= rows[q, a] * rows[q, b] / theta
    for a in range(col2):
        for b in range(a):
            inner[a, b] = inner[b, a]
    if not _solve_dense(inner, rhs):
        return False
    d = np.empty(n_free)
    for q in range(n_free):
        d[q] = r[q] / theta + _dot(rows[q], rhs) / (theta * theta)
    # project the step onto the box (L-BFGS-B 3.0)
    touched = False
    for q in range(n_free):
        k = index[q]
        value = xcp[k] + d[q]
        if value <= low[k]:
            value = low[k]
            touched = True
        if value >= high[k]:
            value = high[k]
            touched = True
        z[k] = value
    if not touched:
        return True
    slope = 0.0
    for i in range(n):
        slope += (z[i] - x[i]) * g[i]
    if slope <= 0.0:
        return True
    # not a descent direction: the longest feasible step along d from the Cauchy point
    for i in range(n):
        z[i] = xcp[i]
    alpha = 1.0
    hit = -1
    for q in range(n_free):
        k = index[q]
        step = _box_step(z[k], d[q], low[k], high[k], alpha)
        if step < alpha:
            alpha = step
            hit = q
    if alpha < 1.0 and hit >= 0:
        k = index[hit]
        z[k] = high[k] if d[hit] > 0.0 else low[k]
        d[hit] = 0.0
    for q in range(n_free):
        z[index[q]] += alpha * d[q]
    return True


@jit(inline=True)
def _cubic(a, f_a, d_a, b, f_b, d_b, clamp):
    """``(theta, gamma >= 0)`` of the cubic through ``(a, f_a, f'_a)`` and ``(b, f_b, f'_b)``
    (``dcstep``'s interpolation; ``clamp``: a negative discriminant counts as 0)."""
    theta = 3.0 * (f_a - f_b) / (b - a) + d_a + d_b
    s = max(abs(theta), abs(d_a), abs(d_b))
    disc = (theta / s) ** 2 - (d_a / s) * (d_b / s)
    return theta, s * math.sqrt(max(0.0, disc) if clamp else disc)


@jit
def _dcstep(stx, fx, dx, sty, fy, dy, stp, fp, dp, brackt, stpmin, stpmax):
    """One safeguarded step of the Moré-Thuente line search (MINPACK-2 ``dcstep``).
    Returns ``(stx, fx, dx, sty, fy, dy, stp, brackt)``."""
    sgnd = dp * (dx / abs(dx))
    if fp > fx:
        theta, gamma = _cubic(stx, fx, dx, stp, fp, dp, False)
        if stp < stx:
            gamma = -gamma
        p = (gamma - dx) + theta
        q = ((gamma - dx) + gamma) + dp
        stpc = stx + p / q * (stp - stx)
        stpq = stx + ((dx / ((fx - fp) / (stp - stx) + dx)) / 2.0) * (stp - stx)
        stpf = stpc if abs(stpc - stx) < abs(stpq - stx) else stpc + (stpq - stpc) / 2.0
        brackt = True
    elif sgnd < 0.0:
        theta, gamma = _cubic(stx, fx, dx, stp, fp, dp, False)
        if stp > stx:
            gamma = -gamma
        p = (gamma - dp) + theta
        q = ((gamma - dp) + gamma) + dx
        stpc = stp + p / q * (stx - stp)
        stpq = stp + (dp / (dp - dx)) * (stx - stp)
        stpf = stpc if abs(stpc - stp) > abs(stpq - stp) else stpq
        brackt = True
    elif abs(dp) < abs(dx):
        theta, gamma = _cubic(stx, fx, dx, stp, fp, dp, True)
        if stp > stx:
            gamma = -gamma
        p = (gamma - dp) + theta
        q = (gamma + (dx - dp)) + gamma
        r = p / q
        if r < 0.0 and gamma != 0.0:
            stpc = stp + r * (stx - stp)
        elif stp > stx:
            stpc = stpmax
        else:
            stpc = stpmin
        stpq = stp + (dp / (dp - dx)) * (stx - stp)
        if brackt:
            stpf = stpc if abs(stpc - stp) < abs(stpq - stp) else stpq
            if stp > stx:
                stpf = min(stp + 0.66 * (sty - stp), stpf)
            else:
                stpf = max(stp + 0.66 * (sty - stp), stpf)
        else:
            stpf = stpc if abs(stpc - stp) > abs(stpq - stp) else stpq
            stpf = max(stpmin, min(stpmax, stpf))
    elif brackt:
        theta, gamma = _cubic(sty, fy, dy, stp, fp, dp, False)
        if stp > sty:
            gamma = -gamma
        p = (gamma - dp) + theta
        q = ((gamma - dp) + gamma) + dy
        stpf = stp + p / q * (sty - stp)
    else:
        stpf = stpmax if stp > stx else stpmin
    if fp > fx:
        sty, fy, dy = stp, fp, dp
    else:
        if sgnd < 0.0:
            sty, fy, dy = stx, fx, dx
        stx, fx, dx = stp, fp, dp
    return stx, fx, dx, sty, fy, dy, stpf, brackt


@jit
def _line_search(state, z, direction, problem, maxls, first):
    """Moré-Thuente search along ``direction = z - x`` from ``state.x`` (``lnsrlb`` + ``dcsrch``,
    ``ftol = 1e-3``, ``gtol = 0.9``, ``xtol = 0.1``). On success the state's ``x``, ``g``
    and value are the accepted point's and it returns True; else they are left unchanged."""
    ftol, gtol, xtol = 1e-3, 0.9, 0.1
    x, low, high = state.x, state.low, state.high
    n = x.shape[0]
    stpmax = BIG
    constrained = False
    for i in range(n):
        if math.isfinite(low[i]) or math.isfinite(high[i]):
            constrained = True
    if constrained:
        if first:
            stpmax = 1.0
        else:
            for i in range(n):
                # a move within rounding of 0 (an iterate an ulp inside the bound it is held
                # at) bounds nothing: the trial points are clipped to the box below
                if abs(direction[i]) > 4.0 * EPS * abs(x[i]):
                    stpmax = _box_step(x[i], direction[i], low[i], high[i], stpmax)
        if 1.0 - 1e-12 <= stpmax < 1.0:
            stpmax = 1.0  # z lies in the box: a bound at 1 - rounding along d is at 1
    boxed = True
    for i in range(n):
        if not (math.isfinite(low[i]) and math.isfinite(high[i])):
            boxed = False
    stp = min(1.0, stpmax)
    if first and not boxed:
        stp = min(1.0 / math.sqrt(_dot(direction, direction)), stpmax)
    finit = state.floats[F_VALUE]
    ginit = _dot(state.g, direction)
    if not ginit < 0.0:
        return False
    trial = np.empty(n)
    gtrial = np.empty(n)
    gtest = ftol * ginit
    width = stpmax
    width1 = width / 0.5
    stx, fx, gx = 0.0, finit, ginit
    sty, fy, gy = 0.0, finit, ginit
    stmin, stmax = 0.0, stp + 4.0 * stp
    brackt = False
    stage = 1
    f = math.nan
    evaluation = 0
    for _ in range(2 * maxls):  # at most maxls evaluations; a repeated point costs none
        if evaluation == maxls:
            break
        same = evaluation > 0
        for i in range(n):
            # a step short of z can round past a bound by an ulp: the box is kept exactly
            value = z[i] if stp == 1.0 else min(max(x[i] + stp * direction[i], low[i]), high[i])
            same = same and value == trial[i]
            trial[i] = value
        if not same:  # the same point again (the search fell back to its best step): reuse
            f = _evaluate(trial, gtrial, problem, state)
            evaluation += 1
        if not math.isfinite(f):
            return False
        gd = _dot(gtrial, direction)
        ftest = finit + stp * gtest
        if stage == 1 and f <= ftest and gd >= 0.0:
            stage = 2
        done = (f <= ftest and abs(gd) <= gtol * (-ginit))  # convergence
        done = done or (brackt and (stp <= stmin or stp >= stmax))
        done = done or (brackt and stmax - stmin <= xtol * stmax)
        done = done or (stp == stpmax and f <= ftest and gd <= gtest)
        done = done or (stp == 0.0 and (f > ftest or gd >= gtest))
        if done:
            for i in range(n):
                x[i] = trial[i]
                state.g[i] = gtrial[i]
            state.floats[F_VALUE] = f
            return True
        if stage == 1 and f <= fx and f > ftest:
            stx, fxm, gxm, sty, fym, gym, stp, brackt = _dcstep(
                stx, fx - stx * gtest, gx - gtest, sty, fy - sty * gtest, gy - gtest,
                stp, f - stp * gtest, gd - gtest, brackt, stmin, stmax)
            fx, fy = fxm + stx * gtest, fym + sty * gtest
            gx, gy = gxm + gtest, gym + gtest
        else:
            stx, fx, gx, sty, fy, gy, stp, brackt = _dcstep(
                stx, fx, gx, sty, fy, gy, stp, f, gd, brackt, stmin, stmax)
        if brackt:
            if abs(sty - stx) >= 0.66 * width1:
                stp = stx + 0.5 * (sty - stx)
            width1 = width
            width = abs(sty - stx)
            stmin, stmax = min(stx, sty), max(stx, sty)
        else:
            stmin = stp + 1.1 * (stp - stx)
            stmax = stp + 4.0 * (stp - stx)
        stp = max(stp, 0.0)
        stp = min(stp, stpmax)
        if (brackt and (stp <= stmin or stp >= stmax)) or (brackt and stmax - stmin
                                                              <= xtol * stmax):
            stp = stx
    return False


@jit
def _reset_memory(state):
    state.ints[I_COL] = 0
    state.ints[I_HEAD] = 0
    state.floats[F_THETA] = 1.0


@jit
def _update_memory(state, step, grad_change):
    """Add the pair ``(s, y)`` to the memory and refactor (``matupd`` + ``formt``)."""
    m, n = state.s.shape
    col = state.ints[I_COL]
    head = state.ints[I_HEAD]
    if col < m:
        slot = (head + col) % m
        col += 1
    else:
        slot = head
        head = (head + 1) % m
        for i in range(m - 1):  # drop the oldest pair from sy and ss
            for j in range(m - 1):
                state.sy[i, j] = state.sy[i + 1, j + 1]
                state.ss[i, j] = state.ss[i + 1, j + 1]
    for i in range(n):
        state.s[slot, i] = step[i]
        state.y[slot, i] = grad_change[i]
    state.ints[I_COL] = col
    state.ints[I_HEAD] = head
    for j in range(col):
        older = (head + j) % m
        state.sy[col - 1, j] = _dot(step, state.y[older])
        state.ss[j, col - 1] = _dot(state.s[older], step)
    yy = _dot(grad_change, grad_change)
    state.floats[F_THETA] = yy / state.sy[col - 1, col - 1]
    return _formt(state.sy, state.ss, state.floats[F_THETA], col, state.chol) == 0


@jit
def start(x0, low, high, problem, maxcor):
    """A new :class:`State` at ``x0 (n,)`` clipped into ``[low, high]``, with its value
    and gradient evaluated (one evaluation)."""
    n = x0.shape[0]
    x = np.empty(n)
    for i in range(n):
        x[i] = min(max(x0[i], low[i]), high[i])
    state = State(x, np.zeros(n), low.copy(), high.copy(), np.zeros((maxcor, n)),
                  np.zeros((maxcor, n)), np.zeros((maxcor, maxcor)),
                  np.zeros((maxcor, maxcor)), np.zeros((maxcor, maxcor)), x.copy(),
                  np.zeros(5, dtype=np.int64), np.array([0.0, 1.0, math.inf, 0.0]))
    state.floats[F_VALUE] = _evaluate(x, state.g, problem, state)
    if not math.isfinite(state.floats[F_VALUE]):
        state.ints[I_STATUS] = NOT_FINITE
    return state


@jit
def iterate(state, problem, iterations, maxiter, maxfun, ftol, gtol, maxls):
    """Run at most ``iterations`` more iterations of the solve in ``state`` (stopping
    earlier by the rules of the module docstring). Returns the status (``STATUS``)."""
    n = state.x.shape[0]
    xcp = np.empty(n)
    c = np.empty(2 * state.s.shape[0])
    free = np.empty(n, dtype=np.bool_)
    z = np.empty(n)
    direction = np.empty(n)
    x_old = np.empty(n)
    g_old = np.empty(n)
    if state.ints[I_STATUS] == RUNNING and state.ints[I_ITER] == 0 and \
            _projected_gradient_norm(state.x, state.g, state.low, state.high) <= gtol:
        state.ints[I_STATUS] = CONVERGED_GRADIENT
    done = 0
    while state.ints[I_STATUS] == RUNNING and done < iterations:
        if not _cauchy(state, xcp, c, free) or not _subspace(state, xcp, c, free, z):
            _reset_memory(state)  # a singular system: steepest descent again
            continue
        for i in range(n):
            direction[i] = z[i] - state.x[i]
            x_old[i] = state.x[i]
            g_old[i] = state.g[i]
        f_old = state.floats[F_VALUE]
        if not _line_search(state, z, direction, problem, maxls,
                            state.ints[I_ITER] == 0):
            if state.ints[I_COL] == 0 or not math.isfinite(f_old):
                state.ints[I_ITER] += 1
                state.ints[I_STATUS] = LINE_SEARCH_FAILED
            else:
                _reset_memory(state)
            continue
        state.ints[I_ITER] += 1
        done += 1
        state.floats[F_PGNORM] = _projected_gradient_norm(state.x, state.g, state.low,
                                                          state.high)
        f = state.floats[F_VALUE]
        if state.floats[F_PGNORM] <= gtol:
            state.ints[I_STATUS] = CONVERGED_GRADIENT
        elif f_old - f <= ftol * max(abs(f_old), abs(f), 1.0):
            state.ints[I_STATUS] = CONVERGED_VALUE
        elif state.ints[I_ITER] >= maxiter:
            state.ints[I_STATUS] = MAX_ITERATIONS
        elif state.ints[I_NFEV] > maxfun:
            state.ints[I_STATUS] = MAX_EVALUATIONS
        if state.ints[I_STATUS] != RUNNING:
            break
        sy = 0.0
        gs_old = 0.0
        for i in range(n):
            direction[i] = state.x[i] - x_old[i]
            gs_old += g_old[i] * direction[i]
            g_old[i] = state.g[i] - g_old[i]
            sy += g_old[i] * direction[i]
        if sy > EPS * -gs_old and not _update_memory(state, direction, g_old):
            _reset_memory(state)
    return state.ints[I_STATUS]


@jit
def solve_plan(x0, candidates, thetas, weights, terminal_p, scales, kind, probabilities,
               smoothing, alpha, bound, memory, iterations, maxiter, maxfun, ftol, gtol, maxls):
    """One planning solve: the candidate plans ``(C, N)`` (the warm start first) clipped to
    ``[-bound, bound]`` [N] and costed, the aggregator's temperature fixed from the warm
    start's scenario costs (:func:`temperature`), then :func:`iterate` for at most
    ``iterations`` iterations from the best candidate.

    Returns:
        ``(problem, state, values (C,))``: the :class:`Problem`, the :class:`State` (go on
        with :func:`iterate`) and each candidate's objective (inf if not finite).
    """
    n_cand, n = candidates.shape
    n_scen = thetas.shape[0]
    clipped = np.empty((n_cand, n))
    for c in range(n_cand):
        for i in range(n):
            clipped[c, i] = min(max(candidates[c, i], -bound), bound)
    no_grad = np.zeros((0, 0))
    grads = np.zeros((n_scen, n))
    values = np.empty(n_cand)
    tau = 1.0
    for c in range(n_cand):
        costs = kernels.plan_costs(x0, clipped[c], thetas, weights, terminal_p, no_grad, scales)
        if c == 0:
            tau = temperature(costs, smoothing)
        value = aggregate(kind, costs, grads, probabilities, tau, alpha)[0]
        values[c] = value if math.isfinite(value) else math.inf
    best = 0
    for c in range(1, n_cand):
        if values[c] < values[best]:
            best = c
    problem = Problem(x0, thetas, weights, terminal_p, scales, grads, kind, probabilities, tau,
                      alpha)
    low = np.full(n, -bound)
    high = np.full(n, bound)
    state = start(clipped[best], low, high, problem, memory)
    iterate(state, problem, iterations, maxiter, maxfun, ftol, gtol, maxls)
    return problem, state, values


@jit
def plan_step(x0, warm, thetas, weights, terminal_p, gains, n_warm, scales, kind, probabilities,
              smoothing, alpha, bound, restarts, memory, maxiter, maxfun, ftol, gtol, maxls):
    """One MPC agent's planning step in one call: :func:`solve_plan` from the warm start
    ``warm (N,)`` (and, with ``restarts``, the constant plans ``+-bound`` [N]) to at most
    ``maxiter`` iterations, the warm start kept if the solve failed, and the next warm start
    (paper eq. 19: the plan shifted by one step, ending with the LQR law of ``gains (S, 4)``
    for the first ``n_warm`` scenarios, :func:`kernels.shifted_plan`; with no gains
    (shape ``(0, 4)``), ending with 0).

    Returns:
        ``(plan (N,), next_warm (N,), value, warm_value, iterations, evaluations, failed)``:
        ``failed`` when the warm start's or the solve's objective was not finite or the plan
        not finite (the plan is then the warm start clipped to the bounds, NaN as 0).
    """
    n = warm.shape[0]
    n_cand = 3 if restarts else 1
    candidates = np.empty((n_cand, n))
    for i in range(n):
        candidates[0, i] = warm[i]
        if restarts:
            candidates[1, i] = bound
            candidates[2, i] = -bound
    _, state, values = solve_plan(x0, candidates, thetas, weights, terminal_p, scales, kind,
                                  probabilities, smoothing, alpha, bound, memory, maxiter, maxiter,
                                  maxfun, ftol, gtol, maxls)
    warm_value = values[0]
    value = state.floats[F_BEST]
    failed = not math.isfinite(warm_value) or state.ints[I_STATUS] == NOT_FINITE
    if not math.isfinite(value):
        failed, value = True, warm_value
    plan = state.best.copy()
    for i in range(n):
        failed = failed or not math.isfinite(plan[i])
    if failed:  # the warm start within the bounds, NaN as 0
        for i in range(n):
            plan[i] = 0.0 if math.isnan(warm[i]) else min(max(warm[i], -bound), bound)
    if gains.shape[0] == 0:
        next_warm = np.empty(n)
        for i in range(n - 1):
            next_warm[i] = plan[i + 1]
        next_warm[n - 1] = 0.0
    else:
        next_warm = kernels.shifted_plan(x0, plan, thetas[:n_warm], weights, gains[:n_warm], bound)
    return (plan, next_warm, value, warm_value, state.ints[I_ITER], n_cand + state.ints[I_NFEV],
            failed)
