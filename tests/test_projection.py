"""The vectorised reprojection factors equal GTSAM's GenericProjectionFactorCal3_S2 (to 1e-9)."""

import gtsam
import numpy as np
import pytest

from factors import Calibration, ProjectionFactors
from fusion.solver.models import ProjectionModel


def test_residuals_and_jacobians_equal_gtsam(small_window):
    problem = small_window.problem
    model = problem.model
    values = problem.x_star_values
    graph = problem.graph
    E, Jc, Jp = model.factors.linearize(problem.x_star.R, problem.x_star.t, problem.x_star.points,
                                        model.obs_camera, model.obs_point)
    for i in range(0, graph.size(), 7):
        factor = graph.at(i)
        A, b = factor.linearize(values).jacobian()  # whitened [d/d pose (Expmap chart), d/d point]
        R = values.atPose3(factor.keys()[0]).rotation().matrix()
        np.testing.assert_allclose(E[i], -b, atol=1e-9)
        np.testing.assert_allclose(Jc[i, :, :3], A[:, :3], atol=1e-9)
        np.testing.assert_allclose(Jc[i, :, 3:], A[:, 3:6] @ R.T, atol=1e-9)  # u = R v (world chart)
        np.testing.assert_allclose(Jp[i], A[:, 6:], atol=1e-9)


def test_error_is_twice_gtsam_graph_error(small_window):
    problem = small_window.problem
    assert problem.e() == pytest.approx(2.0 * problem.graph.error(problem.x_star_values), rel=1e-12)


def test_point_behind_camera_matches_gtsam_cheirality():
    cal = Calibration(fx=400.0, fy=410.0, cx=300.0, cy=200.0, skew=0.5)
    factors = ProjectionFactors(np.array([1, 1], np.uint64), np.array([2, 3], np.uint64),
                                np.array([[10.0, 20.0], [30.0, 40.0]]), np.array([1.5, 1.5]), cal)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3())
    values.insert(2, gtsam.Point3(0.5, 0.2, -3.0))  # behind
    values.insert(3, gtsam.Point3(0.5, 0.2, 3.0))
    model = ProjectionModel(factors, np.array([1], np.uint64), np.array([2, 3], np.uint64))
    state = model.state_from_values(values)
    graph = factors.to_graph()
    assert model.error(state) == pytest.approx(2.0 * graph.error(values), rel=1e-12)
    E, Jc, Jp = factors.linearize(state.R, state.t, state.points, model.obs_camera, model.obs_point)
    assert np.all(Jc[0] == 0) and np.all(Jp[0] == 0)


def test_graph_round_trip(small_window):
    factors = small_window.problem.model.factors
    back = ProjectionFactors.from_graph(factors.to_graph())
    np.testing.assert_array_equal(back.pose_keys, factors.pose_keys)
    np.testing.assert_array_equal(back.point_keys, factors.point_keys)
    np.testing.assert_array_equal(back.measured, factors.measured)
    assert back.calibration == factors.calibration


def test_from_graph_declines_other_factor_types(small_window):
    graph = small_window.problem.graph.clone()
    graph.add(gtsam.PriorFactorPoint3(int(small_window.point_keys[0]), np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    assert ProjectionFactors.from_graph(graph) is None
