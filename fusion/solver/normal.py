"""Normal equations of a bundle adjustment, solved by eliminating the 3D points (Schur complement).

The unknowns are split as in Triggs et al. (the paper's [14], used in Sec. 4.1):

    H = ( U   W )    U: "reduced" unknowns (poses, and any other variable that is not eliminated),
        ( W^T V )    V: 3x3 block-diagonal, one block per eliminated point,  W: block-sparse coupling.

``solve`` eliminates the point blocks, factorises the reduced camera system once by Cholesky and
back-substitutes any number of right-hand sides: IBA needs two (Eq. 17), EBA 1 + 3 per GPS key
(Eq. 19). Nothing of the size of the whole window is ever dense. The reduced system is dense for a
window (up to ``DENSE_LIMIT`` reduced unknowns, by block height); above, it is block-sparse and factorised as a band
(reverse Cuthill-McKee ordering, LAPACK's banded Cholesky): a sequence's cameras only meet their
neighbours, so a whole drive's system is a narrow band (``sparse_solver``).

H = 2 J^T J and g = 2 J^T E as in the paper (Sec. 3), for e(x) = ||E(x)||^2.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass, field, replace

from functools import cached_property

import numba
import numpy as np
import scipy.linalg
import scipy.sparse as sp
from numba.extending import get_cython_function_address
from scipy.sparse.csgraph import reverse_cuthill_mckee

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
        # the points as one (3 np, k) matrix: one BLAS product instead of one per point (np.matmul
        # on the (np, 3, k) stack), 0.02 against 0.2 ms at k = 40, the same bits (docs/facts.md)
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
# band, by W's block height H. Measured on the synthetic window (benchmarks/window_speed.py, one solve
# with two right-hand sides, docs/facts.md): with 6 x 6 pose blocks the band is 5 % faster than dense
# at 240 unknowns (k = 40), 11 % at 360, 24 % at 600, so it takes over above k = 50 (the paper's
# k <= 40 windows stay dense); with the generic path's scalar rows (H = 1) it is 1.5x slower even at 600.
DENSE_LIMIT = {6: 300, 1: 600}


@dataclass(frozen=True)
class PointBlocks:
    """The sparsity of W grouped by point: point p's (H, 3) blocks are ``point_ptr[p]:point_ptr[p + 1]``
    (in increasing row order), block q against the reduced rows ``row[q]:row[q] + H``.
    ``NormalEquations`` keeps W's blocks in this order, the order in which the elimination and the
    back substitution read them: front to back (W's row-major order, read point by point, is a
    gather: 25-30 % slower elimination at k = 40, docs/facts.md). ``indptr`` / ``indices`` / ``by_point``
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
        sorts instead of ``np.unique`` and a stable argsort (1.8 -> 0.6 ms a k = 40 window)."""
        indptr, indices, by_point, row, point_ptr, block = _observation_blocks(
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
        visited = _visited_pairs(self.row // self.H, self.point_ptr, n_blocks)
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
        eliminate, back_substitute, _ = KERNELS[b.H]
        if self.sparse:
            S_blocks, r, V_inv, ok = _eliminate_blocks(self.U, damping.reduced, self.W_blocks, b, self.V,
                                                       damping.points, bc, bp)
            if not ok:
                raise SingularSystemError("a point block of the damped hessian is singular")
            xc = banded_cholesky_solve(b.band, S_blocks, r, frozen)
            xp = back_substitute(self.W_blocks, b.row, b.point_ptr, V_inv, bp, xc)
            return Step(xc, xp) if multi else Step(xc[:, 0], xp[:, :, 0])
        S, r, V_inv, ok = eliminate(self.U, damping.reduced, self.W_blocks, b.row, b.point_ptr, self.V,
                                    damping.points, bc, bp, *b.spans, _DSYRK, _DGEMM)
        if not ok:
            raise SingularSystemError("a point block of the damped hessian is singular")
        xc = np.zeros_like(bc)
        if frozen is None:
            xc[:] = _cholesky_solve(S, r)
        elif len(frozen) < len(S):
            keep = np.delete(np.arange(len(S)), frozen)
            # rows, then columns: two gathers of whole rows, 0.04 ms at k = 40 against np.ix_'s 0.14
            xc[keep] = _cholesky_solve(S[keep][:, keep], r[keep])
        xp = back_substitute(self.W_blocks, b.row, b.point_ptr, V_inv, bp, xc)
        return Step(xc, xp) if multi else Step(xc[:, 0], xp[:, :, 0])


def _eliminate_blocks(U: sp.spmatrix, d_red: np.ndarray, W_blocks: np.ndarray, b: PointBlocks, V: np.ndarray,
                      d_pts: np.ndarray, bc: np.ndarray, bp: np.ndarray):
    """The point elimination into the blocks of the reduced system's pattern (``PointBlocks.pairs``),
    each block starting from U's (and the damping on the diagonal)."""
    pairs, slots = b.pairs
    H = b.H
    n_blocks = b.n_rows // H
    upper = sp.triu(U).tocoo()
    slot = np.searchsorted(pairs[:, 0] * n_blocks + pairs[:, 1], (upper.row // H) * n_blocks + upper.col // H)
    start = np.zeros((len(pairs), H, H))
    start[slot, upper.row % H, upper.col % H] = upper.data
    diagonal = np.flatnonzero(pairs[:, 0] == pairs[:, 1])
    start[diagonal[:, None], np.arange(H), np.arange(H)] += d_red.reshape(-1, H)[pairs[diagonal, 0]]
    return KERNELS[H][2](start, slots, W_blocks, b.row, b.point_ptr, V, d_pts, bc, bp)


@dataclass(frozen=True)
class BandLayout:
    """Where the blocks of a block-sparse symmetric S go in LAPACK's upper band storage after a
    reverse Cuthill-McKee ordering of the blocks (``ab[u + i - j, j] = S[i, j]``): a sequence's
    cameras only meet their neighbours, so the band is narrow. Fixed for a pattern."""

    perm: np.ndarray  # new unknown -> old
    source: np.ndarray  # entries of blocks.ravel() that land above the diagonal (or on it)
    row: np.ndarray  # their (new) row and column
    col: np.ndarray
    u: int  # upper bandwidth

    @classmethod
    def of(cls, pairs: np.ndarray, H: int, n_blocks: int) -> "BandLayout":
        graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_blocks, n_blocks))
        order = reverse_cuthill_mckee((graph + graph.T).tocsr(), symmetric_mode=True)
        rank = np.empty(n_blocks, int)
        rank[order] = np.arange(n_blocks)
        a, c = rank[pairs[:, 0]], rank[pairs[:, 1]]
        i, j = np.meshgrid(np.arange(H), np.arange(H), indexing="ij")
        row = (a[:, None, None] * H + i).ravel()
        col = (c[:, None, None] * H + j).ravel()
        # a diagonal block holds only its upper triangle; a block that the ordering put below the
        # diagonal goes above it transposed
        keep = ~np.repeat(pairs[:, 0] == pairs[:, 1], H * H) | np.tile((i <= j).ravel(), len(pairs))
        source = np.flatnonzero(keep)
        row, col = row[keep], col[keep]
        below = row > col
        row[below], col[below] = col[below].copy(), row[below].copy()
        perm = (order[:, None] * H + np.arange(H)).ravel()
        return cls(perm, source, row, col, int((col - row).max(initial=0)))


