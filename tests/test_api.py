"""The strategies as a GTSAM program uses them: the optimizer-style interface, x* by minimise, GPS keys
of cameras and NavStates, an antenna lever arm, marginal covariances, bad input."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from fusion import EBA, IBA, UBA, FusionError, FusionOptimizer, FusionProblem, InvalidProblemError, minimise

ALL = [UBA(), IBA(), EBA()]


@pytest.mark.parametrize("strategy", ALL, ids=lambda s: s.name)
def test_the_optimizer_iterates_to_what_refine_returns(small_window, strategy):
    problem = small_window.problem
    seen = []
    optimizer = FusionOptimizer(problem, strategy, callback=seen.append)
    records = []
    e_t = strategy.e_t_ratio * problem.e_star
    while (record := optimizer.iterate()) is not None:
        records.append(record)
        e = problem.e(optimizer.values())  # the current estimate is the one the record describes
        assert e == pytest.approx(record.e, rel=1e-12)
        if strategy.name != "uba":  # IBA and EBA keep e < e_t at every iterate; UBA checks at its end
            assert e < e_t
    result, expected = optimizer.result, strategy.refine(problem)
    assert records == seen == list(result.trace) and optimizer.iterations() == len(records)
    assert result.e_final == expected.e_final and result.accepted == expected.accepted
    np.testing.assert_array_equal(optimizer.values().atPose3(small_window.newest).translation(),
                                  expected.values.atPose3(small_window.newest).translation())
    assert FusionOptimizer(problem, strategy).optimize().e_final == expected.e_final
    assert optimizer.iterate() is None  # finished


def test_minimise_returns_x_star(small_window):
    """From a perturbed start, minimise comes back to the minimiser of e (e within 1e-6)."""
    problem = small_window.problem
    start = gtsam.Values(problem.x_star)
    rng = np.random.default_rng(0)
    for k in small_window.camera_keys[len(problem.fixed):]:
        pose = start.atPose3(int(k))
        start.update(int(k), gtsam.Pose3(pose.rotation(), pose.translation() + 0.02 * rng.standard_normal(3)))
    found = minimise(problem.graph, start, problem.fixed)
    assert 2.0 * problem.graph.error(found) == pytest.approx(problem.e_star, rel=1e-6)


def test_covariance_equals_gtsam_marginals(small_window):
    """FusionResult.covariance = (J^T J)^-1 of the whitened residuals, fixed keys constant; equal to
    gtsam.Marginals with the fixed keys held by tight priors (GTSAM's chart: body-frame translation)."""
    problem = small_window.problem
    result = UBA().refine(problem)
    graph = problem.graph.clone()
    for k in problem.fixed:
        graph.add(gtsam.PriorFactorPose3(k, result.values.atPose3(k), gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)))
    marginals = gtsam.Marginals(graph, result.values)
    for k in (small_window.newest, int(small_window.camera_keys[len(problem.fixed) + 2])):
        R = result.values.atPose3(k).rotation().matrix()
        T = np.block([[np.eye(3), np.zeros((3, 3))], [np.zeros((3, 3)), R]])
        expected = T @ marginals.marginalCovariance(k) @ T.T
        np.testing.assert_allclose(result.covariance(k), expected, rtol=0.01, atol=0.01 * np.abs(expected).max())
    point = int(small_window.point_keys[5])
    np.testing.assert_allclose(result.covariance(point), marginals.marginalCovariance(point), rtol=0.01)


def test_covariance_of_a_fixed_or_unknown_key_is_a_one_line_error(small_window):
    result = EBA().refine(small_window.problem)
    with pytest.raises(InvalidProblemError, match="fixed"):
        result.covariance(next(iter(small_window.problem.fixed)))
    with pytest.raises(InvalidProblemError, match="not a variable"):
        result.covariance(X(999))


def lever_problem(small_window, lever):
    """GPS = the true antenna position of the newest camera (t + R l) plus a 0.6 m error."""
    p = small_window.problem
    key = small_window.newest
    i = list(small_window.camera_keys).index(np.uint64(key))
    truth = small_window.true_state
    gps = {key: truth.t[i] + truth.R[i] @ lever + np.array([0.5, -0.3, 0.0])}
    return p.with_gps(gps, lever_arm=lever)


@pytest.mark.parametrize("strategy", ALL, ids=lambda s: s.name)
def test_a_lever_arm_moves_the_antenna_to_the_gps(small_window, strategy):
    lever = np.array([0.3, -1.2, 0.5])  # body (camera) frame: right, down, forward
    problem = lever_problem(small_window, lever)
    key = small_window.newest
    antenna = problem.model.position(problem._x_star, key)
    camera = problem.model.model.position(problem._x_star, key)
    np.testing.assert_allclose(antenna, camera + problem.model.rotation(problem._x_star, key) @ lever, atol=1e-12)
    result = strategy.refine(problem)
    assert result.accepted and result.e_final < result.e_t
    assert result.gps_distance_final < 0.8 * result.gps_distance_star  # the antenna, not the camera centre
    if strategy.name == "eba":  # c(x) - alpha c(x*) = 0 after every E-iteration, as without a lever arm
        assert all(r.c_alpha_norm <= 1e-9 for r in result.trace if r.kind == "E" and r.accepted)
        np.testing.assert_allclose(problem.c(result.values), result.alpha * problem.c(), atol=1e-9)


def test_a_zero_lever_arm_changes_nothing(small_window):
    p = small_window.problem
    plain = EBA().refine(p)
    zero = EBA().refine(p.with_gps(p.gps, lever_arm=np.zeros(3)))
    assert zero.e_final == pytest.approx(plain.e_final, rel=1e-12)
    np.testing.assert_allclose(zero.position(small_window.newest), plain.position(small_window.newest), atol=1e-12)


@pytest.mark.parametrize("lever", [[1.0, 2.0], [np.nan, 0.0, 0.0], "up", [[1, 2, 3]] * 2])
def test_a_lever_arm_that_is_not_3_finite_numbers(small_window, lever):
    p = small_window.problem
    with pytest.raises(FusionError, match="lever arm must be 3 finite numbers"):
        p.with_gps(p.gps, lever_arm=lever)


def test_a_gps_key_without_a_position(small_window):
    p = small_window.problem
    point = int(small_window.point_keys[0])
    with pytest.raises(InvalidProblemError, match="not a variable with a position"):
        FusionProblem(p.graph, p.x_star, {point: np.zeros(3)}, p.fixed)
