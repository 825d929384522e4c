"""The sequence level: every method is an ``Estimator`` fed one keyframe at a time.

``FusionPipeline`` is the paper's Sec. 5.1: the incremental SfM with local BA (steps 1-4), its
registration in the GPS frame (refit once the GPS has moved 50 m: ``_refit_registration``), then
step 5 for every new keyframe: x* from one iteration of the LBA over the k most recent keyframes,
and the chosen fusion BA (UBA / IBA / EBA) through the public ``FusionProblem`` API with x1 = the
newest keyframe's position and its GPS interpolated at the keyframe time. With ``strategy=None`` it
is the plain SfM ("sfm"). ``GPSOnly`` is the "gps" row.
The baselines (``baselines/``) implement the same interface, so the benchmark treats all alike.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Protocol

import numpy as np
from gtsam.symbol_shorthand import X

from factors.projection import Calibration

from ..errors import FusionError
from ..solver.lm import bundle_adjust
from ..solver.problem import FusionProblem, marginal_covariance
from ..solver.costs import GaussMarkovGPS
from ..solver.strategies import IBA, UBA, Strategy
from .registration import RegistrationError, Similarity, fit_heading_scale, register
from .sfm import IncrementalSfM, SfMConfig, SfMFailure, SfMMap

log = logging.getLogger(__name__)

WARM_LAMBDA = (1e-6, 1e2)  # the clamp of a warm-started lambda ("warm" damping)
# The "global" pass's iterations. A whole map's long-wavelength deformations cost e almost nothing,
# and Marquardt's diagonal damping takes them in small steps: UBA and IBA run their LM loop to the
# listings' convergence test (a step gaining < 0.01 %), with lambda x2 / 2 instead of x10 / 10, with
# which every other iteration was a rejected step (a quick world: 153 iterations to converge with
# x10, 67 with x2, the same optimum; 10 iterations had stopped at a tenth of the cost's decrease).
# EBA's E-iterations each cost up to ``tries`` solves of the whole map's system: it keeps 10.
GLOBAL_PASS = {"uba": {"max_iterations": 200, "lambda_factor": 2.0},
               "iba": {"max_iterations": 200, "lambda_factor": 2.0},
               "eba": {"max_iterations": 10}}
GLOBAL_MIN_DEPTH = 1.0  # m: before the global pass, observations nearer than this become outliers


class KeyframeStatus(str, Enum):
    """What happened to a keyframe (the ``status`` column of keyframes.csv)."""

    INIT = "init"  # buffered while the SfM initialises by two-view geometry
    SFM = "sfm"  # posed by the SfM, nothing fused (SfM alone, or not yet registered in the GPS frame)
    REGISTERED = "registered"  # the map was registered in the GPS frame at this keyframe (Sec. 5.1)
    FUSED = "fused"  # a fusion BA moved the keyframe towards its GPS, with e < e_t
    REJECTED = "rejected"  # the fusion BA's output was discarded (UBA: e >= e_t): x* kept
    NO_GPS = "no-gps"  # no GPS fix near the keyframe (a dropout): plain local BA
    GPS_OUTLIER = "gps-outlier"  # the GPS gate refused the fix (a multipath jump): not fused
    FUSION_FAILED = "fusion-failed"  # the fusion problem was degenerate: x* kept
    FAILED = "failed"  # the SfM could not pose the keyframe: it keeps its predecessor's pose
    MAP_RESET = "map-reset"  # GPS and fused SfM disagreed for too long: the map is rebuilt
    RECOVERED = "recovered"  # (iSAM2) an update failed and the smoother was rebuilt without some points
    GPS = "gps"  # (GPS alone) a fix at this keyframe
    GPS_GAP = "gps-gap"  # (GPS alone) inside a dropout: interpolated across it

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Keyframe:
    """What the camera (and the interpolated GPS) gives at one keyframe."""

    index: int
    time: float
    tracks: np.ndarray  # (m,) track ids
    uv: np.ndarray  # (m, 2) pixels
    gps: np.ndarray | None = None  # (3,) GPS position in the local frame at this time; None: no fix


@dataclass
class KeyframeReport:
    """One row of keyframes.csv."""

    index: int
    time: float
    status: KeyframeStatus
    pose_predicted: bool = False  # P3P failed: the constant-velocity pose, refined by the local BA
    rms: float = float("nan")  # RMS reprojection error (px) of the fusion window at this keyframe
    alpha: float = float("nan")  # EBA's alpha
    accepted: bool = False
    iterations: int = 0
    rejected_steps: int = 0  # of those iterations, the trials not kept (e rose, or beyond e_t)
    gps_distance: float = float("nan")  # ||c(x*)||: SfM prediction to GPS before fusion (m)
    sigma_h: float = float("nan")  # 1-sigma horizontal position uncertainty under the image error (m)
    seconds: float = 0.0
    stages: dict[str, float] = field(default_factory=dict)  # seconds per stage


class Estimator(Protocol):
    """A method of the benchmark: fed keyframes in order, asked for positions."""

    name: str

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport: ...

    def positions(self) -> np.ndarray:
        """(n, 3) current positions of every keyframe added so far (local ENU frame)."""
        ...

    def rotations(self) -> np.ndarray | None:
        """(n, 3, 3) camera-to-world rotations, or None if the method has none."""
        ...

    @property
    def registrations(self) -> list[dict]:
        """The registrations in the GPS frame so far, and their refits (for summary.json)."""
        ...

    def final_map(self) -> SfMMap | None:
        """The map at the end (poses, points, inlier observations), None for a method without points."""
        ...

    def finish(self) -> None:
        """Called once after the last keyframe (a final pass over the whole sequence, if any)."""
        ...


@dataclass(frozen=True)
class PipelineConfig:
    k: int = 40  # keyframes of the fusion window (Sec. 5.1)
    registration_distance: float = 10.0  # m of GPS motion between t0 and t1 (Sec. 5.1)
    refit_distance: float = 50.0  # m of GPS motion from t0: heading and scale re-fitted (0: never)
    gps_gate: float = 15.0  # m: GPS moving against the SfM motion by more than this is an outlier
    gate_interval: float = 1.0  # s: the gate looks back this far (one fix period of a 1 Hz GPS)
    gate_max_age: float = 10.0  # s: after a longer gap in the fused GPS, the returning GPS is believed
    gate_patience: int = 50  # keyframes: after this many rejections in a row, the GPS is believed
    reregister_after_restart: bool = True  # a map rebuilt after a loss is registered again (Sec. 5.1)
    divergence_distance: float = 30.0  # m: GPS and fused SfM this far apart ...
    divergence_time: float = 10.0  # s: ... for this long: the map is broken, rebuilt and registered again
    lever_arm: tuple[float, float, float] | None = None  # the GPS antenna in the camera frame (m): t + R l
    damping: str = "paper"  # "warm": lambda starts from the previous fusion's last accepted one (beyond the paper)
    gps_keyframes: str = "newest"  # "window": the mean of the window's GPS positions (beyond the paper)
    final: str = "none"  # "global": one constrained BA over the whole map after the last keyframe (beyond the paper)
    gps_bias: str = "none"  # "markov": the global pass's GPS term models a Gauss-Markov bias (UBA, IBA; beyond the paper)
    gps_bias_tau: float = 30.0  # s: its correlation time (that of the simulated receiver's error)
    final_weight_scale: float = 1.0  # the global pass's beta (UBA) or gamma (IBA) times this (beyond the paper)
    uncertainty: bool = True  # each keyframe's position covariance in its window (keyframes.csv sigma_h_m)
    sfm: SfMConfig = SfMConfig()


class GPSGate:
    """Gating of GPS fixes against the motion of an estimate; ``innovation`` returns the innovation
    (m) of an outlier, else None.

    With o_i the GPS-minus-estimate offset at keyframe i before its update and p_i the displacement
    the update gave keyframe i, o_(i+1) = o_i - p_i + d_i, where d_i is what the GPS error and the
    drift of the estimate added between i and i + 1. Both change slowly (a correlated GPS error, a
    smooth drift), so the innovation o_j - o_r + sum(p_r ... p_(j-1)) = sum(d) over the last
    ``interval`` seconds is small, whatever the updates pulled; beyond ``threshold`` metres the fix
    is an outlier (multipath jump, also one interpolated over several keyframes). After ``max_age``
    seconds without a recorded fix, or ``patience`` rejections in a row, the GPS is believed again
    (the estimate, not the GPS, may have drifted or jumped)."""

    def __init__(self, threshold: float, interval: float, max_age: float, patience: int):
        self.threshold, self.interval, self.max_age, self.patience = threshold, interval, max_age, patience
        self._history: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t, offset, pull) of accepted fixes
        self._rejected = 0

    @classmethod
    def from_config(cls, config: PipelineConfig) -> "GPSGate":
        return cls(config.gps_gate, config.gate_interval, config.gate_max_age, config.gate_patience)

    def innovation(self, t: float, offset: np.ndarray) -> float | None:
        history = [h for h in self._history if h[0] >= t - self.max_age]
        self._history = history
        if not history or self._rejected >= self.patience:
            self.reset()
            return None
        r = max([i for i, h in enumerate(history) if h[0] <= t - self.interval], default=0)
        innovation = float(np.linalg.norm(offset - history[r][1] + sum(h[2] for h in history[r:])))
        if innovation <= self.threshold:
            self._rejected = 0
            return None
        self._rejected += 1
        return innovation

    def record(self, t: float, offset: np.ndarray, pull: np.ndarray) -> None:
        """A fix the gate let through: its offset before the update and the update's pull."""
        self._history.append((t, np.asarray(offset, float), np.asarray(pull, float)))

    def reset(self) -> None:
        """Forget the history (a new frame: registration, refit, re-initialised map)."""
        self._history, self._rejected = [], 0


