"""A synthetic local-BA window like the paper's (Sec. 5.2), with its ground truth: the fixture of the
fusion tests, the examples and the speed benchmarks (``benchmarks.window_speed``), in the manner of
GTSAM's ``SFMdata``.

A forward-looking 640x352 camera drives along a straight street between building facades; about
600 point matches between consecutive keyframes, tracks of at most 5 views (Sec. 4.3), 1 px noise.
The oldest ``n_fixed`` keyframes are held constant (the gauge of a local BA), and x* is obtained by
bundle adjustment to convergence, so it is the minimiser of e that the paper assumes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gtsam.symbol_shorthand import L, X

from factors.projection import Calibration, ProjectionFactors
from .sequence.sfm import MAX_TRACK_VIEWS, split_tracks, triangulation_angle
from .solver import FusionProblem, bundle_adjust
from .solver.models import ProjectionModel, ProjectionState

CAMERA = Calibration(fx=350.0, fy=350.0, cx=320.0, cy=176.0)
WIDTH, HEIGHT = 640, 352
MIN_ANGLE_DEG = 2.0  # minimum triangulation angle of a track


def look_rotation(forward: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-world rotation of a camera looking along ``forward`` (z forward, x right, y down)."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def window_tracks(visible: np.ndarray, rng: np.random.Generator) -> list[tuple[int, np.ndarray]]:
    """The tracks of points seen in the window's keyframes: runs of consecutive visible keyframes,
    cut every ``MAX_TRACK_VIEWS`` views (Sec. 4.3); ``visible`` is (n_points, n_keyframes) bool.
    Returns (point, keyframe indices) per track. A run that starts at the first keyframe began
    before it: its first piece gets a random length, so that the cuts of such points do not all
    fall on the same keyframes."""
    points, frames = np.nonzero(visible)  # sorted by (point, keyframe)
    first_length = np.full(len(visible), MAX_TRACK_VIEWS)
    for j in np.flatnonzero(visible[:, 0] & (visible.sum(axis=1) >= 2)):
        first_length[j] = int(rng.integers(1, MAX_TRACK_VIEWS + 1))
    track = split_tracks(frames, points, MAX_TRACK_VIEWS, first_length)
    keep = track >= 0
    bounds = np.flatnonzero(np.diff(track[keep])) + 1
    return [(int(p[0]), f) for p, f in zip(np.split(points[keep], bounds), np.split(frames[keep], bounds))]


@dataclass(frozen=True)
class SyntheticWindow:
    """A fusion window: its problem and the ground truth it came from."""

    problem: FusionProblem
    true_state: ProjectionState
    camera_keys: np.ndarray
    point_keys: np.ndarray

    @property
    def newest(self) -> int:
        return int(self.camera_keys[-1])


def make_window(
    rng: np.random.Generator,
    k: int = 40,
    n_fixed: int = 3,
    spacing: float = 1.5,
    matches: int = 600,
    pixel_sigma: float = 1.0,
    gps_offset: float = 3.0,
    gps_keys: int = 1,
) -> SyntheticWindow:
    """A straight-street window of k free keyframes after ``n_fixed`` fixed ones.

    GPS positions are the true positions of the ``gps_keys`` newest cameras plus one horizontal error
    of ``gps_offset`` metres in a random direction."""
    n = k + n_fixed
    centers = np.column_stack([np.zeros(n), spacing * np.arange(n), np.full(n, 1.5)])
    R = np.repeat(look_rotation(np.array([0.0, 1.0, 0.0]))[None], n, axis=0)
    # facades at |x| in [6, 25] m, heights in [0, 20] m, plus some ground points
    length = spacing * n + 60.0
    # point density chosen so that ~`matches` tracks link consecutive keyframes
    n_points = int(matches * length / spacing / 14.0)
    side = rng.choice([-1.0, 1.0], n_points)
    points = np.column_stack([
        side * rng.uniform(6.0, 25.0, n_points),
        rng.uniform(-5.0, length, n_points),
        rng.uniform(0.0, 20.0, n_points),
    ])
    ground = rng.random(n_points) < 0.15
    points[ground, 0] = rng.uniform(-6.0, 6.0, ground.sum())
    points[ground, 2] = 0.0

    q = np.einsum("cji,pcj->pci", R, points[:, None, :] - centers[None])  # (np, nc, 3)
    z = q[..., 2]
    u = CAMERA.fx * q[..., 0] / np.where(z > 0, z, 1) + CAMERA.cx
    v = CAMERA.fy * q[..., 1] / np.where(z > 0, z, 1) + CAMERA.cy
    visible = (z > 1.0) & (z < 60.0) & (u >= 0) & (u < WIDTH) & (v >= 0) & (v < HEIGHT)
    # keep well-conditioned tracks only: points near the focus of expansion, seen under a small
    # triangulation angle, run off to infinity under LM (docs/facts.md)
    tracks = [(j, views) for j, views in window_tracks(visible, rng)
              if triangulation_angle(points[j], centers[views[0]], centers[views[-1]]) > MIN_ANGLE_DEG]

    pose_keys, point_keys, measured, track_points = [], [], [], []
    for tid, (j, views) in enumerate(tracks):
        track_points.append(points[j])
        for c in views:
            pose_keys.append(X(int(c)))
            point_keys.append(L(tid))
            measured.append((u[j, c], v[j, c]))
    measured = np.array(measured) + pixel_sigma * rng.standard_normal((len(measured), 2))
    factors = ProjectionFactors(
        np.array(pose_keys, np.uint64), np.array(point_keys, np.uint64), measured,
        np.full(len(measured), pixel_sigma), CAMERA,
    )
    camera_keys = np.array([X(i) for i in range(n)], np.uint64)
    track_keys = np.array([L(i) for i in range(len(tracks))], np.uint64)
    truth = ProjectionState(R, centers, np.array(track_points))

    # x*: start near the truth, bundle-adjust to convergence with the oldest poses fixed
    fixed = frozenset(int(camera_keys[i]) for i in range(n_fixed))
    start = ProjectionState(
        R, centers + 0.02 * rng.standard_normal(centers.shape) * (np.arange(n) >= n_fixed)[:, None],
        truth.points + 0.05 * rng.standard_normal(truth.points.shape),
    )
    model = ProjectionModel(factors, camera_keys, track_keys, fixed)
    x_star, _, _ = bundle_adjust(model, start, max_iterations=50, min_decrease=1e-13)

    # low-cost GPS errors are time-correlated: one horizontal offset for the few GPS keys
    heading = rng.uniform(0, 2 * np.pi)
    offset = gps_offset * np.array([np.cos(heading), np.sin(heading), 0.0])
    gps = {int(camera_keys[c]): centers[c] + offset for c in range(n - gps_keys, n)}
    problem = FusionProblem._from_arrays(model, x_star, gps)
    return SyntheticWindow(problem, truth, camera_keys, track_keys)
