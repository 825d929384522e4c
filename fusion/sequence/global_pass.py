"""The global pass (``--final global``, beyond the paper): after the last keyframe, one constrained BA of
the pipeline's strategy over the whole current map.

Every keyframe with a GPS fix the gate accepted is in c (with the GPS bias filter, every keyframe it
saw, at its smoothed position), e is the reprojection error of every kept observation (the few of
points drawn into a camera, nearer than ``GLOBAL_MIN_DEPTH``, made outliers first), e_t = e_t_ratio
e(x*) with x* the map at the end of the sequence (or the statistical bound). The reduced camera
system of a sequence is a narrow band: it is solved sparse (``normal.DENSE_LIMIT``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
from gtsam.symbol_shorthand import X

from ..errors import FusionError
from ..solver.problem import FusionProblem
from ..solver.strategies import Strategy
from .config import PipelineConfig
from .drift_filter import TARGET_AXIS_WEIGHTS
from .sfm import IncrementalSfM

log = logging.getLogger(__name__)

# The pass's iterations. A whole map's long-wavelength deformations cost e almost nothing, and
# Marquardt's diagonal damping takes them in small steps: UBA and IBA run their LM loop to the
# listings' convergence test (a step gaining < 0.01 %), with lambda x2 / 2 instead of x10 / 10, with
# which every other iteration was a rejected step (docs/facts.md, "The global pass converges slowly").
# EBA's E-iterations each cost up to ``tries`` solves of the whole map's system: it keeps 10.
GLOBAL_PASS = {"uba": {"max_iterations": 200, "lambda_factor": 2.0},
               "iba": {"max_iterations": 200, "lambda_factor": 2.0},
               "eba": {"max_iterations": 10}}
GLOBAL_MIN_DEPTH = 1.0  # m: before the pass, observations nearer than this become outliers


class GlobalPass:
    """The pass of ``strategy`` over a whole map, with the config's weight scale and GPS bias model."""

    def __init__(self, strategy: Strategy, config: PipelineConfig):
        strategy = replace(strategy, **GLOBAL_PASS.get(strategy.name, {}))  # another strategy: its own
        if config.final_weight_scale != 1.0:  # Eq. 22's weight of the whole map's pass, scaled
            weight = strategy.weight_parameter
            strategy = replace(strategy, **{weight: getattr(strategy, weight) * config.final_weight_scale})
        self.strategy, self.weight_scale = strategy, config.final_weight_scale
        self.statistical = config.image_bound == "statistical"

    def run(self, sfm: IncrementalSfM, gps: list[np.ndarray | None], gated: set[int],
            targets: dict[int, np.ndarray] | None = None) -> dict | None:
        """The pass over ``sfm``'s current map with the keyframes' ``gps`` (those in ``gated`` left
        out), or the ``targets`` of the keyframes that have one; the map is updated if the strategy
        accepts. Returns what it did (summary.json's ``final_pass``), None if there was nothing to fuse."""
        t0 = time.perf_counter()
        try:
            near = sfm.drop_near_observations(GLOBAL_MIN_DEPTH)
            window = sfm.map_window()
        except FusionError as exc:
            log.warning("global pass skipped: %s", exc)
            return None
        keys = {int(i): int(X(int(i))) for i in window.free}
        if targets is None:
            fixes = {keys[i]: gps[i] for i in keys if gps[i] is not None and i not in gated}
        else:
            fixes = {keys[i]: targets[i] for i in keys if i in targets and i not in gated}
        if not fixes:
            return None
        strategy = self.strategy
        try:
            weights = None if targets is None else TARGET_AXIS_WEIGHTS
            problem = FusionProblem._from_arrays(window.model, window.state, fixes, axis_weights=weights)
            if self.statistical:
                strategy = replace(strategy, e_t_ratio=problem.statistical_bound())
            result = strategy.refine(problem)
        except FusionError as exc:
            log.warning("global pass failed: %s", exc)
            return {"accepted": False, "reason": str(exc)}
        if result.accepted:
            sfm.write_back(window, result._state)
        n_obs = len(window.factors)
        record = {
            "strategy": strategy.name, "weight_scale": self.weight_scale,
            "accepted": result.accepted, "iterations": result.iterations,
            "max_iterations": strategy.max_iterations,
            "keyframes": int(len(window.free)), "gps_keys": len(fixes), "observations": n_obs,
            "near_observations_dropped": near,
            "rms_px_start": float(np.sqrt(result.e_star / n_obs)), "rms_px_final": float(np.sqrt(result.e_final / n_obs)),
            "e_ratio": result.e_final / result.e_star, "e_t_ratio": result.e_t / result.e_star,
            "gps_distance_rms_start_m": result.gps_distance_star / np.sqrt(len(fixes)),
            "gps_distance_rms_final_m": result.gps_distance_final / np.sqrt(len(fixes)),
            "alpha": result.alpha, "reason": result.reason, "seconds": time.perf_counter() - t0,
        }
        log.info("global pass (%s, %d keyframes, %d GPS fixes): e/e* %.4f, RMS GPS distance %.2f -> %.2f m in %.0f s",
                 strategy.name, len(window.free), len(fixes), record["e_ratio"], record["gps_distance_rms_start_m"],
                 record["gps_distance_rms_final_m"], record["seconds"])
        return record