def banded_cholesky_solve(layout: BandLayout, blocks: np.ndarray, r: np.ndarray,
                          frozen: np.ndarray | None = None) -> np.ndarray:
    """S x = r for the block-sparse S of ``layout`` (its pattern's blocks in ``blocks``) by LAPACK's
    banded Cholesky. Frozen unknowns are held at 0 (their rows and columns made the identity's)."""
    n = len(layout.perm)
    value = blocks.ravel()[layout.source]
    rhs = r[layout.perm].copy()
    if frozen is not None and len(frozen):
        held = np.zeros(n, bool)
        held[np.argsort(layout.perm)[frozen]] = True
        value[(held[layout.row] | held[layout.col]) & (layout.row != layout.col)] = 0.0
        value[held[layout.row] & (layout.row == layout.col)] = 1.0
        rhs[held] = 0.0
    ab = np.zeros((layout.u + 1, n))
    ab[layout.u + layout.row - layout.col, layout.col] = value
    try:
        factor = scipy.linalg.cholesky_banded(ab, overwrite_ab=True, lower=False, check_finite=False)
    except np.linalg.LinAlgError as exc:
        raise SingularSystemError("the reduced camera system is not positive definite") from exc
    x = scipy.linalg.cho_solve_banded((factor, False), rhs, check_finite=False)
    if not np.all(np.isfinite(x)):
        raise SingularSystemError("the reduced camera system is numerically singular")
    out = np.empty_like(x)
    out[layout.perm] = x
    return out


