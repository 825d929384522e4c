"""One run: a method over a scenario (``fusion.sequence.run_sequence``), and its output files.

    OUT/trajectory.tum   final pose of every keyframe after the whole sequence (Sec. 5.2), local ENU,
                         body axes as groundtruth.tum, stamped with keyframe times (evo-readable)
    OUT/trajectory.kitti the same poses as KITTI 3x4 rows (camera axes)
    OUT/keyframes.csv    one row per keyframe: t, position, status, RMS reprojection error of the
                         fusion BA (px), alpha, accepted, iterations, time spent and its stages (s),
                         final location error against GPS and ground truth (m)
    OUT/summary.json     location errors (mean, std, max: the paper's m, sigma, infinity), time per
                         keyframe (median, mean), keyframes, failures, statuses, parameters, the hash
                         of the measurements read
    OUT/map.npz          the final map (camera poses R, t; track, point; inlier obs_keyframe, obs_track),
                         for the image error of the final poses and points (methods with points)

Every file is written to a temporary name and renamed: an interrupted run leaves no half file, and a
run is complete exactly when its summary.json exists.
"""

from __future__ import annotations

import json
import logging
import os
import platform
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Callable

import numpy as np

from fusion import STRATEGIES, InputError, make_strategy
from fusion.sequence import Estimator, FusionPipeline, GPSOnly, PipelineConfig, Scenario, SequenceResult, run_sequence
from fusion.sequence.run import STAGES, reprojection_rms
from fusion.sequence.scenario import save_npz
from fusion.sequence.sfm import SfMMap
from fusion.sequence.trajectory import Trajectory, write_tum

from . import program
from .gps_model import BASELINE_GPS_SIGMA

log = logging.getLogger(__name__)

