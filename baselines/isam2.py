"""Smoother baselines on the same keyframes and reprojection factors as the SfM, plus GPS factors, as a
GTSAM user would build them:

- ``ISAM2Estimator`` ("isam2"): iSAM2 over the whole sequence (no window), the upper reference;
- ``FixedLagEstimator`` ("isam2-window"): GTSAM's ``IncrementalFixedLagSmoother`` over exactly the
  fusion window: the k most recent keyframes, their points and reprojection factors, the GPS
  factor of each keyframe as it arrives; older keyframes (and points seen only by them) are
  marginalised.

The SfM front end (``fusion.sequence.sfm``) gives data association and initial values: each new
keyframe's pose by P3P RANSAC, its new points by triangulation and their refinement by the local BA.
Only well-conditioned points enter the graph (three views, a 2 degree triangulation angle), each
weakly anchored (a 100 m prior): iSAM2 throws ``IndeterminantLinearSystemException`` on forward
motion otherwise (docs/facts.md). At the registration in the GPS frame (Sec. 5.1) the map so far
(the last k keyframes for the window) becomes the first update, then every keyframe adds its
projection factors (Huber-robust, 1 px), a ``GPSFactor`` (Gaussian, no gating) and a weak motion
prior. The current estimate of the recent keyframes and points is written back to the front end, so
that tracking continues in the GPS-corrected frame. If an update still fails, the smoother is
rebuilt without that keyframe's new points and without the point the exception names (logged;
status "recovered"): iSAM2 from all earlier factors, the window from its keyframes at the front
end's values. If that fails near a variable that is not a point (a pose, a bias), the smoother starts
again from the keyframe, its pose held where it stands (status "map-reset", a failure in a study).

GPS (``baseline_gps``): ``white``, one ``GPSFactor`` per keyframe at the GPS interpolated to its
time, sigma the GPS model's stationary error, as a user who takes the receiver's error for white
would; ``markov``, each fix once at its own time, the camera centre interpolated between the two
keyframes around it plus a horizontal bias b equal to the fix up to the white noise
(``gps_fix_factor``), and the bias a Gauss-Markov chain, one variable per fix (``gauss_markov_factor``
with the discretised process noise, a ``PriorFactorPoint2`` of its stationary deviation on the
first); the height keeps the white sigma."""

from __future__ import annotations

import logging
import re
import time
from dataclasses import replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, X

from factors.projection import Calibration
from fusion.errors import MethodError
from fusion.sequence import FrontEnd, Keyframe, KeyframeReport, KeyframeStatus, PipelineConfig
from fusion.sequence.sfm import SfMMap, triangulation_angle

log = logging.getLogger(__name__)

MIN_ANGLE_DEG = 2.0  # points enter the graph with three views and this triangulation angle at least
POINT_ANCHOR_SIGMA = 100.0  # m: a prior on each point at its triangulation, too weak to bias it
# markov: the anchor is relative, the point seen from its first keyframe (bearing, range). 34,000
# absolute anchors of 100 m held the map in the registration's frame as a 0.5 m prior would (KITTI-07,
# seed 1: a 5-13 m offset, 10.2 m mean error); white GPS outweighs them, markov's honest GPS does not.
# 0.1 rad is 5000x less information than three views' bearings at 1 px.
RELATIVE_ANCHOR_SIGMAS = (0.1, POINT_ANCHOR_SIGMA)  # rad, m
MOTION_PRIOR_SIGMAS = (0.1, 10.0)  # rad, m: between consecutive keyframes; negligible next to the images
FIRST_POSE_SIGMAS = (0.01, 1.0)  # rad, m: the prior on the first keyframe of the first update (gauge)
# With the GPS modelled as it is (markov), its information is honest, and a tight prior on the first
# keyframe would hold the registration's heading (made over 10 m of GPS: off by up to 20 degrees,
# docs/facts.md) against it: the prior is the registration's own uncertainty in heading, a rotation
# about the camera's y axis (down, for a level camera looking along z), and in position. Roll and
# pitch stay held as in white: the GPS positions do not see them on a straight road (free, they ran
# off on KITTI-07's first 30 s, seed 1: 3 km).
FIRST_POSE_SIGMAS_MARKOV = ((0.01, 0.3, 0.01), 10.0)  # rad about the camera's x, y, z; m
MAX_REBUILDS = 20  # points dropped one after the other when a rebuild still fails
# The fixed-lag window marginalises what left it in blocks of this many keyframes: GTSAM's
# IncrementalFixedLagSmoother re-eliminates most of the window whenever it marginalises (0.2-0.4 s an
# update at k = 40 if every update does, docs/facts.md), incremental updates in between cost what
# iSAM2's do. A keyframe and the points only it sees leave the window between k and k + 9 keyframes
# after they entered; what leaves keeps the last estimate it had in the window.
MARGINALISE_EVERY = 10


