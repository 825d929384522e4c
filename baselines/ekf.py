"""EKF baseline (filterpy): a loosely coupled filter over the SfM's relative motion and the GPS.

The SfM (``fusion.sfm``, the same local BA as every method, no fusion) gives the camera motion between
consecutive keyframes in its registered frame (Sec. 5.1). A monocular SfM drifts in heading and
scale, so the state carries them:

    x = (p_e, p_n, p_u, psi, l):  position (ENU, m); heading error psi (rad) and log-scale error l of
                                  the SfM frame about the vertical.
    predict:  p <- p + exp(l) Rz(psi) u,   psi <- psi,   l <- l   (u: SfM motion since last keyframe)
    update:   z = GPS position at the keyframe (interpolated), H = [I3 0 0]

Q per keyframe (random walks scaled by the distance travelled d = |u|):
    position (0.05 d + 0.02 m)^2, heading (0.003 rad/sqrt(m))^2 d, log-scale (0.003 /sqrt(m))^2 d.
R: ``gps_sigma`` per axis (the runner passes the GPS model's stationary error). A GPS fix whose innovation has a Mahalanobis
distance beyond the chi-square 99.9 % quantile (3 dof) is rejected and counted (status "gps-outlier").
Filtered, not smoothed: a keyframe's position is the estimate at its time.

With ``baseline_gps="markov"`` the GPS is modelled as it is: each fix once, at its time, its error a
Gauss-Markov bias (an augmented state) plus white noise, and the SfM's drift as random walks per metre
of its heading and scale (``fusion.sequence.drift_filter.MotionAndGPS``, the filter the fusion
pipeline's ``--gps-bias markov`` runs, on the unfused SfM's motion); the height is the GPS's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from factors.projection import Calibration
from fusion.sequence import FrontEnd, Keyframe, KeyframeReport, KeyframeStatus, PipelineConfig
from fusion.sequence.drift_filter import SfMDrift
from fusion.sequence.pipeline import GPSBiasTracker

log = logging.getLogger(__name__)

GATE = chi2.ppf(0.999, 3)


def _rz(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class EKFEstimator:
    name = "ekf"

    def __init__(self, calibration: Calibration, gps_sigma: float, config: PipelineConfig = PipelineConfig(),
                 position_noise: tuple[float, float] = (0.05, 0.02),
                 heading_noise: float = 0.003, scale_noise: float = 0.003):
        """``gps_sigma``: the GPS error per axis (m) the filter assumes (a user rarely knows it)."""
        # one frame for the whole drive: neither re-registered nor refit
        front_config = replace(config, reregister_after_restart=False, refit_distance=0.0)
        self.front = FrontEnd(calibration, front_config, name="ekf-odometry")
        self.gps_sigma = gps_sigma
        self.R_gps = np.eye(3) * gps_sigma**2
        self.position_noise, self.heading_noise, self.scale_noise = position_noise, heading_noise, scale_noise
        self.filter: ExtendedKalmanFilter | None = None
        self._positions: list[np.ndarray] = []
        self._last_sfm: np.ndarray | None = None
        self.bias = GPSBiasTracker(self.front, config.gps_noise(), SfMDrift(*config.sfm_drift)) \
            if config.baseline_gps == "markov" else None
        self._heights: dict[int, float] = {}  # (markov) each keyframe's GPS height

    def positions(self) -> np.ndarray:
        if self.bias is not None:  # the filter's position at each keyframe it saw, the SfM's at the others
            out = self.front.positions()
            height = 0.0
            for j, xy in sorted(self.bias.motion.positions().items()):
                height = self._heights.get(j, height)
                out[j] = np.r_[xy, height]
            return out
        if self.filter is None:  # never registered: the SfM's own positions
            return self.front.positions()
        out = self.front.positions()
        start = self._start
        out[start:] = np.array(self._positions)
        return out

    @property
    def registrations(self) -> list[dict]:
        return self.front.registrations

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        t0 = time.perf_counter()
        report = self.front.add_keyframe(keyframe)
        t1 = time.perf_counter()
        j = keyframe.index
        if self.bias is not None:
            started = self.bias.motion.started
            self.bias.add_keyframe(keyframe, report)
            if self.bias.motion.started:
                report.status = KeyframeStatus.REGISTERED if not started else \
                    KeyframeStatus.FUSED if len(keyframe.fixes) else KeyframeStatus.NO_GPS
            if keyframe.gps is not None:
                self._heights[j] = float(keyframe.gps[2])
        elif self.front.registration.registered and self.filter is None:
            self._start = j
            self._init(self.front.positions()[j])
            report.status = KeyframeStatus.REGISTERED
        elif self.filter is not None:
            report.status = self._step(j, keyframe.gps)
        if self.filter is not None:
            self._positions.append(self.filter.x[:3].copy())
        report.stages["fusion"] = time.perf_counter() - t1
        report.seconds = time.perf_counter() - t0
        return report

    def _init(self, position: np.ndarray) -> None:
        f = ExtendedKalmanFilter(dim_x=5, dim_z=3)
        f.x = np.r_[position, 0.0, 0.0]
        f.P = np.diag([*(np.full(3, self.gps_sigma**2)), 0.05**2, 0.05**2])
        self.filter = f
        self._last_sfm = position.copy()

    def _step(self, j: int, gps: np.ndarray | None) -> KeyframeStatus:
        f = self.filter
        sfm = self.front.positions()[j]
        u = sfm - self._last_sfm
        self._last_sfm = sfm.copy()
        # predict (our motion model; filterpy's predict is linear)
        p, psi, l = f.x[:3], f.x[3], f.x[4]
        Rz = _rz(psi)
        step = np.exp(l) * Rz @ u
        F = np.eye(5)
        dRz = np.array([[-np.sin(psi), -np.cos(psi), 0.0], [np.cos(psi), -np.sin(psi), 0.0], [0.0, 0.0, 0.0]])
        F[:3, 3] = np.exp(l) * dRz @ u
        F[:3, 4] = step
        d = float(np.linalg.norm(u))
        a, b = self.position_noise
        Q = np.diag([*(np.full(3, (a * d + b) ** 2)), self.heading_noise**2 * d, self.scale_noise**2 * d])
        f.x = np.r_[p + step, psi, l]
        f.P = F @ f.P @ F.T + Q
        if gps is None:
            return KeyframeStatus.NO_GPS
        H = np.hstack([np.eye(3), np.zeros((3, 2))])
        y = gps - f.x[:3]
        S = H @ f.P @ H.T + self.R_gps
        if y @ np.linalg.solve(S, y) > GATE:
            return KeyframeStatus.GPS_OUTLIER
        f.update(gps, HJacobian=lambda x: H, Hx=lambda x: x[:3], R=self.R_gps)
        return KeyframeStatus.FUSED
