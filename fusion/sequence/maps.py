"""A run's track on a map: GeoJSON (RFC 7946) and GPX, in WGS 84 through the scenario's local frame.

``geojson_text`` is a FeatureCollection of LineStrings (longitude, latitude, height, the RFC's order):
the fused track, the GPS fixes and, where known, the ground truth at the keyframes; each carries
its points' times (s) in its properties, and the fused track each keyframe's status and, where the
method has one, its horizontal 1-sigma (``sigma_h_m``; null where unknown: JSON has no NaN).
``gpx_text`` is the same as GPX 1.1 tracks (gpxpy), each point's status and sigma in its
extensions. Times in GPX are absolute: a scenario's seconds from the POSIX epoch (a simulated
drive's clock starts at 0, so its GPX reads 1970).
"""

from __future__ import annotations

import datetime as dt
import xml.etree.ElementTree as ET

import geojson
import gpxpy
import gpxpy.gpx
import numpy as np

from ..errors import FusionError
from .geodesy import LocalFrame

EXTENSIONS = "urn:gps-sfm-fusion:gpx:1"  # the namespace of the GPX points' status and sigma


def _coordinates(origin: LocalFrame, xyz: np.ndarray) -> list[list[float]]:
    lat, lon, alt = origin.to_geodetic(xyz)
    return [[float(a), float(b), float(c)] for a, b, c in zip(lon, lat, alt)]


def _finite(values) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in values]


def tracks(origin: LocalFrame, name: str, t: np.ndarray, positions: np.ndarray, statuses: list[str],
           sigma_h: np.ndarray, gps_t: np.ndarray, gps_xyz: np.ndarray, truth: np.ndarray | None) -> list[dict]:
    """The lines of a run: (name, times, local positions, per-point properties) as dicts, only the
    finite points (a GPS log's NaN rows, a dropout, are left out)."""
    out = [{"name": name, "role": "fused", "t": np.asarray(t, float), "xyz": np.asarray(positions, float),
            "status": list(statuses), "sigma_h_m": np.asarray(sigma_h, float)}]
    ok = np.isfinite(gps_t) & np.all(np.isfinite(gps_xyz), axis=1)
    out.append({"name": "gps", "role": "gps", "t": np.asarray(gps_t, float)[ok], "xyz": np.asarray(gps_xyz, float)[ok]})
    if truth is not None:
        out.append({"name": "ground truth", "role": "truth", "t": np.asarray(t, float), "xyz": np.asarray(truth, float)})
    return [line for line in out if len(line["t"]) >= 2]


def geojson_text(origin: LocalFrame, lines: list[dict]) -> str:
    """RFC 7946 FeatureCollection of the ``tracks``."""
    features = []
    for line in lines:
        properties = {"name": line["name"], "role": line["role"], "times_s": _finite(line["t"])}
        if "status" in line:
            properties.update(status=line["status"], sigma_h_m=_finite(line["sigma_h_m"]))
        # 9 decimals of a degree: 0.1 mm (the geojson package's default, 6, is 0.1 m)
        features.append(geojson.Feature(geometry=geojson.LineString(_coordinates(origin, line["xyz"]), precision=9),
                                        properties=properties))
    collection = geojson.FeatureCollection(features)
    if not collection.is_valid:  # (a bug, not a user's error)
        raise FusionError(f"the track is not valid GeoJSON: {collection.errors()}")
    return geojson.dumps(collection, indent=1, allow_nan=False) + "\n"


def gpx_text(origin: LocalFrame, lines: list[dict], creator: str = "gpsfusion") -> str:
    """GPX 1.1 of the ``tracks``: one track each."""
    gpx = gpxpy.gpx.GPX()
    gpx.creator = creator
    gpx.nsmap["fusion"] = EXTENSIONS
    for line in lines:
        track = gpxpy.gpx.GPXTrack(name=line["name"], description=line["role"])
        segment = gpxpy.gpx.GPXTrackSegment()
        lat, lon, alt = origin.to_geodetic(line["xyz"])
        for i, (t, a, b, c) in enumerate(zip(line["t"], lat, lon, alt)):
            point = gpxpy.gpx.GPXTrackPoint(float(a), float(b), elevation=float(c),
                                            time=dt.datetime.fromtimestamp(float(t), dt.timezone.utc))
            if "status" in line:
                status = ET.Element(f"{{{EXTENSIONS}}}status")
                status.text = line["status"][i]
                point.extensions.append(status)
                if np.isfinite(line["sigma_h_m"][i]):
                    sigma = ET.Element(f"{{{EXTENSIONS}}}sigma_h_m")
                    sigma.text = f"{line['sigma_h_m'][i]:.4f}"
                    point.extensions.append(sigma)
            segment.points.append(point)
        track.segments.append(segment)
        gpx.tracks.append(track)
    return gpx.to_xml(version="1.1")