def _cholesky_solve(S: np.ndarray, r: np.ndarray) -> np.ndarray:
    """S x = r by LAPACK's Cholesky (potrf / potrs on S's upper triangle, the only one filled)."""
    factor, info = scipy.linalg.lapack.dpotrf(S, lower=0, clean=0, overwrite_a=1)
    if info != 0:
        raise SingularSystemError("the reduced camera system is not positive definite")
    x, info = scipy.linalg.lapack.dpotrs(factor, r, lower=0)
    if info != 0 or not np.all(np.isfinite(x)):
        raise SingularSystemError("the reduced camera system is numerically singular")
    return x


# --------------------------------------------------------------------------------------------------
# Compiled kernels: per point p with blocks a, b (rows ra, rb) of W,
#   S = U + D - sum_p sum_{a,b} W_a V_p^-1 W_b^T,   r = b_c - sum_p sum_a W_a V_p^-1 b_p,
#   x_p = V_p^-1 (b_p - sum_a W_a^T x_c[ra]).
# S's upper triangle only (LAPACK's Cholesky reads no other). A scipy BSR formulation costs ~15 ms
# at k = 40 (docs/facts.md). The points of one span (``PointBlocks.spans``) go to BLAS together:
# with V_p^-1 = L_p L_p^T (Cholesky) and Z_p = W_p L_p, their whole contribution to S is the
# rank-3m update -Z Z^T of one diagonal block (syrk) and to r, -Z u with u_p = L_p^T b_p (gemm);
# 2.3 against 4.0 ms for the scalar pair loops at k = 40 (docs/facts.md). The other points, and any
# whose V_p^-1 is not numerically positive definite, take the scalar loops.

# SciPy's Cython BLAS, handed to the kernels as arguments (a function pointer compiled in as a
# constant would be one process's address in numba's on-disk cache).
_DSYRK = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 10)(
    get_cython_function_address("scipy.linalg.cython_blas", "dsyrk"))
_DGEMM = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 13)(
    get_cython_function_address("scipy.linalg.cython_blas", "dgemm"))


@numba.njit(cache=True, inline="always")
def _inverse3(V, d, out) -> bool:
    """out = (V + diag(d))^-1 by the adjugate; False if numerically singular."""
    a00, a01, a02 = V[0, 0] + d[0], V[0, 1], V[0, 2]
    a10, a11, a12 = V[1, 0], V[1, 1] + d[1], V[1, 2]
    a20, a21, a22 = V[2, 0], V[2, 1], V[2, 2] + d[2]
    c00 = a11 * a22 - a12 * a21
    c01 = a02 * a21 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a10 * c01 + a20 * c02
    scale = max(abs(a00), abs(a01), abs(a02), abs(a10), abs(a11), abs(a12), abs(a20), abs(a21), abs(a22))
    if not abs(det) > 1e-14 * scale**3:
        return False
    out[0, 0], out[0, 1], out[0, 2] = c00 / det, c01 / det, c02 / det
    out[1, 0] = (a12 * a20 - a10 * a22) / det
    out[1, 1] = (a00 * a22 - a02 * a20) / det
    out[1, 2] = (a02 * a10 - a00 * a12) / det
    out[2, 0] = (a10 * a21 - a11 * a20) / det
    out[2, 1] = (a01 * a20 - a00 * a21) / det
    out[2, 2] = (a00 * a11 - a01 * a10) / det
    return True