FUSION_METHODS = tuple(STRATEGIES)  # uba, iba, eba
BASELINES = ("isam2", "isam2-window", "ekf")  # told a GPS sigma (RunSpec.gps_sigma_scale)
METHODS = ("sfm", "gps", *FUSION_METHODS, *BASELINES)


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines a run (its provenance)."""

    method: str
    k: int = 40
    weight_scale: float = 1.0  # beta (UBA) or gamma (IBA) times this (Table 4)
    seed: int = 0
    registration_distance: float = PipelineConfig.registration_distance  # m of GPS between t0 and t1
    refit_distance: float = PipelineConfig.refit_distance  # m of GPS when the registration is refit (0: never)
    gps_sigma_scale: float = 1.0  # the baselines' GPS sigma: the GPS model's stationary error times this
    lever_arm: tuple[float, float, float] | None = None  # the GPS antenna in the camera frame (m)
    uncertainty: bool = True  # keyframes.csv's sigma_h_m (6-8 ms per keyframe; changes no result)
    damping: str = PipelineConfig.damping  # "warm": lambda from the previous fusion (beyond the paper)
    gps_keyframes: str = PipelineConfig.gps_keyframes  # "window": the window's mean GPS (beyond the paper)
    final: str = PipelineConfig.final  # "global": a constrained BA over the whole map at the end
    gps_bias: str = PipelineConfig.gps_bias  # "markov": the global pass's GPS term with a Gauss-Markov bias
    gps_bias_tau: float = PipelineConfig.gps_bias_tau  # s: its correlation time
    final_weight_scale: float = PipelineConfig.final_weight_scale  # the global pass's beta or gamma times this

    @property
    def name(self) -> str:
        """e.g. eba_k40; a non-default weight, registration or refit distance, GPS sigma is appended."""
        weight = "" if self.weight_scale == 1.0 else f"_w{self.weight_scale:g}"
        registration = "" if self.registration_distance == PipelineConfig.registration_distance \
            else f"_r{self.registration_distance:g}"
        refit = "" if self.refit_distance == PipelineConfig.refit_distance else f"_rf{self.refit_distance:g}"
        sigma = "" if self.gps_sigma_scale == 1.0 else f"_s{self.gps_sigma_scale:g}"
        lever = "" if self.lever_arm is None else "_la" + "_".join(f"{v:g}" for v in self.lever_arm)
        damping = "" if self.damping == PipelineConfig.damping else f"_{self.damping}"
        gps = "" if self.gps_keyframes == PipelineConfig.gps_keyframes else f"_{self.gps_keyframes}"
        final = "" if self.final == PipelineConfig.final else f"_{self.final}"
        bias = "" if self.gps_bias == PipelineConfig.gps_bias else f"_{self.gps_bias}"
        if bias and self.gps_bias_tau != PipelineConfig.gps_bias_tau:
            bias += f"_tau{self.gps_bias_tau:g}"
        final_weight = "" if self.final_weight_scale == PipelineConfig.final_weight_scale \
            else f"_fw{self.final_weight_scale:g}"
        return (f"{self.method}_k{self.k}{weight}{registration}{refit}{sigma}{lever}{damping}{gps}{final}{bias}"
                f"{final_weight}")


def make_estimator(spec: RunSpec, scenario: Scenario) -> Estimator:
    calibration = scenario.calibration
    config = PipelineConfig(k=spec.k, registration_distance=spec.registration_distance,
                            refit_distance=spec.refit_distance,
                            lever_arm=None if spec.lever_arm is None else tuple(spec.lever_arm),
                            uncertainty=spec.uncertainty, damping=spec.damping, gps_keyframes=spec.gps_keyframes,
                            final=spec.final, gps_bias=spec.gps_bias, gps_bias_tau=spec.gps_bias_tau,
                            final_weight_scale=spec.final_weight_scale)
    if spec.lever_arm is not None and spec.method not in ("sfm", *FUSION_METHODS):
        raise InputError(f"--lever-arm is for the fusion pipeline (sfm, {', '.join(FUSION_METHODS)}), "
                         f"not {spec.method}")
    if spec.method == "sfm":
        return FusionPipeline(calibration, None, config, seed=spec.seed)
    if spec.method == "gps":
        return GPSOnly()
    if spec.method in FUSION_METHODS:
        return FusionPipeline(calibration, make_strategy(spec.method, spec.weight_scale), config, seed=spec.seed)
    sigma = BASELINE_GPS_SIGMA * spec.gps_sigma_scale
    if spec.method == "isam2":
        from baselines.isam2 import ISAM2Estimator

        return ISAM2Estimator(calibration, sigma, config, seed=spec.seed)
    if spec.method == "isam2-window":
        from baselines.isam2 import FixedLagEstimator

        return FixedLagEstimator(calibration, sigma, config, seed=spec.seed)
    if spec.method == "ekf":
        from baselines.ekf import EKFEstimator

        return EKFEstimator(calibration, sigma, config, seed=spec.seed)
    raise InputError(f"unknown method {spec.method!r}; choose one of {', '.join(METHODS)}")


def location_stats(err: np.ndarray) -> dict:
    err = err[np.isfinite(err)]
    if len(err) == 0:
        return {"mean": None, "std": None, "max": None, "n": 0}
    return {"mean": float(err.mean()), "std": float(err.std()), "max": float(err.max()), "n": int(len(err))}


def run(spec: RunSpec, scenario: Scenario, out: Path,
        progress: Callable[[int], None] | None = None) -> tuple[dict, SequenceResult]:
    """Run ``spec`` on ``scenario`` and write OUT/{trajectory.tum, trajectory.kitti, keyframes.csv,
    summary.json}; returns the summary and the result. A signal stops it between two keyframes
    (nothing written)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with program.during_run():
        result = run_sequence(make_estimator(spec, scenario), scenario, progress, program.stop_requested)
    return write_run(spec, scenario, result, out), result


