"""SciPy's L-BFGS-B, driven without the ``minimize`` wrapper.

``scipy.optimize.minimize(method="L-BFGS-B")`` wraps the L-BFGS-B routine in bound
validation, a ``ScalarFunction`` and an ``OptimizeResult`` with an inverse-Hessian
operator: a fixed cost per call and per evaluation that matters when the objective itself
is cheap, as the planner's is at small horizons (``benchmarks/bench_mpc.py --preset paper
--lbfgsb`` compares the two drivers on the planner; docs/performance.md has the numbers).
:func:`minimize_lbfgsb` calls the very same routine
(``scipy.optimize._lbfgsb.setulb``) in the loop ``minimize`` runs, with the same
evaluation caching and stopping rules, so its iterates, evaluation counts and result are
bit-identical to ``minimize``'s (``tests/test_mpc_lbfgsb.py``). The routine is private
SciPy API: if its signature is not the one known here (SciPy >= 1.15), the function
falls back to ``minimize`` itself.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import Bounds, minimize

try:
    from scipy.optimize import _lbfgsb
except ImportError:  # pragma: no cover - a SciPy without the module: use minimize
    _lbfgsb = None

_SIGNATURE = "setulb(m,x,l,u,nbd,f,g,factr,pgtol,wa,iwa,task,lsave,isave,dsave,maxls,ln_task)"
#: Whether the direct driver is used (else every call goes through ``minimize``).
DIRECT = _lbfgsb is not None and (getattr(_lbfgsb.setulb, "__doc__", "") or "").startswith(_SIGNATURE)
_FG, _NEW_X, _STOP = 3, 1, 5  # setulb task codes: evaluate, new iterate, stop

Objective = Callable[[NDArray[np.float64]], tuple[float, NDArray[np.float64]]]


def minimize_lbfgsb(fun: Objective, x0: NDArray[np.float64], low: NDArray[np.float64],
                    high: NDArray[np.float64], *, maxiter: int, maxfun: int, ftol: float,
                    gtol: float, callback: Callable[[], None] | None = None,
                    maxcor: int = 10, maxls: int = 20) -> tuple[NDArray[np.float64], int, int]:
    """Minimise ``fun`` over the box ``[low, high]`` from ``x0``.

    Args:
        fun: ``x (n,) -> (value, gradient (n,))``.
        x0: start ``(n,)``, clipped into the box.
        low, high: bounds ``(n,)``; ``-inf`` / ``inf`` for an unbounded side.
        maxiter, maxfun, ftol, gtol, maxcor, maxls: as in ``minimize``'s L-BFGS-B options.
        callback: called without arguments after each iteration.

    Returns:
        ``(x (n,), iterations, evaluations)``. Exceptions of ``fun`` propagate.
    """
    if not DIRECT:
        result = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=Bounds(low, high),
                          callback=None if callback is None else (lambda *_: callback()),
                          options={"maxiter": maxiter, "maxfun": maxfun, "ftol": ftol,
                                   "gtol": gtol, "maxcor": maxcor, "maxls": maxls})
        return result.x, int(result.nit), int(result.nfev)
    n = x0.shape[0]
    low_finite, high_finite = np.isfinite(low), np.isfinite(high)
    nbd = np.where(low_finite, np.where(high_finite, 2, 1), np.where(high_finite, 3, 0))
    nbd = nbd.astype(np.int32)
    lower = np.where(low_finite, low, 0.0)
    upper = np.where(high_finite, high, 0.0)
    x = np.clip(np.asarray(x0, dtype=np.float64), low, high)
    m = maxcor
    wa = np.zeros(2 * m * n + 5 * n + 11 * m * m + 8 * m)
    iwa = np.zeros(3 * n, dtype=np.int32)
    task, ln_task = np.zeros(2, dtype=np.int32), np.zeros(2, dtype=np.int32)
    lsave, isave = np.zeros(4, dtype=np.int32), np.zeros(44, dtype=np.int32)
    dsave = np.zeros(29)
    factr = ftol / np.finfo(float).eps
    evaluations = iterations = 0

    def evaluate(at: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        nonlocal evaluations
        evaluations += 1
        value, grad = fun(at.copy())
        return float(value), np.array(grad, dtype=np.float64).reshape(n)

    evaluated_at = x.copy()  # like minimize's ScalarFunction: evaluate x0 first, then cache
    f, g = evaluate(evaluated_at)
    while True:
        _lbfgsb.setulb(m, x, lower, upper, nbd, f, g.copy(), factr, gtol, wa, iwa, task,
                       lsave, isave, dsave, maxls, ln_task)
        if task[0] == _FG:
            if not np.array_equal(x, evaluated_at):
                evaluated_at = x.copy()
                f, g = evaluate(evaluated_at)
        elif task[0] == _NEW_X:
            iterations += 1
            if callback is not None:
                callback()
            if iterations >= maxiter:
                task[0], task[1] = _STOP, 504
            elif evaluations > maxfun:
                task[0], task[1] = _STOP, 502
        else:
            break
    return x, iterations, evaluations
