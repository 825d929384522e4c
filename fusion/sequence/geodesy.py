"""GPS fixes in the local metric frame of the fusion (Sec. 5.2).

WGS84 latitude / longitude / height are converted by pyproj to a local ENU frame (x east, y north,
z up) tangent at an origin, then interpolated linearly to keyframe times ("once the GPS coordinates
are converted to euclidean coordinates in meters, linear interpolation is used to obtain a 3D GPS
location at all times"). Keyframes inside a dropout get no GPS position (NaN), never a guess.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from pyproj import Transformer

from ..errors import InputError


@dataclass(frozen=True)
class LocalFrame:
    """A local ENU frame tangent to the WGS84 ellipsoid at (lat, lon, alt) (degrees, metres)."""

    lat: float
    lon: float
    alt: float = 0.0

    @cached_property
    def _to_local(self) -> Transformer:
        # geodetic -> geocentric (cart) -> topocentric ENU at the origin
        return Transformer.from_pipeline(
            f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
            f"+step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={self.lat!r} +lon_0={self.lon!r} +h_0={self.alt!r}"
        )

    def to_local(self, lat: np.ndarray, lon: np.ndarray, alt: np.ndarray) -> np.ndarray:
        """(n, 3) ENU metres of geodetic points (lon/lat in degrees, ellipsoidal height in metres)."""
        x, y, z = self._to_local.transform(np.asarray(lon, float), np.asarray(lat, float), np.asarray(alt, float))
        return np.column_stack([x, y, z])

    def to_geodetic(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lat, lon, alt) of local ENU points (n, 3)."""
        xyz = np.asarray(xyz, float).reshape(-1, 3)
        lon, lat, alt = self._to_local.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2], direction="INVERSE")
        return np.asarray(lat), np.asarray(lon), np.asarray(alt)

    def as_dict(self) -> dict[str, float]:
        return {"lat": self.lat, "lon": self.lon, "alt": self.alt}


def interpolate_positions(t_fix: np.ndarray, xyz_fix: np.ndarray, t_query: np.ndarray,
                          max_gap: float = 3.0) -> np.ndarray:
    """Linear interpolation of GPS positions to ``t_query`` (Sec. 5.2).

    Fixes must be finite and strictly increasing in time (clean them first: ``clean_fixes``).
    A query outside the fixes' span, or between two fixes more than ``max_gap`` seconds apart
    (a dropout), gets NaN."""
    t_fix = np.asarray(t_fix, float)
    xyz_fix = np.asarray(xyz_fix, float).reshape(-1, 3)
    t_query = np.asarray(t_query, float)
    out = np.full((len(t_query), 3), np.nan)
    if len(t_fix) < 2:
        return out
    if np.any(np.diff(t_fix) <= 0):
        raise InputError("GPS fix times must be strictly increasing")
    i = np.searchsorted(t_fix, t_query, side="right")
    inside = (i > 0) & (i < len(t_fix)) | (t_query == t_fix[-1])
    i = np.clip(i, 1, len(t_fix) - 1)
    t0, t1 = t_fix[i - 1], t_fix[i]
    ok = inside & ((t1 - t0 <= max_gap) | (t_query == t0) | (t_query == t1))
    w = ((t_query - t0) / (t1 - t0))[:, None]
    interp = (1 - w) * xyz_fix[i - 1] + w * xyz_fix[i]
    out[ok] = interp[ok]
    return out


@dataclass(frozen=True)
class CleanedFixes:
    """Fixes usable for interpolation, and what was dropped (counts, for logs and summaries)."""

    t: np.ndarray
    xyz: np.ndarray
    dropped_nan: int
    dropped_duplicate: int
    reordered: bool


def clean_fixes(t: np.ndarray, xyz: np.ndarray) -> CleanedFixes:
    """Drop non-finite fixes and repeated times (first kept), sort by time. Documented fallback for
    logs with NaN, duplicate or out-of-order fixes; callers log the counts."""
    t = np.asarray(t, float)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    finite = np.isfinite(t) & np.all(np.isfinite(xyz), axis=1)
    t, xyz = t[finite], xyz[finite]
    reordered = bool(np.any(np.diff(t) < 0))
    order = np.argsort(t, kind="stable")
    t, xyz = t[order], xyz[order]
    keep = np.r_[True, np.diff(t) > 0] if len(t) else np.zeros(0, bool)
    return CleanedFixes(t[keep], xyz[keep], int((~finite).sum()), int((~keep).sum()), reordered)
