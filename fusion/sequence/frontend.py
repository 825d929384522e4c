"""The image front end of Sec. 5.1: Harris corners matched by correlation, keyframes by match count.

For every image: Harris corners (OpenCV, refined to sub-pixel), each with an 11 x 11 patch. Each image
is matched to the previous one by zero-mean normalised cross-correlation (ZNCC) of the patches of the
corners inside a search region (a disc around the corner), keeping a pair only when each corner is
the other's best (mutual consistency) and the ZNCC is high, then only the pairs consistent with one
essential matrix (RANSAC, OpenCV). Matched corners carry their track id along, so a track is a chain
of matches and its position in a later image is a detected corner, not a drifting template.

Keyframes by match count (Mouragnon et al.): an image becomes a keyframe when the next image shares
fewer than ``min_matches`` tracks with the last keyframe, so keyframes are as far apart as the
matching allows (a stopped car gives none). The tracks shared by two consecutive keyframes are
checked once more by an essential matrix between those two keyframes; a failing track is cut there.

The output is the observation format the SfM reads (``fusion.sfm``): for every keyframe, the track id
and the undistorted pixel position of every corner that belongs to a track seen in two keyframes or
more.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.distance import cdist

from factors.projection import Calibration

from ..errors import FusionError

log = logging.getLogger(__name__)


class FrontEndError(FusionError, ValueError):
    """The images cannot give tracks (unreadable, too few, no texture, no motion)."""


@dataclass(frozen=True)
class FrontEndConfig:
    max_corners: int = 3000
    quality: float = 0.0003  # Harris response relative to the image's best corner
    min_distance: float = 5.0  # px between corners
    harris_k: float = 0.04
    patch: int = 11  # px, side of the correlation window
    search_radius: float = 80.0  # px, around the corner's position in the previous image
    min_zncc: float = 0.75
    ransac_px: float = 1.0  # epipolar distance, px
    min_matches: int = 300  # tracks shared with the last keyframe below which a keyframe is taken
    min_parallax_px: float = 3.0  # median corner motion since the last keyframe (a stopped car: none)


@dataclass(frozen=True)
class Tracks:
    """Observations at the keyframes, sorted by (keyframe, track): the SfM's input."""

    keyframe_frame: np.ndarray  # (n,) index of the image of every keyframe
    obs_keyframe: np.ndarray  # (m,) int32
    obs_track: np.ndarray  # (m,) int64
    obs_uv: np.ndarray  # (m, 2) undistorted pixels
    frames: int
    seconds: float
    image_size: tuple[int, int]  # (width, height) of the images, pixels

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


@dataclass
class _Image:
    uv: np.ndarray  # (c, 2) corners, distorted pixels
    patches: np.ndarray  # (c, patch * patch) zero-mean, unit-norm
    track: np.ndarray  # (c,) track id
    normalized: np.ndarray  # (c, 2) undistorted normalised coordinates


