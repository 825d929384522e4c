"""The sequence level: registration, the local BA, every method end to end on a short drive."""

import json

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.runner import METHODS, RunSpec, run
from benchmarks.simulate import SimulationConfig, simulate
from fusion.sequence.registration import (RegistrationError, Similarity, fit_heading_scale, register,
                                          similarity_from_points)

DRIVE = {"route": [["straight", 120], ["turn", 90, 10], ["straight", 100]], "scene": {"vehicles": 4}}


@pytest.fixture(scope="module")
def drive():
    return simulate(SimulationConfig.from_dict(DRIVE))


@pytest.fixture(scope="module")
def runs(drive, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    return {m: (run(RunSpec.of(m, k=30), drive, out / m)[0], out / m) for m in METHODS}


def test_registration_recovers_a_known_similarity():
    """Noise-free: SfM = a similarity of the truth, with level camera x-axes and horizontal motion."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 12, 20)
    truth = np.column_stack([1.2 * t, 0.4 * t + 0.05 * t**2, np.zeros_like(t)])
    heading = np.arctan2(np.gradient(truth[:, 1]), np.gradient(truth[:, 0]))
    body = Rotation.from_euler("z", heading[:, None])
    from fusion.sequence.trajectory import R_BODY_CAMERA

    R_true = body.as_matrix() @ R_BODY_CAMERA
    secret = Similarity(0.137, Rotation.from_rotvec(rng.standard_normal(3)).as_matrix(), rng.standard_normal(3) * 5)
    inverse = secret.inverse()
    sfm_centres = inverse.apply(truth)
    sfm_rotations = np.einsum("ij,njk->nik", inverse.R, R_true)
    found = register(sfm_centres, sfm_rotations, truth[[0] * (len(t) - 1) + [-1]])
    np.testing.assert_allclose(found.apply(sfm_centres), truth, atol=1e-6)
    assert found.scale == pytest.approx(secret.scale, rel=1e-6)
    np.testing.assert_allclose(found.R, secret.R, atol=1e-6)


def test_similarity_from_points_exact():
    rng = np.random.default_rng(0)
    S = Similarity(2.5, Rotation.random(random_state=1).as_matrix(), np.array([10.0, -3.0, 2.0]))
    a = rng.standard_normal((6, 3))
    T = similarity_from_points(a, S.apply(a))
    assert T.scale == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(T.R, S.R, atol=1e-12)


def test_fit_heading_scale_recovers_a_yaw_similarity_on_a_straight_road():
    """The refit's similarity turns about the vertical only and is exact on noise-free data,
    also on a collinear (straight) path, where a 3D fit would leave the roll free."""
    rng = np.random.default_rng(5)
    truth = Similarity(1.31, Rotation.from_euler("z", 0.2).as_matrix(), np.array([4.0, -2.0, 0.5]))
    straight = np.column_stack([np.linspace(0, 60, 25), np.zeros(25), np.zeros(25)])
    curved = rng.standard_normal((25, 3)) * [20, 20, 0]
    for sfm in (straight, curved):
        found = fit_heading_scale(sfm, truth.apply(sfm))
        np.testing.assert_allclose(found.apply(sfm), truth.apply(sfm), atol=1e-9)
        assert found.scale == pytest.approx(1.31, rel=1e-12)
        np.testing.assert_allclose(found.R, truth.R, atol=1e-12)
    with pytest.raises(RegistrationError, match="no horizontal motion"):
        fit_heading_scale(np.zeros((5, 3)), np.ones((5, 3)))


def test_registration_is_refit_once_the_gps_has_moved_far_enough(drive, tmp_path):
    """The heading / scale refit happens once, at the first keyframe whose GPS is more than
    ``refit_distance`` from t0, and summary.json records it; with 0 it never happens."""
    from fusion.sequence.run import gps_at_keyframes

    gps = gps_at_keyframes(drive).xyz
    travelled = np.linalg.norm(gps[:, :2] - gps[0, :2], axis=1)
    summary, _ = run(RunSpec.of("sfm", k=30), drive, tmp_path / "refit")
    registered, refit = summary["registrations"]
    assert registered["event"] == "registered" and refit["event"] == "refit"
    assert registered["keyframe"] == int(np.flatnonzero(travelled > 10.0)[0])
    assert refit["keyframe"] == int(np.flatnonzero(travelled > 50.0)[0])
    assert refit["gps_positions"] == refit["keyframe"] + 1 - registered["t0"]
    assert abs(refit["scale"] - 1.0) < 0.5 and abs(refit["heading_deg"]) < 30.0
    never, _ = run(RunSpec.of("sfm", k=30, refit_distance=0.0), drive, tmp_path / "never")
    assert never["run"] == "sfm_k30_rf0"
    assert [r["event"] for r in never["registrations"]] == ["registered"]
    saved = json.loads((tmp_path / "refit" / "summary.json").read_text())
    assert saved["registrations"] == summary["registrations"]


def test_a_run_that_never_registers_says_so(drive, tmp_path, caplog):
    summary, _ = run(RunSpec.of("eba", k=30, registration_distance=5000.0), drive, tmp_path / "never")
    assert summary["registrations"] == [] and "fused" not in summary["statuses"]
    assert any("never registered" in r.getMessage() for r in caplog.records if r.levelname == "WARNING")


def test_similarity_composition():
    a = Similarity(2.0, Rotation.from_euler("z", 0.3).as_matrix(), np.array([1.0, 2.0, 3.0]))
    b = Similarity(0.5, Rotation.from_euler("x", -0.7).as_matrix(), np.array([-4.0, 0.0, 1.0]))
    x = np.random.default_rng(0).standard_normal((4, 3))
    np.testing.assert_allclose(b.after(a).apply(x), b.apply(a.apply(x)), atol=1e-12)


def _sfm(drive):
    """The SfM over the drive's first 30 keyframes."""
    from fusion.sequence.sfm import IncrementalSfM

    m = drive.measurements
    bounds = np.searchsorted(m.obs_keyframe, np.arange(m.n_keyframes + 1))
    sfm = IncrementalSfM(drive.calibration)
    for j in range(30):
        sfm.add_keyframe(m.keyframe_time[j], m.obs_track[bounds[j]:bounds[j + 1]], m.obs_uv[bounds[j]:bounds[j + 1]])
    return sfm


def _sfm_window(drive):
    """The SfM's window over keyframes 20-29 (10-29 observing)."""
    return _sfm(drive).window(29, 10, observers=20)


def test_local_ba_never_increases_e(drive):
    from fusion.solver.lm import levenberg_marquardt

    window = _sfm_window(drive)

    def step(lin, lam, e, c):
        return lin.solve(lin.diagonal() * lam, -lin.g)

    _, e, _, trace = levenberg_marquardt(window.model, window.state, lambda x: np.zeros(0), lambda e, c: e,
                                         step, 10, 1e-3, 10.0, 0.0)
    errors = [window.model.error(window.state)] + [r.e for r in trace]
    assert all(b <= a for a, b in zip(errors, errors[1:]))


def test_a_map_window_holds_exactly_the_inlier_views_of_its_points(drive):
    """The window's points are the live inlier points of its free keyframes; its factors every inlier
    view of them in the free and observing keyframes, keyframe by keyframe in observation order; its
    fixed cameras the observers with such a view."""
    from gtsam.symbol_shorthand import L, X

    sfm = _sfm(drive)
    free, observers = np.arange(20, 30), np.arange(10, 30)
    window = sfm.window(29, 10, observers=20)
    np.testing.assert_array_equal(window.free, free)
    alive = sfm.map.alive
    points = sorted({int(p) for k in free for p in sfm.views(k).point if alive[p]})
    wanted = set(points)
    views = [(k, p, uv) for k in observers for p, uv in zip(sfm.views(k).point, sfm.views(k).uv) if p in wanted]
    np.testing.assert_array_equal(window.points, points)
    np.testing.assert_array_equal(window.factors.pose_keys, [X(k) for k, _, _ in views])
    np.testing.assert_array_equal(window.factors.point_keys, [L(p) for _, p, _ in views])
    np.testing.assert_array_equal(window.factors.measured, [uv for _, _, uv in views])
    np.testing.assert_array_equal(window.fixed, sorted({k for k, _, _ in views} - set(free.tolist())))


def test_a_map_window_model_equals_the_one_built_from_its_keys(drive):
    """The SfM window hands the model each observation's camera and point rows (a gather); the model
    that looks the factors' keys up instead has the same rows and the same normal equations."""
    from fusion.errors import InvalidProblemError
    from fusion.solver.models import ProjectionModel

    window = _sfm_window(drive)
    given = window.model
    looked_up = ProjectionModel(given.factors, given.camera_keys, given.point_keys, given.fixed)
    np.testing.assert_array_equal(given.obs_camera, looked_up.obs_camera)
    np.testing.assert_array_equal(given.obs_point, looked_up.obs_point)
    a, b = given.linearize(window.state), looked_up.linearize(window.state)
    np.testing.assert_array_equal(a.U, b.U)
    np.testing.assert_array_equal(a.W_blocks, b.W_blocks)
    with pytest.raises(InvalidProblemError, match="one camera row and one point row per factor"):
        ProjectionModel(given.factors, given.camera_keys, given.point_keys, given.fixed,
                        rows=(given.obs_camera[:-1], given.obs_point))
    with pytest.raises(InvalidProblemError, match="a point row is outside"):
        ProjectionModel(given.factors, given.camera_keys, given.point_keys, given.fixed,
                        rows=(given.obs_camera, given.obs_point + len(given.point_keys)))


def test_observations_of_points_drawn_into_a_camera_become_outliers(drive):
    """drop_near_observations (before the global pass): the observations of a point nearer than
    min_depth to a camera become outliers, a point then seen once dies; every other observation stays."""
    from gtsam.symbol_shorthand import L, X

    sfm = _sfm(drive)
    camera = 29
    plain = sfm.map_window()  # the whole map: every point seen twice at least
    np.testing.assert_array_equal(plain.free, np.flatnonzero(sfm.map.posed))
    keys, n_obs = np.unique(plain.factors.point_keys, return_counts=True)
    seen = dict(zip(keys.tolist(), n_obs.tolist()))
    in_camera = set(plain.factors.point_keys[plain.factors.pose_keys == X(camera)].tolist())
    twice = next(p for p in plain.points if seen[L(int(p))] == 2 and L(int(p)) in in_camera)
    often = next(p for p in plain.points if seen[L(int(p))] >= 4 and L(int(p)) in in_camera)
    for p in (twice, often):  # drawn to 1 cm before the camera (unregistered: keyframes 0.3 apart)
        sfm.set_points(np.array([p]), (sfm.map.t[camera] + sfm.map.R[camera][:, 2] * 0.01)[None])
    dropped = sfm.drop_near_observations(0.5)
    near = sfm.map_window()
    assert twice not in near.points and often in near.points and not sfm.map.alive[twice]
    state, cam, q = near.state, near.model.obs_camera, near.model.obs_point
    depth = np.einsum("nji,nj->ni", state.R[cam], state.points[q] - state.t[cam])[:, 2]
    assert depth.min() > 0.5
    _, n_near = np.unique(near.factors.point_keys, return_counts=True)
    assert n_near.min() >= 2
    assert 2 <= dropped < seen[L(int(twice))] + seen[L(int(often))]
    # the dropped observations, and the twice-seen point's other one if it was not near too
    assert dropped <= len(plain.factors) - len(near.factors) <= dropped + 1


def test_a_pnp_pose_whose_refinement_diverged_is_refused():
    """Suburban world 4, keyframe 227 of the markov UBA's map (tests/data): two of 217 points at 2.4e6 m
    after a local BA; AP3P RANSAC's pose, refined on its 152 inliers, went 1.3e5 m off with those
    inliers at 200 px. That pose is refused; the iterative PnP from the prediction gives the keyframe
    within a stride of it, its inliers reprojecting within the threshold."""
    import cv2
    from pathlib import Path

    from fusion.sequence.sfm import SfMConfig, pnp_pose

    data = np.load(Path(__file__).parent / "data" / "pnp_diverging_refinement.npz")
    config = SfMConfig()
    R, t = pnp_pose(data["points"], data["uv"], data["K"], data["R_pred"], data["t_pred"], config)
    assert np.linalg.norm(t - data["t_pred"]) < 2.0  # the car drives 1.7 m between these keyframes
    rvec, _ = cv2.Rodrigues(R.T)
    projected, _ = cv2.projectPoints(data["points"], rvec, -R.T @ t, data["K"], None)
    error = np.linalg.norm(projected.reshape(-1, 2) - data["uv"], axis=1)
    assert np.sum(error < config.pnp_threshold) >= 0.5 * len(error)


@pytest.mark.slow
def test_every_method_end_to_end(runs, drive):
    n = drive.measurements.n_keyframes
    for method, (summary, out) in runs.items():
        rows = pd.read_csv(out / "keyframes.csv")
        assert len(rows) == n, method
        assert np.all(np.isfinite(rows[["x", "y", "z"]].to_numpy())), method  # never a NaN position
        tum = np.loadtxt(out / "trajectory.tum")
        assert tum.shape == (n, 8) and np.all(np.isfinite(tum))
        assert json.loads((out / "summary.json").read_text())["keyframes"] == n
        assert summary["failures"] == 0, (method, summary["statuses"])


@pytest.mark.slow
def test_fusion_beats_sfm_and_stays_near_gps(runs):
    sfm = runs["sfm"][0]["location_error_gt_m"]["mean"]
    gps = runs["gps"][0]["location_error_gt_m"]["mean"]
    for method in ("uba", "iba", "eba", "isam2", "ekf"):
        summary = runs[method][0]
        assert summary["location_error_gt_m"]["mean"] < sfm, method
        assert summary["location_error_gt_m"]["mean"] < 3.0 * gps + 3.0, method


@pytest.mark.slow
def test_image_error_of_fusion_stays_near_sfm(runs):
    """Sec. 5.2: the ratio e_method / e_sfm per keyframe stays close to 1 (e < e_t = 1.05^2 e(x*))."""
    sfm = pd.read_csv(runs["sfm"][1] / "keyframes.csv")["rms_px"]
    for method in ("uba", "iba", "eba"):
        ratio = (pd.read_csv(runs[method][1] / "keyframes.csv")["rms_px"] / sfm).dropna()
        assert len(ratio) > 10 and ratio.mean() < 1.2, method


@pytest.mark.slow
def test_rejected_steps_are_counted(runs):
    """keyframes.csv counts the fusion iterations not kept; summary.json their fraction (--damping warm's figure)."""
    for method in ("uba", "iba", "eba"):
        summary, out = runs[method]
        rows = pd.read_csv(out / "keyframes.csv")
        assert (rows["rejected_steps"] <= rows["iterations"]).all(), method
        assert summary["rejected_step_fraction"] == pytest.approx(rows["rejected_steps"].sum() / rows["iterations"].sum())
        assert 0.0 < summary["rejected_step_fraction"] < 1.0, method  # the paper's lambda = 1e-3 is often too small
    assert runs["sfm"][0]["rejected_step_fraction"] is None


@pytest.mark.slow
def test_warm_damping_is_the_papers_until_a_fusion_hands_on_its_lambda(drive, runs, tmp_path):
    """--damping warm (beyond the paper) changes no report up to and including the first fusion (it
    has no previous lambda to start from: the paper's 1e-3), to the bit; the later ones start from the
    last accepted lambda (test_warm_damping_starts_from_the_last_accepted_lambda)."""
    run(RunSpec.of("iba", k=30, damping="warm"), drive, tmp_path / "warm")
    paper = pd.read_csv(runs["iba"][1] / "keyframes.csv")
    warm = pd.read_csv(tmp_path / "warm" / "keyframes.csv")
    first = int(np.flatnonzero(paper["status"] == "fused")[0])
    reported = ["status", "rms_px", "alpha", "accepted", "iterations", "rejected_steps", "gps_distance_m"]
    pd.testing.assert_frame_equal(warm.loc[:first, reported], paper.loc[:first, reported], check_exact=True)
    assert not warm[reported].equals(paper[reported])  # from the second fusion on, another lambda


@pytest.mark.slow
def test_eba_statuses_and_alpha(runs):
    rows = pd.read_csv(runs["eba"][1] / "keyframes.csv")
    fused = rows[rows.status == "fused"]
    assert len(fused) > 0.5 * len(rows)
    assert fused["alpha"].between(0.0, 1.0).all()


@pytest.mark.slow
def test_registration_waits_for_the_chosen_gps_distance(drive, runs, tmp_path):
    """t1 of the registration (Sec. 5.1) is the first keyframe whose GPS is farther than
    ``registration_distance`` from the first one; fusion starts there."""
    far, _ = run(RunSpec.of("eba", k=30, registration_distance=40.0), drive, tmp_path / "far")
    assert far["run"] == "eba_k30_r40"
    from fusion.sequence.run import gps_at_keyframes

    gps = gps_at_keyframes(drive).xyz
    for summary_dir, distance in ((runs["eba"][1], 10.0), (tmp_path / "far", 40.0)):
        rows = pd.read_csv(summary_dir / "keyframes.csv")
        first_fused = int(np.flatnonzero(rows["status"] == "fused")[0])
        travelled = np.linalg.norm(gps[:first_fused + 1, :2] - gps[0, :2], axis=1)
        assert travelled.max() > distance and travelled[:first_fused - 1].max() <= distance + 15.0


@pytest.mark.slow
@pytest.mark.parametrize("method", ["uba", "iba", "eba", "iba+markov"])
def test_the_global_pass_keeps_e_below_e_t(drive, method):
    """--final global: one constrained BA over the whole map after the last keyframe; it never
    accepts e >= e_t, and it moves the map towards the GPS it was given; UBA's and IBA's run to
    their convergence test, not to their iteration cap (also with the GPS term of a Gauss-Markov
    bias, ``gps_bias="markov"``)."""
    from fusion import make_strategy
    from fusion.sequence import FusionPipeline, PipelineConfig, run_sequence

    method, _, bias = method.partition("+")
    config = PipelineConfig(k=30, final="global", gps_bias=bias or "none")
    pipeline = FusionPipeline(drive.calibration, make_strategy(method), config)
    result = run_sequence(pipeline, drive)
    final = result.extra["final_pass"]
    assert final["keyframes"] >= 0.9 * drive.measurements.n_keyframes and final["gps_keys"] > 50
    assert final["accepted"], final["reason"]
    assert final["e_ratio"] < final["e_t_ratio"] == pytest.approx(1.05**2)
    assert final["gps_distance_rms_final_m"] < 0.95 * final["gps_distance_rms_start_m"]
    if method == "eba":  # at least one E-iteration: the constraint moved the map
        assert final["alpha"] < 1.0
    else:
        assert final["iterations"] < final["max_iterations"] == 200


@pytest.mark.slow
def test_a_larger_global_weight_scale_pulls_iba_less_towards_the_gps(drive):
    """final_weight_scale multiplies the global pass's gamma (Eq. 22): a stronger barrier, so the
    converged pass ends with a smaller e and farther from the GPS, and still below e_t."""
    import copy
    from dataclasses import replace

    from fusion import IBA
    from fusion.sequence import FusionPipeline, PipelineConfig, run_sequence

    pipeline = FusionPipeline(drive.calibration, IBA(), PipelineConfig(k=30, final="global"))
    pipeline.finish = lambda: None  # the sequence only; each copy below runs its own pass
    run_sequence(pipeline, drive)
    passes = {}
    for scale in (1.0, 10.0):
        copied = copy.deepcopy(pipeline)
        copied.config = replace(copied.config, final_weight_scale=scale)
        FusionPipeline.finish(copied)
        passes[scale] = copied.final_pass
    for scale, final in passes.items():
        assert final["accepted"] and final["weight_scale"] == scale, final
        assert final["e_ratio"] < final["e_t_ratio"] and final["iterations"] < final["max_iterations"]
    assert passes[10.0]["e_ratio"] < passes[1.0]["e_ratio"]
    assert passes[10.0]["gps_distance_rms_final_m"] > passes[1.0]["gps_distance_rms_final_m"]


@pytest.mark.slow
def test_the_global_pass_solved_sparse_equals_dense(drive, monkeypatch):
    """The whole map's reduced system solved as a band (as on a long drive) or dense: the same pass."""
    import fusion.solver.models as models
    from fusion import make_strategy
    from fusion.sequence import FusionPipeline, PipelineConfig, run_sequence

    outcomes = []
    for limit in (10**9, 0):
        monkeypatch.setattr(models, "DENSE_LIMIT", dict.fromkeys((1, 6), limit))
        pipeline = FusionPipeline(drive.calibration, make_strategy("uba"), PipelineConfig(k=30, final="global"))
        # the windows of the sequence stay dense
        monkeypatch.setattr(models, "DENSE_LIMIT", dict.fromkeys((1, 6), 10**9))
        sequence_only = pipeline.finish
        pipeline.finish = lambda: None
        run_sequence(pipeline, drive)
        monkeypatch.setattr(models, "DENSE_LIMIT", dict.fromkeys((1, 6), limit))
        sequence_only()
        outcomes.append((pipeline.final_pass, pipeline.positions()))
    (dense, p_dense), (sparse, p_sparse) = outcomes
    assert dense["iterations"] == sparse["iterations"]
    assert sparse["e_ratio"] == pytest.approx(dense["e_ratio"], rel=1e-9)
    np.testing.assert_allclose(p_sparse, p_dense, atol=1e-6)


NOISE_FREE = {"seed": 7, "route": [["straight", 120], ["turn", 90, 12], ["straight", 80]],
              "scene": {"vehicles": 0}, "noise": {"pixel_sigma": 0.0, "outlier_fraction": 0.0},
              "gps": {"rate": 25.0, "sigma_markov": 0.0, "sigma_white": 0.0, "excursions_per_hour": 0.0}}


@pytest.mark.slow
@pytest.mark.parametrize("method", ["iba", "eba"])
def test_window_gps_in_a_noise_free_world_returns_the_truth(method):
    """--gps-keyframes window, exact images and an exact GPS at every frame: the trajectory is the
    truth up to the registration (a similarity) within 1e-6 m; the registration itself leaves the
    roll about the first straight free, hence the similarity."""
    from fusion import make_strategy
    from fusion.sequence import FusionPipeline, PipelineConfig, run_sequence

    world = simulate(SimulationConfig.from_dict(NOISE_FREE))
    pipeline = FusionPipeline(world.calibration, make_strategy(method),
                              PipelineConfig(k=30, gps_keyframes="window", uncertainty=False))
    result = run_sequence(pipeline, world)
    assert (result.table()["status"] == "fused").sum() > 0.8 * world.measurements.n_keyframes
    positions, truth = result.trajectory.positions, world.keyframe_groundtruth().positions
    fitted = similarity_from_points(positions, truth).apply(positions)
    assert np.abs(fitted - truth).max() < 1e-6


@pytest.mark.slow
def test_the_online_markov_fusion_in_a_noise_free_world_returns_the_truth():
    """--gps-bias markov, exact images and an exact GPS at every frame (the filter told the GPS is
    within millimetres): the bias filter's targets and the fused trajectory are the truth, in the GPS
    frame, to 0.1 m (the SfM's motion between two keyframes is taken as uniform in time, and the
    fixes come at 25 Hz between them)."""
    from fusion import IBA
    from fusion.sequence import FusionPipeline, PipelineConfig, run_sequence

    world = simulate(SimulationConfig.from_dict(NOISE_FREE))
    pipeline = FusionPipeline(world.calibration, IBA(),
                              PipelineConfig(k=30, gps_bias="markov", gps_model=(30.0, 0.001, 0.001)))
    result = run_sequence(pipeline, world)
    truth = world.keyframe_groundtruth().positions
    targets = pipeline.bias.smoothed()
    assert len(targets) > 0.9 * world.measurements.n_keyframes
    errors = np.array([np.linalg.norm(xy - truth[j, :2]) for j, xy in targets.items()])
    assert errors.max() < 0.1 and np.median(errors) < 0.01, errors
    assert (result.table()["status"] == "fused").sum() > 0.8 * world.measurements.n_keyframes
    assert np.linalg.norm(result.trajectory.positions - truth, axis=1).max() < 0.1


def test_a_markov_window_whose_map_left_its_targets_tries_its_newest_keyframe_alone_first(drive):
    """--gps-bias markov: every free keyframe that the filter saw is constrained to its target; when
    the newest keyframe's x* is more than NEWEST_ONLY_DISTANCE from its own, the newest keyframe alone
    is tried first, then the whole window."""
    from dataclasses import replace as replace_fields

    from gtsam.symbol_shorthand import X

    from fusion import IBA
    from fusion.sequence import FusionPipeline, PipelineConfig
    from fusion.sequence.pipeline import NEWEST_ONLY_DISTANCE
    from fusion.sequence.run import gps_at_keyframes, keyframes

    pipeline = FusionPipeline(drive.calibration, IBA(), PipelineConfig(gps_bias="markov"))
    for keyframe in keyframes(drive, gps_at_keyframes(drive)):
        pipeline.add_keyframe(keyframe)
        j = keyframe.index
        if len(pipeline.bias.smoothed()) > 20 and pipeline.gps[j] is not None:
            break
    window = pipeline.sfm.window(j, pipeline.config.k)
    x_star = window.state
    e_star = window.model.error(x_star)
    target = pipeline.bias.smoothed([j])[j]
    assert np.linalg.norm(x_star.t[window.row(j), :2] - target) < NEWEST_ONLY_DISTANCE
    (near,) = pipeline._problems(window, x_star, e_star, j, pipeline.gps[j])
    assert len(near.gps) > 10 and X(j) in near.gps
    t = x_star.t.copy()
    t[window.row(j), :2] = target + np.array([NEWEST_ONLY_DISTANCE + 0.5, 0.0])
    newest, whole = pipeline._problems(window, replace_fields(x_star, t=t), e_star, j, pipeline.gps[j])
    assert list(newest.gps) == [X(j)]
    np.testing.assert_allclose(newest.gps[X(j)][:2], target)
    assert sorted(whole.gps) == sorted(near.gps)


def test_a_markov_windows_targets_join_its_fixed_end_and_keep_the_filters_newest_estimate(drive):
    """--gps-bias markov, a window past the map's first k keyframes: its targets are the smoother's
    given its two ends (``_window_ends``): the fused map's position of the newest keyframe older
    than the window, which no longer moves, and the newest keyframe's own smoothed position. So the
    targets meet the fixed end exactly, the newest keyframe's is the filter's estimate, and a fix's
    revision is a bend between them instead of a shift of the whole window."""
    from fusion import IBA
    from fusion.sequence import FusionPipeline, PipelineConfig
    from fusion.sequence.run import gps_at_keyframes, keyframes

    config = PipelineConfig(k=20, gps_bias="markov")
    pipeline = FusionPipeline(drive.calibration, IBA(), config)
    for keyframe in keyframes(drive, gps_at_keyframes(drive)):
        pipeline.add_keyframe(keyframe)
        j = keyframe.index
        if j > 3 * config.k and pipeline.gps[j] is not None:
            break
    window = pipeline.sfm.window(j, config.k)
    ends = pipeline._window_ends(window, j)
    (end,) = set(ends) - {j}
    assert end < window.free.min() and end in window.fixed
    np.testing.assert_array_equal(ends[end], pipeline.sfm.map.t[end, :2])
    free = [int(i) for i in window.free]
    unconditioned = pipeline.bias.smoothed(free)
    targets = pipeline.bias.smoothed([end] + free, ends)
    np.testing.assert_allclose(targets[end], ends[end], atol=1e-9)
    np.testing.assert_allclose(targets[j], unconditioned[j], atol=1e-9)
    assert not np.allclose(targets[free[0]], unconditioned[free[0]], atol=1e-6)  # next to the end: bent to it