def rejected_step_fraction(rows) -> float | None:
    """Of the fusion iterations of a run (keyframes.csv ``rows``: LM steps, EBA's E/U passes), the
    fraction not kept; None for a method without fusion iterations."""
    tried = int(rows["iterations"].sum())
    return float(rows["rejected_steps"].sum() / tried) if tried else None


def write_run(spec: RunSpec, scenario: Scenario, result: SequenceResult, out: Path) -> dict:
    """The four files of a run, with its errors against the GPS and the ground truth."""
    positions = result.trajectory.positions
    truth = scenario.keyframe_groundtruth()
    truth = np.full_like(positions, np.nan) if truth is None else truth.positions
    err_gps = np.linalg.norm(positions - result.gps.xyz, axis=1)
    err_gt = np.linalg.norm(positions - truth, axis=1)
    rows = result.table()
    rows["error_gps_m"], rows["error_gt_m"] = err_gps, err_gt
    seconds = rows["seconds"].to_numpy()
    summary = {
        "run": spec.name, "spec": asdict(spec),
        "location_error_gps_m": location_stats(err_gps), "location_error_gt_m": location_stats(err_gt),
        "time_per_keyframe_s": {"median": float(np.median(seconds)), "mean": float(seconds.mean()),
                                 "max": float(seconds.max())},
        "stage_median_s": {s: float(rows[f"{s}_s"].median()) for s in STAGES},
        "wall_s": result.wall_s, "keyframes": int(len(rows)), "failures": result.failures,
        "statuses": result.statuses(), "pose_predicted": int(rows["pose_predicted"].sum()),
        "registrations": result.registrations, "measurements_hash": measurements_hash(scenario),
        "reprojection_rms_px": None if result.map is None else reprojection_rms(scenario, result.map),
        "rejected_step_fraction": rejected_step_fraction(rows),
        **result.gps.info(), **result.extra, "versions": versions(),
    }
    if result.map is not None:
        m = result.map
        save_npz(out / "map.npz", R=m.R, t=m.t, track=m.track, point=m.point, obs_keyframe=m.obs_keyframe,
                 obs_track=m.obs_track)  # (written atomically too)
    atomic_write(out / "trajectory.tum", lambda p: write_tum(p, result.trajectory))
    atomic_write(out / "trajectory.kitti", lambda p: write_kitti(p, result.trajectory))
    atomic_write(out / "keyframes.csv", lambda p: rows.to_csv(p, index=False, float_format="%.6f"))
    atomic_write(out / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2) + "\n"))
    return summary


def read_map(run_dir: Path | None) -> SfMMap | None:
    """The final map a run wrote (OUT/map.npz), None for a run without one (or no run)."""
    if run_dir is None or not (run_dir / "map.npz").exists():
        return None
    with np.load(run_dir / "map.npz") as data:
        return SfMMap(**{name: data[name] for name in data.files})


def measurements_hash(scenario: Scenario) -> str:
    """What a method reads of a scenario (keyframe times, observations, GPS fixes, calibration), hashed:
    two runs with one hash read identical measurements."""
    import hashlib

    m, digest = scenario.measurements, hashlib.sha256()
    for array in (m.keyframe_time, m.obs_keyframe, m.obs_track, m.obs_uv, scenario.gps_t, scenario.gps_lat,
                  scenario.gps_lon, scenario.gps_alt):
        digest.update(np.ascontiguousarray(array).tobytes())
    c = scenario.calibration
    digest.update(np.array([c.fx, c.fy, c.cx, c.cy, c.skew]).tobytes())
    return digest.hexdigest()[:16]


def write_kitti(path: Path, trajectory: Trajectory) -> None:
    """KITTI poses: 3x4 camera-to-world per line (camera axes, x right, y down, z forward)."""
    R = trajectory.camera_rotations
    rows = np.concatenate([R, trajectory.positions[:, :, None]], axis=2).reshape(len(R), 12)
    np.savetxt(path, rows, fmt="%.9f")


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` then rename onto ``path``: readers never see a half-written file."""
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
