"""Normal equations of a bundle adjustment, solved by eliminating the 3D points (Schur complement).

The unknowns are split as in Triggs et al. (the paper's [14], used in Sec. 4.1):

    H = ( U   W )    U: "reduced" unknowns (poses, and any other variable that is not eliminated),
        ( W^T V )    V: 3x3 block-diagonal, one block per eliminated point,  W: block-sparse coupling.

``solve`` eliminates the point blocks, factorises the small dense reduced camera system once by
Cholesky and back-substitutes any number of right-hand sides: IBA needs two (Eq. 17), EBA 1 + 3 per
GPS key (Eq. 19). Nothing of the size of the whole window is ever dense.

H = 2 J^T J and g = 2 J^T E as in the paper (Sec. 3), for e(x) = ||E(x)||^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from ..errors import SingularSystemError


@dataclass(frozen=True)
class Step:
    """A vector over the unknowns, or several (a trailing axis): reduced part and point part."""

    reduced: np.ndarray  # (nr,) or (nr, k)
    points: np.ndarray  # (np, 3) or (np, 3, k)

    def __add__(self, other: "Step") -> "Step":
        return Step(self.reduced + other.reduced, self.points + other.points)

    def __sub__(self, other: "Step") -> "Step":
        return Step(self.reduced - other.reduced, self.points - other.points)

    def __mul__(self, s: float) -> "Step":
        return Step(self.reduced * s, self.points * s)

    __rmul__ = __mul__

    def __neg__(self) -> "Step":
        return Step(-self.reduced, -self.points)

    def dot(self, other: "Step") -> float:
        return float(self.reduced @ other.reduced + np.sum(self.points * other.points))

    def square(self) -> "Step":
        return Step(self.reduced**2, self.points**2)

    def column(self, i: int) -> "Step":
        return Step(self.reduced[:, i], self.points[:, :, i])

    def combine(self, coefficients: np.ndarray) -> "Step":
        """sum_i coefficients[i] * column(i) (Eq. 19: Delta_2^b c)."""
        return Step(self.reduced @ coefficients, self.points @ coefficients)

    @classmethod
    def zeros_like(cls, other: "Step") -> "Step":
        return cls(np.zeros_like(other.reduced), np.zeros_like(other.points))

    @classmethod
    def stack(cls, steps: list["Step"]) -> "Step":
        """Several steps as the columns of one multi-column Step."""
        return cls(np.stack([s.reduced for s in steps], 1), np.stack([s.points for s in steps], 2))


@dataclass(frozen=True)
class NormalEquations:
    """H = [[U, W], [W^T, V]] and g = (g_reduced, g_points)."""

    U: np.ndarray  # (nr, nr) dense
    W: sp.bsr_matrix  # (nr, 3 np), blocks of (h, 3): h reduced rows against one point
    V: np.ndarray  # (np, 3, 3)
    g: Step

    def __post_init__(self) -> None:
        if not isinstance(self.W, sp.bsr_matrix) or self.W.blocksize[1] != 3:
            object.__setattr__(self, "W", sp.bsr_matrix(self.W, blocksize=(1, 3)))

    @cached_property
    def _structure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First row of each W block, and the blocks grouped by point (order, pointers)."""
        W = self.W
        h = W.blocksize[0]
        block_row = h * np.repeat(np.arange(len(W.indptr) - 1), np.diff(W.indptr))
        by_point = np.argsort(W.indices, kind="stable")
        point_ptr = np.searchsorted(W.indices[by_point], np.arange(self.V.shape[0] + 1))
        return block_row, by_point, point_ptr

    def diagonal(self) -> Step:
        """diag(H), the LM damping pattern of Sec. 3.1."""
        return Step(np.diag(self.U).copy(), np.diagonal(self.V, axis1=1, axis2=2).copy())

    def times(self, x: Step) -> Step:
        """H x for one step (tests, and Eq. 21)."""
        Wx = self.W @ x.points.reshape(-1)
        WTx = (self.W.T @ x.reduced).reshape(-1, 3)
        return Step(self.U @ x.reduced + Wx, WTx + np.einsum("pij,pj->pi", self.V, x.points))

    def column(self, index: int) -> Step:
        """Column ``index`` of H, for a reduced unknown (H_21 of Eq. 19)."""
        W = self.W
        h = W.blocksize[0]
        row_block, offset = divmod(index, h)
        blocks = slice(W.indptr[row_block], W.indptr[row_block + 1])
        points = np.zeros((self.V.shape[0], 3))
        points[W.indices[blocks]] = W.data[blocks, offset, :]
        return Step(self.U[:, index].copy(), points)

    def solve(self, damping: Step, rhs: Step, frozen: np.ndarray | None = None) -> Step:
        """Solve (H + diag(damping)) X = rhs for one or several right-hand sides.

        ``frozen`` lists reduced unknowns held at 0 (their rows and columns are dropped: EBA's x1).
        Raises SingularSystemError if the damped system is not positive definite.
        """
        multi = rhs.reduced.ndim == 2
        bc = rhs.reduced if multi else rhs.reduced[:, None]
        bp = rhs.points if multi else rhs.points[:, :, None]
        block_row, by_point, point_ptr = self._structure
        W = self.W
        S, r, V_inv, ok = _eliminate_points(
            self.U, damping.reduced, W.data, block_row, by_point, point_ptr, self.V, damping.points,
            np.ascontiguousarray(bc, float), np.ascontiguousarray(bp, float))
        if not ok:
            raise SingularSystemError("a point block of the damped hessian is singular")
        active = np.ones(len(S), bool)
        if frozen is not None:
            active[frozen] = False
        xc = np.zeros_like(bc, dtype=float)
        if active.any():
            try:
                factor = scipy.linalg.cho_factor(S[np.ix_(active, active)], check_finite=False)
            except np.linalg.LinAlgError as exc:
                raise SingularSystemError("the reduced camera system is not positive definite") from exc
            xc[active] = scipy.linalg.cho_solve(factor, r[active], check_finite=False)
        if not np.all(np.isfinite(xc)):
            raise SingularSystemError("the reduced camera system is numerically singular")
        xp = _back_substitute(W.data, block_row, by_point, point_ptr, V_inv, np.ascontiguousarray(bp, float), xc)
        return Step(xc, xp) if multi else Step(xc[:, 0], xp[:, :, 0])