class FrontEnd:
    """Feed images in order (``add``), then ``tracks()``. Observations are undistorted (by the
    calibration's OpenCV distortion) to its pinhole. Every image must have the first one's size."""

    def __init__(self, calibration: Calibration, config: FrontEndConfig = FrontEndConfig(), seed: int = 0):
        self.calibration = calibration
        self.K = calibration.matrix()
        self.distortion = np.asarray(calibration.distortion, float) if calibration.distortion else np.zeros(5)
        self.config = config
        cv2.setRNGSeed(seed)  # OpenCV's RANSAC draws
        self._next_track = 0
        self._previous: _Image | None = None
        self._keyframe: _Image | None = None  # the last keyframe
        self._candidate: tuple[int, _Image] | None = None  # the last image still sharing enough tracks
        self._keyframes: list[tuple[int, _Image]] = []
        self._current: _Image | None = None  # the image being added
        self._frames = 0
        self._seconds = 0.0
        self._image_size: tuple[int, int] | None = None

    # --- per image ---------------------------------------------------------------------------
    def add(self, image: np.ndarray) -> None:
        t0 = time.perf_counter()
        gray = _gray(image)
        size = (int(gray.shape[1]), int(gray.shape[0]))
        if self._image_size is None:
            self._check_principal_point(size)
            self._image_size = size
        elif size != self._image_size:
            raise FrontEndError(f"image {self._frames} is {size[0]}x{size[1]}, the first image "
                                f"{self._image_size[0]}x{self._image_size[1]}: every frame must have one size")
        current = self._detect(gray)
        index = self._frames
        self._current = current
        if self._previous is None:
            self._keyframe_at(index, current)
        else:
            self._match(self._previous, current)
            shared, parallax = self._shared_with_keyframe(current)
            if shared >= self.config.min_matches:
                if parallax >= self.config.min_parallax_px:
                    self._candidate = (index, current)
            else:
                if self._candidate is None:  # even the next image shares too few: a weak link
                    log.warning("image %d shares only %d tracks with keyframe image %d: taken as a keyframe",
                                index, shared, self._keyframes[-1][0])
                    self._keyframe_at(index, current)
                else:
                    self._keyframe_at(*self._candidate)
                    shared, parallax = self._shared_with_keyframe(current)
                    if shared >= self.config.min_matches and parallax >= self.config.min_parallax_px:
                        self._candidate = (index, current)
        self._previous = current
        self._frames += 1
        self._seconds += time.perf_counter() - t0

    def add_all(self, images: Iterable[np.ndarray], progress=None) -> Tracks:
        for i, image in enumerate(images):
            self.add(image)
            if progress is not None:
                progress(i + 1)
        return self.tracks()

    def tracks(self) -> Tracks:
        if self._candidate is not None and self._candidate[0] > self._keyframes[-1][0]:
            self._keyframe_at(*self._candidate)  # the end of the sequence closes the last keyframe
            self._candidate = None
        if len(self._keyframes) < 2:
            raise FrontEndError(f"only {len(self._keyframes)} keyframe(s) from {self._frames} image(s): "
                                "the camera must move (and the images need texture)")
        kf = np.concatenate([np.full(len(img.track), j, np.int32) for j, (_, img) in enumerate(self._keyframes)])
        track = np.concatenate([img.track for _, img in self._keyframes])
        uv = np.concatenate([self._undistort(img.uv) for _, img in self._keyframes])
        _, index, count = np.unique(track, return_inverse=True, return_counts=True)
        keep = count[index] >= 2
        order = np.lexsort((track[keep], kf[keep]))
        _, renumbered = np.unique(track[keep][order], return_inverse=True)
        out = Tracks(np.array([i for i, _ in self._keyframes], np.int64), kf[keep][order],
                     renumbered.astype(np.int64), uv[keep][order], self._frames, self._seconds, self._image_size)
        log.info("front end: %d images, %d keyframes, %d tracks, %d observations, %.1f images/s",
                 out.frames, len(out.keyframe_frame), renumbered.max() + 1, len(out.obs_track),
                 out.frames_per_second)
        return out

    def _check_principal_point(self, size: tuple[int, int]) -> None:
        """A principal point outside the image is a wrong calibration (another camera, or pixels
        given in other units): every projection would be off."""
        c = self.calibration
        if not (0.0 <= c.cx <= size[0] and 0.0 <= c.cy <= size[1]):
            raise FrontEndError(f"the calibration's principal point ({c.cx:g}, {c.cy:g}) lies outside the "
                                f"{size[0]}x{size[1]} images: is it this camera's calibration?")

    # --- steps -------------------------------------------------------------------------------
    def _detect(self, gray: np.ndarray) -> _Image:
        c = self.config
        half = c.patch // 2
        mask = np.zeros_like(gray)
        mask[half + 1:-half - 1, half + 1:-half - 1] = 255
        corners = cv2.goodFeaturesToTrack(gray, c.max_corners, c.quality, c.min_distance, mask=mask,
                                          blockSize=3, useHarrisDetector=True, k=c.harris_k)
        if corners is None:
            corners = np.zeros((0, 1, 2), np.float32)
        if len(corners):
            criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01)
            corners = cv2.cornerSubPix(gray, corners, (3, 3), (-1, -1), criteria)
        uv = corners.reshape(-1, 2).astype(np.float64)
        inside = np.all((uv >= half + 1) & (uv < np.array(gray.shape[::-1]) - half - 1), axis=1)
        uv = uv[inside]
        return _Image(uv, _patches(gray, uv, c.patch), np.full(len(uv), -1, np.int64), self._normalize(uv))

    def _match(self, previous: _Image, current: _Image) -> None:
        """Mutual-best ZNCC pairs inside the search disc, filtered by an essential matrix; matched
        corners continue their track, the others start one."""
        c = self.config
        i, j = _mutual_best(previous, current, c.search_radius, c.min_zncc)
        if len(i) >= 8:
            inlier = self._epipolar_inliers(previous.normalized[i], current.normalized[j])
            i, j = i[inlier], j[inlier]
        else:
            i = j = np.zeros(0, np.int64)
        current.track[j] = previous.track[i]
        fresh = current.track < 0
        current.track[fresh] = self._next_track + np.arange(fresh.sum())
        self._next_track += int(fresh.sum())

    def _shared_with_keyframe(self, current: _Image) -> tuple[int, float]:
        kf = self._keyframe
        common, a, b = np.intersect1d(kf.track, current.track, assume_unique=True, return_indices=True)
        if len(common) == 0:
            return 0, 0.0
        return len(common), float(np.median(np.linalg.norm(kf.uv[a] - current.uv[b], axis=1)))

    def _keyframe_at(self, index: int, image: _Image) -> None:
        if image.track.min(initial=0) < 0:  # the first image: every corner starts a track
            fresh = image.track < 0
            image.track[fresh] = self._next_track + np.arange(fresh.sum())
            self._next_track += int(fresh.sum())
        if self._keyframe is not None:
            # the tracks shared with the previous keyframe, checked by one essential matrix across the
            # whole gap: a chain that drifted onto another corner is cut here
            common, a, b = np.intersect1d(self._keyframe.track, image.track, assume_unique=True, return_indices=True)
            if len(common) >= 8:
                bad = ~self._epipolar_inliers(self._keyframe.normalized[a], image.normalized[b])
                renamed = dict(zip(common[bad], self._next_track + np.arange(bad.sum())))
                self._next_track += int(bad.sum())
                for later in (image, self._current):  # a second pass on the same image finds nothing
                    cut = np.flatnonzero(np.isin(later.track, common[bad]))
                    later.track[cut] = [renamed[t] for t in later.track[cut]]
        image = _Image(image.uv, image.patches, image.track.copy(), image.normalized)
        self._keyframes.append((index, image))
        self._keyframe = image
        self._candidate = None

    # --- geometry ----------------------------------------------------------------------------
    def _normalize(self, uv: np.ndarray) -> np.ndarray:
        if len(uv) == 0:
            return uv.copy()
        return cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.distortion).reshape(-1, 2)

    def _undistort(self, uv: np.ndarray) -> np.ndarray:
        if not np.any(self.distortion):
            return uv
        n = self._normalize(uv)
        return n * np.diag(self.K)[:2] + self.K[:2, 2]

    def _epipolar_inliers(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Pairs consistent with one essential matrix (RANSAC). A still camera or a pure rotation
        defines none: then pairs consistent with one homography (logged)."""
        threshold = self.config.ransac_px / self.K[0, 0]
        if np.median(np.linalg.norm(a - b, axis=1)) > 2 * threshold:
            try:
                E, mask = cv2.findEssentialMat(a, b, np.eye(3), cv2.RANSAC, 0.999, threshold)
                if E is not None and mask is not None:
                    return mask.ravel().astype(bool)
            except cv2.error:
                pass
        log.debug("no essential matrix (still camera or pure rotation): homography check")
        H, mask = cv2.findHomography(a, b, cv2.RANSAC, threshold)
        return np.zeros(len(a), bool) if mask is None else mask.ravel().astype(bool)


def _gray(image: np.ndarray) -> np.ndarray:
    if image is None or image.size == 0:
        raise FrontEndError("empty image")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def _patches(gray: np.ndarray, uv: np.ndarray, size: int) -> np.ndarray:
    """Zero-mean, unit-norm patches (rows), sampled at the sub-pixel corners (bilinear, OpenCV)."""
    if len(uv) == 0:
        return np.zeros((0, size * size))
    half = size // 2
    offsets = np.arange(-half, half + 1, dtype=np.float32)
    du, dv = np.meshgrid(offsets, offsets)
    map_x = (uv[:, 0, None] + du.ravel()[None]).astype(np.float32)
    map_y = (uv[:, 1, None] + dv.ravel()[None]).astype(np.float32)
    values = cv2.remap(gray.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR).astype(np.float64)
    values -= values.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(values, axis=1, keepdims=True)
    return (values / np.maximum(norm, 1e-9)).astype(np.float32)  # a flat patch: ZNCC 0 with all


def _mutual_best(a: _Image, b: _Image, radius: float, min_zncc: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j) where b's corner j is a's corner i's best ZNCC inside the disc and vice versa."""
    if len(a.uv) == 0 or len(b.uv) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # every pair at once (a few thousand corners squared is cheap): ZNCC as one matrix product
    score = a.patches @ b.patches.T
    score[cdist(a.uv, b.uv, "sqeuclidean") > radius * radius] = -np.inf
    best_j = np.argmax(score, axis=1)
    best_i = np.argmax(score, axis=0)
    i = np.flatnonzero((best_i[best_j] == np.arange(len(a.uv))) & (score[np.arange(len(a.uv)), best_j] >= min_zncc))
    return i, best_j[i]
