"""Cart-pole dynamics of the paper (Section 7): one implementation, two evaluation paths.

State ``x = [p, p_dot, q, q_dot]`` in ``[m, m/s, rad, rad/s]``; ``q = 0`` is the pole
hanging down, ``q = pi`` upright, and ``q`` is never wrapped. Force ``u`` in N on the cart.
Hidden parameters ``theta = [m, l]``: pole mass [kg] and pole length [m] (a point mass at
the end of a massless rod).

The equations live once, in :func:`accelerations` and :func:`rk4_components`, written
over plain arithmetic so that the same source runs on NumPy arrays (the vectorised
:func:`derivatives` / :func:`rk4_step` used by the particle filter and the MPC), on Python
floats compiled (:func:`rk4_step_scalar`, the environment's step), on CasADi symbols (the
IPOPT peer) and inside compiled kernels: both take the math they are built from as
arguments (``sin``, ``cos``, and for :func:`rk4_components` the ``accelerations``
function itself), so a numba kernel passes its compiled copies
(``numba.njit(accelerations)``) and runs this very source, not a second copy.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc import trig
from riskmpc.jit import jit

T = TypeVar("T", float, np.ndarray)

STATE_DIM = 4
PARAM_DIM = 2


def accelerations(u: T, sin_q: T, cos_q: T, q_dot: T, m: T, l: T, cart_mass: float,
                  gravity: float) -> tuple[T, T]:
    """Cart and pole accelerations ``(p_ddot [m/s^2], q_ddot [rad/s^2])`` of the paper,
    for force ``u`` [N], ``sin q``, ``cos q``, ``q_dot`` [rad/s], pole mass ``m`` [kg],
    pole length ``l`` [m], cart mass [kg] and gravity [m/s^2]; any arithmetic type."""
    den = cart_mass + m * sin_q * sin_q
    p_ddot = (u + m * sin_q * (l * q_dot * q_dot + gravity * cos_q)) / den
    q_ddot = (-u * cos_q - m * l * q_dot * q_dot * cos_q * sin_q
              - (cart_mass + m) * gravity * sin_q) / (l * den)
    return p_ddot, q_ddot


Accelerations = Callable[[T, T, T, T, T, T, float, float], tuple[T, T]]


def rk4_components(p: T, p_dot: T, q: T, q_dot: T, u: T, m: T, l: T, dt: float,
                   cart_mass: float, gravity: float, sin: Callable[[T], T],
                   cos: Callable[[T], T], accelerations: Accelerations) -> tuple[T, T, T, T]:
    """One classical RK4 step of length ``dt`` [s] with ``u`` held constant (zero-order
    hold), from the state components ``p, p_dot, q, q_dot`` [m, m/s, rad, rad/s]; returns
    the next state's components.

    ``sin``, ``cos`` and ``accelerations`` (:func:`accelerations`, or a compiled copy of
    it) are what the step is computed with: NumPy's, ``math``'s, CasADi's or numba's.
    """

    def rates(pd: T, q_: T, qd: T) -> tuple[T, T, T, T]:
        pdd, qdd = accelerations(u, sin(q_), cos(q_), qd, m, l, cart_mass, gravity)
        return pd, pdd, qd, qdd

    h = 0.5 * dt
    a1, b1, c1, d1 = rates(p_dot, q, q_dot)
    a2, b2, c2, d2 = rates(p_dot + h * b1, q + h * c1, q_dot + h * d1)
    a3, b3, c3, d3 = rates(p_dot + h * b2, q + h * c2, q_dot + h * d2)
    a4, b4, c4, d4 = rates(p_dot + dt * b3, q + dt * c3, q_dot + dt * d3)
    s = dt / 6.0
    return (p + s * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            p_dot + s * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            q + s * (c1 + 2.0 * c2 + 2.0 * c3 + c4),
            q_dot + s * (d1 + 2.0 * d2 + 2.0 * d3 + d4))


def _split(x: ArrayLike, u: ArrayLike, theta: ArrayLike) -> tuple[np.ndarray, ...]:
    """``(p, p_dot, q, q_dot, u, m, l)`` as float arrays, each of its own batch shape."""
    xs = np.asarray(x, dtype=float)
    ths = np.asarray(theta, dtype=float)
    if xs.shape[-1:] != (STATE_DIM,):
        raise ValueError(f"x must have shape (..., 4), got {xs.shape}")
    if ths.shape[-1:] != (PARAM_DIM,):
        raise ValueError(f"theta must have shape (..., 2), got {ths.shape}")
    us = np.asarray(u, dtype=float)
    return xs[..., 0], xs[..., 1], xs[..., 2], xs[..., 3], us, ths[..., 0], ths[..., 1]


def derivatives(x: ArrayLike, u: ArrayLike, theta: ArrayLike, *, cart_mass: float = 1.0,
                gravity: float = 9.81) -> NDArray[np.float64]:
    """Continuous-time vector field ``f(x, u, theta)`` of the paper's cart-pole.

    Args:
        x: state, shape ``(..., 4)`` [m, m/s, rad, rad/s].
        u: force on the cart [N], shape broadcastable with ``x[..., 0]``.
        theta: ``[m, l]`` [kg, m], shape ``(..., 2)``, broadcastable with ``x``.
        cart_mass: M [kg]. gravity: g [m/s^2].

    Returns:
        ``dx/dt``, shape = the broadcast batch shape + ``(4,)``.
    """
    p, pd, q, qd, u, m, l = _split(x, u, theta)
    pdd, qdd = accelerations(u, np.sin(q), np.cos(q), qd, m, l, cart_mass, gravity)
    return np.stack(np.broadcast_arrays(pd, pdd, qd, qdd), axis=-1)


def rk4_step(x: ArrayLike, u: ArrayLike, theta: ArrayLike, dt: float, *,
             cart_mass: float = 1.0, gravity: float = 9.81) -> NDArray[np.float64]:
    """Noise-free discrete dynamics: one RK4 step of length ``dt`` [s], batched.

    Shapes as in :func:`derivatives`; leading batch dimensions of ``x``, ``u`` and
    ``theta`` broadcast (e.g. one state against 1000 particles ``theta: (1000, 2)``).
    """
    p, pd, q, qd, u, m, l = _split(x, u, theta)
    out = rk4_components(p, pd, q, qd, u, m, l, dt, cart_mass, gravity, np.sin, np.cos,
                         accelerations)
    return np.stack(np.broadcast_arrays(*out), axis=-1)


def rk4_step_scalar(x: tuple[float, float, float, float], u: float, m: float, l: float,
                    dt: float, cart_mass: float = 1.0,
                    gravity: float = 9.81) -> tuple[float, float, float, float]:
    """:func:`rk4_step` for one state (the environment's step): :func:`rk4_components`
    compiled with :mod:`riskmpc.trig`'s sin / cos, so the plant rounds the same way on every
    CPU and OS (libm's sin / cos differ with the CPU's FMA support)."""
    return _rk4_scalar(float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(u), float(m),
                       float(l), float(dt), float(cart_mass), float(gravity))


def mechanical_energy(x: ArrayLike, theta: ArrayLike, *, cart_mass: float = 1.0,
                      gravity: float = 9.81) -> NDArray[np.float64]:
    """Total mechanical energy [J] of the cart-pole, zero potential at the pivot height.

    ``E = (M + m) p_dot^2 / 2 + m l p_dot q_dot cos q + m l^2 q_dot^2 / 2 - m g l cos q``;
    conserved by the continuous dynamics when ``u = 0``. Shapes as in :func:`derivatives`.
    """
    _, pd, q, qd, _, m, l = _split(x, 0.0, theta)
    return (0.5 * (cart_mass + m) * pd ** 2 + m * l * pd * qd * np.cos(q)
            + 0.5 * m * l ** 2 * qd ** 2 - m * gravity * l * np.cos(q))


def upright_linearization(theta: ArrayLike, *, cart_mass: float = 1.0,
                          gravity: float = 9.81) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Continuous-time ``(A (4, 4), B (4,))`` of ``f`` at the upright ``x = [0, 0, pi, 0], u = 0``.

    Hand-derived: with ``q = pi + d``, ``sin q ~ -d`` and ``cos q ~ -1``.
    """
    m, l = (float(v) for v in np.asarray(theta, dtype=float))
    a = np.zeros((4, 4))
    a[0, 1] = a[2, 3] = 1.0
    a[1, 2] = m * gravity / cart_mass
    a[3, 2] = (cart_mass + m) * gravity / (l * cart_mass)
    b = np.array([0.0, 1.0 / cart_mass, 0.0, 1.0 / (l * cart_mass)])
    return a, b


_compiled_accelerations = jit(inline=True)(accelerations)
_compiled_rk4 = jit(inline=True)(rk4_components)


@jit
def _rk4_scalar(p, pd, q, qd, u, m, l, dt, cart_mass, gravity):
    return _compiled_rk4(p, pd, q, qd, u, m, l, dt, cart_mass, gravity, trig.sin, trig.cos,
                         _compiled_accelerations)


def load_step() -> None:
    """Load (once per source: compile) the compiled step of :func:`rk4_step_scalar` in this
    process now; the environment does at construction, so that no episode's first step
    pays for it (a harness times episodes)."""
    _rk4_scalar(0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.5, 0.05, 1.0, 9.81)
