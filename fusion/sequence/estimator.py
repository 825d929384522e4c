"""What a method of the benchmark is: an ``Estimator`` fed one ``Keyframe`` at a time, answering with a
``KeyframeReport`` (a row of keyframes.csv) whose ``KeyframeStatus`` says what happened to it. The
fusion pipeline, the GPS alone, the baselines and a plug-in method all implement it
(docs/methods.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np


class KeyframeStatus(str, Enum):
    """What happened to a keyframe (the ``status`` column of keyframes.csv)."""

    INIT = "init"  # buffered while the SfM initialises by two-view geometry
    SFM = "sfm"  # posed by the SfM, nothing fused (SfM alone, or not yet registered in the GPS frame)
    REGISTERED = "registered"  # the map was registered in the GPS frame at this keyframe (Sec. 5.1)
    FUSED = "fused"  # a fusion BA moved the keyframe towards its GPS, with e < e_t
    REJECTED = "rejected"  # the fusion BA's output was discarded (UBA: e >= e_t): x* kept
    NO_GPS = "no-gps"  # no GPS fix near the keyframe (a dropout): plain local BA
    GPS_OUTLIER = "gps-outlier"  # the GPS gate refused the fix (a multipath jump): not fused
    FUSION_FAILED = "fusion-failed"  # the fusion problem was degenerate: x* kept
    FAILED = "failed"  # the SfM could not pose the keyframe: it keeps its predecessor's pose
    MAP_RESET = "map-reset"  # GPS and fused SfM disagreed for too long: the map is rebuilt
    RECOVERED = "recovered"  # (iSAM2) an update failed and the smoother was rebuilt without some points
    GPS = "gps"  # (GPS alone) a fix at this keyframe
    GPS_GAP = "gps-gap"  # (GPS alone) inside a dropout: interpolated across it

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Keyframe:
    """What the camera (and the interpolated GPS) gives at one keyframe."""

    index: int
    time: float
    tracks: np.ndarray  # (m,) track ids
    uv: np.ndarray  # (m, 2) pixels
    gps: np.ndarray | None = None  # (3,) GPS position in the local frame at this time; None: no fix
    # the GPS fixes received since the previous keyframe (its time excluded, this one's included):
    # (m, 4) rows of time and local position; each fix of the log is given once, to one keyframe
    fixes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))


@dataclass
class KeyframeReport:
    """One row of keyframes.csv."""

    index: int
    time: float
    status: KeyframeStatus
    pose_predicted: bool = False  # P3P failed: the constant-velocity pose, refined by the local BA
    rms: float = float("nan")  # RMS reprojection error (px) of the fusion window at this keyframe
    alpha: float = float("nan")  # EBA's alpha
    accepted: bool = False
    iterations: int = 0
    rejected_steps: int = 0  # of those iterations, the trials not kept (e rose, or beyond e_t)
    gps_distance: float = float("nan")  # ||c(x*)||: SfM prediction to GPS before fusion (m)
    sigma_h: float = float("nan")  # 1-sigma horizontal position uncertainty under the image error (m)
    seconds: float = 0.0
    stages: dict[str, float] = field(default_factory=dict)  # seconds per stage


@runtime_checkable
class Estimator(Protocol):
    """A method: fed the keyframes in order, asked for positions (docs/methods.md).

    Required: ``name``, ``add_keyframe`` and ``positions``. Optional, each read only if present
    (``run_sequence``): ``rotations()`` ((n, 3, 3) camera-to-world, or None), ``registrations``
    (the map's registrations in the GPS frame, for summary.json), ``finish()`` (called once after
    the last keyframe: a final pass), ``has_final_pass`` (True: ``finish()`` changes the estimate,
    and the one before it is kept as well), ``final_map()`` (an ``SfMMap`` for the image-side
    figures), ``update_seconds`` (a smoother's time per update) and ``final_pass`` (what a final pass
    did)."""

    name: str

    def add_keyframe(self, keyframe: Keyframe) -> KeyframeReport: ...

    def positions(self) -> np.ndarray:
        """(n, 3) current positions of every keyframe added so far (local ENU frame)."""
        ...


REQUIRED = ("add_keyframe", "positions")  # what an object must have to be an Estimator
