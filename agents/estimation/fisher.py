"""Identifiability diagnostic: Fisher information of theta along a trajectory (Section 4.2).

With Gaussian process noise ``w ~ N(0, sigma_w^2 I_4)`` the transition
``x_k = f(x_{k-1}, u_{k-1}, theta) + w`` carries the Fisher information

    I_k(theta) = J_k^T J_k / sigma_w^2,    J_k = d f(x_{k-1}, u_{k-1}, theta) / d theta  (4, 2),

and independent transitions add up. A zero (or tiny) eigenvalue of the sum means the data
seen so far cannot tell parameters apart along its eigenvector: the trajectory stays in a
blind region (the hanging pole at rest, where ``f`` does not depend on theta at all, is
one for both parameters). ``J`` is a central finite difference of ``model.step``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskmpc.envs.model import CartPoleModel


class FisherInformation:
    """Accumulated Fisher information ``sum_k I_k(theta)`` of ``theta = (m, l)``.

    Args:
        model: the public model (dynamics and ``noise_std > 0``).
        theta: where the sensitivities are evaluated, ``(2,)`` [kg, m]; default the centre
            of the prior box. :meth:`update` can override it per transition (e.g. with
            the current posterior mean).
    """

    def __init__(self, model: CartPoleModel, theta: ArrayLike | None = None) -> None:
        if model.noise_std == 0.0:
            raise ValueError("model.noise_std is 0: the Fisher information is infinite; "
                             "build the model with noise_std > 0")
        self.model = model
        centre = 0.5 * (model.prior_low + model.prior_high)
        self.theta = centre if theta is None else self._theta(theta)
        self._steps = 1e-6 * (model.prior_high - model.prior_low)
        self.reset()

    @staticmethod
    def _theta(theta: ArrayLike) -> NDArray[np.float64]:
        arr = np.asarray(theta, dtype=float)
        if arr.shape != (2,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ValueError(f"theta must be (m [kg], l [m]), finite and positive, got {theta!r}")
        return arr

    def reset(self) -> None:
        """Zero information (no transition seen)."""
        self.matrix = np.zeros((2, 2))
        self.n_updates = 0

    def sensitivity(self, x_prev: ArrayLike, u_prev: ArrayLike,
                    theta: ArrayLike | None = None) -> NDArray[np.float64]:
        """``J = d f / d theta`` of transitions from ``x_prev (..., 4)`` under forces
        ``u_prev (...)`` [N]: shape ``(..., 4, 2)`` [state units per kg, per m]."""
        theta = self.theta if theta is None else self._theta(theta)
        x = np.asarray(x_prev, dtype=float)
        u = np.asarray(u_prev, dtype=float)
        if x.shape[-1:] != (4,) or u.shape != x.shape[:-1] or not (
                np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            raise ValueError(f"x_prev must be finite with shape (..., 4) and u_prev finite with "
                             f"shape (...), got shapes {x.shape} and {u.shape}")
        offsets = np.concatenate([np.diag(self._steps), -np.diag(self._steps)])  # (4, 2)
        nxt = self.model.step(x[..., None, :], u[..., None], theta + offsets)  # (..., 4, 4)
        diff = (nxt[..., :2, :] - nxt[..., 2:, :]) / (2.0 * self._steps[:, None])
        return np.swapaxes(diff, -1, -2)

    def update(self, x_prev: ArrayLike, u_prev: ArrayLike, theta: ArrayLike | None = None) -> None:
        """Add the information of the transitions from ``x_prev (..., 4)`` under
        ``u_prev (...)`` [N] (one transition, or a whole trajectory at once)."""
        jac = self.sensitivity(x_prev, u_prev, theta).reshape(-1, 4, 2)
        self.matrix = self.matrix + np.einsum("tij,tik->jk", jac, jac) / self.model.noise_std ** 2
        self.n_updates += len(jac)

    @property
    def eigenvalues(self) -> NDArray[np.float64]:
        """Eigenvalues of the information matrix ``(2,)``, ascending."""
        return np.asarray(np.linalg.eigvalsh(self.matrix), dtype=np.float64)

    @property
    def least_informed_direction(self) -> NDArray[np.float64]:
        """Unit eigenvector ``(2,)`` of the smallest eigenvalue, sign fixed so its largest
        component is positive: the direction of theta the data pin down worst."""
        vec = np.linalg.eigh(self.matrix)[1][:, 0]
        return vec if vec[np.argmax(np.abs(vec))] > 0 else -vec

    @property
    def crlb_std(self) -> NDArray[np.float64]:
        """Cramer-Rao bound ``1 / sqrt(eigenvalues)`` ``(2,)`` on the std along the
        eigenvectors (smallest eigenvalue first; inf where there is no information)."""
        with np.errstate(divide="ignore"):
            return 1.0 / np.sqrt(np.maximum(self.eigenvalues, 0.0))
