"""The paper's Sec. 5.1 as ``Estimator``s fed one keyframe at a time.

``FrontEnd`` is steps 1-4 and the registration: the incremental SfM with local BA, registered in the
GPS frame (``Registration``: at t1, refit once the GPS has moved 50 m), re-initialised and registered
again when the map is lost. The baselines (``baselines/``) build on it. ``FusionPipeline`` adds step
5 for every new keyframe: x* from one iteration of the LBA over the k most recent keyframes, the GPS
checks (``gate.py``) and the chosen fusion BA (UBA / IBA / EBA) through the public ``FusionProblem``
API with x1 = the newest keyframe's position and its GPS interpolated at the keyframe time; and, if
asked, a global pass at the end (``global_pass.py``). With ``strategy=None`` it is the plain SfM
("sfm"). ``GPSOnly`` is the "gps" row.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
from gtsam.symbol_shorthand import X

from factors.projection import Calibration

from ..errors import FusionError
from ..solver.lm import bundle_adjust
from ..solver.problem import FusionProblem, marginal_covariance
from ..solver.strategies import Strategy
from .config import PipelineConfig
from .estimator import Keyframe, KeyframeReport, KeyframeStatus
from .gate import Divergence, GPSGate
from .global_pass import GlobalPass
from .drift_filter import TARGET_AXIS_WEIGHTS, GPSNoise, MotionAndGPS, SfMDrift
from .registration import Registration
from .sfm import IncrementalSfM, MapWindow, SfMFailure, SfMMap

log = logging.getLogger(__name__)

WARM_LAMBDA = (1e-6, 1e2)  # the clamp of a warm-started lambda ("warm" damping)
# --gps-bias markov: a window whose newest keyframe is this far (m, horizontally, at x*) from its filter
# target constrains that keyframe alone first, as the paper's x1 (the whole window if its strategy rejects
# that): the map has left its targets, and the whole window's pull let its scale collapse after a turn
# (docs/facts.md)
NEWEST_ONLY_DISTANCE = 3.0


class FrontEnd:
    """Steps 1-4 of Sec. 5.1 and the registration, one keyframe at a time: what every method with a
    camera builds on. ``add_keyframe`` poses the keyframe (``IncrementalSfM``), registers the map in
    the GPS frame once the GPS has moved far enough, runs ``_step`` (what a subclass adds: the
    fusion of step 5), then the registration's refit; ``restart`` rebuilds a lost map."""

    def __init__(self, calibration: Calibration, config: PipelineConfig = PipelineConfig(), name: str = "sfm"):
        self.config, self.name = config, name
        self.sfm = IncrementalSfM(calibration, config.sfm, config.seed)
        self.gps: list[np.ndarray | None] = []  # each keyframe's GPS position (None: no fix)
        self.registration = Registration(config.registration_distance, config.refit_distance)
        self.gated: set[int] = set()  # keyframes whose GPS the gate refused (FusionPipeline)

    # --- Estimator ------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return self.sfm.map.t.copy()

    def rotations(self) -> np.ndarray:
        return self.sfm.map.R.copy()

    @property
    def registrations(self) -> list[dict]:
        return list(self.registration.events)

    def final_map(self) -> SfMMap:
        return self.sfm.final_map()

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        t_start = time.perf_counter()
        before = self.sfm.stage_seconds()
        sfm = self.sfm
        j = keyframe.index
        if j != sfm.n_keyframes:
            raise FusionError(f"keyframe {j} added out of order (expected {sfm.n_keyframes})")
        self.gps.append(None if keyframe.gps is None else np.asarray(keyframe.gps, float))
        report = KeyframeReport(j, keyframe.time, KeyframeStatus.SFM)
        try:
            posed = sfm.add_keyframe(keyframe.time, keyframe.tracks, keyframe.uv)
            report.pose_predicted = sfm.pose_predicted
        except SfMFailure as exc:
            log.warning("%s", exc)
            sfm.hold_pose(j)
            report.status = KeyframeStatus.FAILED
            posed = []
            if sfm.initialised:
                self.restart(j)
        if not sfm.initialised and report.status != KeyframeStatus.FAILED:
            report.status = KeyframeStatus.INIT
            sfm.hold_pose(j)
        elif not self.registration.registered:
            if self.registration.try_register(sfm, self.gps, j):
                report.status = KeyframeStatus.REGISTERED
        t_step = time.perf_counter()
        if self.registration.registered and posed and report.status != KeyframeStatus.FAILED:
            self._step(keyframe, report)
        # the refit waits for a keyframe that the SfM posed by P3P and the fusion kept or judged
        if (self.registration.awaiting_refit and not report.pose_predicted
                and report.status in (KeyframeStatus.SFM, KeyframeStatus.FUSED, KeyframeStatus.REJECTED)):
            if self.registration.refit(sfm, self.gps, j, self.gated):
                self._refitted()
        report.stages = {k: v - before[k] for k, v in sfm.stage_seconds().items()}
        report.stages["fusion"] = time.perf_counter() - t_step
        report.seconds = time.perf_counter() - t_start
        return report

    def _step(self, keyframe: Keyframe, report: KeyframeReport) -> None:
        """What a method adds once the keyframe is posed in the registered map (step 5)."""

    def _refitted(self) -> None:
        """Called after the registration was refit (a new frame; ``registration.events[-1]``)."""

    def restart(self, j: int) -> None:
        """The map is lost (or broken) at keyframe j: the SfM re-initialises from j + 1 on. The new
        map has its own scale and orientation: it is registered to the GPS as the first one was
        (Sec. 5.1), then fused; until then its keyframes are plain SfM."""
        self.sfm.restart(j)
        if self.config.reregister_after_restart and self.registration.registered:
            self.registration.restart((j + 1, len(self.sfm.map.points)))
            log.warning("keyframe %d: the re-initialised map will be registered to the GPS again", j)


