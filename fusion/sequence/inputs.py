"""The readers of a user's data: camera calibrations, GPS logs (CSV, NMEA, GPX), image frames (a
directory or a video), frame times, TOML files; and a user's frames, calibration and GPS log turned
into the scenario every method runs on.

Calibration file (TOML)::

    fx = 707.09        # pixels
    fy = 707.09
    cx = 601.89
    cy = 183.11
    distortion = [-0.28, 0.07, 0.0, 0.0, 0.0]   # optional: OpenCV k1, k2, p1, p2[, k3]

A KITTI ``calib.txt`` (a ``P0:`` line, or 12 numbers on the first line) is read too.

GPS log: ``csv`` (header t,lat,lon[,alt]: seconds, WGS84 degrees, metres), ``nmea`` (GGA sentences,
with RMC for the date; pynmea2) or ``gpx`` (track points with times; gpxpy). NMEA and GPX times are
UTC, given as POSIX seconds. Frame times are ``start_time + i / fps`` in the same clock (default
start: the first fix, logged), or one time per frame from a file.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from factors.projection import Calibration

from ..errors import InputError
from .frontend import FrontEnd, FrontEndConfig, FrontEndError
from .geodesy import LocalFrame
from .scenario import Measurements, Scenario, read_gps_csv

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
GPS_FORMATS = ("csv", "nmea", "gpx")


# --- TOML ------------------------------------------------------------------------------------------
def load_toml(path: Path, what: str = "config file") -> dict:
    """A TOML file (a config, a calibration) as a dict; a one-line InputError if unreadable."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what}")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None


# --- calibration ---------------------------------------------------------------------------------
def read_calibration(path: Path) -> Calibration:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such calibration file")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (calibration: TOML with fx, fy, cx, cy)") from None
    first = text.split("\n", 1)[0].split()
    if text.lstrip().startswith("P0:") or (len(first) == 12 and _all_numbers(first)):
        return _kitti_calibration(path, text)
    data = load_toml(path, "calibration file")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(f"{path}: calibration is missing field(s) {', '.join(missing)} (needs fx, fy, cx, cy)")
    try:
        values = {k: float(data[k]) for k in ("fx", "fy", "cx", "cy")}
        distortion = tuple(float(d) for d in data.get("distortion", (0.0,) * 5))
    except (TypeError, ValueError):
        raise InputError(f"{path}: fx, fy, cx, cy and distortion must be numbers") from None
    if len(distortion) not in (4, 5, 8):
        raise InputError(f"{path}: distortion needs 4, 5 or 8 numbers (OpenCV k1, k2, p1, p2[, k3...]), "
                         f"got {len(distortion)}")
    if not all(math.isfinite(v) for v in (*values.values(), *distortion)) or values["fx"] <= 0 or values["fy"] <= 0:
        raise InputError(f"{path}: fx and fy must be positive and every value finite")
    return Calibration(**values, distortion=distortion)


def _kitti_calibration(path: Path, text: str) -> Calibration:
    line = next((ln for ln in text.splitlines() if ln.strip()), "")
    numbers = line.split(":", 1)[-1].split()
    if len(numbers) != 12 or not _all_numbers(numbers):
        raise InputError(f"{path}: a KITTI calib.txt needs 12 numbers on its P0 line")
    P = np.array(numbers, float).reshape(3, 4)
    return Calibration(P[0, 0], P[1, 1], P[0, 2], P[1, 2])


def _all_numbers(words: list[str]) -> bool:
    try:
        [float(w) for w in words]
    except ValueError:
        return False
    return True


# --- GPS logs ------------------------------------------------------------------------------------
def read_gps_log(path: Path, fmt: str = "csv") -> pd.DataFrame:
    """Columns t (s), lat, lon (degrees), alt (m), one row per fix, in file order."""
    path = Path(path)
    if fmt not in GPS_FORMATS:
        raise InputError(f"unknown GPS format {fmt!r}; choose one of {', '.join(GPS_FORMATS)}")
    if not path.is_file():
        raise InputError(f"{path}: no such GPS log")
    if fmt == "csv":
        return read_gps_csv(path, require_alt=False)
    frame = _read_nmea(path) if fmt == "nmea" else _read_gpx(path)
    if frame.empty:
        raise InputError(f"{path}: no GPS fix with a time and a position in this {fmt.upper()} file")
    return frame


def _read_nmea(path: Path) -> pd.DataFrame:
    import pynmea2

    try:
        lines = path.read_text(errors="strict").splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text NMEA log") from None
    date, rows, bad = None, [], 0
    for line in lines:
        line = line.strip()
        if not line.startswith("$"):
            continue
        try:
            msg = pynmea2.parse(line)
        except pynmea2.ParseError:
            bad += 1
            continue
        if msg.sentence_type == "RMC" and msg.datestamp is not None:
            date = msg.datestamp
        elif msg.sentence_type == "GGA" and msg.timestamp is not None and msg.gps_qual and int(msg.gps_qual) > 0:
            if date is None:
                continue  # no date yet: the time of day alone cannot be placed
            stamp = dt.datetime.combine(date, msg.timestamp)
            stamp = stamp.replace(tzinfo=dt.timezone.utc) if stamp.tzinfo is None else stamp
            alt = float(msg.altitude) if msg.altitude is not None else 0.0
            rows.append((stamp.timestamp(), float(msg.latitude), float(msg.longitude), alt))
    if bad:
        log.warning("%s: skipped %d unreadable NMEA sentence(s)", path, bad)
    if not rows and date is None and any("GGA" in ln for ln in lines):
        raise InputError(f"{path}: GGA fixes but no RMC sentence with the date: times cannot be placed")
    return pd.DataFrame(rows, columns=["t", "lat", "lon", "alt"])


