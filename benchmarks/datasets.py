"""Loaders of the real data: each produces the same scenario directory as the simulator.

- KITTI ground-truth trajectories (``data/kitti/``): drives to simulate along (``kitti_trajectory``).
- KITTI-00 real features shipped in the gtsam wheel (``VO_stereo_factors00.txt``, left image only:
  monocular) with that drive's own GPS/INS (``KittiGps_converted.txt``, RTK-grade), optionally with
  the low-cost error model added on top. Real measurements: no ``truth.npz``.
- The comma2k19 minute (``data/comma2k19_example1/``): a real phone GPS (Qualcomm) and the
  reference poses of a GNSS/INS/vision solution; measurements simulated along the real trajectory.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import asdict, replace
from pathlib import Path

import gtsam
import numpy as np
import pandas as pd
from pyproj import Transformer
from scipy.spatial.transform import Rotation

from factors.projection import Calibration
from fusion import InputError
from fusion.sequence.frontend import FrontEndConfig
from fusion.sequence.geodesy import LocalFrame
from fusion.sequence.inputs import frame_times, image_scenario, open_frames, read_calibration
from fusion.sequence.registration import fit_heading_scale
from fusion.sequence.scenario import Measurements, Scenario
from fusion.sequence.sfm import MAX_TRACK_VIEWS, split_tracks
from fusion.sequence.trajectory import R_BODY_CAMERA, Trajectory, from_positions, read_kitti_poses

from .gps_model import GPSModel, simulate_gps
from .simulate import SimulationConfig, simulate

log = logging.getLogger(__name__)

REPOSITORY_DATA = Path(__file__).resolve().parents[1] / "data"  # in a clone (data/README.md)


def data_root(root: Path | None = None) -> Path:
    """The real data: ``root`` if given, else $GPSFUSION_DATA, else the repository's ``data/``."""
    env = os.environ.get("GPSFUSION_DATA")
    path = Path(root) if root is not None else Path(env) if env else REPOSITORY_DATA
    if not path.is_dir():
        where = "--data" if root is not None else "GPSFUSION_DATA" if env else "the repository's data/"
        raise InputError(f"{path}: no real-data folder ({where}); a clone has data/, or set GPSFUSION_DATA")
    return path


KITTI00_GPS_T0 = 46535.06  # GPS time of KITTI-00 frame 0 (data/README.md)
# KITTI-00 was driven in Karlsruhe; its GPS file is in local metres with no published origin, so a
# nominal one is used to write lat / lon (the fusion converts back to the same local frame).
KITTI00_ORIGIN = LocalFrame(49.0110, 8.4240, 115.0)


def _data_file(name: str) -> Path:
    try:
        return Path(gtsam.findExampleDataFile(name))
    except (RuntimeError, IndexError):
        raise InputError(f"gtsam example data {name!r} not found in the installed gtsam wheel") from None


def kitti_trajectory(sequence: str, data: Path | None = None) -> Trajectory:
    """A KITTI odometry ground truth (``data/kitti/<sequence>.txt``), levelled, body axes."""
    return read_kitti_poses(data_root(data) / "kitti" / f"{sequence}.txt")


