"""The compiled kernels of the Schur complement (numba): the point elimination into the reduced camera
system (dense, or into the blocks of a banded pattern), the back substitution, and the block patterns
of W. Called by ``reduced.py`` and ``normal.py`` only.
"""

from __future__ import annotations

import ctypes

import numba
import numpy as np
from numba.extending import get_cython_function_address

# Compiled kernels: per point p with blocks a, b (rows ra, rb) of W,
#   S = U + D - sum_p sum_{a,b} W_a V_p^-1 W_b^T,   r = b_c - sum_p sum_a W_a V_p^-1 b_p,
#   x_p = V_p^-1 (b_p - sum_a W_a^T x_c[ra]).
# S's upper triangle only (LAPACK's Cholesky reads no other); a scipy BSR formulation is an order of
# magnitude slower (docs/facts.md). The points of one span (``PointBlocks.spans``) go to BLAS together:
# with V_p^-1 = L_p L_p^T (Cholesky) and Z_p = W_p L_p, their whole contribution to S is the
# rank-3m update -Z Z^T of one diagonal block (syrk) and to r, -Z u with u_p = L_p^T b_p (gemm);
# faster than the scalar pair loops (docs/facts.md, "The points of one span"). The other points, and any
# whose V_p^-1 is not numerically positive definite, take the scalar loops.

# SciPy's Cython BLAS, handed to the kernels as arguments (a function pointer compiled in as a
# constant would be one process's address in numba's on-disk cache).
DSYRK = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 10)(
    get_cython_function_address("scipy.linalg.cython_blas", "dsyrk"))
DGEMM = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 13)(
    get_cython_function_address("scipy.linalg.cython_blas", "dgemm"))


# Integer helpers written as loops: numba's generic np.diff, np.cumsum and boolean array expressions
# compile their shape checks and error messages (string formatting), which was half of a fresh
# install's first refine (docs/facts.md, "A first call's compilation").
@numba.njit(cache=True, inline="always")
def _max_gap(ptr):
    """max(ptr[i + 1] - ptr[i]), 0 for fewer than two entries."""
    out = 0
    for i in range(len(ptr) - 1):
        out = max(out, ptr[i + 1] - ptr[i])
    return out


@numba.njit(cache=True, inline="always")
def _cumsum(counts):
    out = np.empty(len(counts), np.int64)
    total = 0
    for i in range(len(counts)):
        total += counts[i]
        out[i] = total
    return out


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
# compiler and the block loops unroll (docs/facts.md). W's blocks come in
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
    Y = np.empty((max(1, _max_gap(point_ptr)) if npt else 1, H, 3))  # Y_a of one point
    size = 1
    for s in range(len(span_ptr) - 1):
        p = span_points[span_ptr[s]]
        size = max(size, (span_ptr[s + 1] - span_ptr[s]) * (point_ptr[p + 1] - point_ptr[p]))
    Z = np.empty(3 * H * size)  # a span's Z (rows x 3m, column-major) and u (k x 3m)
    u = np.empty(3 * k * size)
    # BLAS's arguments, by reference: 'L', 'N', 'T'; rows, 3m, the leading dimensions of S and r; -1, 1
    flags = np.array([76, 78, 84], np.uint8)  # "L", "N", "T" (ord() would compile numba's unicode support)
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
    # multiply-add's latency. Every sum in the same order as one at a time (bit for bit); four at a
    # time gained nothing (docs/facts.md)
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
    Y = np.empty((max(1, _max_gap(point_ptr)) if npt else 1, H, 3))  # Y_a of one point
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
    start = _cumsum(start)
    out = np.empty(len(items), np.int64)
    for i in items:
        out[start[key[i]]] = i
        start[key[i]] += 1
    return out


@numba.njit(cache=True)
def observation_blocks(block_row, point, n_row_blocks, n_points, h):
    """``PointBlocks.of_observations``: the observations that couple a row block and a point, in
    (point, row block) order by two stable counting sorts; each run of equal pairs is one block."""
    coupled = np.empty(len(block_row), np.int64)
    m = 0
    for i in range(len(block_row)):
        if block_row[i] >= 0 and point[i] >= 0:
            coupled[m] = i
            m += 1
    coupled = coupled[:m]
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
    point_ptr = _cumsum(point_ptr)
    indptr = _cumsum(per_row)  # BSR: by row block, then point (the point order within each)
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
def visited_pairs(block, point_ptr, n_blocks):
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
