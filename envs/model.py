"""What a controller may know (:class:`CartPoleModel`) and the hidden truth (:class:`CartPoleParams`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.envs import dynamics


def check_positive(name: str, value: float) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return value


def _interval(name: str, bounds: tuple[float, float]) -> tuple[float, float]:
    try:
        lo, hi = (float(b) for b in bounds)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high), got {bounds!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo <= 0.0:
        raise ValueError(f"{name} must be finite with a positive lower end, got {bounds!r}")
    if not lo < hi:
        raise ValueError(f"{name} is empty or inverted: low {lo} must be < high {hi}")
    return lo, hi


@dataclass(frozen=True)
class CartPoleParams:
    """The hidden physical parameters ``theta = (m, l)``.

    Attributes:
        mass: pole mass m [kg], > 0.
        length: pole length l [m], > 0.
    """

    mass: float
    length: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "mass", check_positive("mass", self.mass))
        object.__setattr__(self, "length", check_positive("length", self.length))

    def as_array(self) -> NDArray[np.float64]:
        """``theta`` as an array of shape ``(2,)``: ``[m, l]``."""
        return np.array([self.mass, self.length])


@dataclass(frozen=True)
class ParamSchedule:
    """Hidden parameters that change during an episode (e.g. a payload picked up).

    ``changes`` is a tuple of ``(time [s], CartPoleParams)`` pairs with strictly
    increasing times > 0: from the step whose start time ``k * dt`` reaches a pair's time
    on, the plant runs with its parameters. Build it with :meth:`parse`.
    """

    changes: tuple[tuple[float, CartPoleParams], ...]

    @classmethod
    def parse(cls, value: object) -> ParamSchedule:
        """From ``[(time [s], (m [kg], l [m])), ...]``; ``ValueError`` naming the bad entry."""
        if isinstance(value, ParamSchedule):
            return value
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise ValueError("param_schedule must be a list of (time [s], (m, l)) pairs, "
                             f"got {value!r}")
        changes: list[tuple[float, CartPoleParams]] = []
        for i, entry in enumerate(value):
            try:
                t, (m, l) = entry
                time_s = float(t)
                params = CartPoleParams(m, l)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"param_schedule[{i}] must be (time [s], (m [kg], l [m])), "
                                 f"got {entry!r}: {exc}") from None
            if isinstance(t, bool) or not math.isfinite(time_s) or time_s <= 0.0:
                raise ValueError(f"param_schedule[{i}]: the time must be a finite number of "
                                 f"seconds > 0, got {t!r}")
            if changes and time_s <= changes[-1][0]:
                raise ValueError(f"param_schedule[{i}]: times must increase strictly, "
                                 f"{time_s} follows {changes[-1][0]}")
            changes.append((time_s, params))
        if not changes:
            raise ValueError("param_schedule is empty; leave it out (None) for constant parameters")
        return cls(tuple(changes))

    def at(self, time_s: float) -> CartPoleParams | None:
        """The parameters in force at ``time_s`` [s], or None before the first change."""
        current = None
        for t, params in self.changes:
            if time_s + 1e-9 >= t:  # k * dt in floats: 50 * 0.05 may be 2.4999999
                current = params
        return current

    def theta_at(self, step: int, dt: float, initial: CartPoleParams) -> CartPoleParams:
        """The parameters in force during step ``step`` (0-based; from time ``step * dt``
        [s] to the next step): the last change at or before that time, else ``initial``.
        The one rule the env, the vector env and the oracle follow."""
        return self.at(step * dt) or initial

    def to_list(self) -> list[list[object]]:
        """Plain-JSON form ``[[time, [m, l]], ...]``."""
        return [[t, [p.mass, p.length]] for t, p in self.changes]


@dataclass(frozen=True)
class CartPoleModel:
    """The public model: known structure, constants, noise level, prior and cost.

    Everything a controller may use; agents are built from this object, never from the
    environment. The hidden ``theta = (m, l)`` is not here: only its prior support.

    Attributes:
        cart_mass: M [kg] (paper: 1.0).
        gravity: g [m/s^2] (paper: 9.81).
        dt: sampling time of the RK4 discretisation [s] (paper: 0.05).
        noise_std: sigma_w, std of the additive Gaussian process noise on each state
            component after every step (paper: 0.01).
        force_bound: |u| <= force_bound [N] (paper: 10); the env's ``force_limit``.
        track_limit: the cart's track, ``|p| <= track_limit`` [m], or None (the paper: an
            unbounded track). A controller may know it; leaving the track is counted
            as a violation by the env (and may end the episode, see the env's
            ``terminate_on_track_limit``).
        mass_bounds: prior support of m [kg] (uniform prior), default (0.05, 0.5).
        length_bounds: prior support of l [m], default (0.25, 1.0).
        state_weights: diagonal of Q (paper: 1, 0.1, 10, 0.1).
        control_weight: R (paper: 0.01).
        target: x* (paper: [0, 0, pi, 0], the upright).
    """

    cart_mass: float = 1.0
    gravity: float = 9.81
    dt: float = 0.05
    noise_std: float = 0.01
    force_bound: float = 10.0
    track_limit: float | None = None
    mass_bounds: tuple[float, float] = (0.05, 0.5)
    length_bounds: tuple[float, float] = (0.25, 1.0)
    state_weights: tuple[float, float, float, float] = (1.0, 0.1, 10.0, 0.1)
    control_weight: float = 0.01
    target: tuple[float, float, float, float] = field(default=(0.0, 0.0, math.pi, 0.0))

    def __post_init__(self) -> None:
        for name in ("cart_mass", "gravity", "dt", "force_bound"):
            object.__setattr__(self, name, check_positive(name, getattr(self, name)))
        if self.track_limit is not None:
            object.__setattr__(self, "track_limit", check_positive("track_limit", self.track_limit))
        noise = float(self.noise_std)
        if not math.isfinite(noise) or noise < 0.0:
            raise ValueError(f"noise_std must be finite and >= 0, got {self.noise_std!r}")
        object.__setattr__(self, "noise_std", noise)
        object.__setattr__(self, "mass_bounds", _interval("mass_bounds", self.mass_bounds))
        object.__setattr__(self, "length_bounds", _interval("length_bounds", self.length_bounds))
        weights = tuple(float(w) for w in self.state_weights)
        if len(weights) != 4 or any(not math.isfinite(w) or w < 0 for w in weights):
            raise ValueError(f"state_weights must be 4 finite values >= 0, got {self.state_weights!r}")
        object.__setattr__(self, "state_weights", weights)
        r = float(self.control_weight)
        if not math.isfinite(r) or r < 0:
            raise ValueError(f"control_weight must be finite and >= 0, got {self.control_weight!r}")
        object.__setattr__(self, "control_weight", r)
        target = tuple(float(t) for t in self.target)
        if len(target) != 4 or not all(math.isfinite(t) for t in target):
            raise ValueError(f"target must be 4 finite values, got {self.target!r}")
        object.__setattr__(self, "target", target)

    # --- prior ---------------------------------------------------------------------
    @property
    def prior_low(self) -> NDArray[np.float64]:
        """Lower corner of the prior support box, ``[m_min, l_min]``, shape ``(2,)``."""
        return np.array([self.mass_bounds[0], self.length_bounds[0]])

    @property
    def prior_high(self) -> NDArray[np.float64]:
        """Upper corner of the prior support box, ``[m_max, l_max]``, shape ``(2,)``."""
        return np.array([self.mass_bounds[1], self.length_bounds[1]])

    def in_support(self, theta: ArrayLike) -> NDArray[np.bool_]:
        """Whether ``theta (..., 2)`` lies in the closed prior box; shape ``(...)``."""
        theta = np.asarray(theta, dtype=float)
        return np.all((theta >= self.prior_low) & (theta <= self.prior_high), axis=-1)

    def sample_prior(self, rng: np.random.Generator, size: int | None = None) -> NDArray[np.float64]:
        """Draw ``theta`` uniformly from the prior box: shape ``(2,)`` or ``(size, 2)``."""
        shape = (2,) if size is None else (int(size), 2)
        return rng.uniform(self.prior_low, self.prior_high, size=shape)

    # --- dynamics and cost -----------------------------------------------------------
    def derivatives(self, x: ArrayLike, u: ArrayLike, theta: ArrayLike) -> NDArray[np.float64]:
        """Continuous-time ``f(x, u, theta)``; see :func:`riskmpc.envs.dynamics.derivatives`."""
        return dynamics.derivatives(x, u, theta, cart_mass=self.cart_mass, gravity=self.gravity)

    def step(self, x: ArrayLike, u: ArrayLike, theta: ArrayLike) -> NDArray[np.float64]:
        """Noise-free discrete step (RK4, ``dt``); batched as :func:`riskmpc.envs.dynamics.rk4_step`."""
        return dynamics.rk4_step(x, u, theta, self.dt, cart_mass=self.cart_mass,
                                 gravity=self.gravity)

    def step_scalar(self, x: tuple[float, float, float, float], u: float, mass: float,
                    length: float) -> tuple[float, float, float, float]:
        """:meth:`step` for one state in Python floats: the compiled, CPU-independent
        :func:`riskmpc.envs.dynamics.rk4_step_scalar` (the environment's plant)."""
        return dynamics.rk4_step_scalar(x, u, mass, length, self.dt, self.cart_mass, self.gravity)

    def _cost(self, p, p_dot, q, q_dot, u):
        return stage_cost_terms(p, p_dot, q, q_dot, u, self.state_weights, self.target,
                                self.control_weight)

    def stage_cost(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Paper's ``c(x, u) = (x - x*)^T Q (x - x*) + R u^2``; ``x: (..., 4)``, ``u: (...)``."""
        x = np.asarray(x, dtype=float)
        return self._cost(x[..., 0], x[..., 1], x[..., 2], x[..., 3], np.asarray(u, dtype=float))

    def stage_cost_scalar(self, x: tuple[float, float, float, float], u: float) -> float:
        """:meth:`stage_cost` for one state in Python floats (the environment's fast path)."""
        return self._cost(x[0], x[1], x[2], x[3], u)

    # --- constraints -------------------------------------------------------------------
    def violations(self, p: Any, q: Any) -> tuple[Any, Any]:
        """``(|q| > pi, |p| > track_limit)`` for cart positions ``p`` [m] and pole angles ``q``
        [rad], Python floats or arrays: the angle constraint and the track (always False
        without a track limit). What the env counts in ``info`` after every step."""
        return constraint_flags(p, q, self.track_bound)

    @property
    def track_bound(self) -> float:
        """``track_limit`` [m], or ``inf`` for the paper's unbounded track."""
        return math.inf if self.track_limit is None else self.track_limit


def constraint_flags(p: Any, q: Any, track_bound: float) -> tuple[Any, Any]:
    """``(|q| > pi, |p| > track_bound)``: the angle constraint and the track's
    (``track_bound = inf``: none), for any arithmetic type (floats, arrays, numba); the
    one source of :meth:`CartPoleModel.violations`."""
    return abs(q) > math.pi, abs(p) > track_bound


def stage_cost_terms(p: Any, p_dot: Any, q: Any, q_dot: Any, u: Any,
                     weights: tuple[float, float, float, float],
                     target: tuple[float, float, float, float], control_weight: float,
                     two: Any = 2) -> Any:
    """The paper's ``c(x, u) = (x - x*)^T Q (x - x*) + R u^2`` from the state components, the
    diagonal of Q (``weights``), ``x*`` (``target``) and R; any arithmetic type (Python
    floats, NumPy arrays, numba). The one source of :meth:`CartPoleModel.stage_cost`.

    ``two`` is the squares' exponent. Python's ``float ** 2`` is libm's ``pow(d, 2.0)``,
    which rounds differently from ``d * d`` in about one case in a thousand; a compiled
    kernel that must give the env's numbers bit for bit passes ``two = 2.0`` at run time,
    so that the compiler cannot fold the power into ``d * d`` and calls libm's ``pow`` too.
    """
    w, t = weights, target
    return (w[0] * (p - t[0]) ** two + w[1] * (p_dot - t[1]) ** two + w[2] * (q - t[2]) ** two
            + w[3] * (q_dot - t[3]) ** two + control_weight * u * u)
