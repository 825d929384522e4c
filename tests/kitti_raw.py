"""A test helper: a KITTI raw drive folder, in exactly that format, made from the repository's KITTI-06
frames and ground-truth poses (the odometry sequence 06 is the raw drive 2011_09_30_drive_0020).

    base/2011_09_30/calib_cam_to_cam.txt, calib_imu_to_velo.txt, calib_velo_to_cam.txt
    base/2011_09_30/2011_09_30_drive_0020_sync/image_00/{data/0000000000.png ..., timestamps.txt}
                                              /oxts/{data/0000000000.txt ..., timestamps.txt}

The poses (camera 0 in the first camera's frame) are put in an ENU frame at Karlsruhe, carried to
the IMU by the calibration, and written as OXTS packets through pyproj, the 30 fields in the order of
KITTI's dataformat.txt (lat, lon, alt, roll, pitch, yaw, vn, ve, vf, vl, vu, ax, ay, az, af, al, au,
wx, wy, wz, wf, wl, wu, pos_accuracy, vel_accuracy, navstat, numsats, posmode, velmode, orimode).
"""

from __future__ import annotations

import datetime as dt
import shutil
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fusion.sequence.geodesy import LocalFrame
from fusion.sequence.inputs import read_calibration
from fusion.sequence.trajectory import read_kitti_poses

DATA = Path(__file__).resolve().parents[1] / "data" / "kitti06_images"
ORIGIN = LocalFrame(49.0110, 8.4240, 115.0)
START = dt.datetime(2011, 9, 30, 12, 40, 0)
# the calibration of the 2011_09_30 drives (KITTI raw, rounded)
VELO_TO_CAM = (np.array([[7.027555e-03, -9.999753e-01, 2.599616e-05], [-2.254837e-03, -4.184312e-05, -9.999975e-01],
                         [9.999728e-01, 7.027479e-03, -2.255075e-03]]), np.array([-7.137748e-03, -7.482656e-02, -3.336324e-01]))
IMU_TO_VELO = (np.array([[9.999976e-01, 7.553071e-04, -2.035826e-03], [-7.854027e-04, 9.998898e-01, -1.482298e-02],
                         [2.024406e-03, 1.482454e-02, 9.998881e-01]]), np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01]))
CAMERA_TO_ENU = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # the first camera looks east


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _line(name: str, values) -> str:
    return f"{name}: " + " ".join(f"{v:.12e}" for v in np.ravel(values)) + "\n"


def _stamp(seconds: float) -> str:
    return (START + dt.timedelta(seconds=seconds)).strftime("%Y-%m-%d %H:%M:%S.%f") + "000"


def make_kitti_raw(base: Path, frames: int = 51) -> Path:
    """The drive folder (under ``base``) of the first ``frames`` KITTI-06 frames, at 10 Hz."""
    date = base / "2011_09_30"
    drive = date / "2011_09_30_drive_0020_sync"
    calibration = read_calibration(DATA / "calib.txt")
    P = np.array([[calibration.fx, 0.0, calibration.cx, 0.0], [0.0, calibration.fy, calibration.cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    (drive / "image_00" / "data").mkdir(parents=True)
    (drive / "oxts" / "data").mkdir(parents=True)
    (date / "calib_velo_to_cam.txt").write_text(_line("R", VELO_TO_CAM[0]) + _line("T", VELO_TO_CAM[1]))
    (date / "calib_imu_to_velo.txt").write_text(_line("R", IMU_TO_VELO[0]) + _line("T", IMU_TO_VELO[1]))
    (date / "calib_cam_to_cam.txt").write_text("calib_time: 09-Jan-2012 14:00:15\n" + "".join(
        _line(f"P_rect_0{i}", P) + _line(f"R_rect_0{i}", np.eye(3)) for i in range(4)))
    poses = read_kitti_poses(DATA / "poses.txt")
    T_cam_imu = _rigid(*VELO_TO_CAM) @ _rigid(*IMU_TO_VELO)
    images = sorted((DATA / "image_l").glob("*.png"))[:frames]
    t = 0.1 * np.arange(len(images))
    R_cam = CAMERA_TO_ENU @ poses.camera_rotations[:len(images)]
    p_cam = poses.positions[:len(images)] @ CAMERA_TO_ENU.T
    R_imu = R_cam @ T_cam_imu[:3, :3]
    p_imu = p_cam + np.einsum("nij,j->ni", R_cam, T_cam_imu[:3, 3])
    lat, lon, alt = ORIGIN.to_geodetic(p_imu)
    yaw, pitch, roll = Rotation.from_matrix(R_imu).as_euler("ZYX").T
    velocity = np.gradient(p_imu, t, axis=0)
    body = np.einsum("nji,nj->ni", R_imu, velocity)
    for i, image in enumerate(images):
        shutil.copyfile(image, drive / "image_00" / "data" / f"{i:010d}.png")
        fields = [lat[i], lon[i], alt[i], roll[i], pitch[i], yaw[i], velocity[i, 1], velocity[i, 0], body[i, 0],
                  body[i, 1], body[i, 2], *np.zeros(12), 0.05, 0.02, 4, 10, 5, 5, 6]
        (drive / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(f"{v:.12g}" for v in fields) + "\n")
    stamps = "".join(_stamp(s) + "\n" for s in t)
    (drive / "image_00" / "timestamps.txt").write_text(stamps)
    (drive / "oxts" / "timestamps.txt").write_text(stamps)
    return drive
