"""Particle filter over the hidden ``theta = (m, l)`` (paper Algorithm 1, lines 1-8).

Per update ``(x_{k-1}, u_{k-1}, x_k)``:

1. **Jitter** ``theta^- = theta^+ + e`` (line 6). Every particle moves by
   ``e = s (high - low) z`` (``z`` standard normal, ``s = jitter_std``, default 3e-5 of
   the prior width): a reflected random walk, which leaves the uniform prior invariant
   and keeps a collapsed cloud moving. The copies the last resampling made of a particle
   move further, by a Liu-West kernel step: with shrinkage ``a = jitter_shrinkage`` and
   the cloud's mean ``mu`` and covariance ``Sigma``, ``theta^- = mu + a (theta^+ - mu) + K z``,
   ``K K^T = (1 - a^2) Sigma + diag((s (high - low))^2)``. This keeps the cloud's mean and
   covariance, so the static theta's posterior is not widened (a fixed ``e`` of
   ``1e-3`` of the width already makes the posterior ~2x too wide after 100 steps), and
   moving only the copies leaves a cloud that learned nothing (a blind region) at the
   prior. Defaults ``a = 0.95``, ``s = 3e-5`` match the exact grid posterior (measured on
   5 trajectories x 8 seeds, 20-100 steps: mean error <= 0.49 posterior std, std ratio
   0.85-1.22; a floor of 1e-4 widens 100-step posteriors by up to 39 %; tested to 1 std
   and 35 % in ``tests/test_estimation_posterior.py``).
   ``jitter_shrinkage = 1`` turns the kernel step off. Moves are reflected at the prior
   box and clipped into it, so particles always stay in the support.
2. **Weight** (line 7) by ``log N(x_k; f(x_{k-1}, u_{k-1}, theta^-), sigma_w^2 I_4)``, in
   log space, normalised by a log-sum-exp.
   **Tempering.** An observation so informative that the ESS would drop below
   ``tempering_ess * N`` (default N/2; typical of the first transitions from rest, whose
   likelihood is a ridge far narrower than the particle spacing) is assimilated in stages
   ``x^{b_1}, x^{b_2 - b_1}, ...`` of the likelihood, each the largest step that keeps the
   ESS at ``tempering_ess * N``, with a resampling and a jitter move between stages (an SMC
   sampler bridging prior and posterior). The cloud thus spreads over the ridge instead of
   collapsing onto its few particles that happened to fall inside.
3. **Resample** (line 8) every step (``ess_threshold=None``, the paper) or when the ESS
   drops below ``ess_threshold * N``, with a scheme of :mod:`.resampling`.

**Degenerate steps.** If even the best particle's squared Mahalanobis residual
``d2 = ||x_k - f||^2 / sigma_w^2`` exceeds :data:`DEGENERACY_D2` (the chi-square(4)
quantile at ``1 - 1e-6``; e.g. theta outside the support, or the plant differs from the
model), the step is flagged ``degenerate`` and (a) the log-likelihoods are tempered by
``beta = DEGENERACY_D2 / min d2``, so the update is no sharper than one at the edge of
plausibility, (b) the cloud is resampled and (c) a fraction ``redraw_fraction`` of it is
redrawn from the prior so the filter can find a truth the cloud has left. Non-finite
predictions count as ``d2 = 1e300`` (:data:`~.kernels.D2_CAP`); the filter never produces NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.agents.estimation import kernels, regions
from riskmpc.agents.estimation.resampling import get_scheme
from riskmpc.envs.model import CartPoleModel


def _chi2_4_isf(p: float) -> float:
    """The chi-square(4) quantile with upper-tail mass ``p``: solves the closed-form
    survival function ``exp(-x/2) (1 + x/2) = p`` by Newton's method in log space (so an
    evaluation worker need not import scipy.stats)."""
    x = -2.0 * math.log(p)
    for _ in range(50):
        # g(x) = -x/2 + log(1 + x/2) - log p, g'(x) = -x / (2 (2 + x))
        step = (-0.5 * x + math.log1p(0.5 * x) - math.log(p)) / (-x / (2.0 * (2.0 + x)))
        x -= step
        if abs(step) < 1e-13 * x:
            break
    return x


DEGENERACY_D2 = _chi2_4_isf(1e-6)


@dataclass(frozen=True)
class FilterStep:
    """What one :meth:`ParticleFilter.update` did.

    Attributes:
        ess: effective sample size ``1 / sum w_i^2`` of the new weights, in ``[1, N]``.
        resampled: whether the cloud was resampled.
        degenerate: no particle explained the observation (see the module docstring).
        log_evidence: ``log p(x_k | x_{0:k-1}, u_{0:k-1})`` under the jittered cloud, finite.
        tempering: the exponent ``beta`` applied to the log-likelihoods in total (1 unless
            degenerate or the tempering stages were capped).
        stages: tempering stages of this update (1 when the ESS stayed high).
    """

    ess: float
    resampled: bool
    degenerate: bool
    log_evidence: float
    tempering: float = 1.0
    stages: int = 1


def _state(value: ArrayLike, name: str) -> list[float]:
    arr = np.asarray(value, dtype=float)
    values = arr.tolist() if arr.shape == (4,) else []
    if not values or not all(map(math.isfinite, values)):
        raise ValueError(f"{name} must be 4 finite numbers [m, m/s, rad, rad/s], got {value!r}")
    return values


def _force(value: ArrayLike) -> float:
    if type(value) is float and math.isfinite(value):
        return value
    arr = np.asarray(value, dtype=float)
    if arr.size != 1 or not math.isfinite(float(arr.reshape(-1)[0])):
        raise ValueError(f"u_prev must be one finite force [N], got {value!r}")
    return float(arr.reshape(()))


class ParticleFilter:
    """Sequential Bayesian estimator of ``theta = (m, l)`` (paper eq. (9), Algorithm 1).

    Args:
        model: the public model (dynamics, ``noise_std > 0``, prior box).
        n_particles: ``N_s`` (paper: 1000).
        rng: the ``numpy.random.Generator`` of every draw (prior, jitter, resampling).
        jitter_std: floor of the jitter std, relative to the prior width per axis.
        jitter_shrinkage: Liu-West ``a`` in ``(0, 1]``; 1 = plain fixed jitter.
        resampling: a key of :data:`~riskmpc.agents.estimation.RESAMPLING_SCHEMES`.
        ess_threshold: None = resample every step (paper); else resample when
            ``ESS < ess_threshold * N``, ``ess_threshold`` in ``(0, 1]``.
        redraw_fraction: share of the cloud redrawn from the prior on a degenerate step.
        tempering_ess: if one observation would drop the ESS below ``tempering_ess * N``,
            it is assimilated in up to ``max_stages`` tempered stages (see the module
            docstring); None = never.
        max_stages: cap on the tempering stages of one update.
    """

    def __init__(self, model: CartPoleModel, n_particles: int = 1000, *,
                 rng: np.random.Generator, jitter_std: float = 3e-5,
                 jitter_shrinkage: float = 0.95, resampling: str = "systematic",
                 ess_threshold: float | None = None, redraw_fraction: float = 0.05,
                 tempering_ess: float | None = 0.5, max_stages: int = 20) -> None:
        if not isinstance(model, CartPoleModel):
            raise ValueError(f"model must be a riskmpc.envs.CartPoleModel, got {type(model).__name__}")
        if model.noise_std == 0.0:
            raise ValueError("model.noise_std is 0: the transition likelihood is a Dirac and "
                             "a particle filter needs noise; build the model with noise_std > 0")
        if int(n_particles) != n_particles or n_particles < 2:
            raise ValueError(f"n_particles must be an integer >= 2, got {n_particles!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator, e.g. np.random.default_rng(seed)")
        if not (math.isfinite(jitter_std) and jitter_std >= 0.0):
            raise ValueError(f"jitter_std must be finite and >= 0, got {jitter_std!r}")
        if not 0.0 < jitter_shrinkage <= 1.0:
            raise ValueError(f"jitter_shrinkage must lie in (0, 1], got {jitter_shrinkage!r}")
        if ess_threshold is not None and not 0.0 < ess_threshold <= 1.0:
            raise ValueError(f"ess_threshold must be None or in (0, 1], got {ess_threshold!r}")
        if not 0.0 <= redraw_fraction <= 1.0:
            raise ValueError(f"redraw_fraction must lie in [0, 1], got {redraw_fraction!r}")
        if tempering_ess is not None and not 0.0 < tempering_ess < 1.0:
            raise ValueError(f"tempering_ess must be None or in (0, 1), got {tempering_ess!r}")
        if int(max_stages) != max_stages or max_stages < 1:
            raise ValueError(f"max_stages must be a positive integer, got {max_stages!r}")
        self.model = model
        self.n_particles = int(n_particles)
        self.jitter_std = float(jitter_std)
        self.jitter_shrinkage = float(jitter_shrinkage)
        self.resampling = resampling
        self._scheme = get_scheme(resampling)
        self.ess_threshold = ess_threshold
        self.redraw_fraction = float(redraw_fraction)
        self.tempering_ess, self.max_stages = tempering_ess, int(max_stages)
        self._low, self._high = model.prior_low, model.prior_high
        self._log_norm = -2.0 * math.log(2.0 * math.pi * model.noise_std ** 2)
        self._move_params = kernels.move_params(model, self.jitter_shrinkage,
                                                self.jitter_std * (self._high - self._low))
        self._uniform_w = np.full(self.n_particles, 1.0 / self.n_particles)
        self._uniform_log_w = np.full(self.n_particles, -math.log(self.n_particles))
        self._no_copies = np.zeros(self.n_particles, dtype=bool)
        for arr in (self._uniform_w, self._uniform_log_w, self._no_copies):
            arr.flags.writeable = False
        self.reset(rng)

    # --- state -------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Fresh equally weighted cloud from the uniform prior (Algorithm 1, line 2).

        ``rng`` replaces the filter's generator when given.
        """
        if rng is not None:
            if not isinstance(rng, np.random.Generator):
                raise ValueError("rng must be a numpy.random.Generator")
            self._rng = rng
        n = self.n_particles
        self._particles = self.model.sample_prior(self._rng, n)
        self._log_weights, self._weights = self._uniform_log_w, self._uniform_w
        self._mean: NDArray[np.float64] | None = None
        self._copies = self._no_copies
        self._last: FilterStep | None = None
        self._n_updates = 0
        self._n_degenerate = 0
        self._total_log_evidence = 0.0

    @property
    def particles(self) -> NDArray[np.float64]:
        """The cloud ``theta_i``, shape ``(N, 2)`` [kg, m] (read-only view)."""
        view = self._particles.view()
        view.flags.writeable = False
        return view

    @property
    def weights(self) -> NDArray[np.float64]:
        """Normalised weights ``(N,)`` (read-only view)."""
        view = self._weights.view()
        view.flags.writeable = False
        return view

    # --- Algorithm 1, lines 6-8 -------------------------------------------------------
    def update(self, x_prev: ArrayLike, u_prev: ArrayLike, x: ArrayLike) -> FilterStep:
        """Bayes update with the transition ``x_prev --u_prev--> x`` (paper eq. (9)).

        Args:
            x_prev, x: consecutive observed states ``(4,)`` [m, m/s, rad, rad/s].
            u_prev: the force applied in between [N].

        Raises:
            ValueError: on non-finite or mis-shaped input; the filter is left untouched.
        """
        x_prev, x = _state(x_prev, "x_prev"), _state(x, "x")
        u = _force(u_prev)
        n = self.n_particles
        particles, d2, d2_min = self._propose(self._particles, self._weights, self._copies,
                                              x_prev, u, x)
        log_prior_w = self._log_weights
        log_w, weights = np.empty(n), np.empty(n)
        degenerate = d2_min > DEGENERACY_D2
        beta = DEGENERACY_D2 / d2_min if degenerate else 1.0
        ess, log_sum = kernels.normalise(log_prior_w, d2, 1.0, log_w, weights)
        log_evidence = self._log_norm + log_sum
        stages = 1
        if degenerate:
            ess, _ = kernels.normalise(log_prior_w, d2, beta, log_w, weights)
        elif self.tempering_ess is not None and ess < self.tempering_ess * n:
            log_evidence = self._log_norm
            remaining = 1.0
            while True:  # bridge prior and posterior in steps of ESS = tempering_ess * N
                step = self._tempering_step(log_prior_w, d2, remaining, log_w, weights)
                ess, log_sum = kernels.normalise(log_prior_w, d2, step, log_w, weights)
                log_evidence += log_sum
                remaining -= step
                if remaining <= 0.0 or stages == self.max_stages:
                    break
                particles, copies = self._resample(particles, weights)
                particles, d2, _ = self._propose(particles, self._uniform_w, copies, x_prev, u, x)
                log_prior_w = self._uniform_log_w
                stages += 1
            beta = 1.0 - max(remaining, 0.0)
        ess = min(max(ess, 1.0), n)
        resampled = (degenerate or self.ess_threshold is None
                     or ess < self.ess_threshold * self.n_particles)
        copies = self._no_copies
        if resampled:
            particles, copies = self._resample(particles, weights)
            if degenerate:
                n_new = int(round(self.redraw_fraction * n))
                particles[:n_new] = self.model.sample_prior(self._rng, n_new)
                copies[:n_new] = False
            log_w, weights = self._uniform_log_w, self._uniform_w
        self._particles, self._log_weights, self._weights = particles, log_w, weights
        self._mean = None
        self._copies = copies
        self._n_updates += 1
        self._n_degenerate += int(degenerate)
        self._total_log_evidence += log_evidence
        self._last = FilterStep(ess=ess, resampled=bool(resampled), degenerate=bool(degenerate),
                                log_evidence=log_evidence, tempering=beta, stages=stages)
        return self._last

    def _propose(self, particles, weights, copies, x_prev, u, x):
        """Jittered cloud, its residuals ``d2 (N,)`` and their minimum (one kernel call)."""
        z = self._rng.standard_normal((self.n_particles, 2))
        return kernels.jitter_and_residuals(self._move_params, particles, weights, copies, z,
                                            x_prev, u, x)

    def _resample(self, particles, weights):
        """Offspring ``(N, 2)`` by the filter's scheme and which of them are copies ``(N,)``."""
        n = self.n_particles
        offspring, copies = np.empty((n, 2)), np.empty(n, dtype=bool)
        kernels.gather(particles, self._scheme(weights, n, self._rng), offspring, copies)
        return offspring, copies

    def _tempering_step(self, log_w, d2, remaining, out_log_w, out_w) -> float:
        """The largest exponent step ``<= remaining`` whose weights keep
        ``ESS >= tempering_ess * N`` (bisection, 12 halvings; at least ``remaining / 4096``)."""
        assert self.tempering_ess is not None, "called only when tempering is on"
        target = self.tempering_ess * self.n_particles
        if kernels.normalise(log_w, d2, remaining, out_log_w, out_w)[0] >= target:
            return remaining
        low, high = 0.0, remaining
        for _ in range(12):
            mid = 0.5 * (low + high)
            if kernels.normalise(log_w, d2, mid, out_log_w, out_w)[0] >= target:
                low = mid
            else:
                high = mid
        return max(low, remaining / 4096.0)

    # --- posterior summaries -----------------------------------------------------------
    def mean(self) -> NDArray[np.float64]:
        """Posterior mean ``(2,)`` [kg, m] (computed once per update)."""
        if self._mean is None:
            self._mean = kernels.weighted_moments(self._particles, self._weights)[0]
        return self._mean.copy()

    def covariance(self) -> NDArray[np.float64]:
        """Posterior covariance ``(2, 2)`` [kg^2, kg m; kg m, m^2] of the weighted cloud."""
        return kernels.weighted_moments(self._particles, self._weights)[1]

    def quantile(self, q: ArrayLike) -> NDArray[np.float64]:
        """Per-axis weighted quantiles: ``q`` of shape ``(...)`` gives ``(..., 2)`` [kg, m]."""
        return np.stack([regions.weighted_quantile(self._particles[:, d], self._weights, q)
                         for d in range(2)], axis=-1)

    def credible_region(self, level: float = regions.DEFAULT_LEVEL,
                        kind: str = "eti") -> regions.CredibleRegion:
        """:func:`~riskmpc.agents.estimation.credible_region` of the current cloud."""
        return regions.credible_region(self._particles, self._weights, level, kind,
                                       support=(self._low, self._high))

    def sample(self, k: int, rng: np.random.Generator) -> NDArray[np.float64]:
        """``k`` independent draws ``(k, 2)`` from the weighted cloud, using ``rng``."""
        if int(k) != k or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator")
        return self._particles[get_scheme("multinomial")(self._weights, int(k), rng)]

    def diagnostics(self) -> dict[str, Any]:
        """Last step's ``ess``, ``resampled``, ``degenerate``, ``log_evidence``,
        ``tempering``; totals ``n_updates``, ``n_degenerate``, ``total_log_evidence``;
        ``survivors`` (distinct particles kept by the last resampling: N minus its copies,
        a measure of impoverishment) and the posterior ``mean`` / ``std``."""
        last = self._last or FilterStep(float(self.n_particles), False, False, 0.0)
        return {"ess": last.ess, "resampled": last.resampled, "degenerate": last.degenerate,
                "log_evidence": last.log_evidence, "tempering": last.tempering,
                "n_updates": self._n_updates, "n_degenerate": self._n_degenerate,
                "total_log_evidence": self._total_log_evidence,
                "survivors": self.n_particles - int(np.count_nonzero(self._copies)),
                "mean": self.mean(), "std": np.sqrt(np.diag(self.covariance()))}