@numba.njit(cache=True, inline="always")
def _cholesky3(A):
    """A = L L^T for a symmetric 3x3 A: (True, l00, l10, l20, l11, l21, l22), or False first if A is
    not numerically positive definite."""
    if not A[0, 0] > 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    l00 = np.sqrt(A[0, 0])
    l10, l20 = A[1, 0] / l00, A[2, 0] / l00
    d1 = A[1, 1] - l10 * l10
    if not d1 > 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    l11 = np.sqrt(d1)
    l21 = (A[2, 1] - l20 * l10) / l11
    d2 = A[2, 2] - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return True, l00, l10, l20, l11, l21, np.sqrt(d2)


# H is the block height: 6 for a pose of the compiled path, 1 for GTSAM's scalar rows on the generic
# path. Each kernel is inlined into one entry point per H (below), so that H is a constant for the
# compiler and the block loops unroll (~25 % faster than with H a runtime value). W's blocks come in
# point order (``PointBlocks``): point p's are Wd[point_ptr[p]:point_ptr[p + 1]], block q against
# the rows row[q]:row[q] + H.
@numba.njit(cache=True, inline="always")
def _point_rows(H, Wd, row, lo, n, Vi, bp, p, Y, r):
    """Point p's Y_a = W_a V_p^-1 for its n blocks (into Y), and r -= Y_a b_p."""
    k = r.shape[1]
    for q in range(n):
        a = lo + q
        ra = row[a]
        for i in range(H):
            w0, w1, w2 = Wd[a, i, 0], Wd[a, i, 1], Wd[a, i, 2]
            y0 = w0 * Vi[0, 0] + w1 * Vi[1, 0] + w2 * Vi[2, 0]
            y1 = w0 * Vi[0, 1] + w1 * Vi[1, 1] + w2 * Vi[2, 1]
            y2 = w0 * Vi[0, 2] + w1 * Vi[1, 2] + w2 * Vi[2, 2]
            Y[q, i, 0], Y[q, i, 1], Y[q, i, 2] = y0, y1, y2
            for c in range(k):
                r[ra + i, c] -= y0 * bp[p, 0, c] + y1 * bp[p, 1, c] + y2 * bp[p, 2, c]


@numba.njit(cache=True, inline="always")
def _point_pairs(H, S, Wd, row, lo, n, Y):
    """S -= Y_a W_b^T for the pairs a <= b of one point's n blocks (increasing rows: each pair once,
    above the diagonal)."""
    for qa in range(n):
        a = lo + qa
        ra = row[a]
        for i in range(H):
            y0, y1, y2 = Y[qa, i, 0], Y[qa, i, 1], Y[qa, i, 2]
            for j in range(i, H):
                S[ra + i, ra + j] -= y0 * Wd[a, j, 0] + y1 * Wd[a, j, 1] + y2 * Wd[a, j, 2]
        for qb in range(qa + 1, n):
            b = lo + qb
            rb = row[b]
            for i in range(H):
                y0, y1, y2 = Y[qa, i, 0], Y[qa, i, 1], Y[qa, i, 2]
                for j in range(H):
                    S[ra + i, rb + j] -= y0 * Wd[b, j, 0] + y1 * Wd[b, j, 1] + y2 * Wd[b, j, 2]