def held_linearization_point(isam: gtsam.ISAM2) -> gtsam.Values:
    """iSAM2's own linearisation point, as a Python object that wraps it (no copy), to be held as long
    as ``isam`` is used. A ``CustomFactor`` (the markov GPS factors) gets the Values it is evaluated
    at as a Python object: pybind11 reuses an object that already wraps the C++ Values and otherwise
    copies it, and iSAM2 evaluates its factors at its whole linearisation point, so every callback
    copied the map (an update with one such factor: 81 ms with 50,000 points, 4.8 ms with the
    point held; docs/facts.md)."""
    return isam.getLinearizationPoint()


def isam2_params(relinearize_threshold: float, relinearize_skip: int, partial_relinearization: bool) -> gtsam.ISAM2Params:
    """Both smoothers' iSAM2 settings. ``partial_relinearization``: check relinearisation top-down
    from the cliques an update touched, not over every variable, so that the periodic
    relinearisation costs what the recent change needs, not the map's size (isam2-window in the
    limit study: the median keyframe 0.105 -> 0.059 s on the quick drive, 0.104 -> 0.067 s on
    KITTI-07, its errors equal within the study's CIs; docs/facts.md). The threshold is per kind of
    variable: poses and points at ``relinearize_threshold``, the GPS bias (markov) never. Its
    factors are linear in it, so relinearising it changes no linear factor, yet it re-eliminated
    the cliques from the relinearised bias to the root: iSAM2 markov's relinearising updates were 46 %
    of its smoother time on a suburban world (docs/facts.md)."""
    params = gtsam.ISAM2Params()
    thresholds = gtsam.ISAM2ThresholdMap()  # by the keys' symbols; GTSAM needs one for every symbol used
    for key, dim, threshold in ((X(0), 6, relinearize_threshold), (L(0), 3, relinearize_threshold), (B(0), 2, np.inf)):
        thresholds.insert((chr(gtsam.Symbol(key).chr()), np.full(dim, threshold)))
    params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = relinearize_skip
    params.enablePartialRelinearizationCheck = partial_relinearization
    return params


