"""Compiled planning kernels: scenario costs of a force plan and their exact gradients.

For a plan ``u (N,)`` [N] from the state ``x0 (4,)`` and parameter scenarios
``thetas (S, 2)`` [kg, m], :func:`plan_costs` rolls the paper's RK4 cart-pole forward
once per scenario (noise-free: the expectation over w is approximated by certainty
equivalence, w = 0) and returns the planning cost of every scenario,

    J_s(u) = sum_{i<N} l(x_i, u_i) + V_f(x_N; theta_s),                      (paper eq. 2)

and, by reverse-mode differentiation (the discrete adjoint) through every RK4 stage,
the exact gradients ``dJ_s/du (S, N)``. The accelerations are
:func:`riskmpc.envs.dynamics.accelerations` itself, compiled by numba; only their
partial derivatives are written here (tested against finite differences).

The planning stage cost ``l`` is the paper's ``(x - x_ref)^T Q (x - x_ref) + R u^2`` plus a
soft angle-constraint penalty ``w_lim * max(0, |q| - q_lim)^2`` and, on a finite track, a
soft track penalty ``w_track * max(0, |p| - p_lim)^2``; the terminal cost is

    V_f(x) = (x - x_ref)^T Q_f (x - x_ref) + w_e * (e(x) - 1)^2
             + (x - x_ref)^T P_s (x - x_ref) + (the same two soft penalties),

with ``e = l q_dot^2 / (2 g) - cos q`` the pole's energy normalised by ``m g l`` (1 upright
at rest) and ``P_s (S, 4, 4)`` an optional per-scenario quadratic (an LQR cost-to-go).
All weights travel in one array ``weights`` laid out as the ``W_*`` indices below.
"""

from __future__ import annotations

import math

import numpy as np

from riskmpc import trig
from riskmpc.envs import dynamics
from riskmpc.jit import jit

W_Q = 0          # 4 entries: diagonal of Q
W_R = 4          # R
W_REF = 5        # 4 entries: x_ref of the planning cost
W_QLIM = 9       # q_lim [rad]: the soft angle constraint starts here
W_LIM = 10       # w_lim: penalty weight of |q| beyond q_lim
W_ENERGY = 11    # w_e: terminal energy-shaping weight
W_CART = 12      # M [kg]
W_GRAV = 13      # g [m/s^2]
W_DT = 14        # dt [s]
W_QF = 15        # 4 entries: diagonal of the terminal state weight Q_f
W_PLIM = 19      # p_lim [m]: the soft track constraint starts here
W_TRACK = 20     # w_track: penalty weight of |p| beyond p_lim (0: no track)
N_WEIGHTS = 21

_acc = jit(inline=True)(dynamics.accelerations)


@jit(inline=True)
def _acc_partials(a, b, u, s, c, qd, m, l, M, g):
    """The partials of the accelerations ``(a, b)`` of
    :func:`riskmpc.envs.dynamics.accelerations` (their one formula, compiled, evaluated at
    ``(u, sin q = s, cos q = c, q_dot)``) w.r.t. ``(q, q_dot, u)``; ``den`` is that
    formula's denominator."""
    den = M + m * s * s
    dden = 2.0 * m * s * c
    a_q = (m * (c * l * qd * qd + g * (c * c - s * s)) - a * dden) / den
    a_qd = 2.0 * m * s * l * qd / den
    a_u = 1.0 / den
    dnb = u * s - m * l * qd * qd * (c * c - s * s) - (M + m) * g * c
    b_q = (dnb / l - b * dden) / den
    b_qd = -2.0 * m * qd * c * s / den
    b_u = -c / (l * den)
    return a_q, a_qd, a_u, b_q, b_qd, b_u


@jit
def _rk4_forward(x, u, m, l, M, g, dt, stages, k, out):
    """One RK4 step from ``x (4,)``; keeps the four stage states in ``stages (4, 8)``
    (columns 4-7: sin q, cos q and the two accelerations of the stage, reused by the
    adjoint).

    ``k (4, 4)`` is scratch for the stage rates; the next state goes to ``out (4,)``.
    """
    h = 0.5 * dt
    for j in range(4):
        if j == 0:
            for n in range(4):
                stages[0, n] = x[n]
        else:
            step = dt if j == 3 else h
            for n in range(4):
                stages[j, n] = x[n] + step * k[j - 1, n]
        sq = trig.sin(stages[j, 2])
        cq = trig.cos(stages[j, 2])
        stages[j, 4] = sq
        stages[j, 5] = cq
        qd = stages[j, 3]
        pdd, qdd = _acc(u, sq, cq, qd, m, l, M, g)
        stages[j, 6] = pdd
        stages[j, 7] = qdd
        k[j, 0] = stages[j, 1]
        k[j, 1] = pdd
        k[j, 2] = qd
        k[j, 3] = qdd
    for n in range(4):
        out[n] = x[n] + dt / 6.0 * (k[0, n] + 2.0 * k[1, n] + 2.0 * k[2, n] + k[3, n])


