"""The scenario directory: one format for simulated and real drives.

    scenario.json      camera intrinsics (fx, fy, cx, cy, width, height), frame_rate, origin
                       {"lat", "lon", "alt"} of the local ENU frame, seed, the full generating config
    groundtruth.tum    body poses (x forward, y left, z up) in the local ENU frame, TUM format
                       "t tx ty tz qx qy qz qw"; 10 Hz for simulated drives. The camera looks forward
                       (its optical frame is ``trajectory.R_BODY_CAMERA`` in the body). Absent for
                       a user's own sequence (no ground truth: errors against GPS only).
    gps.csv            header t,lat,lon,alt (WGS84 degrees, metres; more columns allowed), one row per fix
    measurements.npz   what the camera gives, and all the SfM may read:
                         keyframe_time (n,) float64 s, keyframe_frame (n,) int64 image index,
                         obs_keyframe (m,) int32, obs_track (m,) int64, obs_uv (m, 2) float64 pixels
                       observations sorted by (keyframe, track); a track is one 3D point's views.
    truth.npz          evaluation only: track_point (n_tracks, 3) (NaN: a moving object),
                       obs_outlier (m,) bool (a wrong match), keyframe_position (n, 3) and
                       keyframe_quaternion (n, 4, x y z w) exact body poses at the keyframes.
                       Absent for real measurements (evaluate against groundtruth.tum).

``.npz`` files are written with fixed zip timestamps, so the same seed gives the same bytes.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from factors.projection import Calibration

from ..errors import InputError
from .drift_filter import GPSNoise
from .geodesy import LocalFrame
from .trajectory import Trajectory, read_tum, write_tum

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Measurements:
    keyframe_time: np.ndarray
    keyframe_frame: np.ndarray
    obs_keyframe: np.ndarray
    obs_track: np.ndarray
    obs_uv: np.ndarray

    def __post_init__(self) -> None:
        n, m = len(self.keyframe_time), len(self.obs_keyframe)
        if len(self.keyframe_frame) != n or self.obs_track.shape != (m,) or self.obs_uv.shape != (m, 2):
            raise InputError("measurements: array lengths do not match")
        if n and np.any(np.diff(self.keyframe_time) <= 0):
            raise InputError("measurements: keyframe times are not strictly increasing")
        if m and (self.obs_keyframe.min() < 0 or self.obs_keyframe.max() >= n):
            raise InputError("measurements: an observation refers to a keyframe that does not exist")
        if not (np.all(np.isfinite(self.obs_uv)) and np.all(np.isfinite(self.keyframe_time))):
            raise InputError("measurements: NaN or infinite values")

    @property
    def n_keyframes(self) -> int:
        return len(self.keyframe_time)

    def matches_per_pair(self) -> np.ndarray:
        """Number of tracks seen in both keyframes j and j + 1, for every j."""
        key = self.obs_track.astype(np.int64) * (self.n_keyframes + 1) + self.obs_keyframe
        following = np.isin(key + 1, key)
        return np.bincount(self.obs_keyframe[following], minlength=self.n_keyframes)[:-1]


@dataclass(frozen=True)
class Truth:
    """Simulated ground truth beyond groundtruth.tum (evaluation and tests only)."""

    track_point: np.ndarray
    obs_outlier: np.ndarray
    keyframe_position: np.ndarray
    keyframe_quaternion: np.ndarray

    def keyframe_trajectory(self, keyframe_time: np.ndarray) -> Trajectory:
        return Trajectory(keyframe_time, self.keyframe_position, Rotation.from_quat(self.keyframe_quaternion))


@dataclass(frozen=True)
class Scenario:
    """A drive: what the camera and the GPS give (all a method reads), and the truth if known."""

    calibration: Calibration  # pinhole of the undistorted pixels
    image_size: tuple[int, int]  # (width, height), pixels
    frame_rate: float
    origin: LocalFrame
    config: dict
    seed: int | None
    measurements: Measurements
    groundtruth: Trajectory | None  # None for a user's own sequence
    gps_t: np.ndarray
    gps_lat: np.ndarray
    gps_lon: np.ndarray
    gps_alt: np.ndarray
    truth: Truth | None = None

    def keyframe_groundtruth(self) -> Trajectory | None:
        """Ground-truth poses at the keyframe times: exact when simulated, else interpolated."""
        if self.groundtruth is None:
            return None
        if self.truth is not None:
            return self.truth.keyframe_trajectory(self.measurements.keyframe_time)
        return self.groundtruth.at(self.measurements.keyframe_time)

    @property
    def gps_noise(self) -> GPSNoise:
        """The receiver's error model: a simulated world's (the ``gps`` table of the config it was
        generated with), else the default receiver's (``GPSNoise()``)."""
        gps = self.config.get("gps") if isinstance(self.config, dict) else None
        if not isinstance(gps, dict) or not {"tau", "sigma_markov", "sigma_white"} <= set(gps):
            return GPSNoise()
        return GPSNoise(float(gps["tau"]), float(gps["sigma_markov"]), float(gps["sigma_white"]))

    def gps_local(self) -> np.ndarray:
        """GPS fixes in the local ENU frame (pyproj)."""
        return self.origin.to_local(self.gps_lat, self.gps_lon, self.gps_alt)


