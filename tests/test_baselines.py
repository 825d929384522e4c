"""iSAM2 and EKF baselines: perfect GPS is tracked; without GPS the EKF follows the SfM motion."""

import numpy as np
import pytest

from baselines.ekf import EKFEstimator, _rz
from baselines.isam2 import ISAM2Estimator
from benchmarks.gps_model import BASELINE_GPS_SIGMA, GPSModel
from benchmarks.simulate import SimulationConfig, simulate
from fusion.sequence.pipeline import Keyframe, PipelineConfig
from fusion.sequence.run import gps_at_keyframes, keyframes

PERFECT = {"route": [["straight", 100], ["turn", 90, 10], ["straight", 80]], "scene": {"vehicles": 0},
           "gps": {"sigma_markov": 0.0, "sigma_white": 0.05, "excursions_per_hour": 0.0}}


@pytest.fixture(scope="module")
def perfect():
    return simulate(SimulationConfig.from_dict(PERFECT))


def feed(estimator, scenario, gps_off_after=None):
    for kf in keyframes(scenario, gps_at_keyframes(scenario)):
        if gps_off_after is not None and kf.index > gps_off_after:
            kf = Keyframe(kf.index, kf.time, kf.tracks, kf.uv, None)
        estimator.add_keyframe(kf)
    return estimator.positions()


@pytest.mark.parametrize("cls", [EKFEstimator, ISAM2Estimator], ids=["ekf", "isam2"])
def test_perfect_gps_and_tiny_sigma_track_ground_truth(perfect, cls):
    estimator = cls(perfect.calibration, 0.1, PipelineConfig(k=20))
    positions = feed(estimator, perfect)
    truth = perfect.keyframe_groundtruth().positions
    err = np.linalg.norm(positions - truth, axis=1)
    late = err[len(err) // 3 :]  # after the registration transient
    print(f"{cls.name}: error vs ground truth with a 5 cm GPS: mean {late.mean():.3f} m, max {late.max():.3f} m")
    assert late.mean() < 0.3 and late.max() < 1.0


def test_ekf_without_gps_follows_the_sfm_motion(perfect):
    estimator = EKFEstimator(perfect.calibration, BASELINE_GPS_SIGMA, PipelineConfig(k=20))
    positions = feed(estimator, perfect, gps_off_after=40)
    sfm = estimator.front.positions()
    # no update after keyframe 40: the filter integrates the SfM motion, rotated and scaled by its
    # (now frozen) heading and scale corrections. The SfM's local BA later refines the positions it
    # gave at the time, so the comparison is on the stretch's shape, to 5 % of its length.
    psi, log_scale = estimator.filter.x[3], estimator.filter.x[4]
    expected = np.exp(log_scale) * np.diff(sfm[40:], axis=0) @ _rz(psi).T
    got = np.diff(positions[40:], axis=0)
    length = np.linalg.norm(expected, axis=1).sum()
    drift = np.linalg.norm(np.cumsum(got - expected, axis=0), axis=1).max()
    print(f"EKF without GPS: {drift:.2f} m from the SfM's motion over {length:.0f} m")
    assert drift < 0.05 * length


def test_the_smoothers_find_every_inlier_view_of_a_new_point(perfect):
    """``_tracks`` (one sort over the span) gives each point not yet in the graph exactly the inlier
    views a search keyframe by keyframe finds, in keyframe order, and their triangulation angle."""
    from fusion.sequence.sfm import triangulation_angle

    estimator = ISAM2Estimator(perfect.calibration, 0.1, PipelineConfig(k=20))
    for kf in keyframes(perfect, gps_at_keyframes(perfect)):
        if kf.index == 40:
            break
        estimator.add_keyframe(kf)
    sfm = estimator.front.sfm
    view = sfm.map
    checked = 0
    for k in (25, 39):
        estimator.in_graph_points = set(range(0, len(view.points), 2))  # every other point "in the graph"
        tracks = estimator._tracks(k, first=0)
        assert set(tracks) == set(sfm.views(k).point.tolist()) - estimator.in_graph_points
        for p, (views, angle) in tracks.items():
            expected = [(kk, uv) for kk in range(max(0, k - sfm.config.max_track_span + 1), k + 1)
                        for q, uv in zip(sfm.views(kk).point, sfm.views(kk).uv) if q == p]
            assert [kk for kk, _ in views] == [kk for kk, _ in expected]
            np.testing.assert_array_equal([uv for _, uv in views], [uv for _, uv in expected])
            assert angle == triangulation_angle(view.points[p], view.t[views[0][0]], view.t[views[-1][0]])
            checked += len(views) >= 2
    assert checked > 50


def test_isam2_recovery_reads_the_point_gtsam_names():
    from baselines.isam2 import _named_points

    message = ("Indeterminate linear system detected while working near variable\n"
               "7782220156096233990 (Symbol: l16902).\nThrown when a linear system is ill-posed.")
    assert _named_points(RuntimeError(message)) == {16902}
    assert _named_points(RuntimeError("near variable 8646911284551352320 (Symbol: x0).")) == set()


def test_the_baselines_gps_sigma_is_the_gps_models_stationary_error():
    assert abs(BASELINE_GPS_SIGMA - GPSModel().stationary_sigma) < 0.01


def test_ekf_starts_with_the_gps_sigma_it_is_given(perfect):
    """Its initial position covariance is the GPS's (sigma^2 per axis), whatever sigma it is given."""
    for sigma in (0.5, 7.0):
        estimator = EKFEstimator(perfect.calibration, sigma, PipelineConfig(k=20))
        estimator._init(np.zeros(3))
        np.testing.assert_allclose(np.diag(estimator.filter.P)[:3], sigma**2)


def test_the_gps_fix_factor_jacobians_equal_numerical_ones():
    """The markov baselines' fix factor: r = (1 - w) t_a + w t_b + (b, 0) - g, its Jacobians against
    central differences in GTSAM's own charts (Pose3's retract, Point2's)."""
    import gtsam
    from gtsam.symbol_shorthand import B, X

    from baselines.isam2 import gps_fix_factor

    rng = np.random.default_rng(3)
    values = gtsam.Values()
    for k in (0, 1):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3)), rng.normal(0, 5, 3)))
    values.insert(B(0), rng.normal(0, 3, 2))
    fix = rng.normal(0, 5, 3)
    factor = gps_fix_factor([X(0), X(1)], [0.3, 0.7], B(0), fix, gtsam.noiseModel.Unit.Create(3))
    expected = 0.3 * values.atPose3(X(0)).translation() + 0.7 * values.atPose3(X(1)).translation() \
        + np.r_[values.atPoint2(B(0)), 0.0] - fix
    np.testing.assert_allclose(factor.unwhitenedError(values), expected, atol=1e-12)
    jacobians = factor.linearize(values).jacobian()[0]  # [d/dX0 (6), d/dX1 (6), d/dB0 (2)]
    h = 1e-6
    for column, (key, dim) in enumerate([(X(0), 6)] * 6 + [(X(1), 6)] * 6 + [(B(0), 2)] * 2):
        index = column % 6 if column < 12 else column - 12
        delta = np.zeros(dim)
        delta[index] = h
        moved = [gtsam.Values(values), gtsam.Values(values)]
        for sign, v in zip((1.0, -1.0), moved):
            if dim == 6:
                v.update(key, values.atPose3(key).retract(sign * delta))
            else:
                v.update(key, values.atPoint2(key) + sign * delta)
        numerical = (factor.unwhitenedError(moved[0]) - factor.unwhitenedError(moved[1])) / (2 * h)
        np.testing.assert_allclose(jacobians[:, column], numerical, atol=1e-6)


