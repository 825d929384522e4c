"""Pinhole reprojection factors as arrays: GTSAM's ``GenericProjectionFactorCal3_S2``, vectorised.

One LM iteration over 24k Python-side factors would cost seconds (docs/facts.md), and GTSAM's own
``linearize`` + ``sparseJacobian_`` + scatter costs ~50 ms per window. Vectorised numpy still makes
~50 passes over the observations (~30 ms at k = 40); the loops below, compiled by numba, make one
(~2 ms), and accumulate the normal equations in the same pass. ``tests/test_projection.py`` checks that residuals and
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
            raise ValueError("ProjectionFactors arrays must have shapes (m,), (m,), (m, 2), (m,)")
        if not np.all(np.isfinite(self.measured)) or not np.all(self.sigma > 0):
            raise ValueError("ProjectionFactors need finite measurements and positive sigmas")
        if any(self.calibration.distortion):
            raise ValueError("ProjectionFactors take undistorted pixels: pass calibration.undistorted")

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


# --------------------------------------------------------------------------------------------------
# Compiled kernels. One observation: q = R^T (P - t), (u, v) = K q / q_z, residual (u, v) - measured.
# In the world-translation chart, q(R Exp(w), t + u) = Exp(-w) R^T (P - t - u), so
#   dq/dw = [q]x,  dq/du = -R^T,  dq/dP = R^T.

@numba.njit(cache=True, inline="always")
def _project_rows(R, t, P, uv, sigma, fx, fy, skew, cx, cy):
    """(in front, r0, r1, w0, w1, p0, p1): the whitened residual and the rows of d/dw (w0, w1) and
    d/dP (p0, p1) as 3-tuples, which the compiler keeps in registers; d/du = -d/dP."""
    d0, d1, d2 = P[0] - t[0], P[1] - t[1], P[2] - t[2]
    qx = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
    qy = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
    qz = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
    w = 1.0 / sigma
    if qz <= 0.0:  # GTSAM's cheirality: residual 2 fx, zero Jacobians
        zero = (0.0, 0.0, 0.0)
        return False, 2.0 * fx * w, 2.0 * fx * w, zero, zero, zero, zero
    iz = 1.0 / qz
    x, y = qx * iz, qy * iz
    r0 = (fx * x + skew * y + cx - uv[0]) * w
    r1 = (fy * y + cy - uv[1]) * w
    # rows of d(u, v)/dq, whitened
    a0, a1, a2 = fx * iz * w, skew * iz * w, -(fx * x + skew * y) * iz * w
    b1, b2 = fy * iz * w, -fy * y * iz * w
    w0 = (a1 * qz - a2 * qy, a2 * qx - a0 * qz, a0 * qy - a1 * qx)  # a [q]x
    w1 = (b1 * qz - b2 * qy, b2 * qx, -b1 * qx)
    p0 = (R[0, 0] * a0 + R[0, 1] * a1 + R[0, 2] * a2, R[1, 0] * a0 + R[1, 1] * a1 + R[1, 2] * a2,
          R[2, 0] * a0 + R[2, 1] * a1 + R[2, 2] * a2)  # d/dP = D R^T
    p1 = (R[0, 1] * b1 + R[0, 2] * b2, R[1, 1] * b1 + R[1, 2] * b2, R[2, 1] * b1 + R[2, 2] * b2)
    return True, r0, r1, w0, w1, p0, p1


@numba.njit(cache=True, inline="always")
def _project(R, t, P, uv, sigma, fx, fy, skew, cx, cy, r, J, jacobian=True):
    """Residual r (2,) and, if ``jacobian`` (a constant at each call: the branch compiles away),
    J (2, 9) = [d/dw, d/du, d/dP]; returns in-front."""
    front, r[0], r[1], w0, w1, p0, p1 = _project_rows(R, t, P, uv, sigma, fx, fy, skew, cx, cy)
    if jacobian:
        for j in range(3):
            J[0, j], J[1, j] = w0[j], w1[j]
            J[0, 6 + j], J[1, 6 + j] = p0[j], p1[j]
            if front:  # d/du = -d/dP; behind the camera GTSAM's zeros, +0.0
                J[0, 3 + j], J[1, 3 + j] = -p0[j], -p1[j]
            else:
                J[0, 3 + j] = J[1, 3 + j] = 0.0
    return front


@numba.njit(cache=True)
def _residuals(R, t, points, cam, pt, measured, sigma, fx, fy, skew, cx, cy):
    m = len(cam)
    E = np.empty((m, 2))
    J = np.empty((2, 9))
    for i in range(m):
        _project(R[cam[i]], t[cam[i]], points[pt[i]], measured[i], sigma[i], fx, fy, skew, cx, cy, E[i], J, False)
    return E


@numba.njit(cache=True)
def _jacobians(R, t, points, cam, pt, measured, sigma, fx, fy, skew, cx, cy):
    m = len(cam)
    E = np.empty((m, 2))
    J = np.empty((m, 2, 9))
    for i in range(m):
        _project(R[cam[i]], t[cam[i]], points[pt[i]], measured[i], sigma[i], fx, fy, skew, cx, cy, E[i], J[i])
    return E, J[:, :, :6].copy(), J[:, :, 6:].copy()


@numba.njit(cache=True)
def _normal_equations(R, t, points, cam, pt, measured, sigma, fx, fy, skew, cx, cy,
                      cam_slot, pt_slot, w_block, n_cams, n_points, n_blocks):
    # d/du = -d/dP (above), so an observation's products with the translation columns are those with
    # the point's, negated: A = 2 J_P^T J_P serves U's translation block, V and W's lower half, and
    # B = 2 J_w^T J_P U's off-diagonal block and W's upper half. Negation is exact in floating point,
    # so this is the same numbers, bit for bit, as the products of the full 2 x 9 Jacobian, at half
    # the multiplications; the Jacobian rows come as tuples (registers: 1.34 -> 1.25 ms at k = 40
    # against a (2, 9) array). W is filled on each block's first observation (0.0 + x, the same bits
    # as accumulating from zero) instead of zeroed beforehand: at k = 40 it is 4.5 MB.
    U = np.zeros((n_cams, 6, 6))
    gc = np.zeros((n_cams, 6))
    V = np.zeros((n_points, 3, 3))
    gp = np.zeros((n_points, 3))
    W = np.empty((n_blocks, 6, 3))
    filled = np.zeros(n_blocks, np.bool_)
    A = np.empty((3, 3))
    B = np.empty((3, 3))
    g = np.empty(3)  # 2 J_P^T r
    e = 0.0
    for i in range(len(cam)):
        _, r0, r1, w0, w1, p0, p1 = _project_rows(R[cam[i]], t[cam[i]], points[pt[i]], measured[i], sigma[i],
                                                  fx, fy, skew, cx, cy)
        e += r0 * r0 + r1 * r1
        c, p = cam_slot[cam[i]], pt_slot[pt[i]]
        for a in range(3):
            g[a] = 2.0 * (p0[a] * r0 + p1[a] * r1)
            for b in range(a, 3):
                A[a, b] = A[b, a] = 2.0 * (p0[a] * p0[b] + p1[a] * p1[b])
        if c >= 0:  # U and V are symmetric: the upper triangle here, mirrored below (the same numbers)
            for a in range(3):
                for b in range(3):
                    B[a, b] = 2.0 * (w0[a] * p0[b] + w1[a] * p1[b])
            for a in range(3):
                gc[c, a] += 2.0 * (w0[a] * r0 + w1[a] * r1)
                gc[c, 3 + a] -= g[a]
                for b in range(a, 3):
                    U[c, a, b] += 2.0 * (w0[a] * w0[b] + w1[a] * w1[b])
                    U[c, 3 + a, 3 + b] += A[a, b]
                for b in range(3):
                    U[c, a, 3 + b] -= B[a, b]
        if p >= 0:
            for a in range(3):
                gp[p, a] += g[a]
                for b in range(a, 3):
                    V[p, a, b] += A[a, b]
        if c >= 0 and p >= 0:
            k = w_block[i]
            if filled[k]:
                for a in range(3):
                    for b in range(3):
                        W[k, a, b] += B[a, b]
                        W[k, 3 + a, b] -= A[a, b]
            else:
                filled[k] = True
                for a in range(3):
                    for b in range(3):
                        W[k, a, b] = 0.0 + B[a, b]
                        W[k, 3 + a, b] = 0.0 - A[a, b]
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
