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


@jit(inline=True)
def _stage(q, qd, u, m, l, M, g):
    """One RK4 stage's ``(sin q, cos q, p_ddot, q_ddot)`` at ``(q, q_dot)``."""
    sq = trig.sin(q)
    cq = trig.cos(q)
    pdd, qdd = _acc(u, sq, cq, qd, m, l, M, g)
    return sq, cq, pdd, qdd


@jit(inline=True)
def _rk4_forward(xs, i, u, m, l, M, g, dt, stages):
    """One RK4 step from ``xs[i] (4,)`` into ``xs[i + 1]``; keeps what the adjoint needs of
    its four stages in ``stages[i] (4, 5)``: q_dot, sin q, cos q and the two accelerations.

    Scalars and indexing only: an array view, or an array passed to a call, in these
    loops makes numba count references to it atomically, which cost as much as the
    arithmetic (about half of :func:`plan_costs`' time).
    """
    h = 0.5 * dt
    p, pd, q, qd = xs[i, 0], xs[i, 1], xs[i, 2], xs[i, 3]
    s1, c1, a1, b1 = _stage(q, qd, u, m, l, M, g)
    pd2, q2, qd2 = pd + h * a1, q + h * qd, qd + h * b1
    s2, c2, a2, b2 = _stage(q2, qd2, u, m, l, M, g)
    pd3, q3, qd3 = pd + h * a2, q + h * qd2, qd + h * b2
    s3, c3, a3, b3 = _stage(q3, qd3, u, m, l, M, g)
    pd4, q4, qd4 = pd + dt * a3, q + dt * qd3, qd + dt * b3
    s4, c4, a4, b4 = _stage(q4, qd4, u, m, l, M, g)
    stages[i, 0, 0], stages[i, 0, 1], stages[i, 0, 2] = qd, s1, c1
    stages[i, 0, 3], stages[i, 0, 4] = a1, b1
    stages[i, 1, 0], stages[i, 1, 1], stages[i, 1, 2] = qd2, s2, c2
    stages[i, 1, 3], stages[i, 1, 4] = a2, b2
    stages[i, 2, 0], stages[i, 2, 1], stages[i, 2, 2] = qd3, s3, c3
    stages[i, 2, 3], stages[i, 2, 4] = a3, b3
    stages[i, 3, 0], stages[i, 3, 1], stages[i, 3, 2] = qd4, s4, c4
    stages[i, 3, 3], stages[i, 3, 4] = a4, b4
    xs[i + 1, 0] = p + dt / 6.0 * (pd + 2.0 * pd2 + 2.0 * pd3 + pd4)
    xs[i + 1, 1] = pd + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    xs[i + 1, 2] = q + dt / 6.0 * (qd + 2.0 * qd2 + 2.0 * qd3 + qd4)
    xs[i + 1, 3] = qd + dt / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)


@jit(inline=True)
def _rk4_backward(x0, x1, x2, x3, u, m, l, M, g, dt, stages, i):
    """Adjoint of :func:`_rk4_forward` at step ``i``: ``(x0, x1, x2, x3)`` = dJ/dx_next in;
    returns ``(dJ/du, dJ/dx's p_dot, q and q_dot parts)`` (its p part is ``x0``)."""
    h = 0.5 * dt
    sixth, third = dt / 6.0, dt / 3.0
    e1, e2, e3 = x1, x2, x3  # the stage rates' adjoints start from dJ/dx_next
    ubar = 0.0
    add1 = add2 = add3 = 0.0
    for j in range(3, -1, -1):
        coef = sixth if j == 0 or j == 3 else third
        v0 = coef * x0
        if j == 3:
            v1, v2, v3 = coef * e1, coef * e2, coef * e3
        else:
            v1, v2, v3 = coef * e1 + add1, coef * e2 + add2, coef * e3 + add3
        a_q, a_qd, a_u, b_q, b_qd, b_u = _acc_partials(stages[i, j, 3], stages[i, j, 4], u,
                                                       stages[i, j, 1], stages[i, j, 2],
                                                       stages[i, j, 0], m, l, M, g)
        ybar1 = v0
        ybar2 = v1 * a_q + v3 * b_q
        ybar3 = v2 + v1 * a_qd + v3 * b_qd
        ubar += v1 * a_u + v3 * b_u
        x1 += ybar1
        x2 += ybar2
        x3 += ybar3
        if j > 0:
            step = dt if j == 3 else h
            add1, add2, add3 = step * ybar1, step * ybar2, step * ybar3
    return ubar, x1, x2, x3


