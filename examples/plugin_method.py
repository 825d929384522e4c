"""A plug-in method (docs/methods.md): the whole drive as one pose graph, solved once by GTSAM's LM.

    gpsfusion study --quick --methods gps,eba,examples/plugin_method.py:pose_graph --out out/plugin
    gpsfusion run --scenario out/quick/scenario --method examples/plugin_method.py:pose_graph --out out/pg

The SfM alone (``FrontEnd``: the paper's incremental SfM, registered in the GPS frame) gives every
keyframe a pose; after the last keyframe, one graph holds each keyframe's pose, the SfM's relative
pose between consecutive keyframes (``BetweenFactorPose3``, its noise growing with the distance) and
a ``GPSFactor`` per keyframe at the GPS interpolated to its time (the receiver's stationary error,
as if white); GTSAM's Levenberg-Marquardt solves it. The factory takes the calibration and the run's
options (``PipelineConfig``) and returns the ``Estimator``.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from factors import Calibration
from fusion.sequence import FrontEnd, Keyframe, KeyframeReport, PipelineConfig

STEP_SIGMAS = (0.002, 0.1)  # rad, m per metre driven: the SfM's relative pose between two keyframes (its scale drifts)


class PoseGraph:
    name = "pose-graph"

    def __init__(self, calibration: Calibration, config: PipelineConfig):
        self.front = FrontEnd(calibration, config, name=self.name)
        noise = config.gps_noise()
        self.gps_noise = gtsam.noiseModel.Isotropic.Sigma(3, float(np.hypot(noise.sigma_markov, noise.sigma_white)))
        self._positions: np.ndarray | None = None

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport:
        return self.front.add_keyframe(keyframe)

    def finish(self) -> None:
        """The pose graph over the keyframes since the map was registered, solved once."""
        events = self.front.registration.events
        if not events:
            return  # never registered: the SfM's own frame
        first = events[0]["keyframe"]
        view = self.front.sfm.map
        poses = [gtsam.Pose3(gtsam.Rot3(R), t) for R, t in zip(view.R, view.t)]
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for j in range(first, len(poses)):
            values.insert(X(j), poses[j])
            if self.front.gps[j] is not None:
                graph.add(gtsam.GPSFactor(X(j), self.front.gps[j], self.gps_noise))
            if j > first:
                step = poses[j - 1].between(poses[j])
                d = max(float(np.linalg.norm(step.translation())), 0.1)
                sigmas = np.r_[np.full(3, STEP_SIGMAS[0] * d), np.full(3, STEP_SIGMAS[1] * d)]
                graph.add(gtsam.BetweenFactorPose3(X(j - 1), X(j), step, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        positions = self.front.positions()
        for j in range(first, len(poses)):
            positions[j] = result.atPose3(X(j)).translation()
        self._positions = positions

    def positions(self) -> np.ndarray:
        return self.front.positions() if self._positions is None else self._positions.copy()

    @property
    def registrations(self) -> list[dict]:
        return self.front.registrations


def pose_graph(calibration: Calibration, config: PipelineConfig) -> PoseGraph:
    """The plug-in's factory."""
    return PoseGraph(calibration, config)
