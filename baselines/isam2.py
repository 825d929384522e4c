"""iSAM2 baseline: the same keyframes and reprojection factors as the SfM, plus GPS factors, smoothed
incrementally over the whole sequence (no window), as a GTSAM user would build it.

The SfM front end (``fusion.sfm``) gives data association and initial values: each new keyframe's
pose by P3P RANSAC, its new points by triangulation and their refinement by the local BA. Only
well-conditioned points enter the graph (three views, a 2 degree triangulation angle), each weakly
anchored (a 100 m prior): iSAM2 throws ``IndeterminantLinearSystemException`` on forward motion
otherwise (docs/facts.md). At the registration in the GPS frame (Sec. 5.1) the map so far
becomes iSAM2's first update, then every keyframe adds its projection factors (Huber-robust, 1 px),
a ``GPSFactor`` (Gaussian, no gating) and a weak motion prior. iSAM2's current
estimate of the recent keyframes and points is written back to the front end, so that tracking
continues in the GPS-corrected frame. If an update still fails, iSAM2 is rebuilt from all earlier
factors at the front end's values, without that keyframe's new points and without the point the
exception names (logged; status "recovered")."""

from __future__ import annotations

import logging
import re
import time
from dataclasses import replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from factors.projection import Calibration
from fusion.sequence.pipeline import FusionPipeline, Keyframe, KeyframeReport, KeyframeStatus, PipelineConfig
from fusion.sequence.sfm import triangulation_angle

log = logging.getLogger(__name__)

MIN_ANGLE_DEG = 2.0  # points enter the graph with three views and this triangulation angle at least
POINT_ANCHOR_SIGMA = 100.0  # m: a prior on each point at its triangulation, too weak to bias it
MOTION_PRIOR_SIGMAS = (0.1, 10.0)  # rad, m: between consecutive keyframes; negligible next to the images
MAX_REBUILDS = 20  # points dropped one after the other when a rebuild still fails


