"""Incremental monocular SfM with local bundle adjustment (Mouragnon et al. 2009, as in Sec. 5.1).

The start of the sequence is reconstructed by two-view geometry (essential matrix, OpenCV), then for
every new keyframe: (2) its pose by P3P (OpenCV's AP3P) inside RANSAC against the reconstructed
points, (3) triangulation of new points with angle, depth and reprojection checks, (4) local BA of
the n = 3 most recent keyframes with the reprojection errors of their points in the N = 10 most recent
keyframes (older poses fixed: no gauge freedom), followed by inlier selection by a reprojection
threshold. Only the measurements are read: keyframe times and 2D observations with track ids.

Poses are camera-to-world ``(R, t)``: camera x right, y down, z forward; ``t`` is the camera centre.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np
from gtsam.symbol_shorthand import L, X

from factors.projection import Calibration, ProjectionFactors

from ..solver.lm import bundle_adjust
from ..solver.models import ProjectionModel, ProjectionState
from ..errors import FusionError, InvalidProblemError
from .registration import Similarity

log = logging.getLogger(__name__)

# Tracks are split every 5 views (Sec. 4.3: "track whose length is larger than 5 is splitted in
# several tracks"): the simulator's tracks, the real features' and the SfM's look-back all use this.
MAX_TRACK_VIEWS = 5


def triangulation_angle(points: np.ndarray, centre_a: np.ndarray, centre_b: np.ndarray) -> np.ndarray:
    """Angle (degrees) at each point between the rays from camera centres a and b (row-wise, broadcast)."""
    ra, rb = np.asarray(points) - centre_a, np.asarray(points) - centre_b
    cos = np.einsum("...i,...i->...", ra, rb) / (np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1) + 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def split_tracks(frame: np.ndarray, landmark: np.ndarray, max_length: int = MAX_TRACK_VIEWS,
                 first_length: np.ndarray | None = None) -> np.ndarray:
    """Track ids for observations (frame, landmark) sorted by (landmark, frame): a landmark's run of
    consecutive frames is one track, cut every ``max_length`` views (Sec. 4.3). Returns -1 for an
    observation left alone by a cut or a gap. ``first_length[landmark]`` is the length of the first
    piece of a run that starts at frame 0 (it began before the data did)."""
    track = np.full(len(frame), -1, np.int64)
    next_id = 0
    start = 0
    for i in range(1, len(frame) + 1):
        limit = max_length if first_length is None or frame[start] != 0 else first_length[landmark[start]]
        if i == len(frame) or landmark[i] != landmark[start] or frame[i] != frame[i - 1] + 1 or i - start == limit:
            if i - start >= 2:
                track[start:i] = next_id
                next_id += 1
            start = i
    return track


@dataclass(frozen=True)
class SfMConfig:
    n: int = 3  # keyframes optimised by the local BA (Sec. 5.1)
    N: int = 10  # keyframes whose observations enter the local BA's e (Sec. 5.1)
    lba_iterations: int = 5  # LM iterations, all of them (the e of N keyframes hides a slow start)
    pixel_sigma: float = 1.0
    inlier_threshold: float = 4.0  # px: observations beyond are outliers (a residual norm)
    pnp_threshold: float = 3.0  # px, RANSAC
    pnp_iterations: int = 200
    pnp_min_points: int = 12
    min_angle_deg: float = 1.0  # triangulation angle of a new point
    init_min_parallax: float = 12.0  # px, median displacement between the two initial keyframes
    init_min_matches: int = 60
    max_track_span: int = MAX_TRACK_VIEWS  # tracks are at most this many keyframes long (Sec. 4.3)
    max_predicted: int = 5  # keyframes in a row that may take the constant-velocity pose when P3P fails


@dataclass
class KeyframeObservations:
    tracks: np.ndarray  # (m,) sorted
    uv: np.ndarray  # (m, 2)
    point: np.ndarray  # (m,) point index or -1
    inlier: np.ndarray  # (m,) bool


@dataclass
class StageTimes:
    pose: float = 0.0
    triangulation: float = 0.0
    lba: float = 0.0


@dataclass
class MapWindow:
    """A BA problem over some keyframes of the map: free ones and fixed observers. The state's
    cameras are the free keyframes (ascending), then the fixed ones."""

    free: np.ndarray  # keyframe indices
    fixed: np.ndarray
    points: np.ndarray  # point indices
    factors: ProjectionFactors
    model: ProjectionModel
    state: ProjectionState

    def row(self, keyframe: int) -> int:
        """The row of a free keyframe in the window's state."""
        row = int(np.searchsorted(self.free, keyframe))
        if row >= len(self.free) or self.free[row] != keyframe:
            raise InvalidProblemError(f"keyframe {keyframe} is not free in this window")
        return row