def test_the_gauss_markov_factor_is_the_bias_step():
    """b_k - phi b_(k-1): its error, and its Jacobians against central differences."""
    import gtsam
    from gtsam.symbol_shorthand import B

    from baselines.isam2 import gauss_markov_factor

    values = gtsam.Values()
    values.insert(B(0), np.array([1.0, -2.0]))
    values.insert(B(1), np.array([0.5, 0.3]))
    factor = gauss_markov_factor(B(0), B(1), 0.9, gtsam.noiseModel.Unit.Create(2))
    np.testing.assert_allclose(factor.unwhitenedError(values), [0.5 - 0.9, 0.3 + 1.8], atol=1e-12)
    jacobian = factor.linearize(values).jacobian()[0]
    h = 1e-6
    for column, (key, index) in enumerate([(B(0), 0), (B(0), 1), (B(1), 0), (B(1), 1)]):
        moved = [gtsam.Values(values), gtsam.Values(values)]
        for sign, v in zip((1.0, -1.0), moved):
            delta = np.zeros(2)
            delta[index] = sign * h
            v.update(key, values.atPoint2(key) + delta)
        numerical = (factor.unwhitenedError(moved[0]) - factor.unwhitenedError(moved[1])) / (2 * h)
        np.testing.assert_allclose(jacobian[:, column], numerical, atol=1e-8)