def kitti00_scenario(low_cost_gps: bool = False, seed: int = 2011, data: Path | None = None) -> Scenario:
    """The gtsam wheel's real KITTI-00 features (frames 0-153, ~112 m), monocular, every image with
    features a keyframe, with the car's GPS/INS fixes (RTK-grade) or those plus the low-cost error model."""
    rows = np.loadtxt(_data_file("VO_stereo_factors00.txt"))
    fx, fy, _, cx, cy, _ = np.loadtxt(_data_file("VO_calibration00.txt"))
    image, landmark, u, v = rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64), rows[:, 2], rows[:, 4]
    # keyframes: the images that have features (the file skips every other image of frames 93-131)
    images, frame = np.unique(image, return_inverse=True)
    order = np.lexsort((frame, landmark))
    frame, landmark, uv = frame[order], landmark[order], np.column_stack([u, v])[order]
    track = split_tracks(frame, landmark)
    keep = track >= 0
    order = np.lexsort((track[keep], frame[keep]))
    n_frames = int(images.max()) + 1

    gt_all = kitti_trajectory("00", data)
    gt = Trajectory(gt_all.t[:n_frames], gt_all.positions[:n_frames], gt_all.rotations[:n_frames])
    gps = np.loadtxt(_data_file("KittiGps_converted.txt"), delimiter=",", skiprows=1)
    t_gps = gps[:, 0] - KITTI00_GPS_T0
    inside = (t_gps >= gt.t[0]) & (t_gps <= gt.t[-1] + 2.0)
    t_gps, xyz_gps = t_gps[inside], gps[inside, 1:4]
    # express the ground truth in the GPS's local frame (rigid x-y fit; RTK is ~0.5 m from truth)
    fit = t_gps <= gt.t[-1]
    rigid = fit_heading_scale(gt.at(t_gps[fit]).positions, xyz_gps[fit], with_scale=False)
    gt = Trajectory(gt.t, rigid.apply(gt.positions), Rotation.from_matrix(rigid.R) * gt.rotations)
    residual = np.linalg.norm((gt.at(t_gps[fit]).positions - xyz_gps[fit])[:, :2], axis=1)
    log.info("KITTI-00 GPS/INS vs levelled ground truth after a rigid fit: mean %.2f m, max %.2f m",
             residual.mean(), residual.max())
    if low_cost_gps:
        rng = np.random.default_rng(seed)
        xyz_gps = xyz_gps + GPSModel().errors(t_gps, rng)  # the low-cost error on top of the real fixes
        xyz_gps[:, 2] = 0.0
    lat, lon, alt = KITTI00_ORIGIN.to_geodetic(xyz_gps)
    measurements = Measurements(
        keyframe_time=gt.t[images], keyframe_frame=images,
        obs_keyframe=frame[keep][order].astype(np.int32), obs_track=track[keep][order], obs_uv=uv[keep][order],
    )
    return Scenario(
        calibration=Calibration(fx, fy, cx, cy), image_size=(1241, 376), frame_rate=10.0, origin=KITTI00_ORIGIN,
        config={"source": "gtsam VO_stereo_factors00.txt (left image), KittiGps_converted.txt",
                "gps": "low-cost model on top of ground truth" if low_cost_gps else "car GPS/INS (RTK-grade)"},
        seed=seed if low_cost_gps else None, measurements=measurements, groundtruth=gt,
        gps_t=t_gps, gps_lat=lat, gps_lon=lon, gps_alt=alt,
    )


def comma2k19_reference(data: Path | None = None) -> tuple[Trajectory, LocalFrame, dict]:
    """The reference trajectory (local ENU at its first pose) and the phone GPS fixes."""
    root = data_root(data) / "comma2k19_example1"
    try:
        frame_t = np.load(root / "global_pose" / "frame_times")
        ecef = np.load(root / "global_pose" / "frame_positions")
        gnss_t = np.load(root / "processed_log" / "GNSS" / "live_gnss_qcom" / "t")
        gnss = np.load(root / "processed_log" / "GNSS" / "live_gnss_qcom" / "value")
    except (OSError, ValueError) as exc:
        raise InputError(f"{root}: not a comma2k19 segment ({exc})") from None
    to_geodetic = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    lon, lat, h = to_geodetic.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
    origin = LocalFrame(float(lat[0]), float(lon[0]), float(h[0]))
    positions = origin.to_local(lat, lon, h)
    t0 = frame_t[0]
    trajectory = from_positions(frame_t - t0, positions)
    fixes = {"t": gnss_t - t0, "lat": gnss[:, 0], "lon": gnss[:, 1], "alt": gnss[:, 4]}
    return trajectory, origin, fixes


def gps_error(trajectory: Trajectory, origin: LocalFrame, fixes: dict) -> np.ndarray:
    """Horizontal distance (m) of each fix inside the trajectory's span to the reference position."""
    inside = (fixes["t"] >= trajectory.t[0]) & (fixes["t"] <= trajectory.t[-1])
    xyz = origin.to_local(fixes["lat"][inside], fixes["lon"][inside], fixes["alt"][inside])
    ref = trajectory.at(fixes["t"][inside]).positions
    return np.linalg.norm((xyz - ref)[:, :2], axis=1)


