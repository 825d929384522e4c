"""Registration of the SfM result in the GPS frame (Sec. 5.1).

"First we select times t0 = 0 and t1 such that the distance between the two GPS positions is
greater than 10 meters. Then we define the vertical direction in the SfM result assuming that both
x-axis and motion of the camera are horizontal between t0 and t1. Now three points are defined in
both coordinate systems (SfM and GPS) and a similarity transformation is estimated from these points."
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import FusionError

log = logging.getLogger(__name__)


class RegistrationError(FusionError):
    """The SfM result cannot be registered (degenerate motion, missing GPS)."""


@dataclass(frozen=True)
class Similarity:
    """x -> scale * R x + t."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(x) @ self.R.T + self.t

    def after(self, first: "Similarity") -> "Similarity":
        """This similarity applied after ``first``."""
        return Similarity(self.scale * first.scale, self.R @ first.R, self.apply(first.t))

    def inverse(self) -> "Similarity":
        return Similarity(1.0 / self.scale, self.R.T, -self.R.T @ self.t / self.scale)


def similarity_from_points(a: np.ndarray, b: np.ndarray) -> Similarity:
    """The least-squares similarity mapping points a onto b (Umeyama 1991; rotation by scipy's
    Kabsch solver). At least three non-collinear points."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 3 or np.linalg.matrix_rank(a - a.mean(0), tol=1e-9 * max(np.abs(a).max(), 1.0)) < 2:
        raise RegistrationError("a similarity needs three non-collinear points")
    ac, bc = a - a.mean(0), b - b.mean(0)
    rotation, _ = Rotation.align_vectors(bc, ac)
    R = rotation.as_matrix()
    scale = float(np.sum(bc * (ac @ R.T)) / np.sum(ac * ac))
    if not scale > 0:
        raise RegistrationError("degenerate point configuration (non-positive scale)")
    return Similarity(scale, R, b.mean(0) - scale * R @ a.mean(0))


def register(sfm_centres: np.ndarray, sfm_rotations: np.ndarray, gps: np.ndarray) -> Similarity:
    """Similarity from the SfM frame to the GPS frame over keyframes t0 = first .. t1 = last.

    ``sfm_centres`` (n, 3) and ``sfm_rotations`` (n, 3, 3, camera-to-world, camera x right, y down)
    of the keyframes between t0 and t1; ``gps`` (n, 3) their GPS positions. The SfM vertical is the
    direction orthogonal to the camera x-axes and to the motion, both assumed horizontal; the three
    points are the positions at t0 and t1 and a point above t0 (at the t0-t1 distance)."""
    motion = sfm_centres[-1] - sfm_centres[0]
    x_axes = sfm_rotations[:, :, 0]
    x_mean = x_axes.mean(axis=0)
    up = np.cross(x_mean, motion)  # right x forward = up (camera x right, y down, z forward)
    norm = np.linalg.norm(up)
    if norm < 1e-9 * max(np.linalg.norm(motion), 1e-12) or np.linalg.norm(motion) == 0:
        raise RegistrationError("no motion, or motion along the camera x-axis: vertical undefined")
    up /= norm
    if up @ -sfm_rotations[:, :, 1].mean(axis=0) < 0:  # the cameras' -y is roughly up
        up = -up
    d_sfm = np.linalg.norm(motion)
    d_gps = np.linalg.norm(gps[-1] - gps[0])
    if d_gps <= 0:
        raise RegistrationError("the GPS did not move between t0 and t1")
    a = np.array([sfm_centres[0], sfm_centres[-1], sfm_centres[0] + d_sfm * up])
    b = np.array([gps[0], gps[-1], gps[0] + d_gps * np.array([0.0, 0.0, 1.0])])
    return similarity_from_points(a, b)


def fit_heading_scale(sfm_centres: np.ndarray, gps: np.ndarray, with_scale: bool = True) -> Similarity:
    """The least-squares similarity (``with_scale=False``: rigid motion) from points a to points b
    whose rotation is about the vertical only: it refits the heading, scale and position of a
    registration made over a short baseline and keeps its vertical (a 2D GPS has no altitude to tell
    it); the vertical offset is the mean one.

    Written by hand because it is the 2D case of Umeyama (1991) in closed form (yaw = atan2 of the
    summed cross and dot products), which also holds for a straight, collinear path, where a 3D
    solver leaves the roll about the path free."""
    a, b = np.asarray(sfm_centres, float), np.asarray(gps, float)
    if len(a) < 2 or not np.ptp(a[:, :2], axis=0).any():
        raise RegistrationError("no horizontal motion to fit a heading to")
    ac, bc = a[:, :2] - a[:, :2].mean(0), b[:, :2] - b[:, :2].mean(0)
    spread = float(np.sum(ac * ac))
    cross = float(np.sum(ac[:, 0] * bc[:, 1] - ac[:, 1] * bc[:, 0]))
    dot = float(np.sum(ac * bc))
    yaw = np.arctan2(cross, dot)
    scale = np.hypot(cross, dot) / spread if with_scale else 1.0
    R = Rotation.from_euler("z", yaw).as_matrix()
    return Similarity(float(scale), R, b.mean(0) - scale * R @ a.mean(0))


class Registration:
    """The current map in the GPS frame (Sec. 5.1), kept by the pipeline and the baselines' front end.

    ``try_register`` registers the map at t1, the first keyframe whose GPS is more than
    ``registration_distance`` from that of t0 (the map's first posed keyframe with a fix).
    ``refit`` re-fits heading, scale and position to every GPS position since t0 once the GPS is
    ``refit_distance`` from t0 (0: never). ``restart`` forgets the registration after the map was
    lost: the new map, whose keyframes and points start at ``segment``, is registered again.
    ``events`` records each registration and refit (summary.json)."""

    def __init__(self, registration_distance: float, refit_distance: float):
        self.registration_distance, self.refit_distance = registration_distance, refit_distance
        self.similarity: Similarity | None = None  # SfM frame -> GPS frame, None until registered
        self.segment = (0, 0)  # first keyframe and first point of the map being registered
        self.events: list[dict] = []
        self._t0: int | None = None  # t0 of the registration, until it is refit

    @property
    def registered(self) -> bool:
        return self.similarity is not None

    @property
    def awaiting_refit(self) -> bool:
        return self._t0 is not None

    def try_register(self, sfm, gps: list[np.ndarray | None], j: int) -> bool:
        """Register the map at keyframe j if the GPS has moved far enough; True if it did."""
        first, _ = self.segment
        posed = sfm.map.posed
        have = [i for i, g in enumerate(gps) if g is not None and posed[i] and i >= first]
        if not have:
            return False
        t0 = have[0]
        far = [i for i in have if np.linalg.norm(gps[i][:2] - gps[t0][:2]) > self.registration_distance]
        if not far:
            return False
        t1 = far[0]
        span = np.arange(t0, t1 + 1)
        span = span[posed[span]]
        try:
            similarity = register(sfm.map.t[span], sfm.map.R[span], np.array([gps[t0], gps[t1]])[[0] * (len(span) - 1) + [1]])
        except RegistrationError as exc:
            log.warning("registration postponed: %s", exc)
            return False
        sfm.apply_similarity(similarity, *self.segment)
        self.similarity = similarity
        self._t0 = t0 if self.refit_distance > 0 else None
        self.events.append({"event": "registered", "keyframe": j, "t0": t0, "t1": t1, "scale": similarity.scale})
        times = sfm.map.times
        log.info("registered at keyframe %d (t0 = %.2f s, t1 = %.2f s): scale %.3f", j, times[t0], times[t1],
                 similarity.scale)
        return True

    def refit(self, sfm, gps: list[np.ndarray | None], j: int, gated: set[int]) -> bool:
        """Once the GPS is ``refit_distance`` from t0, heading, scale and position of the map are
        re-fitted to every GPS position since t0 that the gate accepted (the vertical is kept);
        True if it was (the caller's offsets to the GPS were in the old frame).

        The paper's t1 (GPS "greater than 10 meters" away) gives a registration whose heading and
        scale are off by the GPS error over ~10 m: a low-cost GPS moves 1.3-4.6 m per axis in 2-6 s
        (the real phone GPS of comma2k19), i.e. 10-25 degrees over 10 m. The local fusion, whose
        older keyframes are fixed, needs hundreds of keyframes to bend such an error away; one
        similarity (no change to any reprojection error) removes it at once. The paper names this
        as future work ("improvement to initialize the visual reconstruction in the GPS
        coordinate system", Sec. 6)."""
        t0 = self._t0
        if gps[j] is None or np.linalg.norm(gps[j][:2] - gps[t0][:2]) <= self.refit_distance:
            return False
        posed = sfm.map.posed
        span = [i for i in range(t0, j + 1) if gps[i] is not None and posed[i] and i not in gated]
        try:
            refit = fit_heading_scale(sfm.map.t[span], np.array([gps[i] for i in span]))
        except RegistrationError as exc:
            log.warning("registration not refit: %s", exc)
            return False
        sfm.apply_similarity(refit, *self.segment)
        self.similarity = refit.after(self.similarity)
        self._t0 = None
        heading = float(np.degrees(np.arctan2(refit.R[1, 0], refit.R[0, 0])))
        self.events.append({"event": "refit", "keyframe": j, "gps_positions": len(span), "heading_deg": heading,
                            "scale": refit.scale})
        log.info("keyframe %d: registration refit over %d GPS positions: heading %+.2f deg, scale x %.3f", j,
                 len(span), heading, refit.scale)
        return True

    def restart(self, segment: tuple[int, int]) -> None:
        """The map was lost: the new one, from keyframe ``segment[0]`` and point ``segment[1]`` on, is
        registered again."""
        self.similarity, self._t0 = None, None
        self.segment = segment