class ISAM2Estimator:
    name = "isam2"

    def __init__(self, calibration: Calibration, gps_sigma: float, config: PipelineConfig = PipelineConfig(),
                 seed: int = 0, relinearize_threshold: float = 1.0, relinearize_skip: int = 50,
                 partial_relinearization: bool = True):
        """``gps_sigma``: the GPS error per axis (m) its factors assume (a user rarely knows it)."""
        # one frame for the whole drive: neither re-registered nor refit
        front_config = replace(config, reregister_after_restart=False, refit_distance=0.0)
        self.front = FusionPipeline(calibration, None, front_config, seed, name="isam2-front")
        self.calibration = calibration.undistorted.to_gtsam()
        self.pixel = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                                    gtsam.noiseModel.Isotropic.Sigma(2, config.sfm.pixel_sigma))
        # Gaussian GPS factors: a Huber kernel bounds a multipath jump's pull (45 m jump: 5.9 m mean
        # error instead of 19 m) but lets the monocular scale run off when the GPS disagrees for
        # long (a 1 s clock offset: 139 m instead of 9.7 m). The fusion pipeline's gate
        # (fusion.pipeline.GPSGate) brought the jump to 5.0 m too, but after a turn in place it refused
        # the GPS that iSAM2 needed to recover its heading (800 m mean error instead of 4.2 m): no gating
        self.gps_noise = gtsam.noiseModel.Isotropic.Sigma(3, gps_sigma)
        self.point_anchor = gtsam.noiseModel.Isotropic.Sigma(3, POINT_ANCHOR_SIGMA)
        self.motion_prior = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, MOTION_PRIOR_SIGMAS[0]),
                                                                   np.full(3, MOTION_PRIOR_SIGMAS[1])])
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = relinearize_skip
        # check relinearisation top-down from the cliques this update touched, not over every variable:
        # the periodic relinearisation then costs what the recent change needs, not the map's size
        params.enablePartialRelinearizationCheck = partial_relinearization
        self.params = params
        self.isam: gtsam.ISAM2 | None = None
        self.in_graph_points: set[int] = set()
        self.all_factors = gtsam.NonlinearFactorGraph()  # for a rebuild after a failed update
        self.update_seconds: list[float] = []

    # --- Estimator -------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        self._refresh_all()
        return self.front.positions()

    @property
    def registrations(self) -> list[dict]:
        return self.front.registrations

    def rotations(self) -> np.ndarray:
        self._refresh_all()
        return self.front.rotations()

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        t0 = time.perf_counter()
        front = self.front
        report = front.add_keyframe(keyframe)
        j = keyframe.index
        t1 = time.perf_counter()
        if front.registration is not None:
            if self.isam is None:
                self._start(j)
                report.status = KeyframeStatus.REGISTERED
            elif report.status == KeyframeStatus.FAILED:  # the held pose enters, tied by the motion prior alone
                self._update(j, keyframe)
            else:
                report.status = self._update(j, keyframe)
        report.stages["fusion"] = time.perf_counter() - t1
        report.seconds = time.perf_counter() - t0
        return report

    # --- iSAM2 ------------------------------------------------------------------------------------
    def _start(self, j: int) -> None:
        """The first update: every posed keyframe so far, its points and GPS, a prior on keyframe 0."""
        sfm = self.front.sfm
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for k in range(j + 1):
            values.insert(X(k), gtsam.Pose3(gtsam.Rot3(sfm.R[k]), sfm.t[k]))
            self._add_gps(graph, k)
        graph.add(gtsam.PriorFactorPose3(X(0), values.atPose3(X(0)),
                                         gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), np.full(3, 1.0)])))
        for k in range(j + 1):
            self._add_observations(graph, values, k)
        self._commit(graph, values)

    def _update(self, j: int, keyframe: Keyframe) -> KeyframeStatus:
        sfm = self.front.sfm
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(X(j), gtsam.Pose3(gtsam.Rot3(sfm.R[j]), sfm.t[j]))
        self._add_gps(graph, j)
        # a weak motion prior (the front end's relative pose) keeps a keyframe with few or no points
        # well-posed, e.g. while the front end re-initialises after losing the map
        graph.add(gtsam.BetweenFactorPose3(X(j - 1), X(j), gtsam.Pose3(gtsam.Rot3(sfm.R[j - 1]), sfm.t[j - 1])
                                           .between(gtsam.Pose3(gtsam.Rot3(sfm.R[j]), sfm.t[j])), self.motion_prior))
        self._add_observations(graph, values, j)
        status = KeyframeStatus.FUSED if keyframe.gps is not None else KeyframeStatus.NO_GPS
        if not self._commit(graph, values):
            status = KeyframeStatus.RECOVERED
        self._write_back(j)
        return status

    def _add_gps(self, graph: gtsam.NonlinearFactorGraph, k: int) -> None:
        gps = self.front.gps[k]
        if gps is not None:
            graph.add(gtsam.GPSFactor(X(k), gps, self.gps_noise))

    def _add_observations(self, graph, values, k: int) -> None:
        """Projection factors of keyframe k's inlier observations of well-conditioned points; a point
        enters the graph with all its inlier views at once (never with a single one)."""
        sfm = self.front.sfm
        o = sfm.obs[k]
        for i in np.flatnonzero((o.point >= 0) & o.inlier):
            p = int(o.point[i])
            if not sfm.alive[p]:
                continue
            if p not in self.in_graph_points:
                views = self._views(p, k)
                if len(views) < 3 or triangulation_angle(sfm.points[p], sfm.t[views[0][0]],
                                                         sfm.t[views[-1][0]]) < MIN_ANGLE_DEG:
                    continue  # ill-conditioned: kept out of the graph
                values.insert(L(p), sfm.points[p])
                # a weak anchor: a point that turns behind a camera (zero Jacobian) or loses its
                # parallax would make the system indeterminate
                graph.add(gtsam.PriorFactorPoint3(L(p), sfm.points[p], self.point_anchor))
                self.in_graph_points.add(p)
                for kk, ii in views:
                    graph.add(gtsam.GenericProjectionFactorCal3_S2(sfm.obs[kk].uv[ii], self.pixel, X(kk), L(p),
                                                                   self.calibration))
            else:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(o.uv[i], self.pixel, X(k), L(p), self.calibration))

    def _views(self, p: int, k: int) -> list[tuple[int, int]]:
        sfm = self.front.sfm
        out = []
        for kk in range(max(0, k - sfm.config.max_track_span + 1), k + 1):
            o = sfm.obs[kk]
            hit = np.flatnonzero((o.point == p) & o.inlier)
            out.extend((kk, int(i)) for i in hit)
        return out

    def _commit(self, graph, values) -> bool:
        """iSAM2 update; on failure, iSAM2 is rebuilt from all earlier factors plus this batch's pose
        factors at the front end's current values, without this keyframe's new points nor any point
        the failure names (repeated while iSAM2 names another one)."""
        t0 = time.perf_counter()
        new_points = {int(gtsam.Symbol(k).index()) for k in values.keys() if gtsam.Symbol(k).chr() == ord("l")}
        try:
            if self.isam is None:
                self.isam = gtsam.ISAM2(self.params)
            self.isam.update(graph, values)
            self.all_factors.push_back(graph)
            ok = True
        except RuntimeError as exc:  # IndeterminantLinearSystemException and friends
            log.warning("iSAM2 update failed (%s): rebuilt without this keyframe's new points",
                        " ".join(str(exc).split())[:80])
            self.all_factors.push_back(graph)
            self._rebuild(new_points | _named_points(exc))
            ok = False
        self.update_seconds.append(time.perf_counter() - t0)
        return ok

    def _rebuild(self, drop: set[int]) -> None:
        for _ in range(MAX_REBUILDS):
            self.in_graph_points -= drop
            kept = gtsam.NonlinearFactorGraph()
            for i in range(self.all_factors.size()):
                factor = self.all_factors.at(i)
                if not any(gtsam.Symbol(k).chr() == ord("l") and int(gtsam.Symbol(k).index()) in drop
                           for k in factor.keys()):
                    kept.add(factor)
            self.all_factors = kept
            try:
                self.isam = gtsam.ISAM2(self.params)
                self.isam.update(self.all_factors, self._map_values())
                return
            except RuntimeError as exc:
                named = _named_points(exc) - drop
                if not named:
                    raise RuntimeError(f"iSAM2 cannot be rebuilt: {' '.join(str(exc).split())[:120]}") from None
                log.warning("iSAM2 rebuild failed near point(s) %s: dropped", sorted(named))
                drop = named
        raise RuntimeError(f"iSAM2 cannot be rebuilt after dropping points {MAX_REBUILDS} times")

    def _map_values(self) -> gtsam.Values:
        sfm = self.front.sfm
        values = gtsam.Values()
        keys = set(self.all_factors.keyVector())
        for k in range(sfm.n_keyframes):
            if X(k) in keys:
                values.insert(X(k), gtsam.Pose3(gtsam.Rot3(sfm.R[k]), sfm.t[k]))
        for p in self.in_graph_points:
            if L(p) in keys:
                values.insert(L(p), sfm.points[p])
        return values

    def _write_back(self, j: int) -> None:
        """iSAM2's estimate of the recent keyframes and their points into the front end's map."""
        sfm = self.front.sfm
        lo = max(0, j - sfm.config.N)
        for k in range(lo, j + 1):
            if self.isam.valueExists(X(k)):
                pose = self.isam.calculateEstimatePose3(X(k))
                sfm.set_pose(k, pose.rotation().matrix(), pose.translation())
        for k in range(max(0, j - 2), j + 1):
            o = sfm.obs[k]
            for p in np.unique(o.point[o.point >= 0]):
                if int(p) in self.in_graph_points:
                    sfm.set_point(p, self.isam.calculateEstimatePoint3(L(int(p))))

    def _refresh_all(self) -> None:
        if self.isam is None:
            return
        estimate = self.isam.calculateEstimate()
        sfm = self.front.sfm
        for k in range(sfm.n_keyframes):
            if estimate.exists(X(k)):
                pose = estimate.atPose3(X(k))
                sfm.set_pose(k, pose.rotation().matrix(), pose.translation())


def _named_points(exc: Exception) -> set[int]:
    """The point(s) an IndeterminantLinearSystemException names ("... (Symbol: l16902)")."""
    return {int(i) for i in re.findall(r"Symbol: l(\d+)", str(exc))}
