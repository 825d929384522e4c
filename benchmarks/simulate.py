"""The scenario simulator: a monocular camera and a low-cost GPS on a car in a city (Sec. 5.2).

A drive is a route (straights, sharp turns at junctions, traffic circles, stops at lights) or a given
real trajectory; the scene around it has building facades of varied heights and distances, trees,
ground points and moving vehicles. The camera (640x352, 25 Hz) sees the static and moving points;
a keyframe is taken when the matches with the previous keyframe fall to about 600; tracks longer
than 5 keyframes are split (Sec. 4.3); a small fraction of matches are gross outliers.

What the SfM gets is only what a camera gives: keyframe times and 2D measurements with track ids.
Ground truth (poses at 10 Hz, 3D points, outlier flags) is stored apart, for evaluation.
Every random draw comes from ``numpy.random.Generator``s seeded by ``config.seed``: one independent
stream per component (motion, scene, camera, tracks, GPS, faults; ``SeedSequence.spawn``), so that
changing one component leaves the others' draws as they were.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from factors.projection import Calibration
from fusion import InputError
from fusion.sequence.geodesy import LocalFrame
from fusion.sequence.scenario import Measurements, Scenario, Truth
from fusion.sequence.sfm import MAX_TRACK_VIEWS
from fusion.sequence.trajectory import Trajectory

from .config import dataclass_from_dict, finite_number
from .faults import FaultConfig, corrupt_log, gps_errors_with_faults
from .gps_model import GPSModel, simulate_gps

log = logging.getLogger(__name__)

# The default "paper" route: ~4 km of city driving. ("straight", metres), ("turn", degrees left, radius),
# ("stop", seconds) at the end of the previous piece, ("circle", degrees around, radius): a traffic
# circle entered and left by short right turns (right-hand traffic, counter-clockwise).
PAPER_ROUTE: list[list[Any]] = [
    ["straight", 260], ["stop", 18], ["turn", 90, 9], ["straight", 180], ["turn", -90, 10],
    ["straight", 330], ["stop", 25], ["circle", 140, 18], ["straight", 240], ["turn", 90, 8],
    ["straight", 150], ["stop", 12], ["turn", -90, 9], ["straight", 280], ["turn", -30, 40],
    ["straight", 160], ["stop", 20], ["circle", 230, 16], ["straight", 210], ["turn", 90, 10],
    ["straight", 300], ["stop", 15], ["turn", 90, 9], ["straight", 190], ["turn", -90, 8],
    ["straight", 270], ["stop", 22], ["turn", -90, 10], ["straight", 220], ["turn", 90, 9],
    ["straight", 310], ["stop", 16], ["circle", 140, 20], ["straight", 260], ["turn", -90, 9],
    ["straight", 230],
]


@dataclass(frozen=True)
class CameraConfig:
    fx: float = 420.0
    fy: float = 420.0
    cx: float = 320.0
    cy: float = 176.0
    width: int = 640
    height: int = 352
    frame_rate: float = 25.0
    height_above_ground: float = 1.5  # m; the local frame's origin is the first camera position
    vibration_deg: float = 0.3  # std of the smooth pitch / roll of the car body at full speed

    @property
    def calibration(self) -> Calibration:
        return Calibration(self.fx, self.fy, self.cx, self.cy)


@dataclass(frozen=True)
class MotionConfig:
    max_speed: float = 13.9  # m/s (50 km/h)
    acceleration: float = 1.2  # m/s^2
    deceleration: float = 1.8  # m/s^2
    lateral_acceleration: float = 1.5  # m/s^2, sets the speed in turns


@dataclass(frozen=True)
class SceneConfig:
    facade_density: float = 3.0  # points per m^2 of facade
    setback: tuple[float, float] = (5.5, 16.0)  # m from the road centre
    low_height: tuple[float, float] = (6.0, 12.0)
    high_height: tuple[float, float] = (14.0, 32.0)
    high_fraction: float = 0.4
    building_length: tuple[float, float] = (12.0, 60.0)
    gap_length: tuple[float, float] = (0.0, 10.0)
    tree_spacing: float = 18.0  # m between trees in gaps and along circles
    tree_points: int = 300
    ground_density: float = 0.2  # points per m^2 on the road (markings)
    clearance: float = 4.0  # m: no scene point closer to the path
    junction_extension: float = 35.0  # m: outer facades continued past a sharp turn
    vehicles: int = 25  # moving vehicles (gross outliers for the SfM)
    vehicle_points: int = 14


@dataclass(frozen=True)
class KeyframeConfig:
    matches: int = 600  # a new keyframe when the matches with the previous one fall to this
    search_radius: float = 35.0  # px: correlation search region (matches beyond it are lost)
    max_scale_change: float = 1.35  # depth ratio beyond which correlation fails
    max_view_change: float = 8.0  # degrees between the viewing rays beyond which correlation fails
    min_depth: float = 1.0
    max_depth: float = 80.0
    detection_rate: float = 0.92  # a point is detected in a given image with this probability
    min_parallax: float = 0.75  # degrees: median triangulation angle a keyframe needs (none when stopped)
    min_matches: int = 200  # ... unless the matches fall below this (tracking about to be lost)
    grid: tuple[int, int] = (8, 5)  # detector buckets (columns, rows)
    per_cell: int = 41  # corners kept per bucket
    max_track: int = MAX_TRACK_VIEWS  # Sec. 4.3


@dataclass(frozen=True)
class NoiseConfig:
    pixel_sigma: float = 1.0
    outlier_fraction: float = 0.01  # wrong correlation matches, besides moving vehicles
    outlier_offset: tuple[float, float] = (4.0, 30.0)  # px


@dataclass(frozen=True)
class SimulationConfig:
    seed: int = 2011
    route: list = field(default_factory=lambda: [list(p) for p in PAPER_ROUTE])
    origin: tuple[float, float, float] = (45.7772, 3.0870, 0.0)  # lat, lon, alt of the first camera
    camera: CameraConfig = CameraConfig()
    motion: MotionConfig = MotionConfig()
    scene: SceneConfig = SceneConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    noise: NoiseConfig = NoiseConfig()
    gps: GPSModel = GPSModel()
    faults: FaultConfig = FaultConfig()

    @classmethod
    def from_dict(cls, data: dict) -> "SimulationConfig":
        """Defaults overridden by ``data`` (a parsed TOML config); unknown keys are errors."""
        return dataclass_from_dict(cls, data, "config", {"faults": FaultConfig.from_dict})

    def to_dict(self) -> dict:
        out = _plain(asdict(self))
        out["faults"] = self.faults.to_dict()
        return out


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


# --- the drive -------------------------------------------------------------------------------------
def route_path(route: list, step: float = 0.05) -> tuple[np.ndarray, np.ndarray, list[tuple[float, float]]]:
    """Path samples (x, y, heading) every ``step`` metres from the route, and the stops
    (arclength, seconds)."""
    x = y = heading = 0.0
    xs, ys, hs = [0.0], [0.0], [0.0]
    stops = []

    def arc(angle_deg: float, radius: float):
        nonlocal x, y, heading
        length = abs(np.radians(angle_deg)) * radius
        n = max(1, int(round(length / step)))
        dh = np.radians(angle_deg) / n
        ds = length / n
        for _ in range(n):
            heading += dh / 2
            x += ds * np.cos(heading)
            y += ds * np.sin(heading)
            heading += dh / 2
            xs.append(x)
            ys.append(y)
            hs.append(heading)

    for n, piece in enumerate(route):
        if not isinstance(piece, (list, tuple)) or not piece:
            raise InputError(f"route[{n}]: expected [kind, numbers...], got {piece!r}")
        kind, args = piece[0], [finite_number(a, f"route[{n}]") for a in piece[1:]]
        if kind == "straight" and len(args) == 1 and args[0] > 0:
            count = max(1, int(round(args[0] / step)))
            for _ in range(count):
                x += step * np.cos(heading)
                y += step * np.sin(heading)
                xs.append(x)
                ys.append(y)
                hs.append(heading)
        elif kind == "turn" and len(args) == 2 and args[1] > 0:
            arc(args[0], args[1])
        elif kind == "circle" and len(args) == 2 and args[1] > 0:
            arc(-60.0, 8.0)  # enter to the right
            arc(args[0] + 120.0, args[1])  # around, counter-clockwise
            arc(-60.0, 8.0)  # leave to the right
        elif kind == "stop" and len(args) == 1 and args[0] >= 0:
            stops.append(((len(xs) - 1) * step, args[0]))
        else:
            raise InputError(f"route[{n}]: cannot read {piece!r} (straight L | turn deg radius | "
                             "circle deg radius | stop seconds)")
    return np.column_stack([xs, ys]), np.array(hs), stops


def speed_profile(path_xy: np.ndarray, heading: np.ndarray, stops, motion: MotionConfig,
                  step: float) -> np.ndarray:
    """Time at each path sample: speed limited by max speed, curvature and stops; accelerations
    bounded (forward / backward passes)."""
    n = len(path_xy)
    curvature = np.abs(np.gradient(np.unwrap(heading), step))
    curvature = np.convolve(curvature, np.ones(41) / 41, mode="same")  # 2 m smoothing
    v = np.minimum(motion.max_speed, np.sqrt(motion.lateral_acceleration / np.maximum(curvature, 1e-9)))
    stop_idx = [min(int(round(s / step)), n - 1) for s, _ in stops]
    v[0] = v[-1] = 0.0
    v[stop_idx] = 0.0
    for i in range(1, n):  # acceleration limit
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * motion.acceleration * step))
    for i in range(n - 2, -1, -1):  # deceleration limit
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * motion.deceleration * step))
    v_mid = 0.5 * (v[1:] + v[:-1])
    dt = step / np.maximum(v_mid, 1e-3)
    dt = np.minimum(dt, 2 * np.sqrt(2 * step / min(motion.acceleration, motion.deceleration)))
    t = np.r_[0.0, np.cumsum(dt)]
    for i, (_, dwell) in zip(stop_idx, stops):
        t[i + 1 :] += dwell
    return t


def route_trajectory(config: SimulationConfig, rng: np.random.Generator) -> Trajectory:
    """Camera-rate body poses along the route, with a smooth pitch / roll vibration."""
    step = 0.05
    path, heading, stops = route_path(config.route, step)
    t_path = speed_profile(path, heading, stops, config.motion, step)
    if config.faults.motion.stops:  # a fault: extra long stops, at drive times of the plain drive
        s_path = np.arange(len(path)) * step
        extra = [(float(np.interp(t_stop, t_path, s_path)), dwell) for t_stop, dwell in config.faults.motion.stops]
        t_path = speed_profile(path, heading, sorted(stops + extra), config.motion, step)
    t = np.arange(0.0, t_path[-1], 1.0 / config.camera.frame_rate)
    s = np.interp(t, t_path, np.arange(len(path)) * step)
    xy = np.column_stack([np.interp(s, np.arange(len(path)) * step, path[:, i]) for i in range(2)])
    yaw = np.interp(s, np.arange(len(path)) * step, np.unwrap(heading))
    # road-induced pitch / roll: proportional to the speed (none while stopped)
    speed = np.gradient(s, t)
    vib = _smooth_noise(rng, len(t), config.camera.frame_rate, np.radians(config.camera.vibration_deg))
    vib *= (speed / config.motion.max_speed)[:, None]
    rotations = Rotation.from_euler("zyx", np.column_stack([yaw, vib[:, 0], vib[:, 1]]))
    return Trajectory(t, np.column_stack([xy, np.zeros(len(t))]), rotations)


def _smooth_noise(rng, n: int, rate: float, sigma: float) -> np.ndarray:
    """Two channels of low-pass (about 1 s) Gaussian noise of std sigma."""
    raw = rng.standard_normal((n + 200, 2))
    # math.exp, not np.exp: numpy's vectorised exp differs in the last bits by CPU (AVX-512 or not),
    # and a world must be the same bytes on every machine
    kernel = np.array([math.exp(-0.5 * (i / (0.5 * rate)) ** 2) for i in range(-100, 101)])
    smooth = np.stack([np.convolve(raw[:, i], kernel, mode="same") for i in range(2)], 1)[100:-100]
    return sigma * smooth / max(smooth.std(), 1e-12)


# --- the scene -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scene:
    points: np.ndarray  # (n, 3) static points
    normals: np.ndarray  # (n, 3) facing direction (0 for points seen from everywhere)
    arclength: np.ndarray  # (n,) path arclength they were generated at (for visibility queries)
    strength: np.ndarray  # (n,) corner response: the detector keeps the strongest per image cell


def make_scene(trajectory: Trajectory, cfg: SceneConfig, ground_z: float, rng: np.random.Generator) -> Scene:
    """Facades on both sides of the path, trees in the gaps, sparse ground points."""
    p = trajectory.positions
    keep = np.r_[True, np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) > 1e-6]
    p = p[keep]
    # the scene goes on 100 m beyond both ends of the drive
    if len(p) >= 2:
        d0 = (p[0] - p[min(10, len(p) - 1)])[:2]
        d1 = (p[-1] - p[max(len(p) - 11, 0)])[:2]
        d0, d1 = d0 / max(np.linalg.norm(d0), 1e-9), d1 / max(np.linalg.norm(d1), 1e-9)
        ext = np.arange(100.0, 0.0, -2.0)[:, None]
        before = np.column_stack([p[0, :2] + ext * d0, np.full(len(ext), p[0, 2])])
        after = np.column_stack([p[-1, :2] + ext[::-1] * d1, np.full(len(ext), p[-1, 2])])
        p = np.concatenate([before, p, after])
    s_start = 100.0 if len(p) >= 2 else 0.0  # arclength of the first camera
    seg = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    s_path = np.r_[0.0, np.cumsum(seg)]
    grid = np.arange(0.0, s_path[-1], 0.5)
    xy = np.column_stack([np.interp(grid, s_path, p[:, i]) for i in range(2)])
    tangent = np.gradient(xy, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    left = np.column_stack([-tangent[:, 1], tangent[:, 0]])

    pts, normals, arcs = [], [], []
    for side in (1.0, -1.0):
        s = float(rng.uniform(0, 10))
        while s < grid[-1]:
            length = rng.uniform(*cfg.building_length)
            setback = rng.uniform(*cfg.setback)
            tall = rng.random() < cfg.high_fraction
            height = rng.uniform(*(cfg.high_height if tall else cfg.low_height))
            i0, i1 = np.searchsorted(grid, [s, min(s + length, grid[-1])])
            if i1 - i0 >= 2:
                # the facade is the path offset by the setback; sample it by its own length (longer on
                # the outside of a turn), and not where the offset folds (inside of a sharp turn)
                wall = xy[i0:i1] + side * setback * left[i0:i1]
                seg = np.linalg.norm(np.diff(wall, axis=0), axis=1)
                seg[seg > 2.0] = 0.0  # folded
                if seg.sum() > 0:
                    count = rng.poisson(cfg.facade_density * seg.sum() * height)
                    k = i0 + rng.choice(len(seg), count, p=seg / seg.sum()) + rng.random(count)
                    k0 = np.minimum(k.astype(int), len(grid) - 2)
                    w = (k - k0)[:, None]
                    base = (1 - w) * (xy[k0] + side * setback * left[k0]) + w * (xy[k0 + 1] + side * setback * left[k0 + 1])
                    z = ground_z + rng.uniform(0.0, height, count)
                    pts.append(np.column_stack([base, z]))
                    normals.append(np.column_stack([-side * left[k0], np.zeros(count)]))
                    arcs.append(grid[k0])
            s += length
            gap = rng.uniform(*cfg.gap_length)
            # trees in the gap
            for g in np.arange(s + cfg.tree_spacing / 2, s + gap, cfg.tree_spacing):
                if g < grid[-1]:
                    pts_t, arc_t = _tree(xy, left, grid, g, side * rng.uniform(4.0, 7.0), ground_z, cfg, rng)
                    pts.append(pts_t)
                    normals.append(np.zeros_like(pts_t))
                    arcs.append(arc_t)
            s += gap
    # junctions: at a sharp turn the buildings across the junction face the arriving car. The outer
    # facades of the streets before and after the turn are extended past the corner (a T-junction's
    # far side), instead of the rounded offset of the path alone
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    lag = 30  # samples: 15 m before and after
    for i in _turn_centres(heading, lag, np.radians(60.0)):
        i_in, i_out = max(i - lag, 0), min(i + lag, len(grid) - 1)
        turn_left = heading[i_out] > heading[i_in]
        for k_, direction in ((i_out, -tangent[i_out]), (i_in, tangent[i_in])):
            outer = -left[k_] if turn_left else left[k_]
            setback = rng.uniform(*cfg.setback)
            height = rng.uniform(*cfg.high_height if rng.random() < cfg.high_fraction else cfg.low_height)
            length = cfg.junction_extension
            count = rng.poisson(cfg.facade_density * length * height)
            u = rng.uniform(0.0, length, count)
            base = xy[k_] + setback * outer + u[:, None] * direction
            pts.append(np.column_stack([base, ground_z + rng.uniform(0.0, height, count)]))
            normals.append(np.tile(np.r_[-outer, 0.0], (count, 1)))
            arcs.append(np.full(count, grid[i]))
    # ground points (road markings, kerbs)
    count = rng.poisson(cfg.ground_density * grid[-1] * 10.0)
    k = rng.integers(0, len(grid), count)
    ground = np.column_stack([xy[k] + rng.uniform(-5.0, 5.0, (count, 1)) * left[k], np.full(count, ground_z)])
    pts.append(ground)
    normals.append(np.tile([0.0, 0.0, 1.0], (count, 1)))
    arcs.append(grid[k])

    points, normals, arcs = np.concatenate(pts), np.concatenate(normals), np.concatenate(arcs)
    # keep the road clear: nothing closer than `clearance` to the path, horizontally
    tree = cKDTree(xy)
    dist, _ = tree.query(points[:, :2])
    clear = (dist >= cfg.clearance) | (points[:, 2] <= ground_z + 1e-9)
    order = np.argsort(arcs[clear], kind="stable")
    n = int(clear.sum())
    return Scene(points[clear][order], normals[clear][order], arcs[clear][order] - s_start, rng.random(n))


def _turn_centres(heading: np.ndarray, lag: int, min_turn: float) -> list[int]:
    """Indices of the sharp turns: heading change over +-lag samples above min_turn, one per turn."""
    change = np.abs(heading[2 * lag :] - heading[: -2 * lag]) if len(heading) > 2 * lag else np.zeros(0)
    centres, i = [], 0
    while i < len(change):
        if change[i] > min_turn:
            j = i
            while j < len(change) and change[j] > min_turn:
                j += 1
            centres.append(lag + (i + j) // 2)
            i = j
        else:
            i += 1
    return centres


def _tree(xy, left, grid, s, offset, ground_z, cfg, rng):
    i = min(np.searchsorted(grid, s), len(grid) - 1)
    centre = np.r_[xy[i] + offset * left[i], ground_z + rng.uniform(3.5, 5.5)]
    d = rng.standard_normal((cfg.tree_points, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return centre + rng.uniform(1.5, 3.0) * d * rng.uniform(0.7, 1.0, (cfg.tree_points, 1)), np.full(cfg.tree_points, grid[i])


# --- the camera ------------------------------------------------------------------------------------
@dataclass
class View:
    """What one image sees: point ids (sorted), pixels and depths."""

    ids: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    ray: np.ndarray  # unit viewing directions, world frame


class Camera3D:
    """Projects the static scene and the moving vehicles into the frames of a trajectory."""

    def __init__(self, trajectory: Trajectory, scene: Scene, config: SimulationConfig, rng: np.random.Generator):
        self.trajectory = trajectory
        self.scene = scene
        self.cfg = config
        self.R = trajectory.camera_rotations
        self.C = trajectory.positions
        self.rng = rng
        p = trajectory.positions
        self.s_frame = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))]
        self._vehicles = self._make_vehicles()
        self.n_static = len(scene.points)
        strength = scene.strength
        if self._vehicles is not None:
            strength = np.concatenate([strength, rng.random(len(self._vehicles[3].reshape(-1, 3)))])
        # every point's rank by decreasing strength, ties by id: the detector's order within a cell
        # is then one integer sort per image (a lexsort of the float strengths was a quarter of view)
        self._strength_rank = np.empty(len(strength), np.int64)
        self._strength_rank[np.argsort(-strength, kind="stable")] = np.arange(len(strength))

    def _make_vehicles(self):
        cfg = self.cfg.scene
        if cfg.vehicles == 0:
            return None
        rng = self.rng
        total = self.s_frame[-1]
        start = rng.uniform(0.0, total, cfg.vehicles)
        speed = rng.uniform(4.0, 12.0, cfg.vehicles) * rng.choice([1.0, -1.0], cfg.vehicles)
        lane = np.where(speed > 0, rng.uniform(-0.5, 0.5, cfg.vehicles), rng.uniform(-4.0, -3.0, cfg.vehicles))
        shape = rng.uniform([-2.0, -0.9, 0.0], [2.0, 0.9, 1.5], (cfg.vehicles, cfg.vehicle_points, 3))
        return start, speed, lane, shape

    def vehicle_points(self, t: float) -> np.ndarray:
        """(n_vehicles * vehicle_points, 3) world positions of the vehicle points at time t."""
        start, speed, lane, shape = self._vehicles
        s_path, p = self.s_frame, self.C
        s = np.clip(start + speed * t, 0.0, s_path[-1])
        xy = np.column_stack([np.interp(s, s_path, p[:, i]) for i in range(2)])
        ahead = np.column_stack([np.interp(np.minimum(s + 1.0, s_path[-1]), s_path, p[:, i]) for i in range(2)])
        fwd = ahead - xy
        fwd /= np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-9)
        left = np.column_stack([-fwd[:, 1], fwd[:, 0]])
        ground = -self.cfg.camera.height_above_ground
        world = (xy[:, None, :] + shape[:, :, :1] * fwd[:, None, :] + (shape[:, :, 1:2] + lane[:, None, None]) * left[:, None, :])
        return np.concatenate([world, ground + shape[:, :, 2:]], axis=2).reshape(-1, 3)

    def view(self, frame: int) -> View:
        kc = self.cfg.keyframes
        cam = self.cfg.camera
        s = self.s_frame[frame]
        # candidates: points generated within [s - 80, s + max_depth + 20] m of path (80 m back: in a
        # turn or a traffic circle, what was generated behind is still in view)
        lo, hi = np.searchsorted(self.scene.arclength, [s - 80.0, s + kc.max_depth + 20.0])
        pts = self.scene.points[lo:hi]
        nrm = self.scene.normals[lo:hi]
        ids = np.arange(lo, hi)
        if self._vehicles is not None:
            vp = self.vehicle_points(self.trajectory.t[frame])
            pts = np.concatenate([pts, vp])
            nrm = np.concatenate([nrm, np.zeros_like(vp)])
            ids = np.concatenate([ids, self.n_static + np.arange(len(vp))])
        d = pts - self.C[frame]
        q = d @ self.R[frame]
        z = q[:, 2]
        zs = np.where(z > 0, z, 1.0)
        u = cam.fx * q[:, 0] / zs + cam.cx
        v = cam.fy * q[:, 1] / zs + cam.cy
        facing = np.einsum("ij,ij->i", nrm, -d) >= 0.0
        ok = (z > kc.min_depth) & (z < kc.max_depth) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & facing
        rate = kc.detection_rate
        for start, duration, low in self.cfg.faults.motion.few_matches:  # a fault: poor texture
            if start <= self.trajectory.t[frame] < start + duration:
                rate = low
        ok &= self.rng.random(len(ids)) < rate
        # the detector: at most `per_cell` corners in each cell of a grid over the image, the
        # strongest ones (bucketing: features spread over the image, as a real front end's)
        idx = np.flatnonzero(ok)
        cw, ch = cam.width / kc.grid[0], cam.height / kc.grid[1]
        cell = (u[idx] // cw).astype(int) + kc.grid[0] * (v[idx] // ch).astype(int)
        order = np.argsort(cell * len(self._strength_rank) + self._strength_rank[ids[idx]])  # unique keys
        cell_sorted = cell[order]
        first = np.searchsorted(cell_sorted, cell_sorted)  # start of each one's cell
        rank = np.arange(len(order)) - first
        idx = np.sort(idx[order[rank < kc.per_cell]])
        ray = d[idx] / np.linalg.norm(d[idx], axis=1, keepdims=True)
        return View(ids[idx], np.column_stack([u[idx], v[idx]]), z[idx], ray)


def matched(a: View, b: View, cfg: KeyframeConfig) -> tuple[np.ndarray, np.ndarray]:
    """Indices into a and b of the points matched between two views: seen in both, within the
    search region (around the predicted global motion), with a scale and viewpoint change that
    correlation of image patches can follow."""
    _, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
    # the matcher predicts the global image motion (rotation in turns): the search region is
    # centred on the median displacement
    d = b.uv[ib] - a.uv[ia]
    disp = np.linalg.norm(d - np.median(d, axis=0), axis=1) if len(d) else np.zeros(0)
    ratio = a.depth[ia] / b.depth[ib]
    cos_view = np.einsum("ij,ij->i", a.ray[ia], b.ray[ib])  # the patch's perspective change
    ok = ((disp < cfg.search_radius) & (ratio < cfg.max_scale_change) & (ratio > 1.0 / cfg.max_scale_change)
          & (cos_view > np.cos(np.radians(cfg.max_view_change))))
    return ia[ok], ib[ok]


def select_keyframes(camera: Camera3D, progress=None) -> tuple[list[int], list[View]]:
    """A new keyframe when the matches with the previous keyframe fall to ``cfg.matches`` (Sec. 5.2):
    the last frame that still has that many becomes the keyframe. A frame whose matches have a median
    triangulation angle below ``cfg.min_parallax`` is no keyframe (stopped, or turning slowly: no
    baseline), unless its matches fall below ``cfg.min_matches``."""
    cfg = camera.cfg.keyframes
    n = len(camera.trajectory)
    frames = [0]
    views = [camera.view(0)]
    candidate = None  # (frame, view): the last frame with enough matches
    f = 1
    while f < n:
        v = camera.view(f)
        ia, ib = matched(views[-1], v, cfg)
        # baseline: the median angle between the viewing rays of the matches (rotation-free); a
        # keyframe needs some, unless tracking is about to be lost
        cos = np.einsum("ij,ij->i", views[-1].ray[ia], v.ray[ib]) if len(ia) else np.zeros(1)
        parallax = np.degrees(np.arccos(np.clip(np.median(cos), -1.0, 1.0)))
        moved = parallax >= cfg.min_parallax or len(ia) < cfg.min_matches
        if len(ia) < cfg.matches and moved:
            if candidate is not None:
                frames.append(candidate[0])
                views.append(candidate[1])
                candidate = None
                continue  # test this frame again, against the new keyframe
            frames.append(f)
            views.append(v)
        elif moved:
            candidate = (f, v)
        if progress is not None:
            progress(f)
        f += 1
    if candidate is not None:
        frames.append(candidate[0])
        views.append(candidate[1])
    return frames, views


def build_tracks(views: list[View], cfg: KeyframeConfig, noise: NoiseConfig, rng: np.random.Generator):
    """Observations (keyframe, track, uv) from matches between consecutive keyframes; a track longer
    than ``cfg.max_track`` views is split into disjoint tracks (Sec. 4.3), at keyframes staggered by
    point; pixel noise and wrong
    matches added. Returns the observation arrays, the wrong-match flags and, per track, the scene
    point id it follows."""
    obs_kf, obs_track, obs_view = [], [], []  # obs_view: (keyframe, index in its view)
    track_point: list[int] = []
    current: dict[int, tuple[int, int]] = {}  # point id -> (track id, views so far)
    for j in range(1, len(views)):
        ia, ib = matched(views[j - 1], views[j], cfg)
        nxt: dict[int, tuple[int, int]] = {}
        for a, b in zip(ia.tolist(), ib.tolist()):
            pid = int(views[j].ids[b])
            track, length = current.get(pid, (None, 0))
            if track is None:  # a new track: keyframes j-1 and j
                track, length = len(track_point), 1
                track_point.append(pid)
                obs_kf.append(j - 1)
                obs_track.append(track)
                obs_view.append(a)
            elif length >= cfg.max_track or (j + pid) % cfg.max_track == 0:
                # split: the next track starts at keyframe j. The cut keyframes depend on the point
                # (a phase), so that points seen together are not all cut at once (which would leave
                # a keyframe with no reconstructed point to estimate its pose from)
                track, length = len(track_point), 0
                track_point.append(pid)
            obs_kf.append(j)
            obs_track.append(track)
            obs_view.append(b)
            nxt[pid] = (track, length + 1)
        current = nxt
    obs_kf = np.array(obs_kf, np.int32)
    obs_track = np.array(obs_track, np.int64)
    obs_view = np.array(obs_view, np.int64)
    # drop tracks left with a single view by a split
    counts = np.bincount(obs_track, minlength=len(track_point))
    keep = counts[obs_track] >= 2
    used = np.flatnonzero(counts >= 2)
    renumber = np.full(len(track_point), -1, np.int64)
    renumber[used] = np.arange(len(used))
    obs_kf, obs_track, obs_view = obs_kf[keep], renumber[obs_track[keep]], obs_view[keep]
    track_point = np.array(track_point, np.int64)[used]
    order = np.lexsort((obs_track, obs_kf))
    obs_kf, obs_track, obs_view = obs_kf[order], obs_track[order], obs_view[order]
    bounds = np.searchsorted(obs_kf, np.arange(len(views) + 1))
    uv = np.concatenate([views[k].uv[obs_view[bounds[k] : bounds[k + 1]]] for k in range(len(views))])
    uv = uv + noise.pixel_sigma * rng.standard_normal(uv.shape)
    wrong = rng.random(len(uv)) < noise.outlier_fraction
    angle = rng.uniform(0, 2 * np.pi, wrong.sum())
    radius = rng.uniform(*noise.outlier_offset, wrong.sum())
    uv[wrong] += np.column_stack([np.cos(angle), np.sin(angle)]) * radius[:, None]
    return obs_kf, obs_track, uv, wrong, track_point


# --- everything ------------------------------------------------------------------------------------
def simulate(config: SimulationConfig, trajectory: Trajectory | None = None, gps_fixes=None,
             progress=None) -> Scenario:
    """A scenario from the config: along ``config.route``, or along a given ``trajectory`` (body
    poses in the local frame at any rate). ``gps_fixes`` (t, xyz) replaces the simulated GPS (a real
    receiver's log)."""
    # one independent stream per component: changing the scene does not change the GPS, and so on
    rng_motion, rng_scene, rng_camera, rng_tracks, rng_gps, rng_faults = (
        np.random.default_rng(s) for s in np.random.SeedSequence(config.seed).spawn(6))
    cam = config.camera
    if trajectory is None:
        trajectory = route_trajectory(config, rng_motion)
    else:
        t = np.arange(trajectory.t[0], trajectory.t[-1], 1.0 / cam.frame_rate)
        trajectory = trajectory.at(t)
        trajectory = Trajectory(trajectory.t - trajectory.t[0], trajectory.positions, trajectory.rotations)
    if len(trajectory) < 3 or trajectory.length() < 1.0:
        raise InputError("trajectory too short: less than 1 m or 3 frames")
    scene = make_scene(trajectory, config.scene, -cam.height_above_ground, rng_scene)
    camera = Camera3D(trajectory, scene, config, rng_camera)
    frames, views = select_keyframes(camera, progress)
    if len(frames) < 3:
        raise InputError(f"trajectory too short to select keyframes: {len(frames)} keyframe(s)")
    obs_kf, obs_track, obs_uv, outlier, track_point = build_tracks(views, config.keyframes, config.noise, rng_tracks)

    # ground truth apart: static points per track (NaN for moving vehicles)
    static = track_point < camera.n_static
    truth_points = np.full((len(track_point), 3), np.nan)
    truth_points[static] = scene.points[track_point[static]]

    if gps_fixes is None:
        fixes = simulate_gps(config.gps, trajectory.t[-1], trajectory.position_at, rng_gps)
        gps_t, gps_xyz = fixes.t, fixes.xyz
        extra, keep = gps_errors_with_faults(config.faults.gps, gps_t, rng_faults)
        gps_t, gps_xyz = gps_t[keep], (gps_xyz + extra)[keep]
    else:
        gps_t, gps_xyz = gps_fixes

    frame = LocalFrame(*config.origin)
    lat, lon, alt = frame.to_geodetic(gps_xyz)
    if not config.gps.three_d and gps_fixes is None:
        alt = np.zeros_like(alt)
    gps_t, lat, lon, alt = corrupt_log(config.faults.gps, gps_t, lat, lon, alt, rng_faults)
    ground_truth = trajectory.at(np.arange(0.0, trajectory.t[-1], 0.1))  # 10 Hz
    measurements = Measurements(
        keyframe_time=trajectory.t[np.array(frames)], keyframe_frame=np.array(frames, np.int64),
        obs_keyframe=obs_kf, obs_track=obs_track, obs_uv=obs_uv,
    )
    keyframe_poses = trajectory.at(measurements.keyframe_time)
    return Scenario(
        calibration=cam.calibration, image_size=(cam.width, cam.height), frame_rate=cam.frame_rate,
        origin=frame, config=config.to_dict(), seed=config.seed, measurements=measurements,
        groundtruth=ground_truth, gps_t=gps_t, gps_lat=lat, gps_lon=lon, gps_alt=alt,
        truth=Truth(truth_points, outlier, keyframe_poses.positions, keyframe_poses.rotations.as_quat()),
    )