@jit(inline=True)
def _state_cost(x0, x1, x2, x3, w0, w1, w2, w3, r0, r1, r2, r3, q_lim, w_lim, p_lim, w_track,
                a, b):
    """``a (x - x_ref)^T diag(w) (x - x_ref) + b soft limits`` and its gradient
    ``(cost, g0, g1, g2, g3)``, each g_n = 0 + the terms in the order they are summed."""
    d0, d1, d2, d3 = x0 - r0, x1 - r1, x2 - r2, x3 - r3
    cost = 0.0
    cost += a * w0 * d0 * d0
    cost += a * w1 * d1 * d1
    cost += a * w2 * d2 * d2
    cost += a * w3 * d3 * d3
    g0 = 0.0 + 2.0 * a * w0 * d0
    g1 = 0.0 + 2.0 * a * w1 * d1
    g2 = 0.0 + 2.0 * a * w2 * d2
    g3 = 0.0 + 2.0 * a * w3 * d3
    over = abs(x2) - q_lim
    if over > 0.0 and b != 0.0:
        cost += b * w_lim * over * over
        g2 += 2.0 * b * w_lim * over * (1.0 if x2 > 0.0 else -1.0)
    if w_track > 0.0 and b != 0.0:
        off = abs(x0) - p_lim
        if off > 0.0:
            cost += b * w_track * off * off
            g0 += 2.0 * b * w_track * off * (1.0 if x0 > 0.0 else -1.0)
    return cost, g0, g1, g2, g3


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
    q0, q1, q2, q3 = weights[W_Q], weights[W_Q + 1], weights[W_Q + 2], weights[W_Q + 3]
    f0, f1, f2, f3 = weights[W_QF], weights[W_QF + 1], weights[W_QF + 2], weights[W_QF + 3]
    r0, r1, r2, r3 = weights[W_REF], weights[W_REF + 1], weights[W_REF + 2], weights[W_REF + 3]
    q_lim, w_lim, p_lim, w_track = weights[W_QLIM], weights[W_LIM], weights[W_PLIM], weights[W_TRACK]
    w_r = weights[W_R]
    costs = np.empty(n_scen)
    xs = np.empty((n_steps + 1, 4))
    stages = np.empty((n_steps, 4, 5))
    xbar = np.zeros(4)
    for s in range(n_scen):
        m, l = thetas[s, 0], thetas[s, 1]
        a, b = scales[s, 0], scales[s, 1]
        for n in range(4):
            xs[0, n] = x0[n]
        total = 0.0
        for i in range(n_steps):
            cost = _state_cost(xs[i, 0], xs[i, 1], xs[i, 2], xs[i, 3], q0, q1, q2, q3,
                               r0, r1, r2, r3, q_lim, w_lim, p_lim, w_track, a, b)[0]
            total += cost + a * w_r * u[i] * u[i]
            _rk4_forward(xs, i, u[i], m, l, M, g, dt, stages)
        # terminal cost and its gradient dV_f/dx_N
        e0, e1, e2, e3 = xs[n_steps, 0], xs[n_steps, 1], xs[n_steps, 2], xs[n_steps, 3]
        cost, xbar[0], xbar[1], xbar[2], xbar[3] = _state_cost(
            e0, e1, e2, e3, f0, f1, f2, f3, r0, r1, r2, r3, q_lim, w_lim, p_lim, w_track, a, b)
        total += cost
        w_e = a * weights[W_ENERGY]
        if w_e > 0.0:
            e = l * e3 * e3 / (2.0 * g) - trig.cos(e2)
            total += w_e * (e - 1.0) ** 2
            xbar[2] += 2.0 * w_e * (e - 1.0) * trig.sin(e2)
            xbar[3] += 2.0 * w_e * (e - 1.0) * l * e3 / g
        for r in range(4):
            dr = xs[n_steps, r] - weights[W_REF + r]
            for c in range(4):
                pab = a * terminal_p[s, r, c]
                if pab != 0.0:
                    total += pab * dr * (xs[n_steps, c] - weights[W_REF + c])
                    xbar[r] += pab * (xs[n_steps, c] - weights[W_REF + c])
                    xbar[c] += pab * dr
        costs[s] = total
        if not want_grad:
            continue
        b0, b1, b2, b3 = xbar[0], xbar[1], xbar[2], xbar[3]
        for i in range(n_steps - 1, -1, -1):
            ubar, b1, b2, b3 = _rk4_backward(b0, b1, b2, b3, u[i], m, l, M, g, dt, stages, i)
            _, g0, g1, g2, g3 = _state_cost(xs[i, 0], xs[i, 1], xs[i, 2], xs[i, 3], q0, q1, q2,
                                            q3, r0, r1, r2, r3, q_lim, w_lim, p_lim, w_track, a, b)
            b0 += g0
            b1 += g1
            b2 += g2
            b3 += g3
            grad[s, i] = ubar + 2.0 * a * w_r * u[i]
    return costs


@jit
def rollout(x0, u, theta, weights):
    """Predicted states ``(N + 1, 4)`` of plan ``u (N,)`` for one ``theta (2,)`` (w = 0)."""
    if x0.shape[0] != 4:  # checked here: numba's own shape error for xs[0] = x0 costs ~4 s of compile
        raise ValueError("rollout: x0 must have 4 entries")
    n_steps = u.shape[0]
    xs = np.empty((n_steps + 1, 4))
    stages = np.empty((n_steps, 4, 5))
    for n in range(4):
        xs[0, n] = x0[n]
    for i in range(n_steps):
        _rk4_forward(xs, i, u[i], theta[0], theta[1], weights[W_CART], weights[W_GRAV],
                     weights[W_DT], stages)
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
