"""The track on a map: RFC 7946 GeoJSON and GPX 1.1, read back by their libraries."""

import json

import geojson
import gpxpy
import numpy as np
import pytest

from fusion.sequence.geodesy import LocalFrame
from fusion.sequence.maps import EXTENSIONS, geojson_text, gpx_text, tracks

ORIGIN = LocalFrame(49.0110, 8.4240, 115.0)  # Karlsruhe


@pytest.fixture
def lines():
    t = np.arange(0.0, 20.0, 0.5)
    fused = np.column_stack([10.0 * t, 30.0 * np.sin(t / 5.0), 0.1 * t])
    truth = fused + 0.5
    gps_t = np.arange(0.0, 20.0, 1.0)
    gps = np.column_stack([10.0 * gps_t, 30.0 * np.sin(gps_t / 5.0), np.zeros_like(gps_t)])
    gps[3] = np.nan  # a NaN row of the log: left out
    sigma = np.full(len(t), 0.25)
    sigma[:4] = np.nan  # not computed there: null
    statuses = ["init"] * 4 + ["fused"] * (len(t) - 4)
    return tracks(ORIGIN, "eba", t, fused, statuses, sigma, gps_t, gps, truth), fused


def test_the_geojson_is_rfc_7946(lines):
    lines, fused = lines
    text = geojson_text(ORIGIN, lines)
    data = json.loads(text)  # (no NaN: json.loads would refuse nothing, so check the text)
    assert "NaN" not in text and "crs" not in data
    collection = geojson.loads(text)
    assert collection.is_valid and data["type"] == "FeatureCollection"
    assert [f["properties"]["role"] for f in data["features"]] == ["fused", "gps", "truth"]
    for feature in data["features"]:
        assert feature["type"] == "Feature" and feature["geometry"]["type"] == "LineString"
        coordinates = np.array(feature["geometry"]["coordinates"])
        assert coordinates.shape[1] == 3 and len(coordinates) >= 2
        assert np.all(np.abs(coordinates[:, 0] - 8.42) < 0.1) and np.all(np.abs(coordinates[:, 1] - 49.01) < 0.1)  # lon, lat
        assert len(feature["properties"]["times_s"]) == len(coordinates)
    fused_feature, gps_feature, _ = data["features"]
    assert len(gps_feature["geometry"]["coordinates"]) == 19
    assert fused_feature["properties"]["sigma_h_m"][:4] == [None] * 4 and fused_feature["properties"]["sigma_h_m"][4] == 0.25
    assert fused_feature["properties"]["status"][4] == "fused"
    # back to the local frame within 1 mm
    lon, lat, alt = np.array(fused_feature["geometry"]["coordinates"]).T
    np.testing.assert_allclose(ORIGIN.to_local(lat, lon, alt), fused, atol=1e-3)


def test_the_gpx_reads_back(lines):
    lines, fused = lines
    gpx = gpxpy.parse(gpx_text(ORIGIN, lines))
    assert [t.name for t in gpx.tracks] == ["eba", "gps", "ground truth"]
    points = gpx.tracks[0].segments[0].points
    assert len(points) == len(fused)
    assert points[1].time.timestamp() == pytest.approx(0.5)
    local = ORIGIN.to_local([p.latitude for p in points], [p.longitude for p in points], [p.elevation for p in points])
    np.testing.assert_allclose(local, fused, atol=1e-3)
    extensions = {e.tag: e.text for e in points[5].extensions}
    assert extensions == {f"{{{EXTENSIONS}}}status": "fused", f"{{{EXTENSIONS}}}sigma_h_m": "0.2500"}
    assert {e.tag for e in points[0].extensions} == {f"{{{EXTENSIONS}}}status"}  # no sigma where unknown


def test_lat_lon_local_lat_lon_round_trip_within_a_millimetre():
    rng = np.random.default_rng(0)
    lat, lon, alt = 49.0 + rng.uniform(-0.05, 0.05, 100), 8.4 + rng.uniform(-0.05, 0.05, 100), rng.uniform(50, 200, 100)
    back = ORIGIN.to_geodetic(ORIGIN.to_local(lat, lon, alt))
    local = ORIGIN.to_local(*back)
    np.testing.assert_allclose(local, ORIGIN.to_local(lat, lon, alt), atol=1e-3)
    np.testing.assert_allclose(back[0], lat, atol=1e-8)  # 1e-8 degrees is about 1 mm
    np.testing.assert_allclose(back[1], lon, atol=1e-8)
