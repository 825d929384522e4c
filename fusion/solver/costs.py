"""The GPS side of the three fusion costs, as functions of c(x) = x1 - x1_gps and of e(x).

They act on x1 only (the constrained camera positions, world frame) or on the scalar e, so each is a
few numpy lines, kept apart from the image term so that each cost reads like its equation:

- UBA, Eq. 1:   e_U(x) = e(x) + beta ||c(x)||^2                 -> ``SquaredGPSDistance(beta)``
- IBA, Eq. 2:   e_I(x) = gamma / (e_t - e(x)) + ||c(x)||^2     -> ``Barrier`` + ``SquaredGPSDistance(1)``
- EBA, Eq. 14:  c_alpha(x) = c(x) - alpha c(x*) = 0             -> ``PositionConstraint``

(UBA's term as a GTSAM factor, for GTSAM's own optimizers, is ``factors.gps_factor``.)

Beyond the paper: with a GPS error correlated in time (``GaussMarkovGPS``, a bias state), the GPS
term of UBA and IBA becomes c^T Q c, Q the error's precision over the GPS keys.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import InvalidProblemError


@dataclass(frozen=True)
class GaussMarkovGPS:
    """A GPS error that is a first-order Gauss-Markov process in time, correlation time ``tau`` (s):
    a bias state b_i = phi_i b_(i-1) + w_i, phi_i = exp(-(t_i - t_(i-1)) / tau), of stationary
    variance sigma^2. Taking each GPS key's offset c_i for its bias and eliminating the bias states
    gives sigma^2 times the error's negative log-likelihood,
        c^T Q c = ||c_1||^2 + sum_i ||c_i - phi_i c_(i-1)||^2 / (1 - phi_i^2)   (keys in time order):
    a deviation from the GPS that is smooth over tau costs little, one that jumps costs much.
    (The white part of a receiver's error is left out: it would make Q dense; the Gauss-Markov part
    alone keeps Q tridiagonal over time, so the term couples only consecutive GPS keys.)"""

    tau: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.tau) and self.tau > 0):
            raise InvalidProblemError(f"the GPS bias correlation time must be > 0 s, got {self.tau!r}")

    def precision(self, times: np.ndarray) -> sp.csr_matrix:
        """Q over c stacked per key (3 per key, keys in the order of ``times``, which must differ)."""
        times = np.asarray(times, float)
        order = np.argsort(times, kind="stable")
        dt = np.diff(times[order])
        if not np.all(np.isfinite(times)) or np.any(dt <= 0):
            raise InvalidProblemError("the GPS keys' times must be finite and all different")
        phi = np.exp(-dt / self.tau)
        scale = 1.0 / np.sqrt(1.0 - phi**2)
        n = len(times)
        # the whitening W (rows: the innovations), keys in time order; then back to the given order
        W = sp.diags([np.r_[1.0, scale], -phi * scale], [0, -1], shape=(n, n), format="csr")
        P = sp.csr_matrix((np.ones(n), (np.arange(n), order)), shape=(n, n))  # c_sorted = P c
        Q = (P.T @ (W.T @ W) @ P).tocsr()
        return sp.kron(Q, sp.identity(3), format="csr")


@dataclass(frozen=True)
class SquaredGPSDistance:
    """weight ||c||^2 with its gradient and Gauss-Newton hessian over x1: UBA's GPS term of Eq. 1
    (weight beta) and IBA's objective term of Eq. 2 (weight 1); weight c^T Q c with a ``precision`` Q
    (``GaussMarkovGPS``), whose off-diagonal part couples the GPS keys (``hessian_off_diagonal``)."""

    weight: float
    precision: sp.csr_matrix | None = None  # None: Q = I, the paper's term

    def value(self, c: np.ndarray) -> float:
        if self.precision is None:
            return self.weight * float(c @ c)
        return self.weight * float(c @ (self.precision @ c))

    def gradient(self, c: np.ndarray) -> np.ndarray:
        if self.precision is None:
            return 2.0 * self.weight * c  # 2 w P^T c, P = (I 0)
        return 2.0 * self.weight * (self.precision @ c)

    def hessian_diagonal(self, c: np.ndarray) -> np.ndarray:
        if self.precision is None:
            return np.full_like(c, 2.0 * self.weight)  # 2 w P^T P
        return 2.0 * self.weight * self.precision.diagonal()

    def hessian_off_diagonal(self) -> sp.csr_matrix | None:
        """2 w (Q - diag(Q)) over x1, or None if the term is diagonal."""
        if self.precision is None:
            return None
        off = (2.0 * self.weight * (self.precision - sp.diags(self.precision.diagonal()))).tocsr()
        off.eliminate_zeros()
        return off if off.nnz else None  # a diagonal Q (``axis_weights``) adds nothing to H's pattern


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
