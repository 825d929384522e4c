"""One run: a method over a scenario (``fusion.sequence.run_sequence``), and its output files.

    OUT/trajectory.tum   final pose of every keyframe after the whole sequence (Sec. 5.2), local ENU,
                         body axes as groundtruth.tum, stamped with keyframe times (evo-readable)
    OUT/trajectory.kitti the same poses as KITTI 3x4 rows (camera axes)
    OUT/keyframes.csv    one row per keyframe: t, position, status, RMS reprojection error of the
                         fusion BA (px), alpha, accepted, iterations, time spent and its stages (s),
                         final location error against GPS and ground truth (m)
    OUT/summary.json     location errors (mean, std, max: the paper's m, sigma, infinity), time per
                         keyframe (median, mean), keyframes, failures, statuses, parameters, the hash
                         of the measurements read, the hash of the code that ran (``code``:
                         benchmarks.fingerprint)
    OUT/map.npz          the final map (camera poses R, t; track, point; inlier obs_keyframe, obs_track),
                         for the image error of the final poses and points (methods with points)
    OUT/trajectory.geojson, OUT/trajectory.gpx   the track on a map (WGS 84): the fused track with each
                         keyframe's status and sigma_h_m, the GPS fixes, the ground truth where known
    OUT/online/          a method with a final pass (``final="global"``): the same files for its
                         estimate before that pass, which is the run without it (``RunSpec.online``)

Every file is written to a temporary name and renamed: an interrupted run leaves no half file, and a
run is complete when its summary.json exists; it is current while its ``code`` is the code's now
(``benchmarks.parallel.state``).
"""

from __future__ import annotations

import json
import logging
import os
import platform
from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fusion.sequence import Estimator, PipelineConfig, Scenario, SequenceResult, run_sequence
from fusion.sequence.config import ROLES
from fusion.sequence.maps import geojson_text, gpx_text, tracks
from fusion.sequence.run import STAGES, reprojection_rms
from fusion.sequence.scenario import save_npz
from fusion.sequence.sfm import SfMMap
from fusion.sequence.trajectory import Trajectory, write_tum

from . import program
from .methods import BASELINES, FUSION_METHODS, METHODS, method  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class RunSpec:
    """Everything that defines a run (its provenance): a method and the options it runs with."""

    method: str
    config: PipelineConfig = PipelineConfig()

    def __post_init__(self) -> None:
        roles = method(self.method).roles
        if roles is not None:
            self.config.check_method(self.method, roles)

    @classmethod
    def of(cls, method_name: str, **options: Any) -> "RunSpec":
        """``RunSpec.of("iba", k=30, damping="warm")``."""
        return cls(method_name, PipelineConfig(**options))

    @classmethod
    def from_label(cls, label: str, **options: Any) -> "RunSpec":
        """The run of a study label: a method and options joined by "+" (``iba+warm+global+fw30``),
        the tokens of ``PipelineConfig``'s options; ``options``: the other fields (k, seed)."""
        name, *tokens = label.split("+")
        roles = method(name).roles
        config = PipelineConfig.from_tokens(tokens, ROLES if roles is None else roles, f"method {label!r}", **options)
        return cls(name, config)

    def online(self) -> "RunSpec":
        """The run whose result is this run's before its final pass (``PipelineConfig.online``)."""
        return RunSpec(self.method, self.config.online())

    @property
    def k(self) -> int:
        return self.config.k

    @property
    def name(self) -> str:
        """The run's directory: ``<method>_k<k>`` and a token per non-default option, e.g.
        ``iba_k40_warm_global_fw30``."""
        method_name = self.method.replace("/", ".").replace(":", "-")  # a plug-in's path: one directory
        return "_".join([f"{method_name}_k{self.k}", *self.config.name_tokens()])

    @property
    def label(self) -> str:
        """The study label of this run's method and options (``iba+warm+global+fw30``)."""
        return "+".join([self.method, *self.config.label_tokens()])

    def to_dict(self) -> dict:
        """The method and every option's value (summary.json's ``spec``, runs.csv's columns)."""
        return {"method": self.method, **self.config.options()}

    @classmethod
    def from_dict(cls, data: dict) -> "RunSpec":
        options = dict(data)
        name = options.pop("method")
        if options.get("lever_arm") is not None:
            options["lever_arm"] = tuple(options["lever_arm"])
        return cls.of(name, **options)


def make_estimator(spec: RunSpec, scenario: Scenario) -> Estimator:
    """The run's estimator; a method that models the GPS's bias is told the scenario's receiver model
    unless the run gives one (``gps_model``)."""
    config = spec.config
    if config.gps_model is None and "markov" in (config.gps_bias, config.baseline_gps):
        noise = scenario.gps_noise
        config = replace(config, gps_model=(noise.tau, noise.sigma_markov, noise.sigma_white))
    return method(spec.method).factory(scenario.calibration, config)


def location_stats(err: np.ndarray) -> dict:
    err = err[np.isfinite(err)]
    if len(err) == 0:
        return {"mean": None, "std": None, "max": None, "n": 0}
    return {"mean": float(err.mean()), "std": float(err.std()), "max": float(err.max()), "n": int(len(err))}


