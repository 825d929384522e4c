"""KITTI raw drives: a fixture in exactly that folder format (``kitti_raw.make_kitti_raw``, from the
repository's KITTI-06 frames and poses) read by pykitti into a scenario, and run end to end."""

import json

import numpy as np
import pytest

from benchmarks.cli import main
from benchmarks.datasets import kitti_raw_scenario
from fusion.sequence.trajectory import read_kitti_poses
from kitti_raw import CAMERA_TO_ENU, DATA, make_kitti_raw


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return make_kitti_raw(tmp_path_factory.mktemp("kitti_raw"))


def test_a_kitti_raw_drive_is_read_into_a_scenario(drive):
    scenario, _ = kitti_raw_scenario(drive, seed=1)
    poses = read_kitti_poses(DATA / "poses.txt")
    truth = scenario.groundtruth.positions
    expected = poses.positions[:len(truth)] @ CAMERA_TO_ENU.T
    # the OXTS pose carried back to camera 0 is the KITTI-06 pose (the frame's origin: the first OXTS fix)
    np.testing.assert_allclose(truth - truth[0], expected - expected[0], atol=1e-4)  # (the packets: 12 digits)
    assert scenario.calibration.fx == pytest.approx(707.0912) and scenario.measurements.n_keyframes >= 10
    assert np.all(np.diff(scenario.gps_t) == pytest.approx(1.0))  # the low-cost GPS: 1 Hz, its model's error
    errors = np.linalg.norm(scenario.gps_local()[:, :2] - scenario.groundtruth.position_at(scenario.gps_t)[:, :2], axis=1)
    assert 0.5 < errors.mean() < 15.0
    again, _ = kitti_raw_scenario(drive, seed=1)
    np.testing.assert_array_equal(again.gps_lat, scenario.gps_lat)  # seeded
    rtk, _ = kitti_raw_scenario(drive, gps_noise="none")
    np.testing.assert_allclose(rtk.gps_local(), rtk.groundtruth.positions, atol=1e-4)  # the fixes as they are, at 10 Hz


def test_a_kitti_raw_drive_runs_end_to_end(drive, tmp_path, capsys):
    out = tmp_path / "eba"
    assert main(["run", "--kitti-raw", str(drive), "--method", "eba", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["keyframes"] >= 10 and summary["location_error_gt_m"]["mean"] < 10.0
    for name in ("trajectory.tum", "trajectory.kitti", "trajectory.geojson", "trajectory.gpx", "keyframes.csv",
                 "scenario/scenario.json"):
        assert (out / name).stat().st_size > 0, name
    assert main(["run", "--scenario", str(out / "scenario"), "--method", "gps", "--out", str(tmp_path / "gps")]) == 0


def test_bad_kitti_raw_folders_are_one_line_errors(tmp_path, capsys, drive):
    for argv, message in ((["--kitti-raw", str(tmp_path)], "not a KITTI raw drive folder"),
                          (["--kitti-raw", str(drive), "--gps-noise", "rtk"], "invalid choice")):
        with pytest.raises(SystemExit) if "invalid" in message else _nothing():
            code = main(["run", *argv, "--method", "eba", "--out", str(tmp_path / "o")])
            assert code == 2
        assert message in capsys.readouterr().err
    broken = tmp_path / "2011_09_30" / "2011_09_30_drive_0020_sync"
    broken.mkdir(parents=True)
    assert main(["run", "--kitti-raw", str(broken), "--method", "eba", "--out", str(tmp_path / "o")]) == 2
    assert "unreadable KITTI raw data or calibration" in capsys.readouterr().err


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