@jit
def _rk4_backward(xbar, u, m, l, M, g, dt, stages, kbar):
    """Adjoint of :func:`_rk4_forward`: ``xbar (4,)`` in = dJ/dx_next, out = dJ/dx; returns dJ/du.

    ``kbar (4, 4)`` is scratch for the adjoints of the stage rates.
    """
    h = 0.5 * dt
    coef = (dt / 6.0, dt / 3.0, dt / 3.0, dt / 6.0)
    for j in range(4):
        for n in range(4):
            kbar[j, n] = coef[j] * xbar[n]
    ubar = 0.0
    for j in range(3, -1, -1):
        a_q, a_qd, a_u, b_q, b_qd, b_u = _acc_partials(stages[j, 6], stages[j, 7], u,
                                                       stages[j, 4], stages[j, 5],
                                                       stages[j, 3], m, l, M, g)
        v0, v1, v2, v3 = kbar[j, 0], kbar[j, 1], kbar[j, 2], kbar[j, 3]
        ybar1 = v0
        ybar2 = v1 * a_q + v3 * b_q
        ybar3 = v2 + v1 * a_qd + v3 * b_qd
        ubar += v1 * a_u + v3 * b_u
        xbar[1] += ybar1
        xbar[2] += ybar2
        xbar[3] += ybar3
        if j > 0:
            step = dt if j == 3 else h
            kbar[j - 1, 1] += step * ybar1
            kbar[j - 1, 2] += step * ybar2
            kbar[j - 1, 3] += step * ybar3
    return ubar


@jit(inline=True)
def _state_cost(x, w, xbar, diag, a, b):
    """``a (x - x_ref)^T diag(w[diag:diag+4]) (x - x_ref) + b soft limits``; adds its
    gradient to ``xbar``."""
    cost = 0.0
    for n in range(4):
        d = x[n] - w[W_REF + n]
        cost += a * w[diag + n] * d * d
        xbar[n] += 2.0 * a * w[diag + n] * d
    over = abs(x[2]) - w[W_QLIM]
    if over > 0.0 and b != 0.0:
        cost += b * w[W_LIM] * over * over
        xbar[2] += 2.0 * b * w[W_LIM] * over * (1.0 if x[2] > 0.0 else -1.0)
    if w[W_TRACK] > 0.0 and b != 0.0:
        off = abs(x[0]) - w[W_PLIM]
        if off > 0.0:
            cost += b * w[W_TRACK] * off * off
            xbar[0] += 2.0 * b * w[W_TRACK] * off * (1.0 if x[0] > 0.0 else -1.0)
    return cost


