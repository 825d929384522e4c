"""Running a method over a sequence: the GPS log interpolated at the keyframes, the keyframes fed in
order, and the trajectory with every keyframe's report returned. No file is written here (the CLI
in ``benchmarks/`` writes them).

    from fusion.sequence import FusionPipeline, read_scenario, run_sequence
    scenario = read_scenario("drive/")
    result = run_sequence(FusionPipeline(scenario.calibration, EBA()), scenario)
    result.trajectory.positions, result.table()          # positions; one row per keyframe
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from ..errors import InputError, MethodError
from ..threads import single_threaded_blas
from .geodesy import clean_fixes, interpolate_positions
from .estimator import Estimator, Keyframe, KeyframeReport, KeyframeStatus
from .scenario import Scenario
from .sfm import SfMMap
from .trajectory import R_BODY_CAMERA, Trajectory, from_positions

log = logging.getLogger(__name__)

# keyframes between two fixes further apart than this many fix periods get no GPS (a dropout)
MAX_GAP_PERIODS = 3.0
STAGES = ("pose", "triangulation", "lba", "fusion")


@dataclass(frozen=True)
class GPSAtKeyframes:
    """The GPS interpolated at the keyframe times (NaN rows in dropouts), the cleaned fixes, and what
    was cleaned."""

    xyz: np.ndarray  # (n, 3) local ENU
    fixes: int
    dropped_nan: int
    dropped_duplicate: int
    reordered: bool
    fix_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the cleaned fixes' times ...
    fix_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # ... and local positions

    def info(self) -> dict:
        return {"gps_fixes": self.fixes, "gps_dropped_nan": self.dropped_nan,
                "gps_dropped_duplicate": self.dropped_duplicate, "gps_reordered": self.reordered}


def gps_at_keyframes(scenario: Scenario) -> GPSAtKeyframes:
    """Linear interpolation of the cleaned GPS log (``geodesy.clean_fixes``) to the keyframe times
    (Sec. 5.2); keyframes inside a gap of more than ``MAX_GAP_PERIODS`` fix periods get NaN."""
    cleaned = clean_fixes(scenario.gps_t, scenario.gps_local())
    if cleaned.dropped_nan or cleaned.dropped_duplicate or cleaned.reordered:
        log.warning("GPS log: dropped %d non-finite and %d duplicate fixes%s", cleaned.dropped_nan,
                    cleaned.dropped_duplicate, ", sorted out-of-order times" if cleaned.reordered else "")
    t = scenario.measurements.keyframe_time
    if len(cleaned.t) < 2 or cleaned.t[-1] < t[0] or cleaned.t[0] > t[-1]:
        raise InputError("the GPS log has no fix inside the keyframes' time span")
    rate = 1.0 / float(np.median(np.diff(cleaned.t)))
    max_gap = MAX_GAP_PERIODS / max(rate, 1e-3)  # (at most 3000 s for a log of very sparse fixes)
    xyz = interpolate_positions(cleaned.t, cleaned.xyz, t, max_gap=max_gap)
    return GPSAtKeyframes(xyz, int(len(cleaned.t)), cleaned.dropped_nan, cleaned.dropped_duplicate, cleaned.reordered,
                          cleaned.t, cleaned.xyz)


def keyframes(scenario: Scenario, gps: GPSAtKeyframes) -> Iterator[Keyframe]:
    """The scenario's keyframes in order, each with its observations, its GPS (None in a dropout)
    and the fixes received since the previous keyframe."""
    m = scenario.measurements
    bounds = np.searchsorted(m.obs_keyframe, np.arange(m.n_keyframes + 1))
    fix_bounds = np.searchsorted(gps.fix_t, m.keyframe_time, side="right")
    fixes = np.column_stack([gps.fix_t, gps.fix_xyz])
    for j in range(m.n_keyframes):
        s = slice(bounds[j], bounds[j + 1])
        g = gps.xyz[j] if np.all(np.isfinite(gps.xyz[j])) else None
        received = fixes[(fix_bounds[j - 1] if j else 0):fix_bounds[j]]
        yield Keyframe(j, float(m.keyframe_time[j]), m.obs_track[s], m.obs_uv[s], g, received)


@dataclass
class SequenceResult:
    """A method's output over a sequence: the final trajectory (Sec. 5.2: every keyframe's pose after
    the whole sequence), the GPS at the keyframes and one report per keyframe."""

    name: str
    trajectory: Trajectory  # body poses, local ENU (rotations from the motion for methods without)
    camera_rotations: np.ndarray | None  # (n, 3, 3) camera-to-world, None if the method has none
    gps: GPSAtKeyframes
    reports: list[KeyframeReport]
    registrations: list[dict]
    wall_s: float
    map: SfMMap | None = None  # the final map (poses, points, inlier observations), None without points
    extra: dict = field(default_factory=dict)  # method-specific figures (e.g. a smoother's update times)
    online: "SequenceResult | None" = None  # a method with a final pass: its estimate before that pass

    def table(self) -> pd.DataFrame:
        """One row per keyframe: t, position, status, RMS reprojection error, alpha, time per stage."""
        p, r = self.trajectory.positions, self.reports
        return pd.DataFrame({
            "keyframe": [x.index for x in r], "t": self.trajectory.t, "x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
            "status": [str(x.status) for x in r], "pose_predicted": [x.pose_predicted for x in r],
            "rms_px": [x.rms for x in r], "alpha": [x.alpha for x in r], "accepted": [x.accepted for x in r],
            "iterations": [x.iterations for x in r], "rejected_steps": [x.rejected_steps for x in r],
            "gps_distance_m": [x.gps_distance for x in r],
            "sigma_h_m": [x.sigma_h for x in r],
            "seconds": [x.seconds for x in r],
            **{f"{stage}_s": [x.stages.get(stage, 0.0) for x in r] for stage in STAGES},
        })

    def statuses(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for report in self.reports:
            counts[str(report.status)] = counts.get(str(report.status), 0) + 1
        return dict(sorted(counts.items()))

    @property
    def failures(self) -> int:
        return sum(r.status in (KeyframeStatus.FAILED, KeyframeStatus.FUSION_FAILED) for r in self.reports)


def squared_reprojection_errors(scenario: Scenario, the_map: SfMMap, keyframe: np.ndarray,
                                track: np.ndarray) -> np.ndarray:
    """The squared pixel error of each observation (keyframe[i], track[i]) of the scenario in the
    map's final poses and points (every pair must be one of the map's observations)."""
    m = scenario.measurements
    width = int(m.obs_track.max()) + 1
    all_keys = m.obs_keyframe.astype(np.int64) * width + m.obs_track
    order = np.argsort(all_keys)
    uv = m.obs_uv[order[np.searchsorted(all_keys[order], keyframe.astype(np.int64) * width + track)]]
    point = the_map.point[np.searchsorted(the_map.track, track)]
    q = np.einsum("nji,nj->ni", the_map.R[keyframe], point - the_map.t[keyframe])
    projected = (q @ scenario.calibration.matrix().T)[:, :2] / q[:, 2:3]
    return np.sum((projected - uv) ** 2, axis=1)


def reprojection_rms(scenario: Scenario, the_map: SfMMap) -> float:
    """The RMS reprojection error (px) of the final map over every observation it kept."""
    if len(the_map.obs_keyframe) == 0:
        return float("nan")
    return float(np.sqrt(np.mean(squared_reprojection_errors(scenario, the_map, the_map.obs_keyframe,
                                                             the_map.obs_track))))


def run_sequence(estimator: Estimator, scenario: Scenario, progress: Callable[[int], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> SequenceResult:
    """Feed every keyframe of ``scenario`` to ``estimator``; ``progress(n)`` after each, and a
    ``should_stop()`` that returns True ends the run between two keyframes (KeyboardInterrupt). BLAS is
    single-threaded for the run's duration (``fusion.threads``)."""
    with single_threaded_blas():
        return _run_sequence(estimator, scenario, progress, should_stop)