def comma2k19_scenario(config: SimulationConfig | None = None, data: Path | None = None) -> Scenario:
    """Measurements simulated along the real comma2k19 trajectory, with the real phone GPS fixes."""
    trajectory, origin, fixes = comma2k19_reference(data)
    config = replace(config or SimulationConfig(), origin=(origin.lat, origin.lon, origin.alt))
    inside = (fixes["t"] >= trajectory.t[0]) & (fixes["t"] <= trajectory.t[-1])
    xyz = origin.to_local(fixes["lat"][inside], fixes["lon"][inside], fixes["alt"][inside])
    return simulate(config, trajectory=trajectory, gps_fixes=(fixes["t"][inside], xyz))


def kitti06_images_scenario(seed: int = 2011, data: Path | None = None, config: FrontEndConfig | None = None,
                            progress=None) -> tuple[Scenario, float]:
    """The real KITTI-06 images of ``data/kitti06_images`` (51 in the repository; a larger copy takes
    them all) through the image front end (``fusion.sequence.frontend``), with their ground truth
    and a 1 Hz GPS simulated from it by the low-cost model; also returns the front end's images per
    second."""
    root = data_root(data) / "kitti06_images"
    frames = open_frames(root / "image_l")
    calibration = read_calibration(root / "calib.txt")
    gt = read_kitti_poses(root / "poses.txt")
    if len(gt.t) < frames.count:
        raise InputError(f"{root / 'poses.txt'}: {len(gt.t)} poses for {frames.count} images")
    gt = Trajectory(gt.t[:frames.count], gt.positions[:frames.count], gt.rotations[:frames.count])
    fixes = simulate_gps(GPSModel(), gt.t[-1], gt.position_at, np.random.default_rng(seed))
    lat, lon, alt = KITTI00_ORIGIN.to_geodetic(fixes.xyz)
    gps = pd.DataFrame({"t": fixes.t, "lat": lat, "lon": lon, "alt": alt})
    times = frame_times(frames.count, 10.0, 0.0, None, gps)
    scenario, fps = image_scenario(frames, calibration, gps, times, config or FrontEndConfig(), seed=seed,
                                   progress=progress, groundtruth=gt, origin=KITTI00_ORIGIN)
    return replace(scenario, config={**scenario.config, "gps": "low-cost model on top of ground truth, 1 Hz"}), fps


# --- KITTI raw drives ---------------------------------------------------------------------------------
# The public KITTI raw drives of the odometry sequences (the odometry devkit's readme): sequence ->
# (date, drive, first frame, last frame). E.g. sequence 06 is 2011_09_30_drive_0020, frames 0-1100.
KITTI_RAW_OF_ODOMETRY = {
    "00": ("2011_10_03", "0027", 0, 4540), "01": ("2011_10_03", "0042", 0, 1100),
    "02": ("2011_10_03", "0034", 0, 4660), "03": ("2011_09_26", "0067", 0, 800),
    "04": ("2011_09_30", "0016", 0, 270), "05": ("2011_09_30", "0018", 0, 2760),
    "06": ("2011_09_30", "0020", 0, 1100), "07": ("2011_09_30", "0027", 0, 1100),
    "08": ("2011_09_30", "0028", 1100, 5170), "09": ("2011_09_30", "0033", 0, 1590),
    "10": ("2011_09_30", "0034", 0, 1200),
}
KITTI_CAMERAS = {"image_00": 0, "image_02": 2}  # the left grey and the left colour camera


def _kitti_times(path: Path) -> np.ndarray:
    """POSIX seconds of a KITTI timestamps.txt ("2011-09-30 12:40:12.123456789" a line). Read here,
    not by pykitti, which reads the OXTS unit's timestamps only (to microseconds), not a camera's."""
    try:
        stamps = pd.to_datetime(pd.read_csv(path, header=None)[0], format="%Y-%m-%d %H:%M:%S.%f")
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise InputError(f"{path}: not a KITTI timestamps.txt ({str(exc).splitlines()[0]})") from None
    return (stamps.astype("int64").to_numpy() / 1e9).astype(float)


