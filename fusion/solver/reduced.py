"""The reduced camera system of the Schur complement (Sec. 4.1, the paper's [14]) and its solvers.

Once the 3x3 point blocks are eliminated from H + D, the reduced unknowns (poses) satisfy S x_c = r.
``ReducedSystem`` is the interface of a solver of it: ``eliminate`` forms S and r (and the points'
V^-1 for the back substitution), ``solve`` factorises S once for any number of right-hand sides.
``DENSE`` keeps S dense and factorises it by LAPACK's Cholesky (a window: up to ``DENSE_LIMIT``
reduced unknowns); ``BANDED`` keeps S as the blocks of its sparse pattern and factorises it as a band
after a reverse Cuthill-McKee ordering (a sequence's cameras only meet their neighbours). A sparse
Cholesky would be a third implementation of the same interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

from ..errors import SingularSystemError
from .kernels import DGEMM, DSYRK, KERNELS

if TYPE_CHECKING:
    from .normal import NormalEquations, PointBlocks, Step


class ReducedSystem(Protocol):
    """A solver of the reduced camera system S x_c = r."""

    def eliminate(self, lin: "NormalEquations", damping: "Step", bc: np.ndarray,
                  bp: np.ndarray) -> tuple[object, np.ndarray, np.ndarray]:
        """(S in the solver's form, r, V^-1 per point) of H + diag(damping) with right-hand sides
        (bc, bp); SingularSystemError if a point block is singular."""
        ...

    def solve(self, blocks: "PointBlocks", S: object, r: np.ndarray, frozen: np.ndarray | None) -> np.ndarray:
        """x_c (rows as r's) with the ``frozen`` unknowns held at 0 (their rows and columns dropped)."""
        ...


class DenseSystem:
    """S dense (its upper triangle), its points of one span eliminated together by BLAS."""

    def eliminate(self, lin, damping, bc, bp):
        b = lin.blocks
        S, r, V_inv, ok = KERNELS[b.H][0](lin.U, damping.reduced, lin.W_blocks, b.row, b.point_ptr, lin.V,
                                          damping.points, bc, bp, *b.spans, DSYRK, DGEMM)
        if not ok:
            raise SingularSystemError("a point block of the damped hessian is singular")
        return S, r, V_inv

    def solve(self, blocks, S, r, frozen):
        x = np.zeros_like(r)
        if frozen is None:
            x[:] = _cholesky_solve(S, r)
        elif len(frozen) < len(S):
            keep = np.delete(np.arange(len(S)), frozen)
            x[keep] = _cholesky_solve(S[keep][:, keep], r[keep])  # rows, then columns: two row gathers
        return x


class BandedSystem:
    """S as the blocks of its pattern (``PointBlocks.pairs``), factorised as a band."""

    def eliminate(self, lin, damping, bc, bp):
        S, r, V_inv, ok = _eliminate_blocks(lin.U, damping.reduced, lin.W_blocks, lin.blocks, lin.V, damping.points,
                                            bc, bp)
        if not ok:
            raise SingularSystemError("a point block of the damped hessian is singular")
        return S, r, V_inv

    def solve(self, blocks, S, r, frozen):
        return banded_cholesky_solve(blocks.band, S, r, frozen)


DENSE, BANDED = DenseSystem(), BandedSystem()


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
