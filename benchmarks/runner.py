"""One run: a method over a scenario, keyframe by keyframe, and its output files.

    OUT/trajectory.tum   final pose of every keyframe after the whole sequence (Sec. 5.2), local ENU,
                         body axes as groundtruth.tum, stamped with keyframe times (evo-readable)
    OUT/trajectory.kitti the same poses as KITTI 3x4 rows (camera axes)
    OUT/keyframes.csv    one row per keyframe: t, position, status, RMS reprojection error of the
                         fusion BA (px), alpha, accepted, iterations, time spent and its stages (s),
                         final location error against GPS and ground truth (m)
    OUT/summary.json     location errors (mean, std, max: the paper's m, sigma, infinity), time per
                         keyframe (median, mean), keyframes, failures, statuses, parameters

Every file is written to a temporary name and renamed: an interrupted run leaves no half file, and a
run is complete exactly when its summary.json exists.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from fusion import STRATEGIES
from fusion.geodesy import clean_fixes, interpolate_positions
from fusion.pipeline import Estimator, FusionPipeline, GPSOnly, Keyframe, PipelineConfig

from .errors import InputError
from .scenario import Scenario
from .trajectory import R_BODY_CAMERA, Trajectory, from_positions, write_tum

log = logging.getLogger(__name__)

FUSION_METHODS = ("uba", "iba", "eba")
METHODS = ("sfm", "gps", *FUSION_METHODS, "isam2", "ekf")


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines a run (its provenance)."""

    method: str
    k: int = 40
    weight_scale: float = 1.0  # beta (UBA) or gamma (IBA) times this (Table 4)
    seed: int = 0
    registration_distance: float = PipelineConfig.registration_distance  # m of GPS between t0 and t1
    refinement_distance: float = PipelineConfig.refinement_distance  # m of GPS when it is refined (0: never)

    @property
    def name(self) -> str:
        """e.g. eba_k40; a non-default weight, registration or refinement distance is appended."""
        weight = "" if self.weight_scale == 1.0 else f"_w{self.weight_scale:g}"
        registration = "" if self.registration_distance == PipelineConfig.registration_distance \
            else f"_r{self.registration_distance:g}"
        refinement = "" if self.refinement_distance == PipelineConfig.refinement_distance \
            else f"_rf{self.refinement_distance:g}"
        return f"{self.method}_k{self.k}{weight}{registration}{refinement}"


def gps_at_keyframes(scenario: Scenario) -> tuple[np.ndarray, dict]:
    """GPS positions interpolated at keyframe times (NaN in dropouts), and what was cleaned."""
    cleaned = clean_fixes(scenario.gps_t, scenario.gps_local())
    if cleaned.dropped_nan or cleaned.dropped_duplicate or cleaned.reordered:
        log.warning("GPS log: dropped %d non-finite and %d duplicate fixes%s", cleaned.dropped_nan,
                    cleaned.dropped_duplicate, ", sorted out-of-order times" if cleaned.reordered else "")
    t = scenario.measurements.keyframe_time
    if len(cleaned.t) < 2 or cleaned.t[-1] < t[0] or cleaned.t[0] > t[-1]:
        raise InputError("the GPS log has no fix inside the keyframes' time span")
    gap = 3.0 / max(_fix_rate(cleaned.t), 1e-3)
    xyz = interpolate_positions(cleaned.t, cleaned.xyz, t, max_gap=gap)
    return xyz, {"gps_fixes": int(len(cleaned.t)), "gps_dropped_nan": cleaned.dropped_nan,
                 "gps_dropped_duplicate": cleaned.dropped_duplicate, "gps_reordered": cleaned.reordered}


def _fix_rate(t: np.ndarray) -> float:
    return 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 1.0


def keyframes(scenario: Scenario, gps: np.ndarray):
    m = scenario.measurements
    bounds = np.searchsorted(m.obs_keyframe, np.arange(m.n_keyframes + 1))
    for j in range(m.n_keyframes):
        s = slice(bounds[j], bounds[j + 1])
        g = gps[j] if np.all(np.isfinite(gps[j])) else None
        yield Keyframe(j, float(m.keyframe_time[j]), m.obs_track[s], m.obs_uv[s], g)


def make_estimator(spec: RunSpec, scenario: Scenario) -> Estimator:
    calibration = scenario.camera.calibration
    config = PipelineConfig(k=spec.k, registration_distance=spec.registration_distance,
                            refinement_distance=spec.refinement_distance)
    if spec.method == "sfm":
        return FusionPipeline(calibration, None, config, seed=spec.seed)
    if spec.method == "gps":
        return GPSOnly()
    if spec.method in FUSION_METHODS:
        params = {}
        if spec.method == "uba":
            params["beta_scale"] = spec.weight_scale
        elif spec.method == "iba":
            params["gamma_scale"] = spec.weight_scale
        return FusionPipeline(calibration, STRATEGIES[spec.method](**params), config, seed=spec.seed)
    if spec.method == "isam2":
        from baselines.isam2 import ISAM2Estimator

        return ISAM2Estimator(calibration, config, seed=spec.seed)
    if spec.method == "ekf":
        from baselines.ekf import EKFEstimator

        return EKFEstimator(calibration, config, seed=spec.seed)
    raise InputError(f"unknown method {spec.method!r}; choose one of {', '.join(METHODS)}")