@numba.njit(cache=True, inline="always")
def _eliminate(H, U, d_red, Wd, row, point_ptr, V, d_pts, bc, bp, span_ptr, span_points, others, syrk, gemm):
    npt, k = V.shape[0], bc.shape[1]
    S = U.copy()
    for i in range(S.shape[0]):
        S[i, i] += d_red[i]
    r = bc.copy()
    V_inv = np.empty((npt, 3, 3))
    Y = np.empty((max(1, int(np.max(np.diff(point_ptr)))) if npt else 1, H, 3))  # Y_a of one point
    size = 1
    for s in range(len(span_ptr) - 1):
        p = span_points[span_ptr[s]]
        size = max(size, (span_ptr[s + 1] - span_ptr[s]) * (point_ptr[p + 1] - point_ptr[p]))
    Z = np.empty(3 * H * size)  # a span's Z (rows x 3m, column-major) and u (k x 3m)
    u = np.empty(3 * k * size)
    # BLAS's arguments, by reference: 'L', 'N', 'T'; rows, 3m, the leading dimensions of S and r; -1, 1
    flags = np.array([ord("L"), ord("N"), ord("T")], np.uint8)
    ints = np.array([0, 0, S.shape[0], k], np.int32)
    coef = np.array([-1.0, 1.0])
    for s in range(len(span_ptr) - 1):
        p = span_points[span_ptr[s]]
        n = point_ptr[p + 1] - point_ptr[p]
        r0, rows = row[point_ptr[p]], H * n
        m = 0
        for t in range(span_ptr[s], span_ptr[s + 1]):
            p = span_points[t]
            Vi = V_inv[p]
            if not _inverse3(V[p], d_pts[p], Vi):
                return S, r, V_inv, False
            lo = point_ptr[p]
            ok, l00, l10, l20, l11, l21, l22 = _cholesky3(Vi)
            if not ok:  # V_p^-1 not numerically positive definite: this point by the scalar loops
                _point_rows(H, Wd, row, lo, n, Vi, bp, p, Y, r)
                _point_pairs(H, S, Wd, row, lo, n, Y)
                continue
            z = 3 * m * rows
            for q in range(n):
                for i in range(H):
                    w0, w1, w2 = Wd[lo + q, i, 0], Wd[lo + q, i, 1], Wd[lo + q, i, 2]
                    x = z + q * H + i
                    Z[x] = w0 * l00 + w1 * l10 + w2 * l20
                    Z[x + rows] = w1 * l11 + w2 * l21
                    Z[x + 2 * rows] = w2 * l22
            for c in range(k):
                b0, b1, b2 = bp[p, 0, c], bp[p, 1, c], bp[p, 2, c]
                u[3 * m * k + c] = l00 * b0 + l10 * b1 + l20 * b2
                u[(3 * m + 1) * k + c] = l11 * b1 + l21 * b2
                u[(3 * m + 2) * k + c] = l22 * b2
            m += 1
        if m == 0:
            continue
        ints[0], ints[1] = rows, 3 * m
        # S[r0:, r0:] (row-major upper = column-major lower) -= Z Z^T;  r[r0:] -= Z u  (as r^T -= u^T Z^T)
        syrk(flags[0:].ctypes, flags[1:].ctypes, ints[0:].ctypes, ints[1:].ctypes, coef[0:].ctypes,
             Z.ctypes, ints[0:].ctypes, coef[1:].ctypes, S[r0:, r0:].ctypes, ints[2:].ctypes)
        gemm(flags[1:].ctypes, flags[2:].ctypes, ints[3:].ctypes, ints[0:].ctypes, ints[1:].ctypes,
             coef[0:].ctypes, u.ctypes, ints[3:].ctypes, Z.ctypes, ints[0:].ctypes, coef[1:].ctypes,
             r[r0:].ctypes, ints[3:].ctypes)
    for t in range(len(others)):
        p = others[t]
        Vi = V_inv[p]
        if not _inverse3(V[p], d_pts[p], Vi):
            return S, r, V_inv, False
        lo, n = point_ptr[p], point_ptr[p + 1] - point_ptr[p]
        _point_rows(H, Wd, row, lo, n, Vi, bp, p, Y, r)
        _point_pairs(H, S, Wd, row, lo, n, Y)
    return S, r, V_inv, True


