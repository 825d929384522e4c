"""The sequence level: every method is an ``Estimator`` fed one keyframe at a time.

``FusionPipeline`` is the paper's Sec. 5.1: the incremental SfM with local BA (steps 1-4), its
registration in the GPS frame, then step 5 for every new keyframe: x* from one iteration of the LBA
over the k most recent keyframes, and the chosen fusion BA (UBA / IBA / EBA) through the public
``FusionProblem`` API with x1 = the newest keyframe's position and its GPS interpolated at the
keyframe time. With ``strategy=None`` it is the plain SfM ("sfm"). ``GPSOnly`` is the "gps" row.
The baselines (``baselines/``) implement the same interface, so the benchmark treats all alike.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from gtsam.symbol_shorthand import X

from factors.projection import Calibration

from .errors import FusionError
from .problem import FusionProblem
from .registration import RegistrationError, Similarity, register
from .sfm import IncrementalSfM, SfMConfig, SfMFailure
from .strategies import Strategy, bundle_adjust

log = logging.getLogger(__name__)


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
    status: str  # init | sfm | registered | fused | rejected | no-gps | gps-outlier | failed | ...
    rms: float = float("nan")  # RMS reprojection error (px) of the fusion window at this keyframe
    alpha: float = float("nan")  # EBA's alpha
    accepted: bool = False
    iterations: int = 0
    gps_distance: float = float("nan")  # ||c(x*)||: SfM prediction to GPS before fusion (m)
    seconds: float = 0.0
    stages: dict = field(default_factory=dict)  # seconds per stage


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


@dataclass(frozen=True)
class PipelineConfig:
    k: int = 40  # keyframes of the fusion window (Sec. 5.1)
    registration_distance: float = 10.0  # m of GPS motion between t0 and t1 (Sec. 5.1)
    gps_gate: float = 15.0  # m: a jump of the GPS - SfM offset beyond this is a GPS outlier (not fused)
    gate_patience: int = 50  # keyframes: after this many rejections in a row, the GPS is believed
    sfm: SfMConfig = SfMConfig()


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
        self._offset: np.ndarray | None = None  # last accepted GPS - SfM offset (gating)
        self._rejected = 0

    # --- Estimator ------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return self.sfm.centres()

    def rotations(self) -> np.ndarray:
        return self.sfm.R.copy()

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        t_start = time.perf_counter()
        before = vars(self.sfm.stage).copy()
        self.gps.append(None if keyframe.gps is None else np.asarray(keyframe.gps, float))
        j = keyframe.index
        if j != self.sfm.n_keyframes:
            raise FusionError(f"keyframe {j} added out of order (expected {self.sfm.n_keyframes})")
        report = KeyframeReport(j, keyframe.time, "sfm")
        try:
            posed = self.sfm.add_keyframe(keyframe.time, keyframe.tracks, keyframe.uv)
            if self.sfm.predicted_run:
                report.status = "pose-predicted"
        except SfMFailure as exc:
            log.warning("%s", exc)
            self._hold_pose(j)
            report.status = "failed"
            posed = []
            if self.sfm.initialised:
                self.sfm.restart(j)
        if not self.sfm.initialised and report.status != "failed":
            report.status = "init"
            self._hold_pose(j)
        elif self.registration is None:
            self._try_register()
            if self.registration is not None:
                report.status = "registered"
        t_fusion = time.perf_counter()
        if self.registration is not None and posed and report.status != "failed":
            predicted = report.status == "pose-predicted"
            self._fusion_step(j, report)
            if predicted and report.status in ("sfm", "fused"):
                report.status += "+pose-predicted"
        stages = {k: v - before[k] for k, v in vars(self.sfm.stage).items()}
        stages["fusion"] = time.perf_counter() - t_fusion
        report.stages = stages
        report.seconds = time.perf_counter() - t_start
        return report

    # --- registration (Sec. 5.1) ------------------------------------------------------------------
    def _try_register(self) -> None:
        have = [i for i, g in enumerate(self.gps) if g is not None and self.sfm.posed[i]]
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
        sfm = self.sfm
        sfm.R = np.einsum("ij,njk->nik", similarity.R, sfm.R)
        sfm.t = similarity.apply(sfm.t)
        sfm.points = similarity.apply(sfm.points)
        self.registration = similarity
        log.info("registered at keyframe %d (t0 = %.2f s, t1 = %.2f s): scale %.3f", len(self.gps) - 1,
                 sfm.times[t0], sfm.times[t1], similarity.scale)

    # --- the fusion step (Sec. 5.1, step 5) --------------------------------------------------------
    def _fusion_step(self, j: int, report: KeyframeReport) -> None:
        cfg = self.config
        sfm = self.sfm
        free = np.arange(max(1, j - cfg.k + 1), j + 1)
        observers = np.arange(max(0, free[0] - cfg.sfm.max_track_span), j + 1)
        window = sfm.window(free, observers)
        n_obs = len(window.factors)
        if self.strategy is None:  # SfM alone: the window's image error, nothing optimised
            report.rms = float(np.sqrt(window.model.error(window.state) / n_obs))
            return
        x_star, e_star, _ = bundle_adjust(window.model, window.state, 1)  # x*: one LBA iteration
        sfm.write_back(window, x_star)
        gps = self.gps[j]
        report.rms = float(np.sqrt(e_star / n_obs))
        if gps is None:
            report.status = "no-gps"
            return
        offset = gps - x_star.t[len(free) - 1]  # c(x*), GPS minus the SfM prediction
        report.gps_distance = float(np.linalg.norm(offset))
        if self._gate(offset):
            report.status = "gps-outlier"
            log.info("keyframe %d: GPS jumped %.1f m against the SfM motion (gate %.0f m): not fused",
                     j, float(np.linalg.norm(offset - self._offset)), cfg.gps_gate)
            return
        fixed = frozenset(int(X(int(k))) for k in window.fixed)
        try:
            problem = FusionProblem.from_model(window.model, x_star, {int(X(j)): gps}, fixed)
            result = self.strategy.refine(problem)
        except FusionError as exc:
            log.warning("keyframe %d: fusion failed: %s", j, exc)
            report.status = "fusion-failed"
            return
        report.accepted = result.accepted
        report.iterations = result.iterations
        report.alpha = float("nan") if result.alpha is None else result.alpha
        report.rms = float(np.sqrt(result.e_final / n_obs))
        report.status = "fused" if result.accepted else "rejected"
        if result.accepted:
            sfm.write_back(window, result.state)

    def _gate(self, offset: np.ndarray) -> bool:
        """Gating against the SfM prediction: the GPS-minus-SfM offset changes slowly (the GPS error is
        correlated, the SfM drifts smoothly); a change beyond ``gps_gate`` metres since the last
        accepted fix is a GPS outlier (multipath jump). After ``gate_patience`` rejections in a row
        the new offset is accepted (the SfM, not the GPS, may have jumped)."""
        if self._offset is None or self._rejected >= self.config.gate_patience or \
                np.linalg.norm(offset - self._offset) <= self.config.gps_gate:
            self._offset, self._rejected = offset, 0
            return False
        self._rejected += 1
        return True

    def _hold_pose(self, j: int) -> None:
        """A keyframe whose pose failed keeps its predecessor's pose (never NaN); logged by caller."""
        if j > 0:
            self.sfm.R[j] = self.sfm.R[j - 1]
            self.sfm.t[j] = self.sfm.t[j - 1]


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
        return KeyframeReport(keyframe.index, keyframe.time, "gps" if keyframe.gps is not None else "gps-gap")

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