# --------------------------------------------------------------------------------------------------
# Compiled kernels: per point p with blocks a, b (rows ra, rb) of W,
#   S = U + D - sum_p sum_{a,b} W_a V_p^-1 W_b^T,   r = b_c - sum_p sum_a W_a V_p^-1 b_p,
#   x_p = V_p^-1 (b_p - sum_a W_a^T x_c[ra]).
# A sparse-matrix formulation (scipy BSR products) costs ~15 ms at k = 40; these loops ~2 ms.

@numba.njit(cache=True)
def _eliminate_points(U, d_red, Wd, block_row, by_point, point_ptr, V, d_pts, bc, bp):
    h = Wd.shape[1]
    k = bc.shape[1]
    npt = V.shape[0]
    S = U.copy()
    for i in range(S.shape[0]):
        S[i, i] += d_red[i]
    r = bc.copy()
    V_inv = np.empty((npt, 3, 3))
    Y = np.empty((Wd.shape[0], h, 3))
    A = np.empty((3, 3))
    for p in range(npt):
        for i in range(3):
            for j in range(3):
                A[i, j] = V[p, i, j]
            A[i, i] += d_pts[p, i]
        # inverse by the adjugate (3x3)
        c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
        c01 = A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]
        c02 = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
        det = A[0, 0] * c00 + A[1, 0] * c01 + A[2, 0] * c02
        scale = np.abs(A).max()
        if not abs(det) > 1e-14 * scale**3:
            return S, r, V_inv, False
        Vi = V_inv[p]
        Vi[0, 0], Vi[0, 1], Vi[0, 2] = c00 / det, c01 / det, c02 / det
        Vi[1, 0] = (A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]) / det
        Vi[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) / det
        Vi[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) / det
        Vi[2, 0] = (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]) / det
        Vi[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) / det
        Vi[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) / det
        lo, hi = point_ptr[p], point_ptr[p + 1]
        for q in range(lo, hi):
            a = by_point[q]
            ra = block_row[a]
            for i in range(h):
                for j in range(3):
                    Y[a, i, j] = Wd[a, i, 0] * Vi[0, j] + Wd[a, i, 1] * Vi[1, j] + Wd[a, i, 2] * Vi[2, j]
                for c in range(k):
                    r[ra + i, c] -= Y[a, i, 0] * bp[p, 0, c] + Y[a, i, 1] * bp[p, 1, c] + Y[a, i, 2] * bp[p, 2, c]
        for qa in range(lo, hi):  # S is symmetric: each pair of blocks once
            a = by_point[qa]
            ra = block_row[a]
            for qb in range(qa, hi):
                b = by_point[qb]
                rb = block_row[b]
                for i in range(h):
                    y0, y1, y2 = Y[a, i, 0], Y[a, i, 1], Y[a, i, 2]
                    for j in range(h):
                        v = y0 * Wd[b, j, 0] + y1 * Wd[b, j, 1] + y2 * Wd[b, j, 2]
                        S[ra + i, rb + j] -= v
                        if qb != qa:
                            S[rb + j, ra + i] -= v
    return S, r, V_inv, True


@numba.njit(cache=True)
def _back_substitute(Wd, block_row, by_point, point_ptr, V_inv, bp, xc):
    h = Wd.shape[1]
    npt, _, k = bp.shape
    xp = np.empty((npt, 3, k))
    t = np.empty((3, k))
    for p in range(npt):
        t[:, :] = bp[p]
        for q in range(point_ptr[p], point_ptr[p + 1]):
            a = by_point[q]
            ra = block_row[a]
            for i in range(h):
                for j in range(3):
                    for c in range(k):
                        t[j, c] -= Wd[a, i, j] * xc[ra + i, c]
        for j in range(3):
            for c in range(k):
                xp[p, j, c] = V_inv[p, j, 0] * t[0, c] + V_inv[p, j, 1] * t[1, c] + V_inv[p, j, 2] * t[2, c]
    return xp
