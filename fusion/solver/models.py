"""The image term e(x) of a fusion problem: evaluation, linearisation and update of x.

Two implementations of one small interface, chosen by ``FusionProblem``:

- ``GraphModel``: any ``gtsam.NonlinearFactorGraph``; linearised by GTSAM (``linearize`` +
  ``sparseJacobian_``). The generic path: a GTSAM user's own factor types work.
- ``ProjectionModel``: the project's reprojection factors as arrays (``factors.ProjectionFactors``),
  residuals, Jacobians and normal equations in one compiled pass (numba); about 10x faster, equal to
  GTSAM's to 1e-9 (tested).

Both use the same chart for poses, world-frame translation: ``(R, t) + (w, u) = (R Exp(w), t + u)``,
so x1 (camera positions) is exactly linear in the unknowns (paper Eq. 8 with C1 = I, docs/conventions.md).
Fixed keys are not unknowns: they keep their values and have no columns.
Reduced unknowns (poses and any non-point variable) come first, in sorted key order, 6 per pose
(rotation, then translation); eliminated 3D points follow.
"""

from __future__ import annotations

from collections.abc import Callable, Set
from functools import cached_property
from dataclasses import dataclass
from typing import Protocol, Union

import gtsam
import numba
import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from factors.projection import ProjectionFactors

from ..errors import InvalidProblemError
from .normal import DENSE_LIMIT, NormalEquations, PointBlocks, Step


class ResidualModel(Protocol):
    """What the fusion algorithms need of e(x) = ||E(x)||^2."""

    fixed: frozenset[int]  # keys held constant (not unknowns)
    position_index: dict[int, np.ndarray]  # free pose key -> its 3 translation unknowns (reduced)
    n_residuals: int  # the whitened residuals of e
    n_unknowns: int  # the unknowns (the fixed keys' excluded)

    def error(self, state: "State") -> float: ...
    def linearize(self, state: "State") -> NormalEquations: ...
    def retract(self, state: "State", step: Step) -> "State": ...
    def position(self, state: "State", key: int) -> np.ndarray: ...
    def rotation(self, state: "State", key: int) -> np.ndarray: ...
    def index_of(self, key: int) -> tuple[str, np.ndarray] | None: ...
    def to_values(self, state: "State") -> gtsam.Values: ...