def _run_sequence(estimator: Estimator, scenario: Scenario, progress: Callable[[int], None] | None,
                  should_stop: Callable[[], bool] | None) -> SequenceResult:
    gps = gps_at_keyframes(scenario)
    reports = []
    t0 = time.perf_counter()
    for kf in keyframes(scenario, gps):
        reports.append(estimator.add_keyframe(kf))
        if progress is not None:
            progress(kf.index + 1)
        if should_stop is not None and should_stop():
            raise KeyboardInterrupt
    online = None
    if getattr(estimator, "has_final_pass", False):  # the estimate before the final pass is kept too
        online = _result(estimator, scenario, gps, reports, time.perf_counter() - t0)
    finish = getattr(estimator, "finish", None)
    if finish is not None:
        finish()
    registrations = list(getattr(estimator, "registrations", []))
    if estimator.name != "gps" and not registrations:
        log.warning("%s: the GPS never got far enough from its first fix: the map was never registered in "
                    "the GPS frame, nothing was fused and the positions are in the SfM's own frame", estimator.name)
    result = _result(estimator, scenario, gps, reports, time.perf_counter() - t0)
    if getattr(estimator, "final_pass", None) is not None:  # what a final pass did (optional)
        result.extra["final_pass"] = estimator.final_pass
        result.online = online
    return result


def _result(estimator: Estimator, scenario: Scenario, gps: GPSAtKeyframes, reports: list[KeyframeReport],
            wall: float) -> SequenceResult:
    """The estimator's result as it stands."""
    positions = estimator.positions()
    if not np.all(np.isfinite(positions)):  # never returned: a bug, reported as such
        bad = np.flatnonzero(~np.isfinite(positions).all(1))[:5]
        raise MethodError(f"{estimator.name}: non-finite positions at keyframes {bad}")
    times = scenario.measurements.keyframe_time
    rotations = getattr(estimator, "rotations", lambda: None)()
    body = from_positions(times, positions).rotations if rotations is None else \
        Rotation.from_matrix(rotations @ R_BODY_CAMERA.T)
    extra = {}
    if hasattr(estimator, "update_seconds"):  # a smoother's time per update (optional)
        extra["update_seconds"] = list(estimator.update_seconds)
    final_map = getattr(estimator, "final_map", lambda: None)()
    return SequenceResult(estimator.name, Trajectory(times, positions, body), rotations, gps, list(reports),
                          list(getattr(estimator, "registrations", [])), wall, final_map, extra)
