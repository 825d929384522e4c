"""Scenarios: determinism, the GPS model's statistics, exact projections, geodesy, loaders, bad input."""

import hashlib

import numpy as np
import pytest

from benchmarks.cli import main
from benchmarks.simulate import SimulationConfig, simulate
from benchmarks.summary import gps_errors
from fusion.sequence.geodesy import LocalFrame
from fusion.sequence.scenario import read_scenario, write_scenario

SHORT = {"route": [["straight", 90], ["turn", 90, 9], ["straight", 50]], "scene": {"vehicles": 4}}


def digest(directory):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.iterdir())}


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    directory = tmp_path_factory.mktemp("short")
    scenario = simulate(SimulationConfig.from_dict(SHORT))
    write_scenario(directory, scenario)
    return scenario, directory


def test_same_seed_same_bytes(short, tmp_path):
    _, directory = short
    write_scenario(tmp_path, simulate(SimulationConfig.from_dict(SHORT)))
    assert digest(tmp_path) == digest(directory)
    other = tmp_path / "other"
    write_scenario(other, simulate(SimulationConfig.from_dict({**SHORT, "seed": 5})))
    assert digest(other)["measurements.npz"] != digest(directory)["measurements.npz"]


def test_read_back_gives_identical_arrays(short):
    scenario, directory = short
    back = read_scenario(directory)
    for name in ("keyframe_time", "keyframe_frame", "obs_keyframe", "obs_track", "obs_uv"):
        a, b = getattr(scenario.measurements, name), getattr(back.measurements, name)
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert np.array_equal(back.truth.track_point, scenario.truth.track_point, equal_nan=True)
    np.testing.assert_allclose(back.gps_lat, scenario.gps_lat, atol=1e-10)
    np.testing.assert_allclose(back.groundtruth.positions, scenario.groundtruth.positions, atol=1e-6)
    assert back.calibration == scenario.calibration and back.image_size == scenario.image_size
    assert back.origin == scenario.origin


def test_tracks_are_split_and_keyframes_increase(short):
    m = short[0].measurements
    lengths = np.bincount(m.obs_track)
    assert lengths.min() >= 2 and lengths.max() <= 5  # Sec. 4.3
    assert np.all(np.diff(m.keyframe_time) > 0)
    # a track's views are consecutive keyframes
    order = np.lexsort((m.obs_keyframe, m.obs_track))
    same = np.diff(m.obs_track[order]) == 0
    assert np.all(np.diff(m.obs_keyframe[order])[same] == 1)


def test_noise_free_measurements_reproject_exactly():
    config = SimulationConfig.from_dict({**SHORT, "noise": {"pixel_sigma": 0.0, "outlier_fraction": 0.0},
                                         "scene": {"vehicles": 0}})
    scenario = simulate(config)
    m, truth, cam = scenario.measurements, scenario.truth, scenario.calibration
    poses = scenario.keyframe_groundtruth()
    R = poses.camera_rotations[m.obs_keyframe]
    q = np.einsum("mji,mj->mi", R, truth.track_point[m.obs_track] - poses.positions[m.obs_keyframe])
    uv = np.column_stack([cam.fx * q[:, 0] / q[:, 2] + cam.cx, cam.fy * q[:, 1] / q[:, 2] + cam.cy])
    assert np.abs(uv - m.obs_uv).max() < 1e-9