def location_stats(err: np.ndarray) -> dict:
    err = err[np.isfinite(err)]
    if len(err) == 0:
        return {"mean": None, "std": None, "max": None, "n": 0}
    return {"mean": float(err.mean()), "std": float(err.std()), "max": float(err.max()), "n": int(len(err))}


class _Interrupt:
    """SIGINT / SIGTERM during a run stop it between two keyframes (never inside compiled code or a
    file write); a second signal, or one outside a run, interrupts at once."""

    in_run = False
    requested = False

    @classmethod
    def handler(cls, signum, frame) -> None:
        if cls.in_run and not cls.requested:
            cls.requested = True
            return
        raise KeyboardInterrupt


def install_signal_handlers() -> None:
    import signal

    signal.signal(signal.SIGINT, _Interrupt.handler)
    signal.signal(signal.SIGTERM, _Interrupt.handler)


def run(spec: RunSpec, scenario: Scenario, out: Path, progress=None) -> dict:
    """Run ``spec`` on ``scenario`` and write OUT/{trajectory.tum, trajectory.kitti, keyframes.csv,
    summary.json}; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    gps, gps_info = gps_at_keyframes(scenario)
    estimator = make_estimator(spec, scenario)
    reports = []
    t0 = time.perf_counter()
    _Interrupt.in_run, _Interrupt.requested = True, False
    try:
        for kf in keyframes(scenario, gps):
            reports.append(estimator.add_keyframe(kf))
            if progress is not None:
                progress(kf.index + 1)
            if _Interrupt.requested:
                raise KeyboardInterrupt
    finally:
        _Interrupt.in_run = False
    wall = time.perf_counter() - t0
    if spec.method != "gps" and not estimator.registrations:
        log.warning("%s: the GPS never got %g m from its first fix: the map was never registered in the GPS "
                    "frame, nothing was fused and the positions are in the SfM's own frame", spec.name,
                    spec.registration_distance)
    positions = estimator.positions()
    if not np.all(np.isfinite(positions)):  # never written: a bug, reported as such
        raise RuntimeError(f"{spec.name}: non-finite positions at keyframes {np.flatnonzero(~np.isfinite(positions).all(1))[:5]}")
    times = scenario.measurements.keyframe_time
    rotations = estimator.rotations()
    if rotations is None:
        body = from_positions(times, positions).rotations
    else:
        body = Rotation.from_matrix(rotations @ R_BODY_CAMERA.T)
    trajectory = Trajectory(times, positions, body)
    truth = scenario.keyframe_groundtruth()
    truth = np.full_like(positions, np.nan) if truth is None else truth.positions
    err_gps = np.linalg.norm(positions - gps, axis=1)
    err_gt = np.linalg.norm(positions - truth, axis=1)

    rows = pd.DataFrame({
        "keyframe": [r.index for r in reports], "t": times,
        "x": positions[:, 0], "y": positions[:, 1], "z": positions[:, 2],
        "status": [r.status for r in reports], "rms_px": [r.rms for r in reports],
        "alpha": [r.alpha for r in reports], "accepted": [r.accepted for r in reports],
        "iterations": [r.iterations for r in reports], "gps_distance_m": [r.gps_distance for r in reports],
        "seconds": [r.seconds for r in reports],
        **{f"{stage}_s": [r.stages.get(stage, 0.0) for r in reports] for stage in ("pose", "triangulation", "lba", "fusion")},
        "error_gps_m": err_gps, "error_gt_m": err_gt,
    })
    seconds = rows["seconds"].to_numpy()
    summary = {
        "run": spec.name, "spec": asdict(spec),
        "location_error_gps_m": location_stats(err_gps), "location_error_gt_m": location_stats(err_gt),
        "time_per_keyframe_s": {"median": float(np.median(seconds)), "mean": float(seconds.mean()),
                                 "max": float(seconds.max())},
        "stage_median_s": {s: float(rows[f"{s}_s"].median()) for s in ("pose", "triangulation", "lba", "fusion")},
        "wall_s": wall, "keyframes": int(len(rows)),
        "failures": int(rows["status"].isin(["failed", "fusion-failed"]).sum()),
        "statuses": {k: int(v) for k, v in rows["status"].value_counts().sort_index().items()},
        "registrations": estimator.registrations,
        **gps_info, "versions": versions(),
    }
    _atomic(out / "trajectory.tum", lambda p: write_tum(p, trajectory))
    _atomic(out / "trajectory.kitti", lambda p: write_kitti(p, trajectory))
    _atomic(out / "keyframes.csv", lambda p: rows.to_csv(p, index=False, float_format="%.6f"))
    _atomic(out / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2) + "\n"))
    return summary


def write_kitti(path: Path, trajectory: Trajectory) -> None:
    """KITTI poses: 3x4 camera-to-world per line (camera axes, x right, y down, z forward)."""
    R = trajectory.camera_rotations
    rows = np.concatenate([R, trajectory.positions[:, :, None]], axis=2).reshape(len(R), 12)
    np.savetxt(path, rows, fmt="%.9f")


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    write(tmp)
    os.replace(tmp, path)


def versions() -> dict:
    out = {"python": platform.python_version()}
    for package in ("gps-sfm-fusion", "gtsam", "numpy", "scipy", "numba", "opencv-python-headless"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = None
    return out