class GPSBiasTracker:
    """The GPS bias filter fed by an unfused SfM (beyond the paper: ``--gps-bias markov``,
    ``--baseline-gps markov``). ``front`` is the SfM alone with its registration and refit; after it
    has taken each keyframe, ``add_keyframe`` gives the filter (``MotionAndGPS``) its motion since the
    filter's last keyframe and the fixes received since. The motion must not come from a map that the
    filter's own targets deformed: fed the fused map's motion, the filter reads its targets back and
    its error doubled (docs/facts.md). The filter starts once the front is registered, takes a refit's
    scale, and starts again after the front's map was lost."""

    def __init__(self, front: FrontEnd, noise: GPSNoise, drift: SfMDrift):
        self.front, self.noise, self.drift = front, noise, drift
        self.motion = MotionAndGPS(noise, drift)
        self._pending: list[np.ndarray] = []  # fixes received since the filter's last keyframe
        self._events = 0  # the front's registrations and refits seen

    def add_keyframe(self, keyframe: Keyframe, report: KeyframeReport) -> None:
        """After the front end took ``keyframe`` (its ``report``)."""
        front, j = self.front, keyframe.index
        events = front.registration.events
        if not front.registration.registered:  # not yet, or lost: the filter starts again at the next registration
            if self.motion.started:
                self.motion, self._pending = MotionAndGPS(self.noise, self.drift), []
            self._events = len(events)
            return
        for event in events[self._events:]:
            if event["event"] == "refit" and self.motion.started:
                self.motion.rescaled(event["scale"])
        self._events = len(events)
        self._pending.append(keyframe.fixes)
        if report.status in (KeyframeStatus.FAILED, KeyframeStatus.INIT):
            return  # no pose of its own: its fixes wait for the next posed keyframe
        view = front.sfm.map
        pose = (view.R[j], view.t[j])
        if not self.motion.started:
            self.motion.start(j, keyframe.time, *pose)
            previous = pose
        else:
            previous = (view.R[self.motion.last], view.t[self.motion.last])
        fixes = np.concatenate(self._pending)
        self._pending = []
        self.motion.keyframe(j, keyframe.time, previous, pose, fixes)

    def smoothed(self, keyframes: list[int] | None = None,
                 given: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """The smoothed horizontal positions given the fixes so far, and ``given`` positions
        (``MotionAndGPS.smoothed``)."""
        return self.motion.smoothed(keyframes, given) if self.motion.started else {}


class FusionPipeline(FrontEnd):
    """Incremental SfM + registration + fusion step (Sec. 5.1); ``strategy=None`` is SfM alone."""

    def __init__(self, calibration: Calibration, strategy: Strategy | None, config: PipelineConfig = PipelineConfig(),
                 name: str | None = None):
        super().__init__(calibration, config, name or (strategy.name if strategy is not None else "sfm"))
        roles = {"pipeline"}
        if strategy is not None:
            roles |= {"fusion"} | ({"weighted"} if strategy.weight_parameter is not None else set())
        config.check_method(self.name, roles)
        self.strategy = strategy
        self.gate = GPSGate.from_config(config)
        self.divergence = Divergence.from_config(config)
        self._lambda: float | None = None  # the last accepted lambda of a fusion ("warm" damping)
        self.final_pass: dict | None = None  # what the global pass did (summary.json)
        self.bias: GPSBiasTracker | None = None  # the GPS bias filter (``gps_bias="markov"``)
        self.newest_only = 0  # markov windows that constrained their newest keyframe alone
        if config.gps_bias == "markov":  # fed by the SfM alone, run beside the fused map
            alone = FrontEnd(calibration, config, name=f"{self.name}-odometry")
            self.bias = GPSBiasTracker(alone, config.gps_noise(), SfMDrift(*config.sfm_drift))

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        if self.bias is not None:  # the filter's state at this keyframe, before the fusion asks for it
            self.bias.add_keyframe(keyframe, self.bias.front.add_keyframe(keyframe))
        return super().add_keyframe(keyframe)

    @property
    def has_final_pass(self) -> bool:
        """Whether ``finish`` runs a final pass (``final="global"``): ``run_sequence`` then keeps the
        estimate before it too (``SequenceResult.online``)."""
        return self.config.final == "global" and self.strategy is not None

    def finish(self) -> None:
        """After the last keyframe: the "global" pass if asked (``final="global"``); with the GPS bias
        filter, its targets are the smoothed positions."""
        if self.bias is not None:
            log.info("%s: %d windows constrained their newest keyframe alone (more than %.0f m from its target)",
                     self.name, self.newest_only, NEWEST_ONLY_DISTANCE)
        if self.config.final == "global" and self.strategy is not None and self.registration.registered:
            targets = None
            if self.bias is not None:
                gps, view = self.gps, self.sfm.map
                targets = {j: np.r_[xy, gps[j][2] if gps[j] is not None else view.t[j, 2]]
                           for j, xy in self.bias.smoothed().items()}
            self.final_pass = GlobalPass(self.strategy, self.config).run(self.sfm, self.gps, self.gated, targets)

    def restart(self, j: int) -> None:
        registered = self.registration.registered
        super().restart(j)
        self.divergence.reset()
        if registered and not self.registration.registered:
            self.gate.reset()  # its offsets were in the lost map's frame

    def _refitted(self) -> None:
        self.gate.reset()  # its offsets were in the old frame

    # --- the fusion step (Sec. 5.1, step 5) --------------------------------------------------------
    def _step(self, keyframe: Keyframe, report: KeyframeReport) -> None:
        cfg = self.config
        sfm = self.sfm
        j = keyframe.index
        try:
            window = sfm.window(j, cfg.k)
        except SfMFailure as exc:
            log.warning("keyframe %d: fusion skipped: %s", j, exc)
            report.status = KeyframeStatus.FUSION_FAILED
            return
        n_obs = len(window.factors)
        if self.strategy is None:  # SfM alone: the window's image error, nothing optimised
            report.rms = float(np.sqrt(window.model.error(window.state) / n_obs))
            self._uncertainty(report, window, window.state, j)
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
        keyframe_time = sfm.map.times[j]
        if self.divergence(keyframe_time, report.gps_distance):
            log.warning("keyframe %d: the GPS has been more than %.0f m from the SfM for %.0f s: map rebuilt",
                        j, cfg.divergence_distance, cfg.divergence_time)
            report.status = KeyframeStatus.MAP_RESET
            self.restart(j)
            return
        innovation = self.gate.innovation(keyframe_time, offset)
        if innovation is not None:
            report.status = KeyframeStatus.GPS_OUTLIER
            self.gated.add(j)
            log.info("keyframe %d: GPS moved %.1f m against the SfM motion within %.0f s (gate %.0f m): not fused",
                     j, innovation, cfg.gate_interval, cfg.gps_gate)
            return
        pull = np.zeros(3)
        try:
            strategy = self._strategy()
            problems = self._problems(window, x_star, e_star, j, gps)
            self.newest_only += len(problems) > 1
            for problem in problems:
                result = strategy.refine(problem)
                if self.bias is not None and not result.accepted and result.trace:
                    # every free keyframe pulled is more nonlinear than the paper's newest one: when all It_max
                    # steps were rejected, the damping schedule continues where it stopped (docs/methods.md)
                    result = replace(strategy, lambda_init=result.trace[-1].lambda_ * strategy.lambda_factor).refine(problem)
                if result.accepted:
                    break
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
        state = result._state  # the window's arrays (package-internal; users read result.values)
        if result.accepted:
            pull = state.t[newest] - x_star.t[newest]
            sfm.write_back(window, state)
        self.gate.record(keyframe_time, offset, pull)
        self._uncertainty(report, window, state, j)

    def _problems(self, window: MapWindow, x_star, e_star: float, j: int, gps: np.ndarray) -> list[FusionProblem]:
        """The paper's problem: x1 the newest keyframe, at its GPS. With ``gps_keyframes="window"``
        (beyond the paper) its target is the GPS of the whole window carried to it by the SfM's own
        motion, g~_j = t_j(x*) + mean_i (g_i - t_i(x*)) over the window's keyframes whose fix the gate
        accepted: the GPS's white noise averaged over the window, the newest keyframe still the one
        constrained (a constraint on the window's mean position instead leaves its heading free: its
        error grew to 11 m on the quick drive). With the GPS bias filter (``gps_bias="markov"``), x1 is
        every free keyframe the filter saw, each at its position smoothed by the filter given the fixes
        so far (a fixed-lag smoother over the window: a keyframe's last window, k - 1 keyframes later,
        sets its final position) and given the window's two ends (``_window_ends``), its height the
        GPS's, weighted ``HEIGHT_WEIGHT`` times its horizontal position. When the newest keyframe is
        more than ``NEWEST_ONLY_DISTANCE`` from its target (the map has left its targets), the newest
        keyframe alone comes first, the whole window second (if the first is rejected). The fusion
        takes the first problem its strategy accepts."""
        if self.bias is not None:
            targets = self.bias.smoothed([int(i) for i in window.free if int(i) not in self.gated],
                                         self._window_ends(window, j))
            view = self.sfm.map

            def problem(chosen: dict[int, np.ndarray]) -> FusionProblem:
                fixes = {int(X(i)): np.r_[xy, self.gps[i][2] if self.gps[i] is not None else view.t[i, 2]]
                         for i, xy in chosen.items()}
                return FusionProblem._from_arrays(window.model, x_star, fixes, e_star=e_star,
                                                  axis_weights=TARGET_AXIS_WEIGHTS)

            newest = targets.get(j)
            if newest is not None and np.linalg.norm(x_star.t[window.row(j)][:2] - newest) > NEWEST_ONLY_DISTANCE:
                return [problem({j: newest}), problem(targets)]
            return [problem(targets)]
        if self.config.gps_keyframes == "window":
            fixes = [(window.row(int(i)), self.gps[i]) for i in window.free
                     if self.gps[i] is not None and i not in self.gated and i >= self.registration.segment[0]]
            offsets = [g - x_star.t[row] for row, g in fixes] or [gps - x_star.t[window.row(j)]]
            gps = x_star.t[window.row(j)] + np.mean(offsets, axis=0)
        return [FusionProblem._from_arrays(window.model, x_star, {int(X(j)): gps}, lever_arm=self.config.lever_arm,
                                           e_star=e_star)]

    def _window_ends(self, window: MapWindow, j: int) -> dict[int, np.ndarray]:
        """What the markov window's targets are conditioned on: the fused map's position of the newest
        keyframe older than the window that the window's points tie it to (it no longer moves), and
        the newest keyframe's own smoothed position. Each fix revises the smoother's estimate of the
        whole window; unconditioned, the window is pulled as a block against its fixed end (after a
        standstill, by 2 m on the paper drive), which the images take up as rotations, and its height and
        scale ran away. Given its ends, the revision is a bend between them as the SfM's drift model
        allows it, the newest keyframe still at the filter's estimate (docs/facts.md)."""
        older = window.fixed[window.fixed < window.free.min()]
        if not len(older):
            return {}
        end = int(older.max())
        ends = {end: self.sfm.map.t[end][:2].copy()}
        newest = self.bias.smoothed([j]).get(j)
        if newest is not None:
            ends[j] = newest
        return ends

    def _strategy(self) -> Strategy:
        """The paper's strategy, or ("warm" damping) one whose lambda starts from the last accepted
        lambda of the previous fusion, clamped to [1e-6, 1e2]: It_max = 4 is then not spent on steps
        that a window like the previous one rejects (beyond the paper)."""
        strategy = self.strategy
        if self.config.damping == "warm" and self._lambda is not None:
            strategy = replace(strategy, lambda_init=float(np.clip(self._lambda, WARM_LAMBDA[0], WARM_LAMBDA[1])))
        return strategy

    def _uncertainty(self, report: KeyframeReport, window: MapWindow, x, j: int) -> None:
        """The newest keyframe's horizontal 1-sigma (the major semi-axis of its position covariance
        under the image error, 1 px; relative to the window's fixed older keyframes)."""
        if not self.config.uncertainty:
            return
        try:
            covariance = marginal_covariance(window.model, x, int(X(j)))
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