class FusionPipeline:
    """Incremental SfM + registration + fusion step (Sec. 5.1); ``strategy=None`` is SfM alone."""

    def __init__(self, calibration: Calibration, strategy: Strategy | None, config: PipelineConfig = PipelineConfig(),
                 seed: int = 0, name: str | None = None):
        self.strategy = strategy
        self.config = config
        self.name = name or (strategy.name if strategy is not None else "sfm")
        self.sfm = IncrementalSfM(calibration, config.sfm, seed)
        self.gps: list[np.ndarray | None] = []
        self.registration: Similarity | None = None
        self.gate = GPSGate.from_config(config)
        self._segment = (0, 0)  # first keyframe and first point of the map being registered
        self._t0: int | None = None  # t0 of the registration, until it is refit
        self._gated: set[int] = set()  # keyframes whose GPS the gate refused
        self._diverged_since: float | None = None
        self._registrations: list[dict] = []
        self._lambda: float | None = None  # the last accepted lambda of a fusion ("warm" damping)
        if config.damping not in ("paper", "warm"):
            raise FusionError(f"damping must be 'paper' or 'warm', got {config.damping!r}")
        if config.gps_keyframes not in ("newest", "window"):
            raise FusionError(f"gps_keyframes must be 'newest' or 'window', got {config.gps_keyframes!r}")
        if config.gps_keyframes == "window" and config.lever_arm is not None:
            raise FusionError("gps_keyframes 'window' and a lever arm cannot be combined")
        if config.final not in ("none", "global"):
            raise FusionError(f"final must be 'none' or 'global', got {config.final!r}")
        if config.gps_bias not in ("none", "markov"):
            raise FusionError(f"gps_bias must be 'none' or 'markov', got {config.gps_bias!r}")
        if config.gps_bias == "markov" and (config.final != "global" or not isinstance(strategy, (UBA, IBA))):
            raise FusionError("gps_bias 'markov' weights the GPS term of the global pass of UBA or IBA "
                              "(final 'global'); a window's fusion has one GPS key, EBA no GPS term")
        if config.gps_bias == "markov" and not config.gps_bias_tau > 0:
            raise FusionError(f"gps_bias_tau must be > 0 s, got {config.gps_bias_tau!r}")
        if not (np.isfinite(config.final_weight_scale) and config.final_weight_scale > 0):
            raise FusionError(f"final_weight_scale must be a positive number, got {config.final_weight_scale!r}")
        if config.final_weight_scale != 1.0 and (config.final != "global" or not isinstance(strategy, (UBA, IBA))):
            raise FusionError("final_weight_scale scales the weight of the global pass of UBA or IBA (final "
                              "'global'); EBA has no weight")
        self._gps_error = GaussMarkovGPS(config.gps_bias_tau) if config.gps_bias == "markov" else None
        self.final_pass: dict | None = None  # what the global pass did (summary.json)

    # --- Estimator ------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return self.sfm.centres()

    def rotations(self) -> np.ndarray:
        return self.sfm.R.copy()

    @property
    def registrations(self) -> list[dict]:
        return list(self._registrations)

    def final_map(self) -> SfMMap:
        return self.sfm.final_map()

    def finish(self) -> None:
        """After the last keyframe: the "global" pass if asked (``final="global"``)."""
        if self.config.final == "global" and self.strategy is not None and self.registration is not None:
            self._global_pass()

    def _global_pass(self) -> None:
        """One constrained BA of the pipeline's strategy over the whole current map (beyond the paper):
        every keyframe with a GPS fix the gate accepted in c, e the reprojection error of every kept
        observation (the few of points drawn into a camera, nearer than ``GLOBAL_MIN_DEPTH``, made
        outliers first), e_t = e_t_ratio e(x*) with x* the map at the end of the sequence. The reduced
        camera system of a sequence is a narrow band: it is solved sparse (``normal.DENSE_LIMIT``)."""
        t0 = time.perf_counter()
        sfm = self.sfm
        free = np.array([i for i in range(sfm.base, sfm.n_keyframes) if sfm.posed[i]])
        try:
            near = sfm.drop_near_observations(free, GLOBAL_MIN_DEPTH)
            window = sfm.window(free, free)
        except SfMFailure as exc:
            log.warning("global pass skipped: %s", exc)
            return
        gps = {int(X(int(i))): self.gps[i] for i in window.free if self.gps[i] is not None and i not in self._gated}
        if not gps:
            return
        strategy = replace(self.strategy, **GLOBAL_PASS.get(self.strategy.name, {}))  # another strategy: its own
        if self.config.final_weight_scale != 1.0:  # Eq. 22's weight of the whole map's pass, scaled
            weight = strategy.weight_parameter
            strategy = replace(strategy, **{weight: getattr(strategy, weight) * self.config.final_weight_scale})
        try:
            times = {int(X(int(i))): sfm.times[i] for i in window.free} if self._gps_error is not None else None
            problem = FusionProblem.from_model(window.model, window.state, gps, gps_error=self._gps_error,
                                               gps_times=times)
            result = strategy.refine(problem)
        except FusionError as exc:
            log.warning("global pass failed: %s", exc)
            self.final_pass = {"accepted": False, "reason": str(exc)}
            return
        if result.accepted:
            sfm.write_back(window, result.x)
        n_obs = len(window.factors)
        self.final_pass = {
            "strategy": strategy.name, "weight_scale": self.config.final_weight_scale,
            "accepted": result.accepted, "iterations": result.iterations,
            "max_iterations": strategy.max_iterations,
            "keyframes": int(len(free)), "gps_keys": len(gps), "observations": n_obs, "near_observations_dropped": near,
            "rms_px_start": float(np.sqrt(result.e_star / n_obs)), "rms_px_final": float(np.sqrt(result.e_final / n_obs)),
            "e_ratio": result.e_final / result.e_star, "e_t_ratio": result.e_t / result.e_star,
            "gps_distance_rms_start_m": result.gps_distance_star / np.sqrt(len(gps)),
            "gps_distance_rms_final_m": result.gps_distance_final / np.sqrt(len(gps)),
            "alpha": result.alpha, "reason": result.reason, "seconds": time.perf_counter() - t0,
        }
        log.info("global pass (%s, %d keyframes, %d GPS fixes): e/e* %.4f, RMS GPS distance %.2f -> %.2f m in %.0f s",
                 strategy.name, len(free), len(gps), self.final_pass["e_ratio"],
                 self.final_pass["gps_distance_rms_start_m"], self.final_pass["gps_distance_rms_final_m"],
                 self.final_pass["seconds"])

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        t_start = time.perf_counter()
        before = vars(self.sfm.stage).copy()
        self.gps.append(None if keyframe.gps is None else np.asarray(keyframe.gps, float))
        j = keyframe.index
        if j != self.sfm.n_keyframes:
            raise FusionError(f"keyframe {j} added out of order (expected {self.sfm.n_keyframes})")
        report = KeyframeReport(j, keyframe.time, KeyframeStatus.SFM)
        try:
            posed = self.sfm.add_keyframe(keyframe.time, keyframe.tracks, keyframe.uv)
            report.pose_predicted = self.sfm.predicted_run > 0
        except SfMFailure as exc:
            log.warning("%s", exc)
            self.sfm.hold_pose(j)
            report.status = KeyframeStatus.FAILED
            posed = []
            if self.sfm.initialised:
                self._restart(j)
        if not self.sfm.initialised and report.status != KeyframeStatus.FAILED:
            report.status = KeyframeStatus.INIT
            self.sfm.hold_pose(j)
        elif self.registration is None:
            self._try_register()
            if self.registration is not None:
                report.status = KeyframeStatus.REGISTERED
        t_fusion = time.perf_counter()
        if self.registration is not None and posed and report.status != KeyframeStatus.FAILED:
            self._fusion_step(j, report)
        # the refit waits for a keyframe that the SfM posed by P3P and the fusion kept or judged
        if (self._t0 is not None and not report.pose_predicted
                and report.status in (KeyframeStatus.SFM, KeyframeStatus.FUSED, KeyframeStatus.REJECTED)):
            self._refit_registration(j)
        stages = {k: v - before[k] for k, v in vars(self.sfm.stage).items()}
        stages["fusion"] = time.perf_counter() - t_fusion
        report.stages = stages
        report.seconds = time.perf_counter() - t_start
        return report

    def _restart(self, j: int) -> None:
        """The map is lost (or broken) at keyframe j: the SfM re-initialises from j + 1 on. The new
        map has its own scale and orientation: it is registered to the GPS as the first one was
        (Sec. 5.1), then fused; until then its keyframes are plain SfM."""
        self.sfm.restart(j)
        self._diverged_since = None
        if self.config.reregister_after_restart and self.registration is not None:
            self.registration, self._t0 = None, None
            self.gate.reset()
            self._segment = (j + 1, len(self.sfm.points))
            log.warning("keyframe %d: the re-initialised map will be registered to the GPS again", j)

    def _diverged(self, t: float, distance: float) -> bool:
        """GPS and the fused SfM more than ``divergence_distance`` apart for ``divergence_time``
        seconds: the SfM is broken (its scale or heading lost, e.g. after a turn in place), not the
        GPS (a multipath excursion lasts seconds, and the gate refuses it meanwhile)."""
        cfg = self.config
        if distance <= cfg.divergence_distance:
            self._diverged_since = None
            return False
        if self._diverged_since is None:
            self._diverged_since = t
        return t - self._diverged_since > cfg.divergence_time

    # --- registration (Sec. 5.1) ------------------------------------------------------------------
    def _try_register(self) -> None:
        first, _ = self._segment
        have = [i for i, g in enumerate(self.gps) if g is not None and self.sfm.posed[i] and i >= first]
        if not have:
            return
        t0 = have[0]
        far = [i for i in have if np.linalg.norm(self.gps[i][:2] - self.gps[t0][:2]) > self.config.registration_distance]
        if not far:
            return
        t1 = far[0]
        span = np.arange(t0, t1 + 1)
        span = span[[self.sfm.posed[i] for i in span]]
        try:
            similarity = register(self.sfm.t[span], self.sfm.R[span], np.array([self.gps[t0], self.gps[t1]])[[0] * (len(span) - 1) + [1]])
        except RegistrationError as exc:
            log.warning("registration postponed: %s", exc)
            return
        self.sfm.apply_similarity(similarity, *self._segment)
        self.registration = similarity
        self._t0 = t0 if self.config.refit_distance > 0 else None
        self._registrations.append({"event": "registered", "keyframe": len(self.gps) - 1, "t0": t0, "t1": t1,
                                    "scale": similarity.scale})
        log.info("registered at keyframe %d (t0 = %.2f s, t1 = %.2f s): scale %.3f", len(self.gps) - 1,
                 self.sfm.times[t0], self.sfm.times[t1], similarity.scale)

    def _refit_registration(self, j: int) -> None:
        """Once the GPS is ``refit_distance`` from t0, heading, scale and position of the map are
        re-fitted to every GPS position since t0 that the gate accepted (the vertical is kept).

        The paper's t1 (GPS "greater than 10 meters" away) gives a registration whose heading and
        scale are off by the GPS error over ~10 m: a low-cost GPS moves 1.3-4.6 m per axis in 2-6 s
        (the real phone GPS of comma2k19), i.e. 10-25 degrees over 10 m. The local fusion, whose
        older keyframes are fixed, needs hundreds of keyframes to bend such an error away; one
        similarity (no change to any reprojection error) removes it at once. The paper names this
        as future work ("improvement to initialize the visual reconstruction in the GPS
        coordinate system", Sec. 6)."""
        t0 = self._t0
        if self.gps[j] is None or np.linalg.norm(self.gps[j][:2] - self.gps[t0][:2]) <= self.config.refit_distance:
            return
        span = [i for i in range(t0, j + 1) if self.gps[i] is not None and self.sfm.posed[i] and i not in self._gated]
        try:
            refit = fit_heading_scale(self.sfm.t[span], np.array([self.gps[i] for i in span]))
        except RegistrationError as exc:
            log.warning("registration not refit: %s", exc)
            return
        self.sfm.apply_similarity(refit, *self._segment)
        self.registration = refit.after(self.registration)
        self._t0 = None
        self.gate.reset()  # its offsets were in the old frame
        heading = float(np.degrees(np.arctan2(refit.R[1, 0], refit.R[0, 0])))
        self._registrations.append({"event": "refit", "keyframe": j, "gps_positions": len(span),
                                    "heading_deg": heading, "scale": refit.scale})
        log.info("keyframe %d: registration refit over %d GPS positions: heading %+.2f deg, scale x %.3f", j,
                 len(span), heading, refit.scale)

    # --- the fusion step (Sec. 5.1, step 5) --------------------------------------------------------
    def _fusion_step(self, j: int, report: KeyframeReport) -> None:
        cfg = self.config
        sfm = self.sfm
        free = np.arange(max(sfm.base + 1, j - cfg.k + 1), j + 1)  # within the current map
        observers = np.arange(max(0, free[0] - cfg.sfm.max_track_span), j + 1)
        try:
            window = sfm.window(free, observers)
        except SfMFailure as exc:
            log.warning("keyframe %d: fusion skipped: %s", j, exc)
            report.status = KeyframeStatus.FUSION_FAILED
            return
        n_obs = len(window.factors)
        if self.strategy is None:  # SfM alone: the window's image error, nothing optimised
            report.rms = float(np.sqrt(window.model.error(window.state) / n_obs))
            self._uncertainty(report, window.model, window.state, j)
            return
        x_star, e_star, _ = bundle_adjust(window.model, window.state, 1)  # x*: one LBA iteration
        sfm.write_back(window, x_star)
        gps = self.gps[j]
        report.rms = float(np.sqrt(e_star / n_obs))
        if gps is None:
            report.status = KeyframeStatus.NO_GPS
            return
        newest = window.row(j)
        antenna = x_star.t[newest] if cfg.lever_arm is None else x_star.t[newest] + x_star.R[newest] @ cfg.lever_arm
        offset = gps - antenna  # c(x*), GPS minus the SfM prediction
        report.gps_distance = float(np.linalg.norm(offset))
        keyframe_time = sfm.times[j]
        if self._diverged(keyframe_time, report.gps_distance):
            log.warning("keyframe %d: the GPS has been more than %.0f m from the SfM for %.0f s: map rebuilt",
                        j, cfg.divergence_distance, cfg.divergence_time)
            report.status = KeyframeStatus.MAP_RESET
            self._restart(j)
            return
        innovation = self.gate.innovation(keyframe_time, offset)
        if innovation is not None:
            report.status = KeyframeStatus.GPS_OUTLIER
            self._gated.add(j)
            log.info("keyframe %d: GPS moved %.1f m against the SfM motion within %.0f s (gate %.0f m): not fused",
                     j, innovation, cfg.gate_interval, cfg.gps_gate)
            return
        pull = np.zeros(3)
        try:
            problem = self._problem(window, x_star, e_star, j, gps)
            result = self._strategy().refine(problem)
        except FusionError as exc:
            log.warning("keyframe %d: fusion failed: %s", j, exc)
            report.status = KeyframeStatus.FUSION_FAILED
            return
        report.accepted = result.accepted
        report.iterations = result.iterations
        report.rejected_steps = sum(not r.accepted for r in result.trace)
        report.alpha = float("nan") if result.alpha is None else result.alpha
        report.rms = float(np.sqrt(result.e_final / n_obs))
        report.status = KeyframeStatus.FUSED if result.accepted else KeyframeStatus.REJECTED
        accepted = [r.lambda_ for r in result.trace if r.accepted]
        if accepted:
            self._lambda = accepted[-1]
        if result.accepted:
            pull = result.x.t[newest] - x_star.t[newest]
            sfm.write_back(window, result.x)
        self.gate.record(keyframe_time, offset, pull)
        self._uncertainty(report, window.model, result.x, j)

    def _problem(self, window, x_star, e_star: float, j: int, gps: np.ndarray) -> FusionProblem:
        """The paper's problem: x1 the newest keyframe, at its GPS. With ``gps_keyframes="window"``
        (beyond the paper) its target is the GPS of the whole window carried to it by the SfM's own
        motion, g~_j = t_j(x*) + mean_i (g_i - t_i(x*)) over the window's keyframes whose fix the gate
        accepted: the GPS's white noise averaged over the window, the newest keyframe still the one
        constrained (a constraint on the window's mean position instead leaves its heading free: its
        error grew to 11 m on the quick drive)."""
        if self.config.gps_keyframes == "window":
            fixes = [(window.row(int(i)), self.gps[i]) for i in window.free
                     if self.gps[i] is not None and i not in self._gated and i >= self._segment[0]]
            offsets = [g - x_star.t[row] for row, g in fixes] or [gps - x_star.t[window.row(j)]]
            gps = x_star.t[window.row(j)] + np.mean(offsets, axis=0)
        return FusionProblem.from_model(window.model, x_star, {int(X(j)): gps}, lever_arm=self.config.lever_arm,
                                        e_star=e_star)

    def _strategy(self) -> Strategy:
        """The paper's strategy, or ("warm" damping) one whose lambda starts from the last accepted
        lambda of the previous fusion, clamped to [1e-6, 1e2]: It_max = 4 is then not spent on steps
        that a window like the previous one rejects (beyond the paper)."""
        if self.config.damping == "paper" or self._lambda is None:
            return self.strategy
        return replace(self.strategy, lambda_init=float(np.clip(self._lambda, WARM_LAMBDA[0], WARM_LAMBDA[1])))

    def _uncertainty(self, report: KeyframeReport, model, x, j: int) -> None:
        """The newest keyframe's horizontal 1-sigma (the major semi-axis of its position covariance
        under the image error, 1 px; relative to the window's fixed older keyframes)."""
        if not self.config.uncertainty:
            return
        try:
            covariance = marginal_covariance(model, x, int(X(j)))
        except FusionError as exc:
            log.info("keyframe %d: no position uncertainty: %s", j, exc)
            return
        report.sigma_h = float(np.sqrt(np.linalg.eigvalsh(covariance[3:5, 3:5]).max()))


class GPSOnly:
    """The "gps" row of Table 1: the GPS interpolated at keyframe times (camera ignored). Keyframes
    in a dropout get the position interpolated across it (status "gps-gap")."""

    name = "gps"

    def __init__(self):
        self._t: list[float] = []
        self._xyz: list[np.ndarray | None] = []

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        self._t.append(keyframe.time)
        self._xyz.append(None if keyframe.gps is None else np.asarray(keyframe.gps, float))
        status = KeyframeStatus.GPS if keyframe.gps is not None else KeyframeStatus.GPS_GAP
        return KeyframeReport(keyframe.index, keyframe.time, status)

    def positions(self) -> np.ndarray:
        t = np.array(self._t)
        have = np.array([x is not None for x in self._xyz])
        out = np.zeros((len(t), 3))
        if have.any():
            known = np.array([x for x in self._xyz if x is not None])
            for i in range(3):
                out[:, i] = np.interp(t, t[have], known[:, i])
        return out

    def rotations(self) -> None:
        return None

    @property
    def registrations(self) -> list[dict]:
        return []  # the GPS is its own frame

    def final_map(self) -> None:
        return None

    def finish(self) -> None:
        pass
