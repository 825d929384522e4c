"""Bad files: every loader and config gives one line naming the file and the problem, exit 2,
no traceback. Property-based: random bytes never raise anything but InputError."""

import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmarks.cli import main
from benchmarks.simulate import SimulationConfig, simulate
from fusion import InputError
from fusion.sequence.inputs import read_calibration, read_gps_log
from fusion.sequence.scenario import read_gps_csv, write_scenario
from fusion.sequence.trajectory import read_kitti_poses, read_tum

JUNK = bytes(range(256)) * 4
TUM_CORPUS = {
    "empty": b"", "binary": JUNK, "truncated": b"0 1 2 3 0 0 0 1\n0.1 1 2", "wrong_columns": b"0 1 2 3\n",
    "text": b"t x y z qx qy qz qw\nzero one two three 0 0 0 1\n", "nan": b"0 nan 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n",
    "huge": b"0 1e300 0 0 0 0 0 1\n0.1 2e300 0 0 0 0 0 1\n", "not_unit_quaternion": b"0 0 0 0 1 1 1 1\n1 1 0 0 1 1 1 1\n",
    "time_backwards": b"1 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n",
}
GPS_CORPUS = {
    "empty": b"", "binary": JUNK, "header_only": b"t,lat,lon,alt\n", "wrong_columns": b"time,x,y\n0,1,2\n",
    "radians_or_metres": b"t,lat,lon,alt\n0,4500.1,300.2,0\n1,4500.2,300.3,0\n",
    "text_values": b"t,lat,lon,alt\n0,north,east,0\n", "huge_altitude": b"t,lat,lon,alt\n0,45,3,1e12\n",
    "infinite": b"t,lat,lon,alt\n0,inf,3,0\n",
}
CONFIG_CORPUS = {
    "not_toml": b"[camera\nfx = 1", "binary": JUNK, "unknown_key": b"speed_of_light = 3\n",
    "wrong_type": b"[camera]\nfx = 'wide'\n", "bad_route": b"route = [['zigzag', 3]]\n",
    "bad_tuple": b"[scene]\nsetback = [1]\n", "nan": b"[camera]\nfx = nan\n",
}
FAULTS_CORPUS = {"unknown_table": b"[sky]\nx = 1\n", "bad_dropout": b"[gps]\ndropouts = [[1]]\n",
                 "negative": b"[gps]\nnan_fixes = -3\n", "negative_duration": b"[gps]\ndropouts = [[10, -5]]\n"}
KITTI_CORPUS = {"empty": b"", "binary": JUNK, "eleven": b"1 0 0 0 0 1 0 0 0 0 1\n", "text": b"a b c\n"}
CALIBRATION_CORPUS = {
    "empty": b"", "binary": JUNK, "missing_cy": b"fx = 700\nfy = 700\ncx = 600\n", "text_value": b"fx = 'wide'\nfy = 1\ncx = 1\ncy = 1\n",
    "negative_f": b"fx = -700\nfy = 700\ncx = 600\ncy = 180\n", "nan": b"fx = nan\nfy = 700\ncx = 600\ncy = 180\n",
    "distortion_3": b"fx = 700\nfy = 700\ncx = 600\ncy = 180\ndistortion = [0.1, 0, 0]\n",
    "kitti_short": b"P0: 700 0 600\n",
}
USER_GPS_CORPUS = {  # (suffix, content)
    "nmea_binary": (".nmea", JUNK), "nmea_no_date": (".nmea", b"$GPGGA,120000.00,4900.0000,N,00824.0000,E,1,08,0.9,100.0,M,47.0,M,,*5C\n"),
    "nmea_garbage": (".nmea", b"$GPGGA,garbage*00\n$GPRMC,,,*00\n"), "gpx_binary": (".gpx", JUNK),
    "gpx_truncated": (".gpx", b"<?xml version='1.0'?><gpx version='1.1'><trk><trkseg><trkpt lat="),
    "gpx_no_times": (".gpx", b"<?xml version='1.0'?><gpx version='1.1' creator='t'><trk><trkseg>"
                             b"<trkpt lat='49' lon='8.4'></trkpt></trkseg></trk></gpx>"),
    "csv_units": (".csv", b"t,lat,lon\n0,4900.1,840.2\n"),
}


def one_line_error(capsys, argv, name) -> str:
    assert main(argv) == 2, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0] and name in err[0], err[0]
    return err[0]


@pytest.mark.parametrize("case", sorted(TUM_CORPUS))
def test_trajectory_files(tmp_path, capsys, case):
    path = tmp_path / f"{case}.tum"
    path.write_bytes(TUM_CORPUS[case])
    one_line_error(capsys, ["simulate", "--trajectory", str(path), "--out", str(tmp_path / "o")], path.name)