# --- writing ---------------------------------------------------------------------------------------
def save_npz(path: Path, **arrays: np.ndarray) -> None:
    """np.savez_compressed with fixed timestamps: identical arrays give identical bytes."""
    tmp = Path(path).with_suffix(".tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buffer.getvalue())
    tmp.replace(path)


def write_scenario(directory: Path, scenario: Scenario) -> None:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    m = scenario.measurements
    meta = {
        "format_version": FORMAT_VERSION,
        "camera": {"fx": scenario.calibration.fx, "fy": scenario.calibration.fy, "cx": scenario.calibration.cx,
                   "cy": scenario.calibration.cy, "width": scenario.image_size[0], "height": scenario.image_size[1]},
        "frame_rate": scenario.frame_rate,
        "origin": scenario.origin.as_dict(),
        "seed": scenario.seed,
        "config": scenario.config,
    }
    (directory / "scenario.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    if scenario.groundtruth is not None:
        write_tum(directory / "groundtruth.tum", scenario.groundtruth)
    gps = pd.DataFrame({"t": scenario.gps_t, "lat": scenario.gps_lat, "lon": scenario.gps_lon, "alt": scenario.gps_alt})
    gps.to_csv(directory / "gps.csv", index=False, float_format="%.10f")
    save_npz(directory / "measurements.npz", keyframe_time=m.keyframe_time, keyframe_frame=m.keyframe_frame,
             obs_keyframe=m.obs_keyframe, obs_track=m.obs_track, obs_uv=m.obs_uv)
    if scenario.truth is not None:
        t = scenario.truth
        save_npz(directory / "truth.npz", track_point=t.track_point, obs_outlier=np.asarray(t.obs_outlier, bool),
                 keyframe_position=t.keyframe_position, keyframe_quaternion=t.keyframe_quaternion)


# --- reading ---------------------------------------------------------------------------------------
def read_gps_csv(path: Path, require_alt: bool = True) -> pd.DataFrame:
    """t, lat, lon, alt columns (more allowed; alt may be absent when not ``require_alt``: 0 m). Rows
    with NaN are kept (the fusion side drops and counts them); wrong columns, units or types are errors."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        frame = pd.read_csv(path)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text CSV file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise InputError(f"{path}: not a CSV with header t,lat,lon,alt ({str(exc).splitlines()[0]})") from None
    if not require_alt and "alt" not in frame.columns:
        frame["alt"] = 0.0
    missing = [c for c in ("t", "lat", "lon", "alt") if c not in frame.columns]
    if missing:
        raise InputError(f"{path}: missing column(s) {missing}; expected header t,lat,lon,alt")
    if frame.empty:
        raise InputError(f"{path}: no GPS fix")
    for c in ("t", "lat", "lon", "alt"):
        values = pd.to_numeric(frame[c], errors="coerce")
        if values.isna().sum() > frame[c].isna().sum():
            raise InputError(f"{path}: column {c} holds non-numeric values")
        frame[c] = values.astype(float)
    lat, lon = frame["lat"].dropna(), frame["lon"].dropna()
    if len(lat) and (lat.abs().max() > 90 or lon.abs().max() > 180):
        raise InputError(f"{path}: latitude / longitude out of range: expected WGS84 degrees")
    if np.isinf(frame[["t", "lat", "lon", "alt"]].to_numpy()).any() or frame["alt"].abs().max() > 1e5:
        raise InputError(f"{path}: infinite or absurd values (altitude beyond 100 km?)")
    return frame


def read_scenario(directory: Path) -> Scenario:
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: not a scenario directory (no such directory)")
    meta_path = directory / "scenario.json"
    try:
        meta = json.loads(meta_path.read_text())
        camera = meta["camera"]
        calibration = Calibration(*(float(camera[k]) for k in ("fx", "fy", "cx", "cy")))
        image_size = (int(camera["width"]), int(camera["height"]))
        origin = LocalFrame(float(meta["origin"]["lat"]), float(meta["origin"]["lon"]), float(meta["origin"]["alt"]))
        frame_rate = float(meta["frame_rate"])
    except FileNotFoundError:
        raise InputError(f"{meta_path}: missing (is {directory} a scenario directory?)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{meta_path}: not valid JSON ({exc})") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{meta_path}: missing or invalid field {exc}") from None
    measurements = Measurements(**_load_npz(directory / "measurements.npz",
                                            ("keyframe_time", "keyframe_frame", "obs_keyframe", "obs_track", "obs_uv")))
    truth = None
    if (directory / "truth.npz").exists():
        truth = Truth(**_load_npz(directory / "truth.npz", ("track_point", "obs_outlier", "keyframe_position",
                                                             "keyframe_quaternion")))
    gps = read_gps_csv(directory / "gps.csv")
    return Scenario(
        calibration=calibration, image_size=image_size, frame_rate=frame_rate, origin=origin, config=meta.get("config", {}), seed=meta.get("seed"),
        measurements=measurements,
        groundtruth=read_tum(directory / "groundtruth.tum") if (directory / "groundtruth.tum").exists() else None,
        gps_t=gps["t"].to_numpy(), gps_lat=gps["lat"].to_numpy(), gps_lon=gps["lon"].to_numpy(),
        gps_alt=gps["alt"].to_numpy(), truth=truth,
    )


def _load_npz(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise InputError(f"{path}: missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [n for n in names if n not in data.files]
            if missing:
                raise InputError(f"{path}: missing array(s) {missing}")
            return {n: data[n] for n in names}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npz file ({exc})") from None