class _Smoother:
    """What both smoothers share: the front end, the factors of a keyframe, the write-back."""

    name = "smoother"

    def __init__(self, calibration: Calibration, gps_sigma: float, config: PipelineConfig):
        # one frame for the whole drive: neither re-registered nor refit
        front_config = replace(config, reregister_after_restart=False, refit_distance=0.0)
        self.front = FrontEnd(calibration, front_config, name=f"{self.name}-front")
        self.sfm = self.front.sfm
        self.calibration = calibration.undistorted.to_gtsam()
        self.pixel = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                                    gtsam.noiseModel.Isotropic.Sigma(2, config.sfm.pixel_sigma))
        # Gaussian GPS factors: a Huber kernel bounds a multipath jump's pull (45 m jump: 5.9 m mean
        # error instead of 19 m) but lets the monocular scale run off when the GPS disagrees for
        # long (a 1 s clock offset: 139 m instead of 9.7 m). The fusion pipeline's gate
        # (fusion.sequence.pipeline.GPSGate) brought the jump to 5.0 m too, but after a turn in place it
        # refused the GPS that iSAM2 needed to recover its heading (800 m mean error instead of 4.2 m)
        self.gps_noise = gtsam.noiseModel.Isotropic.Sigma(3, gps_sigma)
        self.markov = config.baseline_gps == "markov"
        noise = config.gps_noise()
        self.bias_model = noise  # the Gauss-Markov bias and white noise of the fixes (markov)
        self.fix_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.sigma_white, noise.sigma_white, gps_sigma]))
        self.fixes: list[np.ndarray] = []  # each keyframe's fixes (markov)
        self._bias_count = 0
        self._last_bias: tuple[int, float] | None = None  # (key, time) of the newest bias variable
        self.point_anchor = gtsam.noiseModel.Isotropic.Sigma(3, POINT_ANCHOR_SIGMA)
        self.relative_anchor = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(2, RELATIVE_ANCHOR_SIGMAS[0]),
                                                                      RELATIVE_ANCHOR_SIGMAS[1]])
        self.motion_prior = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, MOTION_PRIOR_SIGMAS[0]),
                                                                   np.full(3, MOTION_PRIOR_SIGMAS[1])])
        rotation, position = FIRST_POSE_SIGMAS_MARKOV if self.markov else FIRST_POSE_SIGMAS
        self.first_pose_prior = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.broadcast_to(rotation, 3), np.full(3, position)])
        self.in_graph_points: set[int] = set()
        self.started = False
        self.update_seconds: list[float] = []
        self.theta: gtsam.Values | None = None  # the smoother's linearisation point, held (held_linearization_point)

    # --- Estimator -------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        self._refresh_all()
        return self.front.positions()

    def rotations(self) -> np.ndarray:
        self._refresh_all()
        return self.front.rotations()

    @property
    def registrations(self) -> list[dict]:
        return self.front.registrations

    def final_map(self) -> SfMMap:
        """The smoother's own map: the points it estimated (the others never entered its graph)."""
        self._refresh_all()
        return self.sfm.final_map(self._estimated_points())

    def _estimated_points(self) -> set[int]:
        return self.in_graph_points

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        t0 = time.perf_counter()
        self.fixes.append(keyframe.fixes)
        report = self.front.add_keyframe(keyframe)
        j = keyframe.index
        t1 = time.perf_counter()
        if self.front.registration.registered:
            if not self.started:
                self._start(j)
                self.started = True
                report.status = KeyframeStatus.REGISTERED
            elif report.status == KeyframeStatus.FAILED:  # the held pose enters, tied by the motion prior alone
                self._update(j, keyframe)
            else:
                report.status = self._update(j, keyframe)
        report.stages["fusion"] = time.perf_counter() - t1
        report.seconds = time.perf_counter() - t0
        return report

    # --- the factors of a keyframe ------------------------------------------------------------------
    def _pose(self, k: int) -> gtsam.Pose3:
        view = self.sfm.map
        return gtsam.Pose3(gtsam.Rot3(view.R[k]), view.t[k])

    def _add_gps(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, k: int, first: int,
                 stamps: dict | None = None) -> None:
        """Keyframe k's GPS: its factor (white), or the fixes received since keyframe k - 1 (markov:
        each with its bias variable, chained to the previous one; between ``first`` and k only)."""
        if not self.markov:
            gps = self.front.gps[k]
            if gps is not None:
                graph.add(gtsam.GPSFactor(X(k), gps, self.gps_noise))
            return
        if k <= first:
            return  # fixes before the graph's first keyframe have no keyframe before them
        times = self.sfm.map.times
        t0, t1 = times[k - 1], times[k]
        noise = self.bias_model
        for t, x, y, z in self.fixes[k]:
            key = B(self._bias_count)
            self._bias_count += 1
            values.insert(key, np.zeros(2))
            if stamps is not None:
                stamps[key] = float(k)
            if self._last_bias is None:
                graph.add(gtsam.PriorFactorPoint2(key, np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, noise.sigma_markov)))
            else:
                phi = np.exp(-(t - self._last_bias[1]) / noise.tau)
                graph.add(gauss_markov_factor(self._last_bias[0], key, phi, gtsam.noiseModel.Isotropic.Sigma(
                    2, noise.sigma_markov * np.sqrt(max(1.0 - phi**2, 1e-12)))))
            w = float(np.clip((t - t0) / (t1 - t0), 0.0, 1.0)) if t1 > t0 else 1.0
            graph.add(gps_fix_factor([X(k - 1), X(k)], [1.0 - w, w], key, np.array([x, y, z]), self.fix_noise))
            self._last_bias = (key, t)

    def _keyframe_factors(self, j: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, set[int]]:
        """Keyframe j's pose, GPS factor, motion prior and observations; also the points it sees."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(X(j), self._pose(j))
        self._add_gps(graph, values, j, self._first_keyframe(j))
        # a weak motion prior (the front end's relative pose) keeps a keyframe with few or no points
        # well-posed, e.g. while the front end re-initialises after losing the map
        graph.add(gtsam.BetweenFactorPose3(X(j - 1), X(j), self._pose(j - 1).between(self._pose(j)), self.motion_prior))
        seen = self._add_observations(graph, values, j, self._first_keyframe(j))
        return graph, values, seen

    def _add_observations(self, graph, values, k: int, first: int) -> set[int]:
        """Projection factors of keyframe k's inlier observations of well-conditioned points; a point
        enters the graph with all its inlier views from keyframe ``first`` on at once (never with a
        single one). Returns the points keyframe k observes in the graph."""
        view = self.sfm.map
        alive, points = view.alive, view.points
        tracks = self._tracks(k, first)
        seen = set()
        observations = self.sfm.views(k)
        for p, uv in zip(observations.point.tolist(), observations.uv):
            if not alive[p] or not self._observable(p):
                continue
            if p not in self.in_graph_points:
                views, angle = tracks[p]
                if len(views) < 3 or angle < MIN_ANGLE_DEG:
                    continue  # ill-conditioned: kept out of the graph
                values.insert(L(p), points[p])
                # a weak anchor: a point that turns behind a camera (zero Jacobian) or loses its
                # parallax would make the system indeterminate
                graph.add(self._anchor(p, views[0][0], points[p]))
                self.in_graph_points.add(p)
                for kk, view_uv in views:
                    graph.add(gtsam.GenericProjectionFactorCal3_S2(view_uv, self.pixel, X(kk), L(p), self.calibration))
            else:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, self.pixel, X(k), L(p), self.calibration))
            seen.add(p)
        return seen

    def _anchor(self, p: int, k: int, point: np.ndarray) -> gtsam.NonlinearFactor:
        """The weak prior on point p as triangulated: absolute (white), or relative to keyframe k (markov)."""
        if not self.markov:
            return gtsam.PriorFactorPoint3(L(p), point, self.point_anchor)
        local = self._pose(k).transformTo(point)
        return gtsam.BearingRangeFactor3D(X(k), L(p), gtsam.Unit3(local), float(np.linalg.norm(local)),
                                          self.relative_anchor)

    def _tracks(self, k: int, first: int) -> dict[int, tuple[list[tuple[int, np.ndarray]], float]]:
        """For every point keyframe k observes that is not in the graph yet: its inlier views
        (keyframe, pixel) from keyframe ``first`` on (within a track's span), in keyframe order, and
        the triangulation angle between the first and the last of them. One sort over the span's
        observations, not one search per point (which was a third of an iSAM2 run's time)."""
        sfm = self.sfm
        frames = range(max(first, k - sfm.config.max_track_span + 1), k + 1)
        views = [sfm.views(kk) for kk in frames]
        frame = np.repeat(np.arange(frames.start, frames.stop), [len(v.point) for v in views])
        uv = np.concatenate([v.uv for v in views])
        point = np.concatenate([v.point for v in views])
        order = np.argsort(point, kind="stable")  # stable: keyframe order, then observation order
        frame, uv, point = frame[order], uv[order], point[order]
        wanted = np.array([p for p in np.unique(views[-1].point).tolist()
                           if p not in self.in_graph_points], np.int64)  # the points not in the graph yet
        lo, hi = np.searchsorted(point, wanted), np.searchsorted(point, wanted, side="right")
        view = sfm.map
        angle = triangulation_angle(view.points[wanted], view.t[frame[lo]], view.t[frame[hi - 1]])
        return {int(p): (list(zip(frame[a:b].tolist(), uv[a:b])), float(angle[n]))
                for n, (p, a, b) in enumerate(zip(wanted, lo, hi))}

    def _carry_young_points(self, first: int, j: int, R_old: np.ndarray, t_old: np.ndarray,
                            estimated: set[int]) -> None:
        """The front end's points not in the smoother's estimate yet (fewer than three views, a small
        angle) that keyframes ``first``..j see move with keyframe j, whose pose (R_old, t_old) the
        smoother just changed: the front end poses the next keyframe from its points, and a correction
        of the poses that left these behind left it points in two frames (quick drive, seed 3, markov:
        a 3 m correction at keyframe 14, the map lost at 17)."""
        sfm = self.sfm
        view = sfm.map
        seen = np.unique(np.concatenate([sfm.views(k, inliers=False).point for k in range(first, j + 1)]))
        young = np.array([p for p in seen.tolist() if view.alive[p] and p not in estimated], np.int64)
        if not len(young):
            return
        R_new, t_new = view.R[j], view.t[j]
        sfm.set_points(young, (view.points[young] - t_old) @ R_old @ R_new.T + t_new)

    def _write_back(self, j: int, estimate_pose, estimate_point, exists) -> None:
        """The smoother's estimate of the recent keyframes and their points into the front end's map
        (the points it does not estimate moved with keyframe j)."""
        sfm = self.sfm
        R_old, t_old = sfm.map.R[j].copy(), sfm.map.t[j].copy()
        for k in range(max(0, j - sfm.config.N), j + 1):
            if exists(X(k)):
                pose = estimate_pose(X(k))
                sfm.set_pose(k, pose.rotation().matrix(), pose.translation())
        recent = np.concatenate([sfm.views(k, inliers=False).point for k in range(max(0, j - 2), j + 1)])
        for p in np.unique(recent).tolist():
            if p in self.in_graph_points and exists(L(p)):
                sfm.set_points(np.array([p]), estimate_point(L(p))[None])
        self._carry_young_points(max(0, j - sfm.config.N), j, R_old, t_old, self.in_graph_points)

    # --- what each smoother does ------------------------------------------------------------------
    def _first_keyframe(self, j: int) -> int:
        raise NotImplementedError

    def _observable(self, p: int) -> bool:
        return True

    def _start(self, j: int) -> None:
        raise NotImplementedError

    def _update(self, j: int, keyframe: Keyframe) -> KeyframeStatus:
        raise NotImplementedError

    def _refresh_all(self) -> None:
        raise NotImplementedError


class ISAM2Estimator(_Smoother):
    """iSAM2 over the whole sequence: every keyframe since the registration stays a variable."""

    name = "isam2"

    def __init__(self, calibration: Calibration, gps_sigma: float, config: PipelineConfig = PipelineConfig(),
                 relinearize_threshold: float = 1.0, relinearize_skip: int | None = None,
                 partial_relinearization: bool = True):
        """``gps_sigma``: the GPS error per axis (m) its factors assume (a user rarely knows it);
        ``relinearize_skip``: by default 50 updates (white) or 10 (markov: the honest GPS moves the map
        further between updates; at 50, the quick drive's third world ran off, the
        front end losing a map it tracks in the smoother's estimate again and again)."""
        super().__init__(calibration, gps_sigma, config)
        skip = (10 if self.markov else 50) if relinearize_skip is None else relinearize_skip
        self.params = isam2_params(relinearize_threshold, skip, partial_relinearization)
        self.isam: gtsam.ISAM2 | None = None
        self.all_factors = gtsam.NonlinearFactorGraph()  # for a rebuild after a failed update
        self.origin = 0  # the graph's first keyframe: 0, or where it restarted

    def _first_keyframe(self, j: int) -> int:
        return self.origin

    def _start(self, j: int) -> None:
        """The first update: every posed keyframe so far, its points and GPS, a prior on the first."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        first = self.origin
        for k in range(first, j + 1):
            values.insert(X(k), self._pose(k))
            self._add_gps(graph, values, k, first)
        graph.add(gtsam.PriorFactorPose3(X(first), values.atPose3(X(first)), self.first_pose_prior))
        for k in range(first, j + 1):
            self._add_observations(graph, values, k, first)
        self._commit(graph, values)

    def _restart(self, j: int) -> None:
        """A new graph from keyframe j on, its first pose held where the smoother had it: after a
        rebuild failed (the front end's map re-initialised again and again; the keyframes before j
        keep their estimates). Reported as a map reset, which the study counts as a failure."""
        self.origin, self.isam, self.all_factors = j, None, gtsam.NonlinearFactorGraph()
        self.in_graph_points, self._last_bias = set(), None
        self._start(j)

    def _update(self, j: int, keyframe: Keyframe) -> KeyframeStatus:
        graph, values, _ = self._keyframe_factors(j)
        status = KeyframeStatus.FUSED if keyframe.gps is not None else KeyframeStatus.NO_GPS
        try:
            if not self._commit(graph, values):
                status = KeyframeStatus.RECOVERED
        except MethodError as exc:
            log.warning("%s: iSAM2 restarts at keyframe %d", exc, j)
            self._restart(j)
            status = KeyframeStatus.MAP_RESET
        self._write_back(j, self.isam.calculateEstimatePose3, self.isam.calculateEstimatePoint3, self.isam.valueExists)
        return status

    def _commit(self, graph, values) -> bool:
        """iSAM2 update; on failure, iSAM2 is rebuilt from all earlier factors plus this batch's pose
        factors at the front end's current values, without this keyframe's new points nor any point
        the failure names (repeated while iSAM2 names another one)."""
        t0 = time.perf_counter()
        try:
            if self.isam is None:
                self._new_isam()
            self.isam.update(graph, values)
            self.all_factors.push_back(graph)
            ok = True
        except RuntimeError as exc:  # IndeterminantLinearSystemException and friends
            log.warning("iSAM2 update failed (%s): rebuilt without this keyframe's new points", _brief(exc))
            self.all_factors.push_back(graph)
            self._rebuild(_new_points(values) | _named_points(exc))
            ok = False
        self.update_seconds.append(time.perf_counter() - t0)
        return ok

    def _rebuild(self, drop: set[int]) -> None:
        for _ in range(MAX_REBUILDS):
            self.in_graph_points -= drop
            self.all_factors = _without_points(self.all_factors, drop)
            try:
                self._new_isam()
                self.isam.update(self.all_factors, self._map_values(self.all_factors))
                return
            except RuntimeError as exc:
                named = _named_points(exc) - drop
                if not named:
                    raise MethodError(f"iSAM2 cannot be rebuilt: {_brief(exc, 120)}") from None
                log.warning("iSAM2 rebuild failed near point(s) %s: dropped", sorted(named))
                drop = named
        raise MethodError(f"iSAM2 cannot be rebuilt after dropping points {MAX_REBUILDS} times")

    def _new_isam(self) -> None:
        self.isam = gtsam.ISAM2(self.params)
        self.theta = held_linearization_point(self.isam)

    def _map_values(self, factors: gtsam.NonlinearFactorGraph) -> gtsam.Values:
        values = gtsam.Values()
        keys = set(factors.keyVector())
        for k in range(self.sfm.n_keyframes):
            if X(k) in keys:
                values.insert(X(k), self._pose(k))
        points = self.sfm.map.points
        for p in self.in_graph_points:
            if L(p) in keys:
                values.insert(L(p), points[p])
        for key in keys:  # the GPS bias variables (markov): linear, any start will do
            if gtsam.Symbol(key).chr() == ord("b"):
                values.insert(key, np.zeros(2))
        return values

    def _refresh_all(self) -> None:
        if self.isam is None:
            return
        estimate = self.isam.calculateEstimate()
        sfm = self.sfm
        for k in range(sfm.n_keyframes):
            if estimate.exists(X(k)):
                pose = estimate.atPose3(X(k))
                sfm.set_pose(k, pose.rotation().matrix(), pose.translation())
        index, xyz = _points_of(estimate)
        sfm.set_points(index, xyz)


class FixedLagEstimator(_Smoother):
    """GTSAM's ``IncrementalFixedLagSmoother`` over the fusion window: the k most recent keyframes
    (timestamps are keyframe indices, lag k - 1) and the points they see; a point is re-stamped
    whenever a keyframe observes it, so that it leaves the window with its last observer (points
    seen after their first keyframe left are kept). What is older than the lag is marginalised in
    blocks of ``MARGINALISE_EVERY`` keyframes (the smoother's lag is k - 1 + that in between), and a
    keyframe keeps the last estimate it had in the window (written back on every update)."""

    name = "isam2-window"

    def __init__(self, calibration: Calibration, gps_sigma: float, config: PipelineConfig = PipelineConfig(),
                 relinearize_threshold: float = 1.0, relinearize_skip: int = 10,
                 partial_relinearization: bool = True):
        """``gps_sigma``: the GPS error per axis (m) its factors assume (a user rarely knows it)."""
        super().__init__(calibration, gps_sigma, config)
        self.lag = float(config.k - 1)
        self.params = isam2_params(relinearize_threshold, relinearize_skip, partial_relinearization)
        self.smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self.last_seen: dict[int, int] = {}  # point -> the newest keyframe observing it
        self.estimated: set[int] = set()  # every point the window has estimated (marginalised ones too)
        self.variables: list[tuple[int, int]] = []  # (poses, points) in the smoother after each update
        self.origin = 0  # no keyframe before it enters the window: 0, or where the window restarted

    def _first_keyframe(self, j: int) -> int:
        return max(self.origin, j - int(self.lag))

    def _observable(self, p: int) -> bool:
        """A point already in the graph can take new factors while it is still in the window."""
        return p not in self.in_graph_points or p in self.last_seen

    def _start(self, j: int) -> None:
        """The window's first update: its keyframes, their GPS, points and a prior on its oldest
        keyframe (the gauge; later, marginalisation carries it)."""
        self._new_smoother()
        self._commit(j, *self._window_factors(j, set()))

    def _new_smoother(self) -> None:
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag, self.params)
        self.theta = held_linearization_point(self.smoother.getISAM2())

    def _window_factors(self, j: int, drop: set[int]) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict]:
        """Everything of the window ending at keyframe j at the front end's values, without ``drop``."""
        first = self._first_keyframe(j)
        self.in_graph_points, self.last_seen = set(drop), {}  # the dropped points do not enter
        self._last_bias = None  # a new chain: the window's first bias takes the stationary prior
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        for k in range(first, j + 1):
            values.insert(X(k), self._pose(k))
            stamps[X(k)] = float(k)
            self._add_gps(graph, values, k, first, stamps)
            if k > first:
                graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), self._pose(k - 1).between(self._pose(k)),
                                                   self.motion_prior))
        graph.add(gtsam.PriorFactorPose3(X(first), self._pose(first), self.first_pose_prior))
        for k in range(first, j + 1):
            for p in self._add_observations(graph, values, k, first):
                stamps[L(p)] = float(k)
                self.last_seen[p] = k
        self.in_graph_points -= drop  # they may enter again later, as new points
        self.estimated -= drop
        return graph, values, stamps

    def _update(self, j: int, keyframe: Keyframe) -> KeyframeStatus:
        graph, values, seen = self._keyframe_factors(j)
        stamps = {X(j): float(j)}
        for key in values.keys():  # the bias variables of this keyframe's fixes (markov)
            if gtsam.Symbol(key).chr() == ord("b"):
                stamps[key] = float(j)
        for p in seen:
            stamps[L(p)] = float(j)
            self.last_seen[p] = j
        status = KeyframeStatus.FUSED if keyframe.gps is not None else KeyframeStatus.NO_GPS
        try:
            if not self._commit(j, graph, values, stamps):
                status = KeyframeStatus.RECOVERED
        except MethodError as exc:
            log.warning("%s: the fixed-lag window restarts at keyframe %d", exc, j)
            self._restart(j)
            status = KeyframeStatus.MAP_RESET
        return status

    def _restart(self, j: int) -> None:
        """A new window from keyframe j on, its first pose held where it stands (the front end's,
        written back by the smoother until then): after a rebuild failed near a variable that is not
        a point (a pose, a bias), as ``ISAM2Estimator._restart``. Reported as a map reset, which the
        study counts as a failure; the keyframes before j keep their estimates."""
        self.origin = j
        self._new_smoother()
        self._commit(j, *self._window_factors(j, set()))

    def _commit(self, j: int, graph, values, stamps) -> bool:
        """One smoother update, then the window's estimate written back; on failure the window is
        rebuilt at the front end's values without this keyframe's new points nor the named ones."""
        t0 = time.perf_counter()
        try:  # the window's lag at a block's end, else a block longer (nothing to marginalise)
            self.smoother.setSmootherLag(self.lag if j % MARGINALISE_EVERY == 0 else self.lag + MARGINALISE_EVERY)
            self.smoother.update(graph, values, stamps)
            ok = True
        except RuntimeError as exc:  # IndeterminantLinearSystemException and friends
            log.warning("fixed-lag update failed (%s): window rebuilt without this keyframe's new points", _brief(exc))
            self._rebuild(j, _new_points(values) | _named_points(exc))
            ok = False
        cutoff = j - self.lag
        self.estimated |= self.in_graph_points
        self.last_seen = {p: k for p, k in self.last_seen.items() if k >= cutoff}
        estimate = self.smoother.calculateEstimate()
        keys = np.array(estimate.keys(), dtype=np.uint64) >> np.uint64(56)
        self.variables.append((int(np.sum(keys == ord("x"))), int(np.sum(keys == ord("l")))))  # (poses, points)
        sfm = self.sfm
        R_old, t_old = sfm.map.R[j].copy(), sfm.map.t[j].copy()
        for k in range(self._first_keyframe(j), j + 1):  # the window; what leaves it keeps its last estimate
            if estimate.exists(X(k)):
                pose = estimate.atPose3(X(k))
                sfm.set_pose(k, pose.rotation().matrix(), pose.translation())
        index, xyz = _points_of(estimate)
        sfm.set_points(index, xyz)
        self._carry_young_points(max(self._first_keyframe(j), j - sfm.config.N), j, R_old, t_old, set(index.tolist()))
        self.update_seconds.append(time.perf_counter() - t0)
        return ok

    def _rebuild(self, j: int, drop: set[int]) -> None:
        for _ in range(MAX_REBUILDS):
            self._new_smoother()
            try:
                self.smoother.update(*self._window_factors(j, drop))
                return
            except RuntimeError as exc:
                named = _named_points(exc) - drop
                if not named:
                    raise MethodError(f"the fixed-lag smoother cannot be rebuilt: {_brief(exc, 120)}") from None
                log.warning("fixed-lag rebuild failed near point(s) %s: dropped", sorted(named))
                drop = drop | named
        raise MethodError(f"the fixed-lag smoother cannot be rebuilt after dropping points {MAX_REBUILDS} times")

    def _refresh_all(self) -> None:
        pass  # every keyframe's estimate was written back while it was in the window

    def _estimated_points(self) -> set[int]:
        return self.estimated