@pytest.mark.parametrize("case", sorted(KITTI_CORPUS))
def test_kitti_files(tmp_path, capsys, case):
    path = tmp_path / f"{case}.txt"
    path.write_bytes(KITTI_CORPUS[case])
    one_line_error(capsys, ["simulate", "--trajectory", str(path), "--trajectory-format", "kitti",
                            "--out", str(tmp_path / "o")], path.name)


@pytest.mark.parametrize("case", sorted(GPS_CORPUS))
def test_latlon_tracks(tmp_path, capsys, case):
    path = tmp_path / f"{case}.csv"
    path.write_bytes(GPS_CORPUS[case])
    one_line_error(capsys, ["simulate", "--trajectory", str(path), "--trajectory-format", "latlon",
                            "--out", str(tmp_path / "o")], path.name)


@pytest.mark.parametrize("case", sorted(CONFIG_CORPUS))
def test_simulation_configs(tmp_path, capsys, case):
    path = tmp_path / f"{case}.toml"
    path.write_bytes(CONFIG_CORPUS[case])
    one_line_error(capsys, ["simulate", "--config", str(path), "--out", str(tmp_path / "o")], path.name)


@pytest.mark.parametrize("case", sorted(FAULTS_CORPUS))
def test_fault_configs(tmp_path, capsys, case):
    path = tmp_path / f"{case}.toml"
    path.write_bytes(FAULTS_CORPUS[case])
    one_line_error(capsys, ["simulate", "--faults", str(path), "--out", str(tmp_path / "o")], path.name)


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    import cv2

    directory = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(directory / f"{i:06d}.png"), rng.integers(0, 255, (48, 64), dtype=np.uint8))
    return directory


def _images_argv(frames, calib, gps, out, *extra):
    return ["run", "--images", str(frames), "--calib", str(calib), "--gps", str(gps), "--fps", "10",
            "--start-time", "0", "--method", "eba", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def good_calib_and_gps(tmp_path_factory):
    directory = tmp_path_factory.mktemp("user")
    (directory / "cam.toml").write_text("fx = 50\nfy = 50\ncx = 32\ncy = 24\n")
    (directory / "gps.csv").write_text("t,lat,lon\n0,49.0,8.4\n1,49.0001,8.4\n")
    return directory / "cam.toml", directory / "gps.csv"


@pytest.mark.parametrize("case", sorted(CALIBRATION_CORPUS))
def test_calibration_files(frames_dir, good_calib_and_gps, tmp_path, capsys, case):
    path = tmp_path / f"{case}.toml"
    path.write_bytes(CALIBRATION_CORPUS[case])
    one_line_error(capsys, _images_argv(frames_dir, path, good_calib_and_gps[1], tmp_path / "o"), path.name)


@pytest.mark.parametrize("case", sorted(USER_GPS_CORPUS))
def test_user_gps_logs(frames_dir, good_calib_and_gps, tmp_path, capsys, case):
    suffix, content = USER_GPS_CORPUS[case]
    path = tmp_path / f"{case}{suffix}"
    path.write_bytes(content)
    one_line_error(capsys, _images_argv(frames_dir, good_calib_and_gps[0], path, tmp_path / "o"), path.name)


def test_bad_frames(good_calib_and_gps, tmp_path, capsys):
    calib, gps = good_calib_and_gps
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(capsys, _images_argv(empty, calib, gps, tmp_path / "o"), "empty: no images")
    video = tmp_path / "drive.mp4"
    video.write_bytes(JUNK)
    one_line_error(capsys, _images_argv(video, calib, gps, tmp_path / "o"), "drive.mp4: not a readable video")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "000000.png").write_bytes(JUNK)
    one_line_error(capsys, _images_argv(junk, calib, gps, tmp_path / "o"), "000000.png: unreadable image")


def test_a_frame_of_another_size(frames_dir, good_calib_and_gps, tmp_path, capsys):
    import cv2

    mixed = tmp_path / "mixed"
    shutil.copytree(frames_dir, mixed)
    cv2.imwrite(str(mixed / "000001.png"), np.zeros((20, 60), np.uint8))
    calib, gps = good_calib_and_gps
    line = one_line_error(capsys, _images_argv(mixed, calib, gps, tmp_path / "o"), "image 1 is 60x20")
    assert "64x48" in line


def test_a_principal_point_outside_the_image(frames_dir, good_calib_and_gps, tmp_path, capsys):
    calib = tmp_path / "far.toml"
    calib.write_text("fx = 50\nfy = 50\ncx = 99999\ncy = 24\n")
    one_line_error(capsys, _images_argv(frames_dir, calib, good_calib_and_gps[1], tmp_path / "o"),
                   "principal point (99999, 24) lies outside the 64x48 images")