def run(spec: RunSpec, scenario: Scenario, out: Path, progress: Callable[[int], None] | None = None,
        maps: bool = True, code: str | None = None, online_out: Path | None = None) -> tuple[dict, SequenceResult]:
    """Run ``spec`` on ``scenario`` and write OUT/{trajectory.tum, trajectory.kitti, keyframes.csv,
    summary.json} (and with ``maps`` trajectory.geojson, trajectory.gpx); returns the summary and the
    result. A method with a final pass writes its estimate before that pass to ``online_out``
    (default OUT/online) as the run of ``spec.online()``, which it is. A signal stops it between two
    keyframes (nothing written). ``code``: the fingerprint of the method's code, taken before it runs
    (an edit made meanwhile is not what ran); by default taken here."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    code = method(spec.method).fingerprint() if code is None else code
    with program.during_run():
        result = run_sequence(make_estimator(spec, scenario), scenario, progress, program.stop_requested)
    if result.online is not None:
        online_out = out / "online" if online_out is None else Path(online_out)
        online_out.mkdir(parents=True, exist_ok=True)
        write_run(spec.online(), scenario, result.online, online_out, code, maps)
    return write_run(spec, scenario, result, out, code, maps), result


def write_failure(spec: RunSpec, scenario: Scenario, error: BaseException, out: Path, code: str) -> dict:
    """summary.json of a run whose method raised (a plug-in's bug, a smoother that cannot be
    rebuilt): the run is done, a counted failure with the message and no positions (the study goes
    on with the other runs)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    message = " ".join(f"{type(error).__name__}: {error}".split())[:500]
    nothing = {"mean": None, "std": None, "max": None, "n": 0}
    summary = {
        "run": spec.name, "spec": spec.to_dict(), "error": message,
        "location_error_gps_m": nothing, "location_error_gt_m": nothing,
        "time_per_keyframe_s": {"median": None, "mean": None, "max": None}, "stage_median_s": {}, "wall_s": None,
        "keyframes": int(scenario.measurements.n_keyframes), "failures": int(scenario.measurements.n_keyframes),
        "statuses": {}, "registrations": [], "measurements_hash": measurements_hash(scenario),
        "reprojection_rms_px": None, "rejected_step_fraction": None, "versions": versions(),
        "code": code,
    }
    atomic_write(out / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2) + "\n"))
    log.warning("%s failed: %s", spec.name, message)
    return summary


def rejected_step_fraction(rows) -> float | None:
    """Of the fusion iterations of a run (keyframes.csv ``rows``: LM steps, EBA's E/U passes), the
    fraction not kept; None for a method without fusion iterations."""
    tried = int(rows["iterations"].sum())
    return float(rows["rejected_steps"].sum() / tried) if tried else None


def write_run(spec: RunSpec, scenario: Scenario, result: SequenceResult, out: Path, code: str,
              maps: bool = True) -> dict:
    """The files of a run, with its errors against the GPS and the ground truth (``maps``: the track
    as GeoJSON and GPX too; a study's runs leave them out)."""
    positions = result.trajectory.positions
    truth = scenario.keyframe_groundtruth()
    truth = np.full_like(positions, np.nan) if truth is None else truth.positions
    err_gps = np.linalg.norm(positions - result.gps.xyz, axis=1)
    err_gt = np.linalg.norm(positions - truth, axis=1)
    rows = result.table()
    rows["error_gps_m"], rows["error_gt_m"] = err_gps, err_gt
    seconds = rows["seconds"].to_numpy()
    summary = {
        "run": spec.name, "spec": spec.to_dict(),
        "location_error_gps_m": location_stats(err_gps), "location_error_gt_m": location_stats(err_gt),
        "time_per_keyframe_s": {"median": float(np.median(seconds)), "mean": float(seconds.mean()),
                                 "max": float(seconds.max())},
        "stage_median_s": {s: float(rows[f"{s}_s"].median()) for s in STAGES},
        "wall_s": result.wall_s, "keyframes": int(len(rows)), "failures": result.failures,
        "statuses": result.statuses(), "pose_predicted": int(rows["pose_predicted"].sum()),
        "registrations": result.registrations, "measurements_hash": measurements_hash(scenario),
        "reprojection_rms_px": None if result.map is None else reprojection_rms(scenario, result.map),
        "rejected_step_fraction": rejected_step_fraction(rows),
        **result.gps.info(), **result.extra, "versions": versions(), "code": code,
    }
    if result.map is not None:
        m = result.map
        save_npz(out / "map.npz", R=m.R, t=m.t, track=m.track, point=m.point, obs_keyframe=m.obs_keyframe,
                 obs_track=m.obs_track)  # (written atomically too)
    if maps:
        lines = tracks(scenario.origin, spec.method, result.trajectory.t, positions, list(rows["status"]),
                       rows["sigma_h_m"].to_numpy(), scenario.gps_t, scenario.gps_local(),
                       None if scenario.groundtruth is None else truth)
        atomic_write(out / "trajectory.geojson", lambda p: p.write_text(geojson_text(scenario.origin, lines)))
        atomic_write(out / "trajectory.gpx", lambda p: p.write_text(gpx_text(scenario.origin, lines,
                                                                                 f"gpsfusion {spec.name}")))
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
