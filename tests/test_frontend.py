"""The image front end (Harris + ZNCC, Sec. 5.1) on real KITTI frames and on a rendered sequence, and
the user-input path (calibration, GPS logs, frames) of ``gpsfusion run --images``."""

from __future__ import annotations

import datetime as dt
import shutil

import cv2
import numpy as np
import pandas as pd
import pytest

from benchmarks.cli import main
from benchmarks.datasets import data_root
from factors import Calibration
from fusion import InputError
from fusion.sequence.frontend import FrontEnd, FrontEndConfig, FrontEndError
from fusion.sequence.geodesy import LocalFrame
from fusion.sequence.inputs import open_frames, read_calibration, read_gps_log
from fusion.sequence.trajectory import read_kitti_poses, read_tum

KITTI06 = data_root() / "kitti06_images"
K_KITTI = np.array([[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1]])


def pinhole(K: np.ndarray) -> Calibration:
    return Calibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def epipolar_px(tracks, R, c, K) -> list[np.ndarray]:
    """For every pair of consecutive keyframes, the distance (px) of each shared observation to the
    epipolar line of the true relative pose (camera-to-world R, centres c, at the keyframes)."""
    out = []
    Kinv = np.linalg.inv(K)
    for j in range(len(tracks.keyframe_frame) - 1):
        a, b = tracks.obs_keyframe == j, tracks.obs_keyframe == j + 1
        common, ia, ib = np.intersect1d(tracks.obs_track[a], tracks.obs_track[b], return_indices=True)
        xa = np.c_[tracks.obs_uv[a][ia], np.ones(len(ia))] @ Kinv.T
        xb = np.c_[tracks.obs_uv[b][ib], np.ones(len(ib))] @ Kinv.T
        Ra, Rb = R[j], R[j + 1]
        t = Rb.T @ (c[j] - c[j + 1])
        E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ (Rb.T @ Ra)
        lines = xa @ E.T  # lines in image b (normalised)
        d = np.abs(np.sum(lines * xb, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
        out.append(d * K[0, 0])
    return out


# --- a rendered sequence -------------------------------------------------------------------------
def render_corridor(n: int = 14, step: float = 0.25, size=(320, 240), f: float = 260.0, seed: int = 0):
    """Frames of a camera driving down a textured corridor (walls at x = +-3 m, ground 1.5 m below),
    ray-cast in numpy; returns images, K, camera-to-world rotations and centres."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (512, 512)).astype(np.float32), (0, 0), 2.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    w, h = size
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(w) + 0.0, np.arange(h) + 0.0)
    rays = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], axis=-1)
    images, Rs, cs = [], [], []
    for i in range(n):
        yaw = 0.02 * np.sin(i / 3.0)
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        c = np.array([0.3 * np.sin(i / 5.0), 0.0, step * i])
        d = rays @ R.T
        wall_x = np.where(d[..., 0] > 0, 3.0, -3.0)
        t_wall = np.divide(wall_x - c[0], d[..., 0], out=np.full(u.shape, 1e3), where=np.abs(d[..., 0]) > 1e-9)
        t_ground = np.divide(1.5 - c[1], d[..., 1], out=np.full(u.shape, np.inf), where=d[..., 1] > 1e-9)
        ground = t_ground < t_wall
        t = np.where(ground, t_ground, t_wall)
        p = c + t[..., None] * d
        s, r = np.where(ground, p[..., 0], p[..., 2]), np.where(ground, p[..., 2], p[..., 1])
        scale = 60.0  # texture pixels per metre
        image = cv2.remap(texture, (s * scale).astype(np.float32), (r * scale).astype(np.float32),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        image = np.where(ground, 0.6 * image + 40, image)
        images.append(np.clip(image, 0, 255).astype(np.uint8))
        Rs.append(R)
        cs.append(c)
    return images, K, np.array(Rs), np.array(cs)


def test_rendered_sequence_matches_follow_the_true_geometry():
    images, K, R, c = render_corridor()
    tracks = FrontEnd(pinhole(K), config=FrontEndConfig(min_matches=150, search_radius=40)).add_all(images)
    kf = tracks.keyframe_frame
    assert 3 <= len(kf) < len(images)  # keyframes by match count: fewer than the frames
    errors = np.concatenate(epipolar_px(tracks, R[kf], c[kf], K))
    assert len(errors) > 150 * (len(kf) - 1)
    assert np.median(errors) < 0.3 and np.mean(errors < 1.5) > 0.97
    # the output format the SfM reads: sorted by (keyframe, track), every track seen twice or more
    key = tracks.obs_keyframe.astype(np.int64) * (tracks.obs_track.max() + 1) + tracks.obs_track
    assert np.all(np.diff(key) > 0)
    assert np.bincount(tracks.obs_track).min() >= 2


def test_a_still_camera_gives_a_clear_error():
    images, K, _, _ = render_corridor(n=2)
    with pytest.raises(FrontEndError, match="camera must move"):
        FrontEnd(pinhole(K)).add_all([images[0]] * 6)


def test_a_video_file_is_read_like_a_directory(tmp_path):
    images, _, _, _ = render_corridor(n=5)
    path = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, images[0].shape[::-1], False)
    for image in images:
        writer.write(image)
    writer.release()
    frames = open_frames(path)
    assert frames.count == 5 and frames.fps == pytest.approx(10.0)
    read = list(frames)
    assert len(read) == 5 and np.abs(cv2.cvtColor(read[2], cv2.COLOR_BGR2GRAY).astype(float) - images[2]).mean() < 4


# --- real KITTI-06 frames ------------------------------------------------------------------------
def test_real_kitti_frames_give_the_ground_truth_relative_motion():
    """The relative pose of consecutive keyframes from the matches (essential matrix) against the
    KITTI ground truth. KITTI's poses are not pixel-exact over 0.3 s: OpenCV's own LK tracker on the
    same frames disagrees with them by 0.2-0.4 degrees in rotation too, hence the tolerances."""
    files = sorted((KITTI06 / "image_l").glob("*.png"))[:8]
    tracks = FrontEnd(pinhole(K_KITTI)).add_all(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files)
    P = np.loadtxt(KITTI06 / "poses.txt").reshape(-1, 3, 4)[tracks.keyframe_frame]
    assert len(tracks.keyframe_frame) >= 3
    for j in range(len(tracks.keyframe_frame) - 1):
        a, b = tracks.obs_keyframe == j, tracks.obs_keyframe == j + 1
        _, ia, ib = np.intersect1d(tracks.obs_track[a], tracks.obs_track[b], return_indices=True)
        ua, ub = tracks.obs_uv[a][ia], tracks.obs_uv[b][ib]
        assert len(ua) >= 250  # shared tracks between consecutive keyframes
        E, mask = cv2.findEssentialMat(ua, ub, K_KITTI, cv2.RANSAC, 0.999, 1.0)
        assert mask.mean() > 0.85  # the matches are already consistent with one motion
        _, R, t, _ = cv2.recoverPose(E, ua, ub, K_KITTI, mask=mask)
        R_true = P[j + 1, :, :3].T @ P[j, :, :3]
        t_true = P[j + 1, :, :3].T @ (P[j, :, 3] - P[j + 1, :, 3])
        assert np.degrees(np.linalg.norm(cv2.Rodrigues(R @ R_true.T)[0])) < 0.6
        assert np.degrees(np.arccos(t.ravel() @ t_true / np.linalg.norm(t_true))) < 2.0


# --- user input ----------------------------------------------------------------------------------
def test_calibration_files(tmp_path):
    good = tmp_path / "cam.toml"
    good.write_text("fx = 700\nfy = 701\ncx = 600\ncy = 180\ndistortion = [-0.1, 0.01, 0, 0]\n")
    cal = read_calibration(good)
    assert cal.matrix()[1, 1] == 701 and cal.distortion == (-0.1, 0.01, 0.0, 0.0)
    if KITTI06.is_dir():
        assert read_calibration(KITTI06 / "calib.txt").fx == pytest.approx(707.0912)
    missing = tmp_path / "missing.toml"
    missing.write_text("fx = 700\nfy = 700\ncx = 600\n")
    with pytest.raises(InputError, match=r"missing\.toml: calibration is missing field\(s\) cy"):
        read_calibration(missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("fx = -1\nfy = 700\ncx = 600\ncy = 1\n")
    with pytest.raises(InputError, match="positive"):
        read_calibration(bad)


def _fixes(n=5):
    origin = LocalFrame(49.0, 8.4, 100.0)
    xyz = np.c_[np.arange(n) * 10.0, np.arange(n) * 2.0, np.zeros(n)]
    lat, lon, alt = origin.to_geodetic(xyz)
    t0 = dt.datetime(2026, 5, 17, 12, 0, 0, tzinfo=dt.timezone.utc)
    return [(t0 + dt.timedelta(seconds=i), lat[i], lon[i], alt[i]) for i in range(n)]


def _nmea(body: str) -> str:
    checksum = 0
    for ch in body:
        checksum ^= ord(ch)
    return f"${body}*{checksum:02X}"


def _dm(value: float, degree_digits: int) -> str:
    d = int(abs(value))
    return f"{d:0{degree_digits}d}{(abs(value) - d) * 60:07.4f}"


def test_nmea_and_gpx_logs_give_the_same_fixes(tmp_path):
    fixes = _fixes()
    lines = []
    for stamp, lat, lon, alt in fixes:
        hms = stamp.strftime("%H%M%S.00")
        lines.append(_nmea(f"GPRMC,{hms},A,{_dm(lat, 2)},N,{_dm(lon, 3)},E,0.0,0.0,{stamp:%d%m%y},,"))
        lines.append(_nmea(f"GPGGA,{hms},{_dm(lat, 2)},N,{_dm(lon, 3)},E,1,08,0.9,{alt:.1f},M,47.0,M,,"))
    lines.insert(3, "$GPGGA,garbage*00")
    nmea = tmp_path / "log.nmea"
    nmea.write_text("\n".join(lines) + "\n")
    gpx = tmp_path / "log.gpx"
    points = "".join(f'<trkpt lat="{lat:.9f}" lon="{lon:.9f}"><ele>{alt:.2f}</ele>'
                     f'<time>{stamp:%Y-%m-%dT%H:%M:%SZ}</time></trkpt>' for stamp, lat, lon, alt in fixes)
    gpx.write_text('<?xml version="1.0"?><gpx version="1.1" creator="test" xmlns="http://www.topografix.com/GPX/1/1">'
                   f"<trk><trkseg>{points}</trkseg></trk></gpx>")
    a, b = read_gps_log(nmea, "nmea"), read_gps_log(gpx, "gpx")
    expected_t = np.array([s.timestamp() for s, *_ in fixes])
    for frame in (a, b):
        assert len(frame) == 5
        np.testing.assert_allclose(frame["t"], expected_t, atol=1e-6)
        np.testing.assert_allclose(frame["lat"], [f[1] for f in fixes], atol=2e-7)  # NMEA keeps 1e-4 minutes
        np.testing.assert_allclose(frame["lon"], [f[2] for f in fixes], atol=2e-7)
    csv = tmp_path / "log.csv"
    csv.write_text("t,lat,lon\n0,49.0,8.4\n1,49.0001,8.4\n")
    assert read_gps_log(csv, "csv")["alt"].tolist() == [0.0, 0.0]
    empty = tmp_path / "empty.gpx"
    empty.write_text('<?xml version="1.0"?><gpx version="1.1" creator="t"><trk><trkseg></trkseg></trk></gpx>')
    with pytest.raises(InputError, match="no GPS fix"):
        read_gps_log(empty, "gpx")
    with pytest.raises(InputError, match="not a GPX file"):
        read_gps_log(nmea, "gpx")


def test_run_on_user_images_end_to_end(tmp_path, capsys):
    images = tmp_path / "frames"
    images.mkdir()
    for f in sorted((KITTI06 / "image_l").glob("*.png"))[:30]:
        shutil.copy(f, images / f.name)
    gt = read_kitti_poses(KITTI06 / "poses.txt")
    origin = LocalFrame(49.011, 8.424, 115.0)
    t_gps = np.arange(0.0, 3.01, 0.5)
    lat, lon, alt = origin.to_geodetic(gt.position_at(t_gps) + np.array([1.5, -1.0, 0.0]))
    gps = tmp_path / "gps.csv"
    pd.DataFrame({"t": t_gps + 1000.0, "lat": lat, "lon": lon, "alt": alt}).to_csv(gps, index=False)
    calib = tmp_path / "cam.toml"
    calib.write_text("fx = 707.0912\nfy = 707.0912\ncx = 601.8873\ncy = 183.1104\n")
    out = tmp_path / "out"
    argv = ["run", "--images", str(images), "--calib", str(calib), "--gps", str(gps), "--fps", "10",
            "--start-time", "1000", "--method", "eba", "--out", str(out)]
    assert main(argv) == 0
    for name in ("trajectory.tum", "trajectory.kitti", "keyframes.csv", "summary.json", "trajectory_latlon.csv",
                 "topview.png", "scenario/measurements.npz"):
        assert (out / name).is_file(), name
    trajectory, latlon = read_tum(out / "trajectory.tum"), pd.read_csv(out / "trajectory_latlon.csv")
    back = LocalFrame(float(lat[0]), float(lon[0]), 0.0).to_local(latlon["lat"], latlon["lon"], latlon["alt"])
    np.testing.assert_allclose(back, trajectory.positions, atol=1e-3)
    # the fused trajectory follows the (biased) GPS: within a few metres of it over ~35 m of driving
    rows = pd.read_csv(out / "keyframes.csv")
    assert rows["status"].eq("fused").sum() >= 3 and rows["error_gps_m"].mean() < 3.0
    assert np.all(np.isfinite(trajectory.positions))
    capsys.readouterr()
    # bad input: one line each, non-zero exit
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "000000.png").write_bytes(b"\x89PNG not really")
    cases = {
        "unreadable image": (["--images", str(junk)], "000000.png: unreadable image"),
        "no fix in the span": (["--images", str(images), "--start-time", "5000"], "no GPS fix inside the frames' time span"),
        "no calibration": (["--images", str(images), "--calib", str(tmp_path / "x.toml")], "no such calibration file"),
    }
    no_cy = tmp_path / "no_cy.toml"
    no_cy.write_text("fx = 707.0912\nfy = 707.0912\ncx = 601.8873\n")
    cases["calibration field"] = (["--images", str(images), "--calib", str(no_cy)], "missing field(s) cy")
    for name, (extra, message) in cases.items():
        base = {"--calib": str(calib), "--gps": str(gps), "--fps": "10", "--start-time": "1000",
                "--method": "eba", "--out": str(tmp_path / name.replace(" ", "_"))}
        for i in range(0, len(extra), 2):
            base[extra[i]] = extra[i + 1]
        code = main(["run", *[x for kv in base.items() for x in kv]])
        err = capsys.readouterr().err.strip()
        assert code == 2 and message in err and "\n" not in err, (name, err)
