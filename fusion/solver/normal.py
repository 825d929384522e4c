"""Normal equations of a bundle adjustment, solved by eliminating the 3D points (Schur complement).

The unknowns are split as in Triggs et al. (the paper's [14], used in Sec. 4.1):

    H = ( U   W )    U: "reduced" unknowns (poses, and any other variable that is not eliminated),
        ( W^T V )    V: 3x3 block-diagonal, one block per eliminated point,  W: block-sparse coupling.

``NormalEquations.solve`` eliminates the point blocks, factorises the reduced camera system once and
back-substitutes any number of right-hand sides: IBA needs two (Eq. 17), EBA 1 + 3 per GPS key
(Eq. 19). Nothing of the size of the whole window is ever dense. The reduced system is solved by a
``reduced.ReducedSystem``: dense for a window (up to ``DENSE_LIMIT`` reduced unknowns, by block
height), banded above (a sequence's cameras only meet their neighbours). The compiled loops are in
``kernels.py``.

H = 2 J^T J and g = 2 J^T E as in the paper (Sec. 3), for e(x) = ||E(x)||^2.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .kernels import KERNELS, observation_blocks, visited_pairs
from .reduced import BANDED, DENSE, BandLayout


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
        # the points as one (3 np, k) matrix: one BLAS product instead of one per point (np.matmul
        # on the (np, 3, k) stack), the same bits (docs/facts.md)
        points = self.points.reshape(-1, self.points.shape[-1]) @ coefficients
        return Step(self.reduced @ coefficients, points.reshape(self.points.shape[:-1]))

    @classmethod
    def zeros_like(cls, other: "Step") -> "Step":
        return cls(np.zeros_like(other.reduced), np.zeros_like(other.points))

    @classmethod
    def stack(cls, steps: list["Step"]) -> "Step":
        """Several steps as the columns of one multi-column Step."""
        return cls(np.stack([s.reduced for s in steps], 1), np.stack([s.points for s in steps], 2))


# Reduced unknowns above which the reduced camera system is kept sparse (U too) and factorised as a
# band, by W's block height H: with 6 x 6 pose blocks the band is faster than dense above about
# k = 50 keyframes (the paper's k <= 40 windows stay dense); with the generic path's scalar rows
# (H = 1) it is slower even at 600 (docs/facts.md, "The reduced system of a sequence is a band").
DENSE_LIMIT = {6: 300, 1: 600}


@dataclass(frozen=True)
class PointBlocks:
    """The sparsity of W grouped by point: point p's (H, 3) blocks are ``point_ptr[p]:point_ptr[p + 1]``
    (in increasing row order), block q against the reduced rows ``row[q]:row[q] + H``.
    ``NormalEquations`` keeps W's blocks in this order, the order in which the elimination and the
    back substitution read them: front to back (W's row-major order, read point by point, is a
    gather, docs/facts.md). ``indptr`` / ``indices`` / ``by_point``
    give W's row-major (BSR) pattern. Fixed for a window: its model computes it once and every
    linearisation reuses it."""

    H: int
    n_rows: int  # reduced unknowns
    row: np.ndarray
    point_ptr: np.ndarray
    indptr: np.ndarray  # BSR pattern of W: the blocks of H-row block i are indptr[i]:indptr[i + 1] ...
    indices: np.ndarray  # ... against points indices[...]
    by_point: np.ndarray  # the BSR position of each block, in point order
    coupled: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # blocks U couples too

    @classmethod
    def of(cls, W: sp.bsr_matrix, n_points: int, U: sp.spmatrix | None = None) -> "PointBlocks":
        return cls.of_pattern(W.blocksize[0], W.shape[0], W.indptr, W.indices, n_points, U)

    @classmethod
    def of_pattern(cls, h: int, n_rows: int, indptr: np.ndarray, indices: np.ndarray, n_points: int,
                   U: sp.spmatrix | None = None) -> "PointBlocks":
        """From W's BSR pattern alone (``indptr``, ``indices``: the point of each (h, 3) block); the
        blocks that a sparse U couples too, if given."""
        coupled = np.zeros((0, 2), np.int64)
        if U is not None and sp.issparse(U):
            upper = sp.triu(U).tocoo()
            coupled = np.unique(np.column_stack([upper.row // h, upper.col // h]), axis=0)
        by_point = np.argsort(indices, kind="stable")
        row = (h * np.repeat(np.arange(len(indptr) - 1), np.diff(indptr)))[by_point]
        point_ptr = np.searchsorted(indices[by_point], np.arange(n_points + 1))
        return cls(h, n_rows, row, point_ptr, np.asarray(indptr), np.asarray(indices), by_point, coupled)

    @classmethod
    def of_observations(cls, h: int, n_rows: int, block_row: np.ndarray, point: np.ndarray,
                        n_points: int) -> tuple["PointBlocks", np.ndarray]:
        """From the observations themselves: observation i couples the reduced rows
        ``h * block_row[i]`` with point ``point[i]`` (-1 in either: it couples nothing). Returns the
        blocks (one per distinct pair) and the point-order block of each observation (-1: none). The
        same as ``of_pattern`` on W's BSR pattern (sorted by row block, then point), by two counting
        sorts instead of ``np.unique`` and a stable argsort."""
        indptr, indices, by_point, row, point_ptr, block = observation_blocks(
            np.asarray(block_row, np.int64), np.asarray(point, np.int64), n_rows // h, n_points, h)
        return cls(h, n_rows, row, point_ptr, indptr, indices, by_point), block

    def coupling(self, U: sp.spmatrix) -> "PointBlocks":
        """The same W pattern, with the blocks that the sparse U couples."""
        return PointBlocks.of_pattern(self.H, self.n_rows, self.indptr, self.indices, len(self.point_ptr) - 1, U)

    @cached_property
    def bsr_order(self) -> np.ndarray:
        """The point-order position of each block in BSR order (the inverse of ``by_point``)."""
        order = np.empty_like(self.by_point)
        order[self.by_point] = np.arange(len(self.by_point))
        return order

    @cached_property
    def spans(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points whose blocks lie on consecutive rows (a track over consecutive keyframes: 98.5 %
        of a k = 40 window's points), grouped by span (first row, number of blocks); the points of one
        span update one dense diagonal block of S, a rank-3m update that BLAS's syrk makes for the
        whole group at once (``_eliminate``). Returns (span_ptr, span_points, other_points): span s
        is span_points[span_ptr[s]:span_ptr[s + 1]], in point order within it; the other points (a
        gap in their track, or no block) are eliminated one by one."""
        lo, hi = self.point_ptr[:-1], self.point_ptr[1:]
        seen = np.flatnonzero(hi > lo)
        first, count = self.row[lo[seen]], (hi - lo)[seen]
        consecutive = self.row[hi[seen] - 1] - first == self.H * (count - 1)
        points, first, count = seen[consecutive], first[consecutive], count[consecutive]
        key = first * (int(count.max(initial=0)) + 1) + count  # (first row, number of blocks)
        order = np.argsort(key, kind="stable")  # stable: point order within a span
        points, key = points[order], key[order]
        span_ptr = np.append(np.flatnonzero(np.diff(key, prepend=-1)), len(points)).astype(np.int64)
        rest = np.ones(len(self.point_ptr) - 1, bool)
        rest[points] = False
        others = np.flatnonzero(rest)
        return span_ptr, points, others

    @cached_property
    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """The block pattern of the reduced system: every pair (a <= b) of H-row blocks that a point
        or U couples, and the diagonal ones, as (n, 2) block indices, sorted; and, for every pair the
        elimination visits (in its order), the pair's slot. Computed once, for the sparse path."""
        n_blocks = self.n_rows // self.H
        visited = visited_pairs(self.row // self.H, self.point_ptr, n_blocks)
        keys = np.concatenate([visited, np.arange(n_blocks, dtype=np.int64) * (n_blocks + 1),
                               self.coupled[:, 0] * n_blocks + self.coupled[:, 1]])
        unique, inverse = np.unique(keys, return_inverse=True)
        return np.column_stack([unique // n_blocks, unique % n_blocks]), inverse[:len(visited)]

    @cached_property
    def band(self) -> "BandLayout":
        return BandLayout.of(self.pairs[0], self.H, self.n_rows // self.H)


@dataclass(frozen=True)
class NormalEquations:
    """H = [[U, W], [W^T, V]] and g = (g_reduced, g_points); W as its (H, 3) blocks in the point
    order of ``blocks`` (``W_blocks``), or as a scipy BSR matrix (``W``, built when asked for)."""

    U: np.ndarray | sp.spmatrix  # (nr, nr): dense up to DENSE_LIMIT[H] reduced unknowns, else sparse
    W_blocks: np.ndarray  # (n_blocks, h, 3): h reduced rows against one point, in blocks' point order
    V: np.ndarray  # (np, 3, 3)
    g: Step
    blocks: PointBlocks

    @classmethod
    def from_bsr(cls, U: np.ndarray | sp.spmatrix, W: sp.spmatrix, V: np.ndarray, g: Step,
                 blocks: PointBlocks | None = None) -> "NormalEquations":
        """From W as a sparse matrix (any format; BSR with (h, 3) blocks is taken as it is)."""
        if not isinstance(W, sp.bsr_matrix) or W.blocksize[1] != 3:
            W = sp.bsr_matrix(W, blocksize=(1, 3))
        if blocks is None:
            blocks = PointBlocks.of(W, V.shape[0], U)
        return cls(U, W.data[blocks.by_point], V, g, blocks)

    @cached_property
    def W(self) -> sp.bsr_matrix:
        """W as a BSR matrix (nr, 3 np)."""
        b = self.blocks
        return sp.bsr_matrix((self.W_blocks[b.bsr_order], b.indices, b.indptr),
                             shape=(b.n_rows, 3 * self.V.shape[0]))

    @property
    def sparse(self) -> bool:
        return sp.issparse(self.U)

    def diagonal(self) -> Step:
        """diag(H), the LM damping pattern of Sec. 3.1."""
        diag_u = self.U.diagonal() if self.sparse else np.diag(self.U).copy()
        return Step(np.asarray(diag_u, float), np.diagonal(self.V, axis1=1, axis2=2).copy())

    def plus(self, M: sp.spmatrix) -> "NormalEquations":
        """H + (M 0; 0 0) for a symmetric M over the reduced unknowns: a GPS term that couples cameras
        (``costs.GaussMarkovGPS``). The reduced system's block pattern grows if M couples blocks that
        no point does (rare in a sequence: consecutive keyframes share points)."""
        if not self.sparse:
            return replace(self, U=self.U + M.toarray())
        U = (self.U + M).tocsr()
        b = self.blocks
        n_blocks = b.n_rows // b.H
        upper = sp.triu(M).tocoo()
        wanted = (upper.row // b.H) * n_blocks + upper.col // b.H
        pairs = b.pairs[0]
        if np.isin(wanted, pairs[:, 0] * n_blocks + pairs[:, 1]).all():
            return replace(self, U=U)
        return replace(self, U=U, blocks=b.coupling(U))

    def times(self, x: Step) -> Step:
        """H x for one step (tests, and Eq. 21)."""
        Wx = self.W @ x.points.reshape(-1)
        WTx = (self.W.T @ x.reduced).reshape(-1, 3)
        return Step(self.U @ x.reduced + Wx, WTx + np.einsum("pij,pj->pi", self.V, x.points))

    def column(self, index: int) -> Step:
        """Column ``index`` of H, for a reduced unknown (H_21 of Eq. 19)."""
        b = self.blocks
        row_block, offset = divmod(index, b.H)
        blocks = slice(b.indptr[row_block], b.indptr[row_block + 1])
        points = np.zeros((self.V.shape[0], 3))
        points[b.indices[blocks]] = self.W_blocks[b.bsr_order[blocks], offset, :]
        if self.sparse:
            unit = np.zeros(self.U.shape[1])
            unit[index] = 1.0
            u = np.asarray(self.U @ unit)  # U is symmetric: its column is U e_index
        else:
            u = self.U[:, index].copy()
        return Step(u, points)

    def solve(self, damping: Step, rhs: Step, frozen: np.ndarray | None = None) -> Step:
        """Solve (H + diag(damping)) X = rhs for one or several right-hand sides.

        ``frozen`` lists reduced unknowns held at 0 (their rows and columns are dropped: EBA's x1).
        Raises SingularSystemError if the damped system is not positive definite.
        """
        multi = rhs.reduced.ndim == 2
        bc = np.ascontiguousarray(rhs.reduced if multi else rhs.reduced[:, None], float)
        bp = np.ascontiguousarray(rhs.points if multi else rhs.points[:, :, None], float)
        b = self.blocks
        system = BANDED if self.sparse else DENSE
        S, r, V_inv = system.eliminate(self, damping, bc, bp)
        xc = system.solve(b, S, r, frozen)
        xp = KERNELS[b.H][1](self.W_blocks, b.row, b.point_ptr, V_inv, bp, xc)
        return Step(xc, xp) if multi else Step(xc[:, 0], xp[:, :, 0])