def _read_gpx(path: Path) -> pd.DataFrame:
    import gpxpy
    import gpxpy.gpx

    try:
        gpx = gpxpy.parse(path.read_text())
    except (gpxpy.gpx.GPXException, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{path}: not a GPX file ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    rows = []
    for track in gpx.tracks:
        for segment in track.segments:
            for p in segment.points:
                if p.time is None:
                    continue
                stamp = p.time if p.time.tzinfo else p.time.replace(tzinfo=dt.timezone.utc)
                rows.append((stamp.timestamp(), p.latitude, p.longitude, p.elevation or 0.0))
    return pd.DataFrame(rows, columns=["t", "lat", "lon", "alt"])


# --- frames --------------------------------------------------------------------------------------
@dataclass
class Frames:
    """The images of a directory (sorted by name) or of a video file, read one at a time."""

    path: Path
    count: int
    fps: float | None  # the video's own rate; None for a directory

    def __iter__(self) -> Iterator[np.ndarray]:
        if self.path.is_dir():
            for f in _image_files(self.path):
                image = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                if image is None:
                    raise InputError(f"{f}: unreadable image")
                yield image
            return
        capture = cv2.VideoCapture(str(self.path))
        try:
            while True:
                ok, image = capture.read()
                if not ok:
                    return
                yield image
        finally:
            capture.release()


def open_frames(path: Path) -> Frames:
    path = Path(path)
    if path.is_dir():
        files = _image_files(path)
        if not files:
            raise InputError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this directory")
        return Frames(path, len(files), None)
    if not path.is_file():
        raise InputError(f"{path}: no such image directory or video file")
    capture = cv2.VideoCapture(str(path))
    count, fps = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), float(capture.get(cv2.CAP_PROP_FPS))
    opened = capture.isOpened()
    capture.release()
    if not opened or count <= 0:
        raise InputError(f"{path}: not a readable video file (nor an image directory)")
    return Frames(path, count, fps if fps > 0 else None)


def _image_files(directory: Path) -> list[Path]:
    return sorted(f for f in directory.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)


def frame_times(count: int, fps: float | None, start_time: float | None, times_file: Path | None,
                gps: pd.DataFrame) -> np.ndarray:
    if times_file is not None:
        try:
            times = np.loadtxt(times_file, ndmin=1, usecols=0)
        except (OSError, ValueError) as exc:
            raise InputError(f"{times_file}: not a file of one time (s) per line ({exc})") from None
        if len(times) != count:
            raise InputError(f"{times_file}: {len(times)} times for {count} frames")
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise InputError(f"{times_file}: times must be finite and strictly increasing")
        return times
    if fps is None:
        raise InputError("the frame rate is unknown: give --fps (or --times)")
    if not fps > 0:
        raise InputError(f"the frame rate must be positive, got {fps:g}")
    if start_time is None:
        start_time = float(np.nanmin(gps["t"]))
        log.info("frames start at the first GPS fix, t = %.3f s (give --start-time to change)", start_time)
    return start_time + np.arange(count) / fps


def image_scenario(frames: Frames, calibration: Calibration, gps: pd.DataFrame, times: np.ndarray,
                   config: FrontEndConfig = FrontEndConfig(), seed: int = 0, progress=None,
                   groundtruth=None, origin: LocalFrame | None = None) -> tuple[Scenario, float]:
    """The front end over the frames, and the scenario it makes; also returns the front end's images/s."""
    try:
        tracks = FrontEnd(calibration, config, seed).add_all(frames, progress)
    except FrontEndError as exc:
        raise InputError(f"{frames.path}: {exc}") from None
    width, height = tracks.image_size
    valid = gps[["lat", "lon"]].notna().all(axis=1)
    if origin is None:
        if not valid.any():
            raise InputError("the GPS log has no valid fix")
        row = gps[valid].iloc[0]
        origin = LocalFrame(float(row["lat"]), float(row["lon"]), 0.0)
    measurements = Measurements(keyframe_time=times[tracks.keyframe_frame], keyframe_frame=tracks.keyframe_frame,
                                obs_keyframe=tracks.obs_keyframe, obs_track=tracks.obs_track, obs_uv=tracks.obs_uv)
    scenario = Scenario(
        calibration=calibration.undistorted, image_size=(width, height),
        frame_rate=float(1.0 / np.median(np.diff(times))) if len(times) > 1 else 0.0, origin=origin,
        config={"source": str(frames.path), "front_end": asdict(config)},
        seed=seed, measurements=measurements, groundtruth=groundtruth,
        gps_t=gps["t"].to_numpy(float), gps_lat=gps["lat"].to_numpy(float), gps_lon=gps["lon"].to_numpy(float),
        gps_alt=gps["alt"].to_numpy(float),
    )
    return scenario, tracks.frames_per_second


def write_latlon(path: Path, t: np.ndarray, xyz: np.ndarray, origin: LocalFrame) -> None:
    lat, lon, alt = origin.to_geodetic(xyz)
    pd.DataFrame({"t": t, "lat": lat, "lon": lon, "alt": alt}).to_csv(path, index=False, float_format="%.9f")
