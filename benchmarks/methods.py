"""The methods a run can name, and how each is built: ``method(name)``.

A method is a factory ``(calibration, config) -> Estimator`` (``fusion.sequence.Estimator``: fed the
keyframes in order, asked for positions) and the roles that say which options it takes
(``fusion.sequence.config.ROLES``). The built-in methods are the SfM alone, the GPS alone, the
paper's three fusion BAs and the baselines.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from factors.projection import Calibration
from fusion import STRATEGIES, InputError, make_strategy
from fusion.sequence import Estimator, FusionPipeline, GPSOnly, PipelineConfig

from .gps_model import BASELINE_GPS_SIGMA

Factory = Callable[[Calibration, PipelineConfig], Estimator]


@dataclass(frozen=True)
class Method:
    """A method: its name, its roles (None: any option, a plug-in's business) and its factory."""

    name: str
    roles: frozenset[str] | None
    factory: Factory

    @property
    def is_fusion(self) -> bool:
        """A fusion BA (run at every window size of a study; Table 2's image ratios)."""
        return self.roles is not None and "fusion" in self.roles

    @property
    def is_baseline(self) -> bool:
        """Told a GPS noise (the study's sigma sweep)."""
        return self.roles is not None and "baseline" in self.roles


def _fusion(name: str) -> Factory:
    return lambda calibration, config: FusionPipeline(calibration, make_strategy(name, config.weight_scale), config)


def _isam2(calibration: Calibration, config: PipelineConfig) -> Estimator:
    from baselines.isam2 import ISAM2Estimator

    return ISAM2Estimator(calibration, BASELINE_GPS_SIGMA * config.gps_sigma_scale, config)


def _isam2_window(calibration: Calibration, config: PipelineConfig) -> Estimator:
    from baselines.isam2 import FixedLagEstimator

    return FixedLagEstimator(calibration, BASELINE_GPS_SIGMA * config.gps_sigma_scale, config)


def _ekf(calibration: Calibration, config: PipelineConfig) -> Estimator:
    from baselines.ekf import EKFEstimator

    return EKFEstimator(calibration, BASELINE_GPS_SIGMA * config.gps_sigma_scale, config)


BUILT_IN: dict[str, Method] = {m.name: m for m in [
    Method("sfm", frozenset({"pipeline"}), lambda calibration, config: FusionPipeline(calibration, None, config)),
    Method("gps", frozenset(), lambda calibration, config: GPSOnly()),
    *(Method(name, frozenset({"pipeline", "fusion"} | ({"weighted"} if cls.weight_parameter else set())),
             _fusion(name)) for name, cls in STRATEGIES.items()),
    Method("isam2", frozenset({"baseline"}), _isam2),
    Method("isam2-window", frozenset({"baseline"}), _isam2_window),
    Method("ekf", frozenset({"baseline"}), _ekf),
]}
METHODS = tuple(BUILT_IN)
FUSION_METHODS = tuple(name for name, m in BUILT_IN.items() if m.is_fusion)
BASELINES = tuple(name for name, m in BUILT_IN.items() if m.is_baseline)


def method(name: str) -> Method:
    """The method called ``name``; InputError naming the choices if there is none."""
    try:
        return BUILT_IN[name]
    except KeyError:
        raise InputError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}") from None