@numba.njit(cache=True, inline="always")
def _back_substitute(H, Wd, row, point_ptr, V_inv, bp, xc):
    # x_p = V_p^-1 t, t = b_p - sum_a W_a^T x_c[ra], with the right-hand sides two at a time: six
    # independent sums in registers instead of three, so that the core is not left waiting on each
    # multiply-add's latency. Every sum in the same order as one at a time (bit for bit): 1.4x faster
    # at 2 and 4 right-hand sides at k = 40; four at a time is slower (docs/facts.md)
    npt, _, k = bp.shape
    xp = np.empty((npt, 3, k))
    for p in range(npt):
        lo, hi = point_ptr[p], point_ptr[p + 1]
        for c in range(0, k - 1, 2):
            t0, t1, t2 = bp[p, 0, c], bp[p, 1, c], bp[p, 2, c]
            s0, s1, s2 = bp[p, 0, c + 1], bp[p, 1, c + 1], bp[p, 2, c + 1]
            for a in range(lo, hi):
                ra = row[a]
                for i in range(H):
                    x, y = xc[ra + i, c], xc[ra + i, c + 1]
                    w0, w1, w2 = Wd[a, i, 0], Wd[a, i, 1], Wd[a, i, 2]
                    t0 -= w0 * x
                    t1 -= w1 * x
                    t2 -= w2 * x
                    s0 -= w0 * y
                    s1 -= w1 * y
                    s2 -= w2 * y
            _times_inverse(V_inv, p, t0, t1, t2, xp, c)
            _times_inverse(V_inv, p, s0, s1, s2, xp, c + 1)
        if k % 2:
            c = k - 1
            t0, t1, t2 = bp[p, 0, c], bp[p, 1, c], bp[p, 2, c]
            for a in range(lo, hi):
                ra = row[a]
                for i in range(H):
                    x = xc[ra + i, c]
                    t0 -= Wd[a, i, 0] * x
                    t1 -= Wd[a, i, 1] * x
                    t2 -= Wd[a, i, 2] * x
            _times_inverse(V_inv, p, t0, t1, t2, xp, c)
    return xp


@numba.njit(cache=True, inline="always")
def _times_inverse(V_inv, p, t0, t1, t2, xp, c):
    """x_p = V_p^-1 t into right-hand side c."""
    for j in range(3):
        xp[p, j, c] = V_inv[p, j, 0] * t0 + V_inv[p, j, 1] * t1 + V_inv[p, j, 2] * t2


@numba.njit(cache=True, inline="always")
def _eliminate_blocks_kernel(H, S, slots, Wd, row, point_ptr, V, d_pts, bc, bp):
    """As ``_eliminate``, into the pair blocks ``S[slots[t]]`` of the sparse pattern."""
    npt = V.shape[0]
    r = bc.copy()
    V_inv = np.empty((npt, 3, 3))
    Y = np.empty((max(1, int(np.max(np.diff(point_ptr)))) if npt else 1, H, 3))  # Y_a of one point
    t = 0
    for p in range(npt):
        Vi = V_inv[p]
        if not _inverse3(V[p], d_pts[p], Vi):
            return S, r, V_inv, False
        lo, n = point_ptr[p], point_ptr[p + 1] - point_ptr[p]
        _point_rows(H, Wd, row, lo, n, Vi, bp, p, Y, r)
        for qa in range(n):
            a = lo + qa
            block = S[slots[t]]
            t += 1
            for i in range(H):
                y0, y1, y2 = Y[qa, i, 0], Y[qa, i, 1], Y[qa, i, 2]
                for j in range(i, H):
                    block[i, j] -= y0 * Wd[a, j, 0] + y1 * Wd[a, j, 1] + y2 * Wd[a, j, 2]
            for qb in range(qa + 1, n):
                b = lo + qb
                block = S[slots[t]]
                t += 1
                for i in range(H):
                    y0, y1, y2 = Y[qa, i, 0], Y[qa, i, 1], Y[qa, i, 2]
                    for j in range(H):
                        block[i, j] -= y0 * Wd[b, j, 0] + y1 * Wd[b, j, 1] + y2 * Wd[b, j, 2]
    return S, r, V_inv, True


@numba.njit(cache=True)
def _eliminate_1(U, d_red, Wd, row, point_ptr, V, d_pts, bc, bp, span_ptr, span_points, others, syrk, gemm):
    return _eliminate(1, U, d_red, Wd, row, point_ptr, V, d_pts, bc, bp, span_ptr, span_points, others,
                      syrk, gemm)


@numba.njit(cache=True)
def _eliminate_6(U, d_red, Wd, row, point_ptr, V, d_pts, bc, bp, span_ptr, span_points, others, syrk, gemm):
    return _eliminate(6, U, d_red, Wd, row, point_ptr, V, d_pts, bc, bp, span_ptr, span_points, others,
                      syrk, gemm)


