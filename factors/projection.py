"""Pinhole reprojection factors as arrays: GTSAM's ``GenericProjectionFactorCal3_S2``, vectorised.

One LM iteration over 24k Python-side factors would cost seconds, GTSAM's own ``linearize`` +
``sparseJacobian_`` + scatter costs several times a whole refine, and vectorised numpy still makes
~50 passes over the observations (docs/facts.md); the loops below, compiled by numba, make one, and
accumulate the normal equations in the same pass. ``tests/test_projection.py`` checks that residuals and
Jacobians equal GTSAM's to 1e-9, so this is a faster path to the same numbers, not a second model.

Conventions (GTSAM's): a pose is camera-to-world ``(R, t)``, camera z forward, x right, y down; the
residual is ``project(point) - measured`` divided by the pixel sigma. Points behind the camera get
GTSAM's cheirality value ``(2 fx, 2 fx) / sigma`` and zero Jacobians.

Jacobians are taken in the *world-translation chart* of a pose, ``(R, t) + (w, u) = (R Exp(w), t + u)``,
so that a camera position is exactly linear in the unknowns (docs/conventions.md; paper Eq. 8, C1 = I).
GTSAM's Expmap chart moves the translation by ``R v`` instead: the two differ by ``u = R v``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numba
import numpy as np


@dataclass(frozen=True)
class Calibration:
    """A camera's intrinsics: the pinhole of GTSAM's ``Cal3_S2`` (pixels), and the lens distortion
    (OpenCV k1, k2, p1, p2[, k3...]) that an image front end removes before anything is projected:
    the factors, the SfM and the scenario format work on undistorted pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0
    distortion: tuple[float, ...] = ()

    @property
    def undistorted(self) -> "Calibration":
        """The pinhole alone (what the reprojection factors see once the pixels are undistorted)."""
        return Calibration(self.fx, self.fy, self.cx, self.cy, self.skew)

    @classmethod
    def from_gtsam(cls, cal: gtsam.Cal3_S2) -> "Calibration":
        return cls(fx=cal.fx(), fy=cal.fy(), cx=cal.px(), cy=cal.py(), skew=cal.skew())

    def to_gtsam(self) -> gtsam.Cal3_S2:
        return gtsam.Cal3_S2(self.fx, self.fy, self.skew, self.cx, self.cy)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ProjectionFactors:
    """A batch of reprojection factors sharing one calibration.

    ``pose_keys[i]`` observes ``point_keys[i]`` at pixel ``measured[i]`` with isotropic noise ``sigma[i]``.
    """

    pose_keys: np.ndarray  # (m,) uint64 gtsam keys
    point_keys: np.ndarray  # (m,) uint64 gtsam keys
    measured: np.ndarray  # (m, 2) pixels
    sigma: np.ndarray  # (m,) pixels
    calibration: Calibration

    def __post_init__(self) -> None:
        m = len(self.pose_keys)
        if self.point_keys.shape != (m,) or self.measured.shape != (m, 2) or self.sigma.shape != (m,):
            raise _invalid("ProjectionFactors arrays must have shapes (m,), (m,), (m, 2), (m,)")
        if not np.all(np.isfinite(self.measured)) or not np.all(self.sigma > 0):
            raise _invalid("ProjectionFactors need finite measurements and positive sigmas")
        if any(self.calibration.distortion):
            raise _invalid("ProjectionFactors take undistorted pixels: pass calibration.undistorted")

    def __len__(self) -> int:
        return len(self.pose_keys)

    # --- evaluation (compiled kernels below) ------------------------------------------------------
    def _args(self) -> tuple:
        k = self.calibration
        return self.measured, self.sigma, k.fx, k.fy, k.skew, k.cx, k.cy

    def residuals(self, R: np.ndarray, t: np.ndarray, points: np.ndarray, cam: np.ndarray,
                  pt: np.ndarray) -> np.ndarray:
        """Whitened residuals (m, 2); observation i sees ``points[pt[i]]`` from pose ``(R, t)[cam[i]]``."""
        return _residuals(R, t, points, cam, pt, *self._args())

    def linearize(self, R: np.ndarray, t: np.ndarray, points: np.ndarray, cam: np.ndarray,
                  pt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Whitened residuals E (m, 2), pose Jacobians (m, 2, 6) in the world-translation chart
        [d/dw (rotation, body frame), d/du (translation, world frame)] and point Jacobians (m, 2, 3)."""
        return _jacobians(R, t, points, cam, pt, *self._args())

    def normal_equations(self, R, t, points, cam, pt, cam_slot, pt_slot, w_block, n_cams, n_points, n_blocks):
        """e(x) and the blocks of H = 2 J^T J, g = 2 J^T E in one pass over the observations.

        ``cam_slot`` / ``pt_slot`` give the unknown index of each camera / point (-1: fixed) and
        ``w_block[i]`` the block of W that observation i adds to. Returns (e, U (n_cams, 6, 6),
        g_cams (n_cams, 6), V (n_points, 3, 3), g_points (n_points, 3), W blocks (n_blocks, 6, 3))."""
        return _normal_equations(R, t, points, cam, pt, *self._args(), cam_slot, pt_slot, w_block,
                                 n_cams, n_points, n_blocks)

    # --- conversion to and from GTSAM ------------------------------------------------------------
    def to_graph(self) -> gtsam.NonlinearFactorGraph:
        """The same factors as a GTSAM graph (for GTSAM users and cross-checks)."""
        graph = gtsam.NonlinearFactorGraph()
        cal = self.calibration.to_gtsam()
        models: dict[float, gtsam.noiseModel.Base] = {}
        for pk, lk, uv, s in zip(self.pose_keys, self.point_keys, self.measured, self.sigma):
            model = models.setdefault(float(s), gtsam.noiseModel.Isotropic.Sigma(2, float(s)))
            graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, model, int(pk), int(lk), cal))
        return graph

    @classmethod
    def from_graph(cls, graph: gtsam.NonlinearFactorGraph) -> "ProjectionFactors | None":
        """The batch form of ``graph`` if every factor is a ``GenericProjectionFactorCal3_S2`` with an
        isotropic Gaussian model and all share one calibration; otherwise None (use the generic path).
        A body_P_sensor offset is invisible from Python: the caller compares e(x) with GTSAM's."""
        n = graph.size()
        pose_keys = np.empty(n, np.uint64)
        point_keys = np.empty(n, np.uint64)
        measured = np.empty((n, 2))
        sigma = np.empty(n)
        calibration = None
        for i in range(n):
            f = graph.at(i)
            if not isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
                return None
            model = f.noiseModel()
            if not isinstance(model, (gtsam.noiseModel.Isotropic, gtsam.noiseModel.Unit)):
                return None
            cal = Calibration.from_gtsam(f.calibration())
            if calibration is None:
                calibration = cal
            elif cal != calibration:
                return None
            pose_keys[i], point_keys[i] = f.keys()
            measured[i] = f.measured()
            sigma[i] = model.sigmas()[0]
        if calibration is None:
            return None
        return cls(pose_keys, point_keys, measured, sigma, calibration)


def _invalid(message: str) -> Exception:
    """The library's error for bad factors (``fusion.errors.InvalidProblemError``, a FusionError).
    Imported here, not at the top: ``fusion`` imports this module, and ``fusion.errors`` depends on
    nothing."""
    from fusion.errors import InvalidProblemError

    return InvalidProblemError(message)


# --------------------------------------------------------------------------------------------------
# Compiled kernels. One observation: q = R^T (P - t), (u, v) = K q / q_z, residual (u, v) - measured.
# In the world-translation chart, q(R Exp(w), t + u) = Exp(-w) R^T (P - t - u), so
#   dq/dw = [q]x,  dq/du = -R^T,  dq/dP = R^T.
#
# The normal equations take the observations in chunks of CHUNK: a scalar loop gathers each one's
# inputs (``_observation``) into the columns of a local buffer, then the projection and the products
# run over the chunk as one loop that the compiler vectorises (4 observations per instruction); only
# the sums into U, V, W and g stay one observation at a time, in the observations' order. Each
# observation's arithmetic is unchanged: the same bits as one at a time (docs/facts.md). Gathering first is what lets the compiler vectorise: it cannot bound loads
# through cam[i] from the caller's arrays, but can from a buffer allocated here. 64 observations
# keep the buffers in L1. The residuals alone gain nothing from it (the
# gather costs what their projection does): they take one observation at a time. The kernels
# compile with error_model="numpy": no Python check of a division, which is an exit from the loop.
CHUNK = 64
GATHERED = 15  # R (row-major), P - t, measured (u, v), sigma


@numba.njit(cache=True, inline="always")
def _observation(R, t, points, cam, pt, measured, sigma, i):
    """Observation i's inputs: (R as a row-major 9-tuple, P - t, measured u, v, sigma)."""
    c, q = cam[i], pt[i]
    rotation = (R[c, 0, 0], R[c, 0, 1], R[c, 0, 2], R[c, 1, 0], R[c, 1, 1], R[c, 1, 2], R[c, 2, 0], R[c, 2, 1], R[c, 2, 2])
    d = (points[q, 0] - t[c, 0], points[q, 1] - t[c, 1], points[q, 2] - t[c, 2])
    return rotation, d, measured[i, 0], measured[i, 1], sigma[i]


@numba.njit(cache=True, inline="always")
def _gather(R, t, points, cam, pt, measured, sigma, start, n, G):
    """Observations start .. start + n - 1 into the columns of G (GATHERED, CHUNK)."""
    for j in range(n):
        rotation, d, u, v, s = _observation(R, t, points, cam, pt, measured, sigma, start + j)
        for a in range(9):
            G[a, j] = rotation[a]
        for a in range(3):
            G[9 + a, j] = d[a]
        G[12, j], G[13, j], G[14, j] = u, v, s


@numba.njit(cache=True, inline="always")
def _gathered(G, j):
    """Column j of G as ``_observation`` gives it."""
    rotation = (G[0, j], G[1, j], G[2, j], G[3, j], G[4, j], G[5, j], G[6, j], G[7, j], G[8, j])
    return rotation, (G[9, j], G[10, j], G[11, j]), G[12, j], G[13, j], G[14, j]


@numba.njit(cache=True, inline="always")
def _project_rows(observation, fx, fy, skew, cx, cy):
    """(in front, r0, r1, w0, w1, p0, p1) of one observation: the whitened residual and the rows of
    d/dw (w0, w1) and d/dP (p0, p1) as 3-tuples, which the compiler keeps in registers; d/du =
    -d/dP. The compiler turns its one branch into selects: a loop of it vectorises."""
    rotation, d, u, v, sigma = observation
    R00, R01, R02, R10, R11, R12, R20, R21, R22 = rotation
    d0, d1, d2 = d
    qx = R00 * d0 + R10 * d1 + R20 * d2
    qy = R01 * d0 + R11 * d1 + R21 * d2
    qz = R02 * d0 + R12 * d1 + R22 * d2
    w = 1.0 / sigma
    if not qz > 0.0:  # GTSAM's cheirality: residual 2 fx, zero Jacobians
        zero = (0.0, 0.0, 0.0)
        return False, 2.0 * fx * w, 2.0 * fx * w, zero, zero, zero, zero
    iz = 1.0 / qz
    x, y = qx * iz, qy * iz
    r0 = (fx * x + skew * y + cx - u) * w
    r1 = (fy * y + cy - v) * w
    # rows of d(u, v)/dq, whitened
    a0, a1, a2 = fx * iz * w, skew * iz * w, -(fx * x + skew * y) * iz * w
    b1, b2 = fy * iz * w, -fy * y * iz * w
    w0 = (a1 * qz - a2 * qy, a2 * qx - a0 * qz, a0 * qy - a1 * qx)  # a [q]x
    w1 = (b1 * qz - b2 * qy, b2 * qx, -b1 * qx)
    p0 = (R00 * a0 + R01 * a1 + R02 * a2, R10 * a0 + R11 * a1 + R12 * a2, R20 * a0 + R21 * a1 + R22 * a2)  # D R^T
    p1 = (R01 * b1 + R02 * b2, R11 * b1 + R12 * b2, R21 * b1 + R22 * b2)
    return True, r0, r1, w0, w1, p0, p1


@numba.njit(cache=True, error_model="numpy")
def _residuals(R, t, points, cam, pt, measured, sigma, fx, fy, skew, cx, cy):
    E = np.empty((len(cam), 2))
    for i in range(len(cam)):
        _, E[i, 0], E[i, 1], _, _, _, _ = _project_rows(_observation(R, t, points, cam, pt, measured, sigma, i),
                                                        fx, fy, skew, cx, cy)
    return E


@numba.njit(cache=True, error_model="numpy")
def _jacobians(R, t, points, cam, pt, measured, sigma, fx, fy, skew, cx, cy):
    m = len(cam)
    E = np.empty((m, 2))
    J = np.empty((m, 2, 9))  # [d/dw, d/du, d/dP]
    for i in range(m):
        front, E[i, 0], E[i, 1], w0, w1, p0, p1 = _project_rows(
            _observation(R, t, points, cam, pt, measured, sigma, i), fx, fy, skew, cx, cy)
        for a in range(3):
            J[i, 0, a], J[i, 1, a] = w0[a], w1[a]
            J[i, 0, 6 + a], J[i, 1, 6 + a] = p0[a], p1[a]
            if front:  # d/du = -d/dP; behind the camera GTSAM's zeros, +0.0
                J[i, 0, 3 + a], J[i, 1, 3 + a] = -p0[a], -p1[a]
            else:
                J[i, 0, 3 + a] = J[i, 1, 3 + a] = 0.0
    return E, J[:, :, :6].copy(), J[:, :, 6:].copy()


# The products of one observation that the normal equations sum (rows of the chunk's buffer C):
# A = 2 J_P^T J_P (upper triangle), B = 2 J_w^T J_P, g = 2 J_P^T r, 2 J_w^T r, 2 J_w^T J_w (upper), e.
_A, _B, _GP, _GW, _UW, _E = 0, 6, 15, 18, 21, 27
PRODUCTS = 28
_UPPER3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_SYMMETRIC3 = ((0, 1, 2), (1, 3, 4), (2, 4, 5))  # entry (a, b) of a symmetric 3 x 3 in _UPPER3's order


@numba.njit(cache=True, error_model="numpy")
def _normal_equations(R, t, points, cam, pt, measured, sigma, fx, fy, skew, cx, cy,
                      cam_slot, pt_slot, w_block, n_cams, n_points, n_blocks):
    # d/du = -d/dP (above), so an observation's products with the translation columns are those with
    # the point's, negated: A = 2 J_P^T J_P serves U's translation block, V and W's lower half, and
    # B = 2 J_w^T J_P U's off-diagonal block and W's upper half. Negation is exact in floating point,
    # so this is the same numbers, bit for bit, as the products of the full 2 x 9 Jacobian, at half
    # the multiplications. W is filled on each block's first observation (0.0 + x, the same bits as
    # accumulating from zero) instead of zeroed beforehand: at k = 40 it is 4.5 MB.
    U = np.zeros((n_cams, 6, 6))
    gc = np.zeros((n_cams, 6))
    V = np.zeros((n_points, 3, 3))
    gp = np.zeros((n_points, 3))
    W = np.empty((n_blocks, 6, 3))
    filled = np.zeros(n_blocks, np.bool_)
    G = np.empty((GATHERED, CHUNK))
    C = np.empty((PRODUCTS, CHUNK))
    e = 0.0
    m = len(cam)
    for start in range(0, m, CHUNK):
        n = min(CHUNK, m - start)
        _gather(R, t, points, cam, pt, measured, sigma, start, n, G)
        for j in range(n):  # vectorised: the products of each observation
            _, r0, r1, w0, w1, p0, p1 = _project_rows(_gathered(G, j), fx, fy, skew, cx, cy)
            C[_E, j] = r0 * r0 + r1 * r1
            for x in range(6):
                a, b = _UPPER3[x]
                C[_A + x, j] = 2.0 * (p0[a] * p0[b] + p1[a] * p1[b])
                C[_UW + x, j] = 2.0 * (w0[a] * w0[b] + w1[a] * w1[b])
            for a in range(3):
                C[_GP + a, j] = 2.0 * (p0[a] * r0 + p1[a] * r1)
                C[_GW + a, j] = 2.0 * (w0[a] * r0 + w1[a] * r1)
                for b in range(3):
                    C[_B + 3 * a + b, j] = 2.0 * (w0[a] * p0[b] + w1[a] * p1[b])
        for j in range(n):  # the sums, in the observations' order
            i = start + j
            e += C[_E, j]
            c, p = cam_slot[cam[i]], pt_slot[pt[i]]
            if c >= 0:  # U and V are symmetric: the upper triangle here, mirrored below (the same numbers)
                for a in range(3):
                    gc[c, a] += C[_GW + a, j]
                    gc[c, 3 + a] -= C[_GP + a, j]
                    for b in range(3):
                        U[c, a, 3 + b] -= C[_B + 3 * a + b, j]
                for x in range(6):
                    a, b = _UPPER3[x]
                    U[c, a, b] += C[_UW + x, j]
                    U[c, 3 + a, 3 + b] += C[_A + x, j]
            if p >= 0:
                for a in range(3):
                    gp[p, a] += C[_GP + a, j]
                for x in range(6):
                    a, b = _UPPER3[x]
                    V[p, a, b] += C[_A + x, j]
            if c >= 0 and p >= 0:
                k = w_block[i]
                first = not filled[k]
                filled[k] = True
                for a in range(3):
                    for b in range(3):
                        upper, lower = C[_B + 3 * a + b, j], C[_A + _SYMMETRIC3[a][b], j]
                        if first:
                            W[k, a, b], W[k, 3 + a, b] = 0.0 + upper, 0.0 - lower
                        else:
                            W[k, a, b] += upper
                            W[k, 3 + a, b] -= lower
    for k in range(n_blocks):  # a block no observation adds to (none in a model's own pattern)
        if not filled[k]:
            W[k] = 0.0
    for c in range(n_cams):
        for a in range(6):
            for b in range(a + 1, 6):
                U[c, b, a] = U[c, a, b]
    for p in range(n_points):
        for a in range(3):
            for b in range(a + 1, 3):
                V[p, b, a] = V[p, a, b]
    return e, U, gc, V, gp, W
