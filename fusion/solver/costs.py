"""The GPS side of the three fusion costs, as functions of c(x) = x1 - x1_gps and of e(x).

They act on x1 only (the constrained camera positions, world frame) or on the scalar e, so each is a
few numpy lines, kept apart from the image term so that each cost reads like its equation:

- UBA, Eq. 1:   e_U(x) = e(x) + beta ||c(x)||^2                 -> ``SquaredGPSDistance(beta)``
- IBA, Eq. 2:   e_I(x) = gamma / (e_t - e(x)) + ||c(x)||^2     -> ``Barrier`` + ``SquaredGPSDistance(1)``
- EBA, Eq. 14:  c_alpha(x) = c(x) - alpha c(x*) = 0             -> ``PositionConstraint``

(UBA's term as a GTSAM factor, for GTSAM's own optimizers, is ``factors.gps_factor``.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SquaredGPSDistance:
    """weight ||c||^2 with its gradient and Gauss-Newton hessian over x1: UBA's GPS term of Eq. 1
    (weight beta) and IBA's objective term of Eq. 2 (weight 1)."""

    weight: float

    def value(self, c: np.ndarray) -> float:
        return self.weight * float(c @ c)

    def gradient(self, c: np.ndarray) -> np.ndarray:
        return 2.0 * self.weight * c  # 2 w P^T c, P = (I 0)

    def hessian_diagonal(self, c: np.ndarray) -> np.ndarray:
        return np.full_like(c, 2.0 * self.weight)  # 2 w P^T P


@dataclass(frozen=True)
class Barrier:
    """The penalty gamma / (e_t - e) of Eq. 2 and the scalars of its derivatives (Eq. 5, 6, 15)."""

    gamma: float
    e_t: float

    def value(self, e: float) -> float:
        return self.gamma / (self.e_t - e) if e < self.e_t else np.inf

    def gradient_scale(self, e: float) -> float:
        """gamma / (e_t - e)^2: d(barrier)/dx = gradient_scale * g (Eq. 5)."""
        return self.gamma / (self.e_t - e) ** 2

    def rank_one_scale(self, e: float) -> float:
        """sqrt(2 gamma / (e_t - e)^3): g~ = rank_one_scale * g, H_I = ... + g~ g~^T (Eq. 6, 15)."""
        return float(np.sqrt(2.0 * self.gamma / (self.e_t - e) ** 3))


@dataclass(frozen=True)
class PositionConstraint:
    """c_alpha(x) = c(x) - alpha c(x*) of Eq. 14; EBA drives alpha from 1 to 0."""

    c_star: np.ndarray  # c(x*)

    def __call__(self, c: np.ndarray, alpha: float) -> np.ndarray:
        return c - alpha * self.c_star