@pytest.mark.parametrize("fps", ["-5", "0"])
def test_a_frame_rate_that_is_not_positive(frames_dir, good_calib_and_gps, tmp_path, capsys, fps):
    calib, gps = good_calib_and_gps
    argv = _images_argv(frames_dir, calib, gps, tmp_path / "o")
    argv[argv.index("--fps") + 1] = fps
    one_line_error(capsys, argv, "the frame rate must be positive")


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory):
    directory = tmp_path_factory.mktemp("good")
    write_scenario(directory, simulate(SimulationConfig.from_dict(
        {"route": [["straight", 40]], "scene": {"vehicles": 0}})))
    return directory


SCENARIO_CORPUS = {
    "scenario.json": [b"", JUNK, b"{\"camera\": {}}", b"[1, 2]"],
    "measurements.npz": [b"", JUNK, b"PK\x03\x04truncated"],
    "gps.csv": [b"", b"t,lat\n0,1\n", JUNK],
    "groundtruth.tum": [b"", b"0 1 2\n", JUNK],
}


@pytest.mark.parametrize("name, n", [(k, i) for k, v in SCENARIO_CORPUS.items() for i in range(len(v))])
def test_scenario_directory_files(scenario_dir, tmp_path, capsys, name, n):
    broken = tmp_path / "broken"
    shutil.copytree(scenario_dir, broken)
    (broken / name).write_bytes(SCENARIO_CORPUS[name][n])
    one_line_error(capsys, ["run", "--scenario", str(broken), "--method", "gps", "--out", str(tmp_path / "o")], name)


def test_missing_scenario_and_bad_k(scenario_dir, tmp_path, capsys):
    one_line_error(capsys, ["run", "--scenario", str(tmp_path / "nope"), "--method", "eba", "--out", str(tmp_path / "o")],
                   "nope")
    one_line_error(capsys, ["run", "--scenario", str(scenario_dir), "--method", "eba", "--k", "1",
                            "--out", str(tmp_path / "o")], "--k")
    one_line_error(capsys, ["run", "--scenario", str(scenario_dir), "--method", "eba", "--registration-distance",
                            "-5", "--out", str(tmp_path / "o")], "--registration-distance")


def test_gps_log_outside_the_drive(scenario_dir, tmp_path, capsys):
    moved = tmp_path / "moved"
    shutil.copytree(scenario_dir, moved)
    text = (moved / "gps.csv").read_text().splitlines()
    shifted = [text[0]] + [",".join([str(float(r.split(",")[0]) + 1e5)] + r.split(",")[1:]) for r in text[1:]]
    (moved / "gps.csv").write_text("\n".join(shifted) + "\n")
    one_line_error(capsys, ["run", "--scenario", str(moved), "--method", "eba", "--out", str(tmp_path / "o")],
                   "no fix inside")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400) | st.text(alphabet="0123456789 .,-e+\nnaif", max_size=400).map(str.encode)
       | st.text(alphabet="$GPRMCGA,*0123456789.NSEW\n", max_size=300).map(str.encode)
       | st.text(alphabet="<>/=\"' gpxtrkseglaonime0123456789.-:TZ", max_size=300).map(str.encode))
def test_loaders_only_raise_input_errors(tmp_path, data):
    path = tmp_path / "f"
    path.write_bytes(data)
    loaders = (read_tum, read_kitti_poses, read_gps_csv, read_calibration,
               lambda p: read_gps_log(p, "nmea"), lambda p: read_gps_log(p, "gpx"))
    for loader in loaders:
        try:
            loader(path)
        except InputError:
            pass


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_interrupted_run_leaves_a_consistent_resumable_directory(scenario_dir, tmp_path, capsys, monkeypatch, sig):
    """A real signal, sent to this process once the run is 5 keyframes in (deterministic): the run
    stops between two keyframes, exit 130, nothing written; the same command then completes."""
    import os
    import signal

    import fusion.sequence.run as sequence_run

    real_keyframes = sequence_run.keyframes

    def signalling(scenario, gps):
        for kf in real_keyframes(scenario, gps):
            if kf.index == 5:
                os.kill(os.getpid(), getattr(signal, sig))
            yield kf

    out = tmp_path / "out"
    argv = ["run", "--scenario", str(scenario_dir), "--method", "eba", "--out", str(out)]
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        monkeypatch.setattr(sequence_run, "keyframes", signalling)
        assert main(argv) == 130
        err = capsys.readouterr().err
        assert "interrupted" in err and "Traceback" not in err
        assert not (out / "summary.json").exists() and not list(out.glob("*.tmp*"))
        monkeypatch.setattr(sequence_run, "keyframes", real_keyframes)
        assert main(argv) == 0  # and it resumes
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert (out / "summary.json").exists()