def gauss_markov_factor(previous: int, key: int, phi: float, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """The Gauss-Markov step of the GPS bias, b_k - phi b_(k-1) = w (Point2 variables). GTSAM's
    ``BetweenFactorPoint2`` is the random walk phi = 1, whose bias drifts without bound; hence a
    ``CustomFactor`` (linear; its Jacobians tested against numerical ones)."""
    phi = float(phi)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        if H is not None:
            H[0], H[1] = -phi * np.eye(2), np.eye(2)
        return values.atPoint2(keys[1]) - phi * values.atPoint2(keys[0])

    return gtsam.CustomFactor(noise, [previous, key], error)


def gps_fix_factor(pose_keys: list[int], weights: list[float], bias_key: int, fix: np.ndarray,
                   noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """A GPS fix at a time between keyframes: the camera centre interpolated to its time
    (sum_i w_i t_i over ``pose_keys``) plus the horizontal bias (b_e, b_n, 0) equals the fix up to
    the noise. GTSAM has no factor for an interpolated position with a bias, hence a
    ``CustomFactor``; its Jacobians (a pose's translation moves by R v in GTSAM's chart) are tested
    against numerical ones."""
    weights = [float(w) for w in weights]
    fix = np.asarray(fix, float)
    lift = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        poses = [values.atPose3(k) for k in keys[:-1]]
        residual = sum(w * p.translation() for w, p in zip(weights, poses)) + lift @ values.atPoint2(keys[-1]) - fix
        if H is not None:
            for i, (w, p) in enumerate(zip(weights, poses)):
                H[i] = np.hstack([np.zeros((3, 3)), w * p.rotation().matrix()])
            H[len(poses)] = lift
        return residual

    return gtsam.CustomFactor(noise, [*pose_keys, bias_key], error)


def _points_of(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """The point indices and positions (n, 3) of every L(p) in ``values`` (the only Point3 values)."""
    keys = np.array(values.keys(), dtype=np.uint64)
    is_point = (keys >> np.uint64(56)) == ord("l")
    # extractPoint3 returns a row per value of any type, the Point3s first (in key order): the rest
    # (the markov baselines' Point2 biases) are not initialised
    xyz = gtsam.utilities.extractPoint3(values)[:int(is_point.sum())]
    return (keys[is_point] & np.uint64((1 << 56) - 1)).astype(np.int64), xyz


def _without_points(factors: gtsam.NonlinearFactorGraph, drop: set[int]) -> gtsam.NonlinearFactorGraph:
    kept = gtsam.NonlinearFactorGraph()
    for i in range(factors.size()):
        factor = factors.at(i)
        if not any(gtsam.Symbol(k).chr() == ord("l") and int(gtsam.Symbol(k).index()) in drop for k in factor.keys()):
            kept.add(factor)
    return kept


def _new_points(values: gtsam.Values) -> set[int]:
    return {int(gtsam.Symbol(k).index()) for k in values.keys() if gtsam.Symbol(k).chr() == ord("l")}


def _brief(exc: Exception, length: int = 80) -> str:
    return " ".join(str(exc).split())[:length]


def _named_points(exc: Exception) -> set[int]:
    """The point(s) an IndeterminantLinearSystemException names ("... (Symbol: l16902)")."""
    return {int(i) for i in re.findall(r"Symbol: l(\d+)", str(exc))}
