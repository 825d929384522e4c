"""Trajectories: poses over time, the TUM and KITTI formats, interpolation, levelling.

Convention of every trajectory in this project (and of the TUM files it reads and writes): a pose is
body-to-world, the world is a local ENU frame (x east, y north, z up), and the body frame is the
vehicle's: x forward, y left, z up. The camera looks forward: its optical frame (x right, y down,
z forward, as GTSAM / OpenCV / KITTI) is ``R_BODY_CAMERA`` in the body.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import InputError

log = logging.getLogger(__name__)

# columns of the camera optical frame (x right, y down, z forward) in the body frame (x fwd, y left, z up)
R_BODY_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Trajectory:
    """Body-to-world poses ``(rotations[i], positions[i])`` at times ``t[i]`` (strictly increasing)."""

    t: np.ndarray  # (n,)
    positions: np.ndarray  # (n, 3)
    rotations: Rotation  # n rotations

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.positions.shape != (n, 3) or len(self.rotations) != n:
            raise InputError("trajectory arrays must have matching lengths")
        if n and (not np.all(np.isfinite(self.t)) or not np.all(np.isfinite(self.positions))):
            raise InputError("trajectory has non-finite times or positions")
        if n > 1 and np.any(np.diff(self.t) <= 0):
            raise InputError("trajectory times must be strictly increasing")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def camera_rotations(self) -> np.ndarray:
        """(n, 3, 3) camera-to-world rotations of the forward-looking camera."""
        return self.rotations.as_matrix() @ R_BODY_CAMERA

    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def position_at(self, t: np.ndarray) -> np.ndarray:
        """(n, 3) positions at any times (linear; clamped to the span)."""
        t = np.asarray(t, float)
        return np.column_stack([np.interp(t, self.t, self.positions[:, i]) for i in range(3)])

    def at(self, t: np.ndarray) -> "Trajectory":
        """Poses at times ``t`` (inside the span): positions linear, rotations by slerp."""
        t = np.asarray(t, float)
        if len(t) and (t.min() < self.t[0] - 1e-9 or t.max() > self.t[-1] + 1e-9):
            raise InputError("interpolation outside the trajectory's time span")
        t = np.clip(t, self.t[0], self.t[-1])
        positions = np.column_stack([np.interp(t, self.t, self.positions[:, i]) for i in range(3)])
        return Trajectory(t, positions, Slerp(self.t, self.rotations)(t))


# --- TUM: "t tx ty tz qx qy qz qw" ------------------------------------------------------------------
def write_tum(path: Path, trajectory: Trajectory) -> None:
    q = trajectory.rotations.as_quat()  # x y z w
    rows = np.column_stack([trajectory.t, trajectory.positions, q])
    np.savetxt(path, rows, fmt="%.6f %.6f %.6f %.6f %.9f %.9f %.9f %.9f")


def read_tum(path: Path) -> Trajectory:
    rows = _read_numbers(path, columns=8, what="TUM trajectory (t tx ty tz qx qy qz qw)")
    q = rows[:, 4:8]
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise InputError(f"{path}: quaternions are not unit length (is the column order t tx ty tz qx qy qz qw?)")
    return _trajectory(path, rows[:, 0], rows[:, 1:4], Rotation.from_quat(q))


def read_kitti_poses(path: Path, rate: float = 10.0) -> Trajectory:
    """KITTI poses, 12 numbers a line (3x4 camera-to-world, camera x right, y down, z forward), or 13
    with a leading time (``../shared/data/kitti/``). Without times, frames are 1 / rate apart.
    The KITTI world is the first camera frame, tilted a few degrees: the result is levelled (the
    trajectory's best-fit plane made horizontal, see ``level``) and expressed in body axes."""
    rows = _read_numbers(path, columns=(12, 13), what="KITTI poses (12 or 13 numbers a line)")
    t = rows[:, 0] if rows.shape[1] == 13 else np.arange(len(rows)) / rate
    P = rows[:, -12:].reshape(-1, 3, 4)
    # KITTI world axes (x right, y down, z forward of camera 0) -> body-like axes (x fwd, y left, z up)
    A = R_BODY_CAMERA
    positions = P[:, :, 3] @ A.T
    R_world_camera = A @ P[:, :, :3]
    rotations = Rotation.from_matrix(R_world_camera @ R_BODY_CAMERA.T)
    return level(_trajectory(path, t, positions, rotations))


def level(trajectory: Trajectory) -> Trajectory:
    """Rotate the world so that the plane fitted to the positions is horizontal (z up kept up). A
    nearly straight drive defines no plane (its roll about the line is free): then only its
    direction is made horizontal, and the first camera's roll is kept."""
    p = trajectory.positions - trajectory.positions.mean(axis=0)
    if len(p) < 3 or np.linalg.matrix_rank(p, tol=1e-3) < 1:
        return trajectory
    _, s, axes = np.linalg.svd(p, full_matrices=False)
    if s[1] < 0.05 * s[0]:
        log.info("nearly straight trajectory: levelled along its direction only")
        direction = axes[0]
        tilt = Rotation.align_vectors([[direction[0], direction[1], 0.0]], [direction])[0]
    else:
        normal = axes[2] if axes[2][2] >= 0 else -axes[2]
        tilt = Rotation.align_vectors([[0.0, 0.0, 1.0]], [normal])[0]
    positions = tilt.apply(trajectory.positions - trajectory.positions[0])
    return Trajectory(trajectory.t, positions, tilt * trajectory.rotations)


def from_positions(t: np.ndarray, positions: np.ndarray, smoothing: float = 2.0) -> Trajectory:
    """A trajectory from positions only (a lat/lon track): level body, heading along the motion
    (central differences over ``smoothing`` metres of travel; kept while stopped)."""
    positions = np.asarray(positions, float)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions[:, :2], axis=0), axis=1))]
    heading = np.zeros(len(t))
    last = None
    for i in range(len(t)):
        a = np.searchsorted(s, s[i] - smoothing / 2)
        b = min(np.searchsorted(s, s[i] + smoothing / 2), len(s) - 1)
        d = positions[b, :2] - positions[a, :2]
        if np.linalg.norm(d) > 1e-6:
            last = np.arctan2(d[1], d[0])
        heading[i] = last if last is not None else np.nan
    if np.all(np.isnan(heading)):
        raise InputError("trajectory never moves: no heading can be defined")
    first = heading[~np.isnan(heading)][0]
    heading = np.where(np.isnan(heading), first, heading)
    return Trajectory(np.asarray(t, float), positions, Rotation.from_euler("z", heading[:, None]))


# --- helpers -------------------------------------------------------------------------------------
def _read_numbers(path: Path, columns, what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    allowed = (columns,) if isinstance(columns, int) else tuple(columns)
    rows = []
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (expected {what})") from None
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) not in allowed:
            raise InputError(f"{path}:{n}: {len(parts)} columns, expected {what}")
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise InputError(f"{path}:{n}: not a number in {line[:60]!r} (expected {what})") from None
    if not rows:
        raise InputError(f"{path}: empty (expected {what})")
    array = np.array(rows)
    if not np.all(np.isfinite(array)):
        raise InputError(f"{path}: NaN or infinite values")
    return array


def _trajectory(path, t, positions, rotations) -> Trajectory:
    if np.any(np.diff(t) <= 0):
        raise InputError(f"{path}: times are not strictly increasing")
    if np.abs(positions).max() > 1e7:
        raise InputError(f"{path}: positions beyond 10,000 km: wrong units or not a local metric frame")
    return Trajectory(np.asarray(t, float), positions, rotations)