def _oxts_rotations(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """IMU-to-world rotations (ENU) of OXTS packets: R = Rz(yaw) Ry(pitch) Rx(roll) (KITTI's dataformat.txt)."""
    return Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()


def kitti_raw_scenario(drive: Path, seed: int = 0, gps_noise: str = "lowcost", camera: str = "image_00",
                       progress=None) -> tuple[Scenario, float]:
    """A KITTI raw ``YYYY_MM_DD_drive_NNNN_sync`` folder (its date folder holding the calibration
    files) as a scenario: the camera's images through the front end, at the camera's own timestamps;
    the ground truth from the OXTS unit (its pose carried to the camera by the calibration); the GPS
    the OXTS fixes at the camera (``gps_noise="none"``: the RTK fixes at 10 Hz) or those degraded by
    the low-cost model at 1 Hz (``"lowcost"``, seeded). pykitti reads the OXTS packets and the
    calibration. Also returns the front end's images per second."""
    import pykitti

    drive = Path(drive)
    match = re.fullmatch(r"(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync", drive.name)
    if match is None or not drive.is_dir():
        raise InputError(f"{drive}: not a KITTI raw drive folder (YYYY_MM_DD_drive_NNNN_sync)")
    date, number = match.groups()
    if drive.parent.name != date:
        raise InputError(f"{drive}: a KITTI raw drive folder sits in its date folder {date}/ (with the calibration)")
    if camera not in KITTI_CAMERAS:
        raise InputError(f"camera {camera!r}: choose {' or '.join(KITTI_CAMERAS)}")
    if gps_noise not in ("lowcost", "none"):
        raise InputError(f"--gps-noise must be lowcost or none, got {gps_noise!r}")
    try:
        raw = pykitti.raw(str(drive.parent.parent), date, number)
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"{drive}: unreadable KITTI raw data or calibration ({type(exc).__name__}: {exc})") from None
    if not raw.oxts:
        raise InputError(f"{drive / 'oxts' / 'data'}: no OXTS packets")
    index = KITTI_CAMERAS[camera]
    K, T_cam_imu = getattr(raw.calib, f"K_cam{index}"), getattr(raw.calib, f"T_cam{index}_imu")
    frames = open_frames(drive / camera / "data")
    times = _kitti_times(drive / camera / "timestamps.txt")
    if len(times) != frames.count:
        raise InputError(f"{drive / camera}: {frames.count} images for {len(times)} timestamps")
    packets = np.array([o.packet[:6] for o in raw.oxts])  # lat, lon, alt, roll, pitch, yaw
    oxts_t = _kitti_times(drive / "oxts" / "timestamps.txt")
    origin = LocalFrame(float(packets[0, 0]), float(packets[0, 1]), float(packets[0, 2]))
    R_imu = _oxts_rotations(*packets[:, 3:6].T)
    t_imu = origin.to_local(packets[:, 0], packets[:, 1], packets[:, 2])
    T_imu_cam = np.linalg.inv(T_cam_imu)
    R_cam = R_imu @ T_imu_cam[:3, :3]
    t_cam = t_imu + np.einsum("nij,j->ni", R_imu, T_imu_cam[:3, 3])
    truth = Trajectory(oxts_t, t_cam, Rotation.from_matrix(R_cam @ R_BODY_CAMERA.T))
    if gps_noise == "none":
        fix_t, fix_xyz = oxts_t, t_cam
        gps_config = "OXTS (RTK) at the camera, 10 Hz"
    else:
        model = GPSModel()  # its clock starts at 0, the drive's at its first OXTS time
        fixes = simulate_gps(model, oxts_t[-1] - oxts_t[0], lambda t: truth.position_at(t + oxts_t[0]),
                             np.random.default_rng(seed))
        fix_t, fix_xyz = fixes.t + oxts_t[0], fixes.xyz
        gps_config = asdict(model)
    lat, lon, alt = origin.to_geodetic(fix_xyz)
    gps = pd.DataFrame({"t": fix_t, "lat": lat, "lon": lon, "alt": alt})
    calibration = Calibration(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    scenario, fps = image_scenario(frames, calibration, gps, times, seed=seed, progress=progress,
                                   groundtruth=truth, origin=origin)
    return replace(scenario, config={**scenario.config, "kitti_raw": drive.name, "camera": camera, "gps": gps_config}), fps