def _lookup(keys: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Index into ``keys`` of each of ``wanted``; InvalidProblemError if one is missing."""
    order = None if np.all(keys[1:] > keys[:-1]) else np.argsort(keys)  # a map window's keys come sorted
    ordered = keys if order is None else keys[order]
    pos = np.minimum(np.searchsorted(ordered, wanted), max(len(keys) - 1, 0))
    if len(keys) == 0 or not np.array_equal(ordered[pos], wanted):
        raise InvalidProblemError("a factor refers to a key that has no value")
    return pos if order is None else order[pos]


def _as_slice(rows: np.ndarray) -> slice | np.ndarray:
    """``rows`` as a slice if they are consecutive (a map window's free cameras and points are):
    numpy then updates them in place, without a gather and a scatter."""
    if len(rows) and np.array_equal(rows, np.arange(rows[0], rows[0] + len(rows))):
        return slice(int(rows[0]), int(rows[0]) + len(rows))
    return rows


# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProjectionState:
    """Poses and points as arrays (the fast path's x)."""

    R: np.ndarray  # (nc, 3, 3) camera-to-world rotations
    t: np.ndarray  # (nc, 3) camera positions (world)
    points: np.ndarray  # (np, 3)


State = Union[ProjectionState, gtsam.Values]  # x as a residual model represents it


class ProjectionModel:
    """e(x) of a ``ProjectionFactors`` batch over cameras ``camera_keys`` and points ``point_keys``."""

    def __init__(
        self,
        factors: ProjectionFactors,
        camera_keys: np.ndarray,
        point_keys: np.ndarray,
        fixed: frozenset[int] = frozenset(),
        rows: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """``rows``: the row in ``camera_keys`` / ``point_keys`` of each factor's pose / point, if the
        caller has them (a map window does), instead of looking the factors' keys up."""
        self.factors = factors
        self.fixed = frozenset(int(k) for k in fixed)
        self.camera_keys = np.asarray(camera_keys, np.uint64)
        self.point_keys = np.asarray(point_keys, np.uint64)
        if rows is None:
            self.obs_camera = _lookup(self.camera_keys, factors.pose_keys)
            self.obs_point = _lookup(self.point_keys, factors.point_keys)
        else:
            self.obs_camera, self.obs_point = (np.asarray(r, np.int64) for r in rows)
            if self.obs_camera.shape != (len(factors),) or self.obs_point.shape != (len(factors),):
                raise InvalidProblemError("rows must give one camera row and one point row per factor")
            for r, n, what in ((self.obs_camera, len(self.camera_keys), "camera"),
                               (self.obs_point, len(self.point_keys), "point")):
                if len(r) and (r.min() < 0 or r.max() >= n):  # the compiled kernels do not check bounds
                    raise InvalidProblemError(f"a {what} row is outside 0..{n - 1}")

        # reduced unknowns: free cameras in sorted key order, 6 each; eliminated: free points
        fixed_arr = np.fromiter((int(k) for k in fixed), np.uint64, len(fixed))
        cam_order = np.argsort(self.camera_keys)
        pt_order = np.argsort(self.point_keys)
        self.free_cams = cam_order[~np.isin(self.camera_keys[cam_order], fixed_arr)]
        self.free_pts = pt_order[~np.isin(self.point_keys[pt_order], fixed_arr)]
        nc, npt = len(self.free_cams), len(self.free_pts)
        self.cam_slot = np.full(len(self.camera_keys), -1)
        self.cam_slot[self.free_cams] = np.arange(nc)
        self.pt_slot = np.full(len(self.point_keys), -1)
        self.pt_slot[self.free_pts] = np.arange(npt)
        self._free_cam_rows, self._free_pt_rows = _as_slice(self.free_cams), _as_slice(self.free_pts)
        self.position_index = {int(self.camera_keys[c]): 6 * s + np.arange(3, 6) for s, c in enumerate(self.free_cams)}
        self._camera_row = {int(k): i for i, k in enumerate(self.camera_keys)}

    @property
    def n_residuals(self) -> int:
        """The whitened residuals of e: two per factor."""
        return 2 * len(self.factors)

    @property
    def n_unknowns(self) -> int:
        """6 per free camera, 3 per free point."""
        return 6 * len(self.free_cams) + 3 * len(self.free_pts)

    @cached_property
    def _pattern(self) -> tuple[PointBlocks, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """The blocks of W, one per (free camera, free point) pair: their pattern (BSR: sorted by
        camera then point), the block of each factor (-1: none), and the entries of U's 6 x 6
        diagonal blocks. The same for every linearisation of this window; built on the first one
        (a model only evaluated, the SfM's window RMS, never pays for it)."""
        nc, npt = len(self.free_cams), len(self.free_pts)
        blocks, w_block = PointBlocks.of_observations(6, 6 * nc, self.cam_slot[self.obs_camera],
                                                      self.pt_slot[self.obs_point], npt)
        block = np.arange(nc).repeat(36)  # row-major within a block
        U_index = (6 * block + np.tile(np.arange(6).repeat(6), nc), 6 * block + np.tile(np.arange(6), 6 * nc))
        return blocks, w_block, U_index

    # --- state ----------------------------------------------------------------------------------
    def state_from_values(self, values: gtsam.Values) -> ProjectionState:
        try:
            poses = [values.atPose3(int(k)) for k in self.camera_keys]
            pts = np.array([values.atPoint3(int(k)) for k in self.point_keys]).reshape(-1, 3)
        except RuntimeError as exc:
            raise InvalidProblemError(f"values do not hold the graph's poses and points: {exc}") from exc
        R = np.array([p.rotation().matrix() for p in poses]).reshape(-1, 3, 3)
        t = np.array([p.translation() for p in poses]).reshape(-1, 3)
        return ProjectionState(R, t, pts)

    def to_values(self, state: ProjectionState) -> gtsam.Values:
        values = gtsam.Values()
        for k, R, t in zip(self.camera_keys, state.R, state.t):
            values.insert(int(k), gtsam.Pose3(gtsam.Rot3(R), t))
        for k, p in zip(self.point_keys, state.points):
            values.insert(int(k), gtsam.Point3(*p))
        return values

    def position(self, state: ProjectionState, key: int) -> np.ndarray:
        return state.t[self._camera_row[key]]

    def rotation(self, state: ProjectionState, key: int) -> np.ndarray:
        return state.R[self._camera_row[key]]

    def index_of(self, key: int) -> tuple[str, np.ndarray] | None:
        """Where variable ``key``'s unknowns are: ("reduced", its indices) or ("point", [its point])."""
        if key in self.position_index:
            start = int(self.position_index[key][0]) - 3
            return "reduced", np.arange(start, start + 6)
        hit = np.flatnonzero(self.point_keys == np.uint64(key))
        if len(hit) and self.pt_slot[hit[0]] >= 0:
            return "point", np.array([self.pt_slot[hit[0]]])
        return None

    # --- e(x) and its linearisation --------------------------------------------------------------
    def residuals(self, state: ProjectionState) -> np.ndarray:
        """Whitened residuals (m, 2), one row per factor."""
        return self.factors.residuals(state.R, state.t, state.points, self.obs_camera, self.obs_point)

    def error(self, state: ProjectionState) -> float:
        E = self.residuals(state).ravel()
        return float(E @ E)

    def linearize(self, state: ProjectionState) -> NormalEquations:
        nc, npt = len(self.free_cams), len(self.free_pts)
        blocks, w_block, U_index = self._pattern
        _, U_blocks, g_c, V, g_p, W_blocks = self.factors.normal_equations(
            state.R, state.t, state.points, self.obs_camera, self.obs_point, self.cam_slot, self.pt_slot,
            w_block, nc, npt, len(blocks.indices))
        if 6 * nc > DENSE_LIMIT[6]:  # a long sequence: U block-diagonal and sparse, the reduced system a band
            U = sp.bsr_matrix((U_blocks, np.arange(nc), np.arange(nc + 1)), shape=(6 * nc, 6 * nc))
        else:
            U = np.zeros((6 * nc, 6 * nc))
            U[U_index] = U_blocks.ravel()  # a pose block only meets itself: U is block-diagonal
        return NormalEquations(U=U, W_blocks=W_blocks, V=V, g=Step(g_c.ravel(), g_p), blocks=blocks)

    def retract(self, state: ProjectionState, step: Step) -> ProjectionState:
        d = step.reduced.reshape(-1, 6)
        cams, pts = self._free_cam_rows, self._free_pt_rows
        R = state.R.copy()
        t = state.t.copy()
        points = state.points.copy()
        R[cams] = state.R[cams] @ Rotation.from_rotvec(d[:, :3]).as_matrix()
        t[cams] += d[:, 3:]
        points[pts] += step.points
        return ProjectionState(R, t, points)


# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PositionKind:
    """A GTSAM variable type with a position: how to read its (R, t) and rebuild it at a new (R, t)
    with the rest of its tangent step (a camera's calibration, a NavState's velocity)."""

    name: str
    get: Callable[[gtsam.Values, int], object]
    pose: Callable[[object], tuple[np.ndarray, np.ndarray]]  # camera-to-world (or body-to-world) R, t
    rebuild: Callable[[object, np.ndarray, np.ndarray, np.ndarray], object]


def _pinhole(name: str) -> PositionKind:
    camera = getattr(gtsam, f"PinholeCamera{name}")

    def rebuild(cam, R, t, rest):
        calibration = cam.calibration()
        calibration = calibration.retract(rest) if len(rest) else calibration
        return camera(gtsam.Pose3(gtsam.Rot3(R), t), calibration)

    return PositionKind(f"PinholeCamera{name}", lambda v, k: getattr(v, f"atPinholeCamera{name}")(k),
                        lambda c: (c.pose().rotation().matrix(), c.pose().translation()), rebuild)


# Every kind's tangent starts (rotation, translation): GTSAM moves the translation by R v (Pose3's
# Expmap, PinholeCamera's pose, NavState's retract alike), our chart by u in the world frame (C1 = I).
POSITION_KINDS = [
    PositionKind("Pose3", lambda v, k: v.atPose3(k), lambda p: (p.rotation().matrix(), p.translation()),
                 lambda p, R, t, rest: gtsam.Pose3(gtsam.Rot3(R), t)),
    PositionKind("NavState", lambda v, k: v.atNavState(k), lambda n: (n.attitude().matrix(), n.position()),
                 lambda n, R, t, rest: gtsam.NavState(gtsam.Rot3(R), t, n.velocity() + n.attitude().matrix() @ rest)),
    *(_pinhole(name) for name in ("Cal3_S2", "Cal3Bundler", "Cal3DS2", "Cal3Fisheye", "Cal3Unified", "Cal3f")),
]


def position_kind(values: gtsam.Values, key: int, dim: int) -> PositionKind | None:
    """The kind of the variable ``key`` if it has a position (Pose3, PinholeCamera*, NavState)."""
    if dim < 6:
        return None
    for kind in POSITION_KINDS:
        try:
            kind.get(values, key)
        except RuntimeError:
            continue
        return kind
    return None


@dataclass(frozen=True)
class _GraphLayout:
    our_col: np.ndarray  # GTSAM's Jacobian column -> ours (-1: a fixed key's), then b's
    pose_of: np.ndarray  # a pose translation column -> the pose's index in ``poses`` (else -1)
    pose_base: np.ndarray  # each pose's first translation column (ours)
    poses: list[int]
    w_indptr: np.ndarray
    w_indices: np.ndarray
    blocks: PointBlocks


@numba.njit(cache=True)
def _accumulate_normal_equations(i, j, s, n_rows, our_col, pose_of, pose_base, R, nr, npt, w_indptr, w_indices,
                                 w_slot, dense):
    """H = 2 J^T J and g = 2 J^T E from GTSAM's triplets (row, column, value; the last column is b =
    -E), in one pass over the rows: each row charted (the translation columns of pose p: J_u[c] =
    sum_a J_v[a] R_p[c, a]) and its outer products added to U (dense, or as COO entries), to W's
    blocks (found in W's BSR pattern, stored at ``w_slot``: in point order) and to V. A row meets at most one point (``GraphModel`` eliminates points that share no
    factor)."""
    n_ours = nr + 3 * npt
    b_col = len(our_col) - 1
    row_ptr = np.zeros(n_rows + 1, np.int64)  # the triplets bucketed by row (GTSAM emits them by key)
    for t in range(len(i)):
        row_ptr[i[t] + 1] += 1
    row_ptr = np.cumsum(row_ptr)
    order = np.empty(len(i), np.int64)
    fill = row_ptr[:-1].copy()
    for t in range(len(i)):
        order[fill[i[t]]] = t
        fill[i[t]] += 1
    U = np.zeros((nr, nr) if dense else (0, 0))
    n_coo = 0
    if not dense:
        for r in range(n_rows):
            n = row_ptr[r + 1] - row_ptr[r] + 2 * 3  # a translation entry may widen to three
            n_coo += n * n
    u_rows, u_cols, u_vals = np.empty(n_coo, np.int64), np.empty(n_coo, np.int64), np.empty(n_coo)
    n_coo = 0
    H = nr // (len(w_indptr) - 1) if nr else 1  # W's block height
    W = np.zeros((len(w_indices), H, 3))
    V = np.zeros((npt, 3, 3))
    g = np.zeros(n_ours)
    slot = np.full(n_ours, -1, np.int64)  # our column -> its place in the current row
    cols = np.empty(n_ours, np.int64)
    vals = np.empty(n_ours)
    for r in range(n_rows):
        n, e = 0, 0.0
        for q in range(row_ptr[r], row_ptr[r + 1]):
            t = order[q]
            col = j[t]
            if col == b_col:
                e = -s[t]
                continue
            ours = our_col[col]
            if ours < 0:  # a fixed key's column
                continue
            p = pose_of[col]
            width = 1 if p < 0 else 3
            for c in range(width):
                oc = ours if p < 0 else pose_base[p] + c
                v = s[t] if p < 0 else s[t] * R[p, c, ours - pose_base[p]]
                if slot[oc] < 0:
                    slot[oc] = n
                    cols[n] = oc
                    vals[n] = 0.0
                    n += 1
                vals[slot[oc]] += v
        point, n_red = -1, 0  # the row's reduced entries first, then its point's (at most three)
        for m in range(n):
            slot[cols[m]] = -1
            g[cols[m]] += 2.0 * vals[m] * e
        for m in range(n):
            if cols[m] < nr:
                cols[n_red], cols[m] = cols[m], cols[n_red]
                vals[n_red], vals[m] = vals[m], vals[n_red]
                n_red += 1
        if n_red < n:
            point = (cols[n_red] - nr) // 3
            for a in range(n_red, n):
                for b in range(n_red, n):
                    V[point, cols[a] - nr - 3 * point, cols[b] - nr - 3 * point] += 2.0 * vals[a] * vals[b]
        for a in range(n_red):
            ca, va = cols[a], vals[a]
            for b in range(n_red):
                if dense:
                    U[ca, cols[b]] += 2.0 * va * vals[b]
                else:
                    u_rows[n_coo], u_cols[n_coo], u_vals[n_coo] = ca, cols[b], 2.0 * va * vals[b]
                    n_coo += 1
            if point >= 0:  # W's block (row ca, this point), among the block row's sorted partners
                lo, hi = w_indptr[ca // H], w_indptr[ca // H + 1]
                while lo < hi:
                    mid = (lo + hi) // 2
                    if w_indices[mid] < point:
                        lo = mid + 1
                    else:
                        hi = mid
                for b in range(n_red, n):
                    W[w_slot[lo], ca % H, cols[b] - nr - 3 * point] += 2.0 * va * vals[b]
    return U, u_rows[:n_coo], u_cols[:n_coo], u_vals[:n_coo], W, V, g


class GraphModel:
    """e(x) = 2 * graph.error(x) for any GTSAM graph, linearised by GTSAM."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, fixed: frozenset[int]):
        self.graph = graph
        self.fixed = frozenset(int(k) for k in fixed)
        keys = sorted(int(k) for k in graph.keyVector())
        missing = [k for k in keys if not values.exists(k)]
        if missing:
            raise InvalidProblemError(f"values have no entry for graph key {gtsam.DefaultKeyFormatter(missing[0])}")
        zero = values.zeroVectors()
        dims = {k: len(zero.at(k)) for k in keys}
        self._kind = {k: position_kind(values, k, dims[k]) for k in keys}
        self._is_pose = {k: self._kind[k] is not None for k in keys}
        free = [k for k in keys if k not in fixed]

        # eliminate dim-3 non-pose variables that share no factor with each other (greedy)
        neighbours: dict[int, set[int]] = {k: set() for k in keys}
        for i in range(graph.size()):
            factor = graph.at(i)
            if factor is None:
                continue
            fkeys = [int(k) for k in factor.keys()]
            for k in fkeys:
                neighbours[k].update(fkeys)
        self._neighbours = neighbours
        eliminated: list[int] = []
        chosen: set[int] = set()
        for k in free:
            if dims[k] == 3 and not self._is_pose[k] and not (neighbours[k] - {k}) & chosen:
                eliminated.append(k)
                chosen.add(k)
        reduced = [k for k in free if k not in chosen]
        self.reduced_keys, self.point_keys = reduced, eliminated
        self.nr = sum(dims[k] for k in reduced)

        # columns: GTSAM's sparseJacobian_ uses sorted key order; ours is reduced keys then points
        gtsam_offset = dict(zip(keys, np.cumsum([0] + [dims[k] for k in keys[:-1]])))
        self._gtsam_columns = sum(dims.values())
        self._our_offset: dict[int, int] = {}
        offset = 0
        for k in reduced + eliminated:
            self._our_offset[k] = offset
            offset += dims[k]
        self._dims = dims
        self._gtsam_offset = gtsam_offset
        self.position_index = {
            k: self._our_offset[k] + np.arange(3, 6) for k in reduced if self._is_pose[k]
        }
        self.n_residuals = sum(graph.at(i).dim() for i in range(graph.size()) if graph.at(i) is not None)
        self.n_unknowns = self.nr + 3 * len(eliminated)

    def error(self, values: gtsam.Values) -> float:
        return 2.0 * self.graph.error(values)

    def _pose(self, values: gtsam.Values, key: int) -> tuple[np.ndarray, np.ndarray]:
        kind = self._kind[key]
        return kind.pose(kind.get(values, key))

    def position(self, values: gtsam.Values, key: int) -> np.ndarray:
        return self._pose(values, key)[1]

    def rotation(self, values: gtsam.Values, key: int) -> np.ndarray:
        return self._pose(values, key)[0]

    def index_of(self, key: int) -> tuple[str, np.ndarray] | None:
        """Where variable ``key``'s unknowns are: ("reduced", its indices) or ("point", [its point])."""
        if key in self.point_keys:
            return "point", np.array([self.point_keys.index(key)])
        if key in self._our_offset:
            return "reduced", self._our_offset[key] + np.arange(self._dims[key])
        return None

    def to_values(self, values: gtsam.Values) -> gtsam.Values:
        return values

    @cached_property
    def _layout(self) -> "_GraphLayout":
        """Where each of GTSAM's Jacobian columns goes in ours, and W's block pattern (every reduced
        row against every point a factor couples it with): fixed for the graph."""
        n_cols = self._gtsam_columns
        our_col = np.full(n_cols + 1, -1, np.int64)  # GTSAM column -> ours (-1: a fixed key's; last: b)
        pose_of = np.full(n_cols + 1, -1, np.int64)  # a pose translation column: its pose's index
        poses = [k for k in self.reduced_keys if self._is_pose[k]]
        pose_index = {k: i for i, k in enumerate(poses)}
        for k, ours in self._our_offset.items():
            base, d = self._gtsam_offset[k], self._dims[k]
            our_col[base:base + d] = ours + np.arange(d)
            if self._is_pose[k]:
                pose_of[base + 3:base + 6] = pose_index[k]
        point_index = {k: i for i, k in enumerate(self.point_keys)}
        # W's blocks: (6, 3) if every reduced unknown is a 6-dof pose (the compiled kernels for whole
        # pose blocks), else (1, 3), one per reduced row
        H = 6 if all(self._dims[k] == 6 for k in self.reduced_keys) else 1
        rows, cols = [], []
        for k in self.reduced_keys:
            partners = sorted(point_index[p] for p in self._neighbours[k] if p in point_index)
            for r in range(self._our_offset[k] // H, (self._our_offset[k] + self._dims[k]) // H):
                rows += [r] * len(partners)
                cols += partners
        w_indptr = np.searchsorted(np.asarray(rows, np.int64), np.arange(self.nr // H + 1))
        w_indices = np.asarray(cols, np.int64)
        pose_base = np.array([self._our_offset[k] + 3 for k in poses], np.int64)
        blocks = PointBlocks.of_pattern(H, self.nr, w_indptr, w_indices, len(point_index))
        return _GraphLayout(our_col, pose_of, pose_base, poses, w_indptr, w_indices, blocks)

    def linearize(self, values: gtsam.Values) -> NormalEquations:
        """GTSAM linearises (whitened Jacobian triplets); one compiled pass over its rows charts them
        (a pose's translation columns times R^T: v = R^T u) and accumulates H = 2 J^T J straight into
        U, W's fixed block pattern and V, and g = 2 J^T E. (A scipy.sparse J^T J took 3x longer.)"""
        layout = self._layout
        triplets = self.graph.linearize(values).sparseJacobian_()
        i, j = triplets[0].astype(np.int64) - 1, triplets[1].astype(np.int64) - 1
        n_rows = int(i.max()) + 1 if len(i) else 0
        R = np.array([self.rotation(values, k) for k in layout.poses]).reshape(-1, 3, 3)
        nr, npt = self.nr, len(self.point_keys)
        dense = nr <= DENSE_LIMIT[layout.blocks.H]
        U, u_rows, u_cols, u_vals, W_blocks, V, g = _accumulate_normal_equations(
            i, j, triplets[2], n_rows, layout.our_col, layout.pose_of, layout.pose_base, R, nr, npt,
            layout.w_indptr, layout.w_indices, layout.blocks.bsr_order, dense)
        gs = Step(g[:nr], g[nr:].reshape(-1, 3))
        if not dense:  # a large graph: U stays sparse, the reduced system is banded
            U_sparse = sp.csr_matrix((u_vals, (u_rows, u_cols)), shape=(nr, nr))
            return NormalEquations(U_sparse, W_blocks, V, gs, layout.blocks.coupling(U_sparse))
        return NormalEquations(U, W_blocks, V, gs, layout.blocks)

    def retract(self, values: gtsam.Values, step: Step) -> gtsam.Values:
        delta = gtsam.VectorValues()
        poses = {}
        for k in self.reduced_keys:
            o, d = self._our_offset[k], self._dims[k]
            x = step.reduced[o : o + d]
            if self._is_pose[k]:  # rebuilt in our chart: R Exp(w), t + u exactly
                kind = self._kind[k]
                variable = kind.get(values, k)
                R, t = kind.pose(variable)
                R_new = gtsam.Rot3(R).compose(gtsam.Rot3.Expmap(x[:3])).matrix()
                poses[k] = kind.rebuild(variable, R_new, t + x[3:6], x[6:])
                delta.insert(k, np.zeros(d))
            else:
                delta.insert(k, x)
        for n, k in enumerate(self.point_keys):
            delta.insert(k, step.points[n])
        new = values.retract(delta)
        for k, pose in poses.items():
            new.update(k, pose)
        return new


# --------------------------------------------------------------------------------------------------
def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class LeverArmModel:
    """A residual model whose GPS-keyed poses are charted at their antenna, ``t + R l`` (``l`` in the
    body frame): (R, a) + (w, u) = (R Exp(w), a + u), the body origin following as t = a - R l.

    The antenna position is then exactly linear in the unknowns (C1 = I, C2 = 0 in Eq. 8), so UBA and
    IBA minimise the antenna's distance to the GPS and EBA's c_alpha(x) = 0 holds as without a lever
    arm. The image Jacobians of the wrapped model (world-translation chart) are converted per pose:
    d t = u + R [l]x w, i.e. J' = J T with T = [[I, 0], [R [l]x, I]] on (w, u) (U' = T^T U T,
    W' = T^T W, g' = T^T g)."""

    def __init__(self, model: ResidualModel, lever_arm: np.ndarray, keys: Set[int]):
        self.model = model
        self.lever_arm = np.asarray(lever_arm, float).reshape(3)
        self.keys = [int(k) for k in keys]
        self.fixed = model.fixed
        self.position_index = model.position_index
        self.factors = getattr(model, "factors", None)
        self.n_residuals, self.n_unknowns = getattr(model, "n_residuals", 0), getattr(model, "n_unknowns", 0)

    def error(self, state: State) -> float:
        return self.model.error(state)

    def position(self, state: State, key: int) -> np.ndarray:
        p = self.model.position(state, key)
        return p + self.model.rotation(state, key) @ self.lever_arm if key in self.keys else p

    def rotation(self, state: State, key: int) -> np.ndarray:
        return self.model.rotation(state, key)

    def index_of(self, key: int) -> tuple[str, np.ndarray] | None:
        return self.model.index_of(key)

    def to_values(self, state: State) -> gtsam.Values:
        return self.model.to_values(state)

    def _blocks(self, state: State) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(rotation indices, translation indices, R [l]x) of every antenna-charted pose."""
        out = []
        for k in self.keys:
            u = self.model.position_index[k]
            out.append((u - 3, u, self.model.rotation(state, k) @ _skew(self.lever_arm)))
        return out

    def chart(self, state: State, n: int) -> sp.csr_matrix:
        """T (n x n) with d_ours-of-the-wrapped-model = T d_antenna."""
        T = sp.identity(n, format="lil")
        for w, u, A in self._blocks(state):
            T[np.ix_(u, w)] = A
        return T.tocsr()

    def linearize(self, state: State) -> NormalEquations:
        lin = self.model.linearize(state)
        nr = len(lin.g.reduced)
        T = self.chart(state, nr)
        U = T.T @ lin.U @ T
        U = U if sp.issparse(lin.U) else np.asarray(U)
        g = T.T @ lin.g.reduced
        b = lin.blocks
        if b.H == 6:  # each pose's 6 rows are whole blocks: the pattern stays
            data = lin.W_blocks.copy()
            for w, u, A in self._blocks(state):
                row_block = w[0] // 6
                blocks = b.bsr_order[b.indptr[row_block]:b.indptr[row_block + 1]]
                data[blocks, :3, :] += np.einsum("ji,bjk->bik", A, data[blocks, 3:, :])
            return NormalEquations(U=U, W_blocks=data, V=lin.V, g=Step(g, lin.g.points), blocks=b)
        W = sp.bsr_matrix((T.T @ lin.W.tocsr()).tocsr(), blocksize=(1, 3))
        return NormalEquations.from_bsr(U, W, lin.V, Step(g, lin.g.points))

    def retract(self, state: State, step: Step) -> State:
        """The antenna moves by u exactly: the body origin's translation step is u + R (l - Exp(w) l)."""
        reduced = step.reduced.copy()
        lever = self.lever_arm
        for k in self.keys:
            u = self.model.position_index[k]
            turn = Rotation.from_rotvec(reduced[u - 3]).as_matrix()
            reduced[u] += self.model.rotation(state, k) @ (lever - turn @ lever)
        return self.model.retract(state, Step(reduced, step.points))