def test_the_detector_keeps_the_strongest_visible_points_of_each_image_cell():
    """With every point detected (detection rate 1), a view holds, in each cell of the detector's
    grid, exactly the per_cell strongest of the points visible there (in front, in the image, facing
    the camera; ties by id)."""
    from benchmarks.simulate import Camera3D, make_scene, route_trajectory

    config = SimulationConfig.from_dict({**SHORT, "scene": {"vehicles": 0},
                                         "keyframes": {"detection_rate": 1.0, "per_cell": 5}})
    rng_motion, rng_scene, rng_camera = (np.random.default_rng(s) for s in np.random.SeedSequence(7).spawn(3))
    trajectory = route_trajectory(config, rng_motion)
    cam, kc = config.camera, config.keyframes
    scene = make_scene(trajectory, config.scene, -cam.height_above_ground, rng_scene)
    camera = Camera3D(trajectory, scene, config, rng_camera)
    for frame in (0, len(trajectory) // 2, len(trajectory) - 1):
        d = scene.points - trajectory.positions[frame]
        q = d @ trajectory.camera_rotations[frame]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = cam.fx * q[:, 0] / q[:, 2] + cam.cx, cam.fy * q[:, 1] / q[:, 2] + cam.cy
        visible = ((q[:, 2] > kc.min_depth) & (q[:, 2] < kc.max_depth) & (u >= 0) & (u < cam.width) & (v >= 0)
                   & (v < cam.height) & (np.einsum("ij,ij->i", scene.normals, -d) >= 0))
        visible[:np.searchsorted(scene.arclength, camera.s_frame[frame] - 80.0)] = False  # not a candidate
        cell = (u // (cam.width / kc.grid[0])).astype(int) + kc.grid[0] * (v // (cam.height / kc.grid[1])).astype(int)
        expected = [ids[np.lexsort((ids, -scene.strength[ids]))][:kc.per_cell]
                    for ids in (np.flatnonzero(visible & (cell == c)) for c in np.unique(cell[visible]))]
        view = camera.view(frame)
        assert len(view.ids) > 10 * kc.per_cell
        assert np.array_equal(view.ids, np.sort(np.concatenate(expected)))


@pytest.mark.slow
def test_default_scenario_gps_statistics():
    """The GPS model's defaults on the default 'paper' scenario: mean 4.3 +- 0.5, std 2.3 +- 0.5,
    max 10-14 m (the paper's receiver: 4.28, 2.34, 12.2)."""
    scenario = simulate(SimulationConfig())
    err = gps_errors(scenario)
    print(f"default scenario GPS error: mean {err.mean():.2f}, std {err.std():.2f}, max {err.max():.2f} m; "
          f"{scenario.measurements.n_keyframes} keyframes, {scenario.groundtruth.length():.0f} m")
    assert abs(err.mean() - 4.3) <= 0.5
    assert abs(err.std() - 2.3) <= 0.5
    assert 10.0 <= err.max() <= 14.0
    assert 3.8e3 <= scenario.groundtruth.length() <= 4.3e3
    assert 2000 <= scenario.measurements.n_keyframes <= 3000


def test_gps_error_is_time_correlated():
    from benchmarks.gps_model import GPSModel

    e = GPSModel().errors(np.arange(0.0, 3000.0), np.random.default_rng(0))[:, 0]
    lag10 = np.corrcoef(e[:-10], e[10:])[0, 1]
    assert lag10 > 0.5  # white noise would give ~0


def test_latlon_round_trip_within_a_millimetre():
    frame = LocalFrame(45.7772, 3.0870, 410.0)
    rng = np.random.default_rng(1)
    xyz = rng.uniform([-3000, -3000, -50], [3000, 3000, 50], (1000, 3))
    back = frame.to_local(*frame.to_geodetic(xyz))
    assert np.abs(back - xyz).max() < 1e-3


def test_kitti_ground_truth_loaders():
    from benchmarks.datasets import data_root
    from fusion.sequence.trajectory import read_kitti_poses

    for name, length in (("00.txt", 3724), ("07.txt", 695)):
        trajectory = read_kitti_poses(data_root() / "kitti" / name)
        assert abs(trajectory.length() - length) < 10
        assert np.ptp(trajectory.positions[:, 2]) < 0.03 * np.ptp(trajectory.positions[:, :2], axis=0).max()


def test_kitti00_real_features_loader():
    from benchmarks.datasets import kitti00_scenario

    scenario = kitti00_scenario()
    m = scenario.measurements
    assert m.n_keyframes == 135 and m.matches_per_pair().min() > 100
    err = gps_errors(scenario)
    print(f"KITTI-00 car GPS/INS vs ground truth: mean {err.mean():.2f} m, max {err.max():.2f} m")
    assert err.mean() < 1.0  # RTK-grade
    low = gps_errors(kitti00_scenario(low_cost_gps=True))
    assert low.mean() > err.mean() + 0.5


def test_comma2k19_phone_gps_error():
    from benchmarks.datasets import comma2k19_reference, gps_error

    trajectory, origin, fixes = comma2k19_reference()
    err = gps_error(trajectory, origin, fixes)
    print(f"comma2k19 phone GPS vs reference: {len(err)} fixes, mean {err.mean():.2f} m, "
          f"std {err.std():.2f} m, max {err.max():.2f} m")
    assert 2.5 < err.mean() < 4.0 and 6.5 < err.max() < 8.5  # README: about 3.3 mean, 7.6 max


def test_simulate_along_a_tum_trajectory(tmp_path):
    from benchmarks.datasets import data_root
    from fusion.sequence.trajectory import read_kitti_poses, write_tum

    kitti = read_kitti_poses(data_root() / "kitti" / "07.txt")
    short = kitti.at(kitti.t[kitti.t <= 15.0])
    write_tum(tmp_path / "drive.tum", short)
    assert main(["simulate", "--trajectory", str(tmp_path / "drive.tum"), "--out", str(tmp_path / "s")]) == 0
    scenario = read_scenario(tmp_path / "s")
    assert scenario.measurements.n_keyframes > 10
    np.testing.assert_allclose(scenario.groundtruth.positions[0], short.positions[0], atol=1e-6)


@pytest.mark.parametrize("args, message", [
    (["--trajectory", "/nonexistent.tum"], "no such file"),
    (["--config", "/nonexistent.toml"], "no such config"),
])
def test_cli_bad_input_one_line(tmp_path, capsys, args, message):
    assert main(["simulate", *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0]


def test_cli_wrong_columns_and_too_short(tmp_path, capsys):
    bad = tmp_path / "bad.tum"
    bad.write_text("0 1 2 3\n1 2 3 4\n")
    assert main(["simulate", "--trajectory", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "columns" in capsys.readouterr().err
    tiny = tmp_path / "tiny.tum"
    tiny.write_text("0 0 0 0 0 0 0 1\n0.1 0.01 0 0 0 0 0 1\n0.2 0.02 0 0 0 0 0 1\n")
    assert main(["simulate", "--trajectory", str(tiny), "--out", str(tmp_path / "o")]) == 2
    assert "too short" in capsys.readouterr().err
    config = tmp_path / "c.toml"
    config.write_text("[camera]\nfx = 'wide'\n")
    assert main(["simulate", "--config", str(config), "--out", str(tmp_path / "o")]) == 2
    assert "camera.fx" in capsys.readouterr().err