def test_the_points_a_smoother_does_not_estimate_move_with_the_keyframe_it_corrected(perfect):
    """After a write-back moved keyframe j, the front end's points outside the smoother's estimate
    (too few views yet) keep their place in keyframe j's frame, so that the next keyframe is posed
    from one map; the points the smoother estimates are left as it wrote them."""
    from baselines.isam2 import FixedLagEstimator

    estimator = FixedLagEstimator(perfect.calibration, 0.1, PipelineConfig(k=20))
    for kf in keyframes(perfect, gps_at_keyframes(perfect)):
        estimator.add_keyframe(kf)
        if kf.index == 40:
            break
    sfm, j = estimator.sfm, 40
    view = sfm.map
    seen = np.unique(np.concatenate([sfm.views(k, inliers=False).point for k in range(j - 5, j + 1)]))
    estimated = set(range(0, len(view.points), 2)) & set(seen.tolist())  # as if the smoother had these
    young = np.array([p for p in seen.tolist() if view.alive[p] and p not in estimated])
    kept = np.array(sorted(estimated))
    assert len(young) > 20 and len(kept) > 20
    R_old, t_old = view.R[j].copy(), view.t[j].copy()
    in_camera = (view.points[young] - t_old) @ R_old
    before_kept = view.points[kept].copy()
    turn = _rz(0.05)
    sfm.set_pose(j, turn @ R_old, t_old + np.array([3.0, -1.0, 0.2]))  # a smoother's correction of j
    estimator._carry_young_points(j - 5, j, R_old, t_old, estimated)
    np.testing.assert_allclose((view.points[young] - view.t[j]) @ view.R[j], in_camera, atol=1e-9)
    np.testing.assert_array_equal(view.points[kept], before_kept)


def test_the_smoothers_relinearise_poses_but_never_the_linear_gps_bias():
    """``isam2_params``: a pose whose update exceeds the threshold is relinearised, a bias variable
    never (its factors are linear in it), however far it moves."""
    import gtsam
    from gtsam.symbol_shorthand import B, X

    from baselines.isam2 import gauss_markov_factor, gps_fix_factor, isam2_params

    isam = gtsam.ISAM2(isam2_params(1.0, 1, partial_relinearization=False))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    values.insert(X(0), gtsam.Pose3())
    values.insert(B(0), np.zeros(2))
    values.insert(B(1), np.zeros(2))
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3(), np.array([20.0, 0.0, 0.0])),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    graph.add(gtsam.PriorFactorPoint2(B(0), np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 10.0)))
    graph.add(gauss_markov_factor(B(0), B(1), 0.9, gtsam.noiseModel.Isotropic.Sigma(2, 1.0)))
    for key in (B(0), B(1)):  # fixes 5 m north of the pose's prior: the bias takes them
        graph.add(gps_fix_factor([X(0)], [1.0], key, np.array([20.0, 5.0, 0.0]), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    isam.update(graph, values)
    isam.update()  # the relinearisation check, one update later
    theta = isam.getLinearizationPoint()
    np.testing.assert_allclose(theta.atPose3(X(0)).translation(), [20.0, 0.0, 0.0], atol=0.05)  # relinearised
    np.testing.assert_allclose(theta.atPoint2(B(1)), [0.0, 0.0])  # never: still where it was inserted
    np.testing.assert_allclose(isam.calculateEstimate().atPoint2(B(1)), [0.0, 5.0], atol=0.1)


def test_a_gps_factor_sees_the_held_linearization_point_itself_not_a_copy():
    """``held_linearization_point``: while a Python object wraps iSAM2's linearisation point, a
    ``CustomFactor`` evaluated by iSAM2 is given that very object (pybind11 reuses it); without it,
    every evaluation is given a copy of the whole Values."""
    import gtsam
    from gtsam.symbol_shorthand import X

    from baselines.isam2 import held_linearization_point

    seen = []

    def error(this, values, H):
        seen.append(values)
        if H is not None:
            H[0] = np.hstack([np.zeros((3, 3)), values.atPose3(this.keys()[0]).rotation().matrix()])
        return values.atPose3(this.keys()[0]).translation()

    def update(isam, key):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(X(key), gtsam.Pose3())
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 1.0), [X(key)], error))
        graph.add(gtsam.PriorFactorPose3(X(key), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
        isam.update(graph, values)

    free = gtsam.ISAM2()
    update(free, 0)
    update(free, 1)
    assert len(seen) >= 2 and len({id(values) for values in seen}) == len(seen)  # a new copy each time
    isam = gtsam.ISAM2()
    held = held_linearization_point(isam)
    seen.clear()
    update(isam, 0)
    update(isam, 1)
    assert len(seen) >= 2 and all(values is held for values in seen)
    assert held.exists(X(1))  # the live linearisation point, not a snapshot