@jit
def plan_costs(x0, u, thetas, weights, terminal_p, grad, scales):
    """Planning cost ``J_s`` of plan ``u (N,)`` from ``x0 (4,)`` for each ``thetas[s]``.

    Args:
        x0: (4,) [m, m/s, rad, rad/s]. u: (N,) [N]. thetas: (S, 2) [kg, m].
        weights: (N_WEIGHTS,) laid out as the module's ``W_*`` indices.
        terminal_p: (S, 4, 4) terminal quadratic per scenario (zeros: none).
        grad: (S, N) output, ``dJ_s/du_i``; or shape (0, 0) to skip the gradient.
        scales: (S, 2) ``(a_s, b_s)``: ``J_s = a_s * (its cost without the soft
            constraints) + b_s * (its soft-constraint penalties)``; ones: the plain cost.
            This is how cost and constraints are aggregated over scenarios apart.

    Returns:
        (S,) costs.
    """
    n_steps = u.shape[0]
    n_scen = thetas.shape[0]
    want_grad = grad.shape[0] > 0
    M, g, dt = weights[W_CART], weights[W_GRAV], weights[W_DT]
    costs = np.empty(n_scen)
    xs = np.empty((n_steps + 1, 4))
    stages = np.empty((n_steps, 4, 8))
    xbar = np.zeros(4)
    scratch = np.zeros(4)
    k = np.empty((4, 4))
    for s in range(n_scen):
        m, l = thetas[s, 0], thetas[s, 1]
        a, b = scales[s, 0], scales[s, 1]
        for n in range(4):
            xs[0, n] = x0[n]
        total = 0.0
        for i in range(n_steps):
            total += (_state_cost(xs[i], weights, scratch, W_Q, a, b)
                      + a * weights[W_R] * u[i] * u[i])
            _rk4_forward(xs[i], u[i], m, l, M, g, dt, stages[i], k, xs[i + 1])
        # terminal cost and its gradient dV_f/dx_N
        for n in range(4):
            xbar[n] = 0.0
        xn = xs[n_steps]
        total += _state_cost(xn, weights, xbar, W_QF, a, b)
        w_e = a * weights[W_ENERGY]
        if w_e > 0.0:
            e = l * xn[3] * xn[3] / (2.0 * g) - trig.cos(xn[2])
            total += w_e * (e - 1.0) ** 2
            xbar[2] += 2.0 * w_e * (e - 1.0) * trig.sin(xn[2])
            xbar[3] += 2.0 * w_e * (e - 1.0) * l * xn[3] / g
        for r in range(4):
            dr = xn[r] - weights[W_REF + r]
            for c in range(4):
                pab = a * terminal_p[s, r, c]
                if pab != 0.0:
                    total += pab * dr * (xn[c] - weights[W_REF + c])
                    xbar[r] += pab * (xn[c] - weights[W_REF + c])
                    xbar[c] += pab * dr
        costs[s] = total
        if not want_grad:
            continue
        for i in range(n_steps - 1, -1, -1):
            ubar = _rk4_backward(xbar, u[i], m, l, M, g, dt, stages[i], k)
            for n in range(4):
                scratch[n] = 0.0
            _state_cost(xs[i], weights, scratch, W_Q, a, b)
            for n in range(4):
                xbar[n] += scratch[n]
            grad[s, i] = ubar + 2.0 * a * weights[W_R] * u[i]
    return costs


@jit
def rollout(x0, u, theta, weights):
    """Predicted states ``(N + 1, 4)`` of plan ``u (N,)`` for one ``theta (2,)`` (w = 0)."""
    if x0.shape[0] != 4:  # checked here: numba's own shape error for xs[0] = x0 costs ~4 s of compile
        raise ValueError("rollout: x0 must have 4 entries")
    n_steps = u.shape[0]
    xs = np.empty((n_steps + 1, 4))
    stages = np.empty((4, 8))
    k = np.empty((4, 4))
    for n in range(4):
        xs[0, n] = x0[n]
    for i in range(n_steps):
        _rk4_forward(xs[i], u[i], theta[0], theta[1], weights[W_CART], weights[W_GRAV],
                     weights[W_DT], stages, k, xs[i + 1])
    return xs


@jit
def max_cart_positions(x0, u, thetas, weights):
    """``max_{i<=N} |p_i|`` [m] of plan ``u (N,)`` from ``x0 (4,)`` for each ``thetas (S, 2)``
    (w = 0, :func:`rollout`): how far each scenario's predicted cart goes, shape ``(S,)``."""
    out = np.empty(thetas.shape[0])
    for s in range(thetas.shape[0]):
        xs = rollout(x0, u, thetas[s], weights)
        out[s] = np.max(np.abs(xs[:, 0]))
    return out


@jit
def shifted_plan(x0, plan, thetas, weights, gains, bound):
    """Paper eq. 19's warm start ``(N,)``: ``plan (N,)`` shifted by one step, ending with the
    LQR law ``-K (x_N - x_ref)`` [N] of the mean scenario of ``thetas (S, 2)`` and the mean
    gain of ``gains (S, 4)`` at its predicted terminal state (:func:`rollout` from
    ``x0 (4,)``), clipped to ``[-bound, bound]`` (0 if not finite). Sums run in order."""
    n = plan.shape[0]
    out = np.empty(n)
    for i in range(n - 1):
        out[i] = plan[i + 1]
    n_scen = thetas.shape[0]
    theta = np.zeros(2)
    gain = np.zeros(4)
    for s in range(n_scen):
        theta[0] += thetas[s, 0]
        theta[1] += thetas[s, 1]
        for j in range(4):
            gain[j] += gains[s, j]
    theta /= n_scen
    gain /= n_scen
    x_n = rollout(x0, plan, theta, weights)[n]
    v_f = 0.0
    for j in range(4):
        v_f -= gain[j] * (x_n[j] - weights[W_REF + j])
    out[n - 1] = min(max(v_f, -bound), bound) if math.isfinite(v_f) else 0.0
    return out
