"""The vectorised reprojection factors equal GTSAM's GenericProjectionFactorCal3_S2 (to 1e-9)."""

import gtsam
import numpy as np
import pytest

from factors import Calibration, ProjectionFactors
from fusion.solver.models import ProjectionModel


def test_residuals_and_jacobians_equal_gtsam(small_window):
    problem = small_window.problem
    model = problem.model
    values = problem.x_star
    graph = problem.graph
    E, Jc, Jp = model.factors.linearize(problem._x_star.R, problem._x_star.t, problem._x_star.points,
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
    assert problem.e() == pytest.approx(2.0 * problem.graph.error(problem.x_star), rel=1e-12)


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


def test_normal_equations_are_the_blocks_of_two_j_transpose_j():
    """One pass's U, V, W, g equal the products of linearize's Jacobians, with fixed cameras and points,
    a point behind a camera, a (camera, point) pair observed twice and a W block no observation fills."""
    rng = np.random.default_rng(5)
    cal = Calibration(fx=400.0, fy=410.0, cx=300.0, cy=200.0, skew=0.5)
    n_cams, n_pts, m = 4, 30, 90
    R = np.array([gtsam.Rot3.Expmap(rng.normal(0, 0.1, 3)).matrix() for _ in range(n_cams)])
    t = rng.normal(0, 0.5, (n_cams, 3))
    points = rng.normal(0, 1, (n_pts, 3)) + [0.0, 0.0, 6.0]
    points[0, 2] = -5.0  # behind every camera
    cam, pt = rng.integers(0, n_cams, m), rng.integers(0, n_pts, m)
    cam[1], pt[1] = cam[0], pt[0] = 1, 0
    cam[2], pt[2] = cam[3], pt[3] = 2, 5  # observed twice
    factors = ProjectionFactors(np.zeros(m, np.uint64), np.zeros(m, np.uint64),
                                rng.uniform(0, 400, (m, 2)), rng.uniform(0.5, 2, m), cal)
    cam_slot = np.array([-1, 0, 1, 2])  # camera 0 fixed
    pt_slot = np.arange(n_pts) - 3  # points 0-2 fixed
    pairs = sorted({(cam_slot[c], pt_slot[p]) for c, p in zip(cam, pt) if cam_slot[c] >= 0 and pt_slot[p] >= 0})
    w_block = np.array([pairs.index((cam_slot[c], pt_slot[p])) if cam_slot[c] >= 0 and pt_slot[p] >= 0 else -1
                        for c, p in zip(cam, pt)])
    e, U, gc, V, gp, W = factors.normal_equations(R, t, points, cam, pt, cam_slot, pt_slot, w_block, 3, n_pts - 3,
                                                  len(pairs) + 1)
    E, Jc, Jp = factors.linearize(R, t, points, cam, pt)
    assert np.all(Jc[pt == 0] == 0) and np.all(Jp[pt == 0] == 0)
    U_ref, gc_ref = np.zeros((3, 6, 6)), np.zeros((3, 6))
    V_ref, gp_ref, W_ref = np.zeros((n_pts - 3, 3, 3)), np.zeros((n_pts - 3, 3)), np.zeros((len(pairs) + 1, 6, 3))
    for i, (c, p) in enumerate(zip(cam_slot[cam], pt_slot[pt])):
        if c >= 0:
            U_ref[c] += 2 * Jc[i].T @ Jc[i]
            gc_ref[c] += 2 * Jc[i].T @ E[i]
        if p >= 0:
            V_ref[p] += 2 * Jp[i].T @ Jp[i]
            gp_ref[p] += 2 * Jp[i].T @ E[i]
        if c >= 0 and p >= 0:
            W_ref[w_block[i]] += 2 * Jc[i].T @ Jp[i]
    assert e == pytest.approx(float(np.sum(E**2)), rel=1e-12)
    for got, ref in ((U, U_ref), (gc, gc_ref), (V, V_ref), (gp, gp_ref), (W, W_ref)):
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    assert np.all(W[-1] == 0.0)  # the block no observation adds to