@numba.njit(cache=True)
def _back_substitute_1(Wd, row, point_ptr, V_inv, bp, xc):
    return _back_substitute(1, Wd, row, point_ptr, V_inv, bp, xc)


@numba.njit(cache=True)
def _back_substitute_6(Wd, row, point_ptr, V_inv, bp, xc):
    return _back_substitute(6, Wd, row, point_ptr, V_inv, bp, xc)


@numba.njit(cache=True)
def _eliminate_blocks_1(S, slots, Wd, row, point_ptr, V, d_pts, bc, bp):
    return _eliminate_blocks_kernel(1, S, slots, Wd, row, point_ptr, V, d_pts, bc, bp)


@numba.njit(cache=True)
def _eliminate_blocks_6(S, slots, Wd, row, point_ptr, V, d_pts, bc, bp):
    return _eliminate_blocks_kernel(6, S, slots, Wd, row, point_ptr, V, d_pts, bc, bp)


KERNELS = {1: (_eliminate_1, _back_substitute_1, _eliminate_blocks_1),
           6: (_eliminate_6, _back_substitute_6, _eliminate_blocks_6)}


@numba.njit(cache=True, inline="always")
def _stable_by(key, items, n_keys):
    """``items`` in increasing ``key[item]`` (0 .. n_keys - 1), equal keys in their given order: a
    counting sort."""
    start = np.zeros(n_keys + 1, np.int64)
    for i in items:
        start[key[i] + 1] += 1
    start = np.cumsum(start)
    out = np.empty(len(items), np.int64)
    for i in items:
        out[start[key[i]]] = i
        start[key[i]] += 1
    return out


@numba.njit(cache=True)
def _observation_blocks(block_row, point, n_row_blocks, n_points, h):
    """``PointBlocks.of_observations``: the observations that couple a row block and a point, in
    (point, row block) order by two stable counting sorts; each run of equal pairs is one block."""
    coupled = np.flatnonzero((block_row >= 0) & (point >= 0))
    sorted_obs = _stable_by(point, _stable_by(block_row, coupled, n_row_blocks), n_points)
    block = np.full(len(block_row), -1, np.int64)  # the point-order block of each observation
    row = np.empty(len(coupled), np.int64)
    point_ptr = np.zeros(n_points + 1, np.int64)
    per_row = np.zeros(n_row_blocks + 1, np.int64)
    n = 0
    for t in range(len(sorted_obs)):
        i = sorted_obs[t]
        if t == 0 or point[i] != point[sorted_obs[t - 1]] or block_row[i] != block_row[sorted_obs[t - 1]]:
            row[n] = h * block_row[i]
            point_ptr[point[i] + 1] += 1
            per_row[block_row[i] + 1] += 1
            n += 1
        block[i] = n - 1
    point_ptr = np.cumsum(point_ptr)
    indptr = np.cumsum(per_row)  # BSR: by row block, then point (the point order within each)
    filled = indptr[:-1].copy()
    indices = np.empty(n, np.int64)
    by_point = np.empty(n, np.int64)
    for p in range(n_points):
        for q in range(point_ptr[p], point_ptr[p + 1]):
            b = row[q] // h
            indices[filled[b]] = p
            by_point[q] = filled[b]
            filled[b] += 1
    return indptr, indices, by_point, row[:n].copy(), point_ptr, block


@numba.njit(cache=True)
def _visited_pairs(block, point_ptr, n_blocks):
    """block_a * n_blocks + block_b for every pair (qa <= qb) of a point's blocks, in the elimination's order."""
    total = 0
    for p in range(len(point_ptr) - 1):
        n = point_ptr[p + 1] - point_ptr[p]
        total += n * (n + 1) // 2
    out = np.empty(total, np.int64)
    t = 0
    for p in range(len(point_ptr) - 1):
        lo, hi = point_ptr[p], point_ptr[p + 1]
        for qa in range(lo, hi):
            for qb in range(qa, hi):
                out[t] = block[qa] * n_blocks + block[qb]
                t += 1
    return out