@dataclass(frozen=True)
class SfMMap:
    """A map at the end of a sequence: every keyframe's camera-to-world pose, the 3D point of every
    reconstructed track and the inlier observations (keyframe, track) of those points."""

    R: np.ndarray  # (n, 3, 3)
    t: np.ndarray  # (n, 3)
    track: np.ndarray  # (m,) track ids
    point: np.ndarray  # (m, 3)
    obs_keyframe: np.ndarray  # (o,)
    obs_track: np.ndarray  # (o,)


class SfMFailure(FusionError):
    """A keyframe could not be added (too few points for its pose, or no initialisation)."""


def _read_only(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


class MapView:
    """The map as it stands, read-only: what the pipeline and the baselines read of the SfM. Each
    property is a view of the current arrays that refuses writes (the map changes through
    ``IncrementalSfM``'s methods only)."""

    def __init__(self, sfm: "IncrementalSfM"):
        self._sfm = sfm

    @property
    def R(self) -> np.ndarray:
        """(n, 3, 3) camera-to-world rotations of the keyframes."""
        return _read_only(self._sfm._R)

    @property
    def t(self) -> np.ndarray:
        """(n, 3) camera centres."""
        return _read_only(self._sfm._t)

    @property
    def times(self) -> np.ndarray:
        return np.array(self._sfm._times)

    @property
    def posed(self) -> np.ndarray:
        """(n,) whether each keyframe has a pose of its own (not held from its predecessor)."""
        return np.array(self._sfm._posed, bool)

    @property
    def points(self) -> np.ndarray:
        return _read_only(self._sfm._points)

    @property
    def alive(self) -> np.ndarray:
        return _read_only(self._sfm._alive)

    @property
    def base(self) -> int:
        """The first keyframe of the current map (a restart moves it)."""
        return self._sfm._base


@dataclass(frozen=True)
class Views:
    """Inlier observations of one keyframe of reconstructed points: observation index, point, pixel."""

    index: np.ndarray
    point: np.ndarray
    uv: np.ndarray


def pnp_pose(points: np.ndarray, uv: np.ndarray, K: np.ndarray, R_pred: np.ndarray, t_pred: np.ndarray,
             config: SfMConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """The camera pose (R camera-to-world, t centre) from known points and their pixels: P3P (AP3P)
    inside RANSAC, refined on its inliers. A minimal solution can put the points behind the camera or
    flip the pose, and the refinement can diverge (a few points at 10^6 m after a local BA: a pose
    10^5 m off whose inliers reprojected at 200 px, suburban world 4): such a pose is refused and
    RANSAC retried from the prediction (R_pred, t_pred) with iterative PnP. None if both are refused."""
    rvec0, _ = cv2.Rodrigues(R_pred.T)
    tvec0 = (-R_pred.T @ t_pred).reshape(3, 1)
    for flags, guess in ((cv2.SOLVEPNP_AP3P, False), (cv2.SOLVEPNP_ITERATIVE, True)):
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points, uv, K, None, rvec0, tvec0, useExtrinsicGuess=guess, iterationsCount=config.pnp_iterations,
            reprojectionError=config.pnp_threshold, confidence=0.999, flags=flags)
        if not ok or inliers is None or len(inliers) < config.pnp_min_points:
            continue
        inliers = inliers.ravel()
        ok, rvec, tvec = cv2.solvePnP(points[inliers], uv[inliers], K, None, rvec, tvec,
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        projected, _ = cv2.projectPoints(points[inliers], rvec, tvec, K, None)
        kept = np.sum(np.linalg.norm(projected.reshape(-1, 2) - uv[inliers], axis=1) < config.pnp_threshold)
        R_cw, _ = cv2.Rodrigues(rvec)
        R, t = R_cw.T, (-R_cw.T @ tvec).ravel()
        if kept < max(config.pnp_min_points, len(inliers) // 2):
            log.info("PnP refined on %d inliers reprojects %d of them within %.0f px: refused",
                     len(inliers), kept, config.pnp_threshold)
        elif _plausible(R, t, R_pred, points[inliers]):
            return R, t
    return None


def _plausible(R: np.ndarray, t: np.ndarray, R_pred: np.ndarray, points: np.ndarray) -> bool:
    """Points in front of the camera, and a rotation within 45 degrees of the prediction."""
    in_front = np.mean((points - t) @ R[:, 2] > 0)
    cos = (np.trace(R_pred.T @ R) - 1.0) / 2.0
    return in_front > 0.9 and cos > np.cos(np.radians(45.0))


class IncrementalSfM:
    """The map: keyframe poses, 3D points and observations, grown one keyframe at a time.

    Read through ``map`` (a read-only ``MapView``), ``views(k)`` and ``window(...)``; changed
    through ``add_keyframe``, ``write_back``, ``set_pose`` / ``set_points``, ``apply_similarity``,
    ``hold_pose`` and ``restart``."""

    def __init__(self, calibration: Calibration, config: SfMConfig = SfMConfig(), seed: int = 0):
        self.calibration = calibration.undistorted  # the observations are undistorted pixels
        self.config = config
        self.K = calibration.matrix()
        cv2.setRNGSeed(seed)  # OpenCV's RANSAC draws from its global RNG
        self._R = np.zeros((0, 3, 3))
        self._t = np.zeros((0, 3))
        self._times: list[float] = []
        self._posed: list[bool] = []
        self._obs: list[KeyframeObservations] = []
        self._points = np.zeros((0, 3))
        self._alive = np.zeros(0, bool)
        self._track_point: dict[int, int] = {}
        self._initialised = False
        self._base = 0  # first keyframe of the current map (a restart moves it)
        self.base_step = 1.0  # length of the initial baseline per keyframe (1: arbitrary scale)
        self._predicted_run = 0  # keyframes in a row whose pose came from the motion model
        self._stage = StageTimes()
        self.map = MapView(self)

    # --- public -------------------------------------------------------------------------------
    @property
    def n_keyframes(self) -> int:
        return len(self._obs)

    @property
    def initialised(self) -> bool:
        """False while the SfM initialises by two-view geometry (at the start, after a restart)."""
        return self._initialised

    @property
    def pose_predicted(self) -> bool:
        """Whether the newest keyframe's pose came from the constant-velocity model (P3P failed)."""
        return self._predicted_run > 0

    def stage_seconds(self) -> dict[str, float]:
        """Seconds spent so far in each step (pose, triangulation, local BA)."""
        return dict(vars(self._stage))

    def views(self, k: int, inliers: bool = True) -> Views:
        """Keyframe k's observations of reconstructed points (alive or not): its inliers, or all."""
        o = self._obs[k]
        index = np.flatnonzero((o.point >= 0) & o.inlier) if inliers else np.flatnonzero(o.point >= 0)
        return Views(index, o.point[index], o.uv[index])

    def add_keyframe(self, time_s: float, tracks: np.ndarray, uv: np.ndarray) -> list[int]:
        """Add a keyframe's observations; returns the keyframes posed by this call (several when
        the initialisation succeeds, none while it waits)."""
        order = np.argsort(tracks, kind="stable")
        tracks, uv = np.asarray(tracks, np.int64)[order], np.asarray(uv, float)[order]
        m = len(tracks)
        self._obs.append(KeyframeObservations(tracks, uv, np.full(m, -1), np.ones(m, bool)))
        self._times.append(float(time_s))
        self._posed.append(False)
        self._R = np.concatenate([self._R, np.eye(3)[None]])
        self._t = np.concatenate([self._t, np.zeros((1, 3))])
        j = self.n_keyframes - 1
        if not self._initialised:
            return self._try_initialise()
        self._process(j)
        return [j]

    def restart(self, j: int) -> None:
        """The map is lost at keyframe j: re-initialise by two-view geometry from keyframe j + 1 on,
        starting at the last pose and with the recent speed as the new baseline's scale (documented
        fallback; the old points are dropped). Positions stay continuous, the scale approximately so."""
        posed = [k for k in range(max(0, j - 10), j) if self._posed[k]]
        steps = np.linalg.norm(np.diff(self._t[posed], axis=0), axis=1) if len(posed) > 1 else np.zeros(0)
        self.base_step = float(np.median(steps)) if len(steps) and np.median(steps) > 0 else self.base_step
        self._alive[:] = False
        self._initialised = False
        self._base = j + 1
        self._predicted_run = 0
        log.warning("map lost at keyframe %d: re-initialising from keyframe %d", j, j + 1)

    def final_map(self, points_kept: set[int] | None = None) -> SfMMap:
        """The map as it stands (alive points, or those of ``points_kept``; their inlier observations)."""
        tracks = np.array(sorted(self._track_point), np.int64)
        points = self._points_of(tracks)
        alive = self._alive.copy()
        if points_kept is not None:
            alive &= np.isin(np.arange(len(alive)), np.fromiter(points_kept, int, len(points_kept)))
        alive = alive[points] if len(points) else np.zeros(0, bool)
        keyframes, obs_tracks = [], []
        kept = np.zeros(len(self._points), bool)
        kept[points[alive]] = True
        for k, o in enumerate(self._obs):
            sel = o.inlier & (o.point >= 0)
            sel[sel] = kept[o.point[sel]]
            keyframes.append(np.full(int(sel.sum()), k))
            obs_tracks.append(o.tracks[sel])
        return SfMMap(self._R.copy(), self._t.copy(), tracks[alive], self._points[points[alive]].reshape(-1, 3),
                      np.concatenate(keyframes + [np.zeros(0, int)]), np.concatenate(obs_tracks + [np.zeros(0, int)]))

    # --- the map's state is changed through these (the pipeline and the baselines use them) --------
    def set_pose(self, k: int, R: np.ndarray, t: np.ndarray) -> None:
        """Keyframe k's camera-to-world pose, estimated elsewhere (a fusion, a smoother)."""
        self._R[k], self._t[k] = R, t

    def hold_pose(self, k: int) -> None:
        """Keyframe k, whose pose failed, keeps its predecessor's pose (never NaN)."""
        if k > 0:
            self._R[k], self._t[k] = self._R[k - 1], self._t[k - 1]

    def set_points(self, index: np.ndarray, xyz: np.ndarray) -> None:
        self._points[index] = xyz

    def apply_similarity(self, similarity: Similarity, first_keyframe: int, first_point: int) -> None:
        """Map keyframes from ``first_keyframe`` and points from ``first_point`` on (one map of the
        sequence) by ``similarity``: a new world frame, the same reprojection errors."""
        self._R[first_keyframe:] = np.einsum("ij,njk->nik", similarity.R, self._R[first_keyframe:])
        self._t[first_keyframe:] = similarity.apply(self._t[first_keyframe:])
        self._points[first_point:] = similarity.apply(self._points[first_point:])

    def drop_near_observations(self, min_depth: float) -> int:
        """Make outliers of the observations, in the current map's posed keyframes, of points nearer
        than ``min_depth`` to the camera, and let die the points so left with fewer than two inlier views. A point that a
        window BA drew into a camera's centre (depth ~1 mm, its image residual still small) puts ~1e18
        into the hessian and swamps a solve over the whole map (docs/facts.md). Returns the number of
        observations dropped."""
        views = np.zeros(len(self._points), int)
        touched = []
        for k in self._map_keyframes():
            o = self._obs[k]
            sel = np.flatnonzero(o.inlier & (o.point >= 0))
            near = self._reprojection(np.full(len(sel), k), self._points[o.point[sel]], o.uv[sel])[1] <= min_depth
            o.inlier[sel[near]] = False
            touched.append(o.point[sel[near]])
            np.add.at(views, o.point[sel[~near]], 1)
        dropped = np.concatenate(touched + [np.zeros(0, int)])
        points = np.unique(dropped)
        self._alive[points[views[points] < 2]] = False
        return len(dropped)

    def window(self, newest: int, span: int, observers: int | None = None) -> MapWindow:
        """The BA over the ``span`` most recent keyframes of the current map up to ``newest`` (never
        the map's first: it holds the gauge) and the points they observe; these points' observations
        in the ``observers`` most recent keyframes too, fixed (default: every keyframe that can see a
        point of the span, a track's length back from its first)."""
        free = np.arange(max(self._base + 1, newest - span + 1), newest + 1)
        first = free[0] - self.config.max_track_span if observers is None else newest - observers + 1
        return self._window(free, np.arange(max(0, first), newest + 1))

    def map_window(self) -> MapWindow:
        """The BA over every posed keyframe of the current map, all free (a pass over the whole map)."""
        free = self._map_keyframes()
        return self._window(free, free)

    def _map_keyframes(self) -> np.ndarray:
        return np.array([i for i in range(self._base, self.n_keyframes) if self._posed[i]])

    def _window(self, free: np.ndarray, observers: np.ndarray) -> MapWindow:
        """The BA over keyframes ``free`` with the points they observe (inliers), these points'
        observations in ``observers`` too (fixed poses) and in every other keyframe of ``free``."""
        free, observers = np.asarray(free), np.asarray(observers)
        # every observation of these keyframes at once (one gather per keyframe, then whole-array
        # masks: a fifth of the Python time of a loop of masks per keyframe), in keyframe order
        frames = np.union1d(free, observers)
        obs = [self._obs[k] for k in frames]
        frame = np.repeat(frames, [len(o.point) for o in obs])
        point = np.concatenate([o.point for o in obs])
        valid = np.concatenate([o.inlier for o in obs]) & (point >= 0)
        is_free = np.zeros(len(self._R), bool)  # masks, not np.isin / np.unique (sorts)
        is_free[free] = True
        in_window = np.zeros(len(self._points), bool)
        in_window[point[valid & is_free[frame]]] = True
        in_window &= self._alive
        pts = np.flatnonzero(in_window)
        sel = np.flatnonzero(valid)
        sel = sel[in_window[point[sel]]]
        cam_idx, pt_idx = frame[sel], point[sel]
        uv = np.concatenate([o.uv for o in obs])[sel]
        if not len(cam_idx):  # e.g. a pose predicted while turning in place, with nothing triangulated
            raise SfMFailure(f"keyframes {free[0]}-{free[-1]}: no reconstructed point in view, no BA possible")
        seen = np.zeros(len(self._R), bool)
        seen[cam_idx] = True
        fixed = np.flatnonzero(seen & ~is_free)  # the observers with a view of the window's points
        cams = np.r_[free, fixed]
        cam_keys, pt_keys = _keys(X, cams), _keys(L, pts)
        factors = ProjectionFactors(_keys(X, cam_idx), _keys(L, pt_idx), uv,
                                    np.full(len(uv), self.config.pixel_sigma), self.calibration)
        cam_row, pt_row = np.empty(len(self._R), np.int64), np.empty(len(self._points), np.int64)
        cam_row[cams], pt_row[pts] = np.arange(len(cams)), np.arange(len(pts))
        rows = (cam_row[cam_idx], pt_row[pt_idx])  # a gather, not a search of the keys
        model = ProjectionModel(factors, cam_keys, pt_keys, frozenset(int(X(int(k))) for k in fixed), rows)
        state = ProjectionState(self._R[cams].copy(), self._t[cams].copy(), self._points[pts].copy())
        return MapWindow(free, fixed, pts, factors, model, state)

    def write_back(self, window: MapWindow, state: ProjectionState) -> None:
        nf = len(window.free)
        self._R[window.free] = state.R[:nf]
        self._t[window.free] = state.t[:nf]
        self._points[window.points] = state.points

    def _select_inliers(self, window: MapWindow) -> int:
        """Re-classify every observation of the window's points in the window's keyframes (outliers
        of earlier passes included): inlier iff its reprojection error is below the threshold.
        Points left with fewer than two inlier views die. Returns the outlier count."""
        thr = self.config.inlier_threshold
        in_window = np.zeros(len(self._points), bool)
        in_window[window.points] = True
        views = np.zeros(len(self._points), int)
        outliers = 0
        for k in np.r_[window.free, window.fixed]:
            o = self._obs[k]
            sel = np.flatnonzero(o.point >= 0)
            sel = sel[in_window[o.point[sel]]]
            err, z = self._reprojection(np.full(len(sel), k), self._points[o.point[sel]], o.uv[sel])
            ok = (err < thr) & (z > 0)
            o.inlier[sel] = ok
            np.add.at(views, o.point[sel[ok]], 1)
            outliers += int((~ok).sum())
        # a window holds every view of its points (tracks span at most max_track_span keyframes)
        self._alive[window.points[views[window.points] < 2]] = False
        return outliers

    # --- the steps ------------------------------------------------------------------------------
    def _process(self, j: int) -> None:
        cfg = self.config
        t0 = time.perf_counter()
        try:
            self._estimate_pose(j)
            self._predicted_run = 0
        except SfMFailure as exc:
            # documented fallback: the constant-velocity pose, refined by the local BA below with
            # whatever observations there are (new points are triangulated from it); after
            # max_predicted keyframes in a row the failure is reported
            if self._predicted_run >= cfg.max_predicted or j < 2:
                raise
            self._predicted_run += 1
            self._R[j], self._t[j] = self._predict_pose(j)
            self._posed[j] = True
            log.info("%s: constant-velocity pose used", exc)
        t1 = time.perf_counter()
        self._triangulate(j)
        t2 = time.perf_counter()
        self._local_ba(self.window(j, cfg.n, cfg.N), cfg.lba_iterations)
        t3 = time.perf_counter()
        self._stage.pose += t1 - t0
        self._stage.triangulation += t2 - t1
        self._stage.lba += t3 - t2

    def _local_ba(self, window: MapWindow, iterations: int) -> float:
        """Bundle-adjust the window's free keyframes (the others observing fixed), then select inliers.
        Returns e."""
        state, e, _ = bundle_adjust(window.model, window.state, iterations, min_decrease=0.0)
        self.write_back(window, state)
        self._select_inliers(window)
        return e

    def _estimate_pose(self, j: int) -> None:
        cfg = self.config
        o = self._obs[j]
        o.point[:] = self._points_of(o.tracks)
        known = np.flatnonzero(o.point >= 0)
        known = known[self._alive[o.point[known]]]
        if len(known) < cfg.pnp_min_points:
            raise SfMFailure(f"keyframe {j}: {len(known)} reconstructed points in view, need {cfg.pnp_min_points}")
        R_pred, t_pred = self._predict_pose(j)
        pose = pnp_pose(self._points[o.point[known]], o.uv[known], self.K, R_pred, t_pred, cfg)
        if pose is None:
            raise SfMFailure(f"keyframe {j}: no plausible P3P RANSAC pose with {cfg.pnp_min_points} inliers")
        self._R[j], self._t[j] = pose
        self._posed[j] = True  # RANSAC's outliers are judged again after the local BA

    def _predict_pose(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        if j >= 2 and self._posed[j - 1] and self._posed[j - 2]:
            dR = self._R[j - 1] @ self._R[j - 2].T
            return dR @ self._R[j - 1], self._t[j - 1] + (self._t[j - 1] - self._t[j - 2])
        return self._R[j - 1], self._t[j - 1]

    def _triangulate(self, j: int) -> int:
        """New points from tracks seen in keyframe j and earlier, not yet reconstructed."""
        cfg = self.config
        o = self._obs[j]
        new = np.flatnonzero((o.point < 0) & (self._points_of(o.tracks) < 0))
        if len(new) == 0:
            return 0
        tracks = o.tracks[new]
        # every earlier view (keyframe, index) of these tracks: consecutive posed keyframes, at most
        # max_track_span back, newest first
        view_n, view_k, view_p = [], [], []
        for k in range(j - 1, max(self._base - 1, j - cfg.max_track_span), -1):
            ok_ = self._obs[k]
            if not self._posed[k]:
                break
            if len(ok_.tracks) == 0:
                continue
            pos = np.minimum(np.searchsorted(ok_.tracks, tracks), len(ok_.tracks) - 1)
            hit = np.flatnonzero(ok_.tracks[pos] == tracks)
            view_n.append(hit)
            view_k.append(np.full(len(hit), k))
            view_p.append(pos[hit])
        if not view_n:
            return 0
        view_n, view_k, view_p = np.concatenate(view_n), np.concatenate(view_k), np.concatenate(view_p)
        n_views = np.bincount(view_n, minlength=len(tracks)) + 1
        earliest = np.full(len(tracks), -1)
        earliest[view_n] = np.arange(len(view_n))  # the last one written: the earliest view, widest baseline
        candidate = np.flatnonzero(earliest >= 0)
        if len(candidate) == 0:
            return 0
        first_kf, first_idx = view_k[earliest[candidate]], view_p[earliest[candidate]]
        cur_idx = new[candidate]
        n_views = n_views[candidate]
        uv_a = self._uv_of(first_kf, first_idx)
        uv_b = o.uv[cur_idx]
        X_ = self._triangulate_pairs(first_kf, uv_a, j, uv_b)
        # checks: positive depth and reprojection in every view so far, and the triangulation angle:
        # cfg.min_angle_deg from two views, 40 % of it once three or more views agree (a point near
        # the focus of expansion, badly placed by two views, is caught by the third)
        angle = triangulation_angle(X_, self._t[first_kf], self._t[j])
        good = (angle >= np.where(n_views >= 3, 0.4, 1.0) * cfg.min_angle_deg) & np.all(np.isfinite(X_), axis=1)
        err, z = self._reprojection(np.full(len(X_), j), X_, uv_b)
        good &= (z > 0) & (err < cfg.inlier_threshold)
        row = np.full(len(tracks), -1)  # track index -> candidate index
        row[candidate] = np.arange(len(candidate))
        check = good[row[view_n]]  # the earlier views of the points still good
        vn, vk, vp = row[view_n][check], view_k[check], view_p[check]
        if len(vn):
            uv_v = self._uv_of(vk, vp)
            e_v, z_v = self._reprojection(vk, X_[vn], uv_v)
            good[vn[~((z_v > 0) & (e_v < cfg.inlier_threshold))]] = False
        idx = np.flatnonzero(good)
        if len(idx) == 0:
            return 0
        base = len(self._points)
        self._points = np.concatenate([self._points, X_[idx]])
        self._alive = np.concatenate([self._alive, np.ones(len(idx), bool)])
        point_of = np.full(len(candidate), -1)
        point_of[idx] = base + np.arange(len(idx))
        self._track_point.update(zip(o.tracks[cur_idx[idx]].tolist(), range(base, base + len(idx))))
        o.point[cur_idx[idx]] = point_of[idx]
        accepted = point_of[row[view_n]] >= 0 if len(view_n) else np.zeros(0, bool)
        view_k, view_p, view_point = view_k[accepted], view_p[accepted], point_of[row[view_n[accepted]]]
        for k in np.unique(view_k):  # a handful of keyframes
            sel = view_k == k
            self._obs[k].point[view_p[sel]] = view_point[sel]
        return len(idx)

    def _triangulate_pairs(self, kf_a: np.ndarray, uv_a: np.ndarray, j: int, uv_b: np.ndarray) -> np.ndarray:
        """Linear (DLT) triangulation of each point from keyframe kf_a[i] and keyframe j."""
        Kinv = np.linalg.inv(self.K)
        xa = (np.c_[uv_a, np.ones(len(uv_a))] @ Kinv.T)
        xb = (np.c_[uv_b, np.ones(len(uv_b))] @ Kinv.T)
        out = np.empty((len(uv_a), 3))
        Pb = np.c_[self._R[j].T, -self._R[j].T @ self._t[j]]
        for k in np.unique(kf_a):
            sel = kf_a == k
            Pa = np.c_[self._R[k].T, -self._R[k].T @ self._t[k]]
            Xh = cv2.triangulatePoints(Pa, Pb, xa[sel, :2].T, xb[sel, :2].T)
            out[sel] = (Xh[:3] / Xh[3]).T
        return out

    def _reprojection(self, kf: np.ndarray, X_: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.einsum("nji,nj->ni", self._R[kf], X_ - self._t[kf])
        z = q[:, 2]
        proj = (q @ self.K.T)[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None]
        return np.linalg.norm(proj - uv, axis=1), z

    def _points_of(self, tracks: np.ndarray) -> np.ndarray:
        """The point of each track (-1: none yet); the dict's lookups in C, not a Python loop."""
        return np.fromiter(map(self._track_point.get, tracks.tolist(), itertools.repeat(-1)), np.int64, len(tracks))

    def _uv_of(self, kf: np.ndarray, index: np.ndarray) -> np.ndarray:
        """uv of observation index[i] of keyframe kf[i]: gathered per keyframe (a handful)."""
        uv = np.empty((len(kf), 2))
        for k in np.unique(kf):
            sel = kf == k
            uv[sel] = self._obs[k].uv[index[sel]]
        return uv

    # --- initialisation -------------------------------------------------------------------------
    def _try_initialise(self) -> list[int]:
        """Two-view geometry between the first buffered keyframe and a later one (the first with
        enough parallax, at most max_track_span - 1 later), then P3P for those in between."""
        cfg = self.config
        j = self.n_keyframes - 1
        a = self._base
        if j == a:
            return []
        o_a, o_b = self._obs[a], self._obs[j]
        common, ia, ib = np.intersect1d(o_a.tracks, o_b.tracks, assume_unique=True, return_indices=True)
        last = j >= a + cfg.max_track_span - 1
        if len(common) < cfg.init_min_matches:
            if last:
                self._base = j  # slide: try again from this keyframe
                raise SfMFailure(f"initialisation: only {len(common)} matches between keyframes {a} and {j}")
            return []
        parallax = np.median(np.linalg.norm(o_a.uv[ia] - o_b.uv[ib], axis=1))
        if parallax < cfg.init_min_parallax and not last:
            return []
        pa, pb = o_a.uv[ia], o_b.uv[ib]
        E, mask = cv2.findEssentialMat(pa, pb, self.K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        if E is None or E.shape != (3, 3):
            raise SfMFailure("initialisation: no essential matrix")
        _, R, tvec, mask = cv2.recoverPose(E, pa, pb, self.K, mask=mask)
        # keyframe a: the world frame (a restart: its last pose); keyframe j: x_j = R x_a + t with a
        # baseline of base_step per keyframe (1: the arbitrary scale of the very first map)
        if a == 0:
            self._R[a], self._t[a] = np.eye(3), np.zeros(3)
        else:
            self._R[a], self._t[a] = self._R[a - 1], self._t[a - 1]
        scale = self.base_step * (j - a) if a > 0 else 1.0
        self._R[j] = self._R[a] @ R.T
        self._t[j] = self._t[a] + scale * (self._R[a] @ (-R.T @ tvec)).ravel()
        self._posed[a] = self._posed[j] = True
        inl = mask.ravel() > 0
        X_ = self._triangulate_pairs(np.full(inl.sum(), a), pa[inl], j, pb[inl])
        _, za = self._reprojection(np.full(len(X_), a), X_, pa[inl])
        _, zb = self._reprojection(np.full(len(X_), j), X_, pb[inl])
        good = (za > 0) & (zb > 0)
        base = len(self._points)
        self._points = np.concatenate([self._points, X_[good]])
        self._alive = np.concatenate([self._alive, np.ones(good.sum(), bool)])
        new_points = base + np.arange(int(good.sum()))
        self._track_point.update(zip(common[inl][good].tolist(), new_points.tolist()))
        o_a.point[ia[inl][good]] = o_b.point[ib[inl][good]] = new_points
        # the keyframes in between, by P3P against these points, as any later keyframe
        for k in range(a + 1, j):
            self._estimate_pose(k)
        for k in range(a + 1, j + 1):
            self._triangulate(k)
        # propagate point ids to every observation of the reconstructed tracks
        for k in range(a, j + 1):
            o = self._obs[k]
            o.point[:] = self._points_of(o.tracks)
        # BA of the initial keyframes: a and j fixed (gauge and scale), the others free
        inner = np.arange(a + 1, j)
        window_free = inner if len(inner) else np.array([j])
        window = self._window(window_free, np.arange(a, j + 1))
        state, _, _ = bundle_adjust(window.model, window.state, 10)
        self.write_back(window, state)
        self._select_inliers(window)
        self._initialised = True
        log.info("initialised on keyframes %d-%d: %d points, median parallax %.1f px",
                 a, j, int(self._alive.sum()), parallax)
        return list(range(a, j + 1))


def _keys(symbol, index: np.ndarray) -> np.ndarray:
    """gtsam keys symbol(i) for an integer array, vectorised (symbol(c, i) = c << 56 | i)."""
    return (np.uint64(symbol(0)) | np.asarray(index, np.uint64)).astype(np.uint64)
