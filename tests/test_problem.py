"""FusionProblem: the paper's e and c, and clear errors on bad input."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from fusion import FusionError, FusionProblem, InvalidProblemError


@pytest.fixture(scope="module")
def parts(small_window):
    p = small_window.problem
    return p.graph, p.x_star, p.gps, p.fixed


def test_e_and_c(parts, small_window):
    graph, values, gps, fixed = parts
    problem = FusionProblem(graph, values, gps, fixed)
    assert problem.e() == pytest.approx(2.0 * graph.error(values), rel=1e-12)
    (key, xyz), = gps.items()
    np.testing.assert_allclose(problem.c(), values.atPose3(key).translation() - xyz)
    moved = gtsam.Values(values)
    pose = values.atPose3(key)
    moved.update(key, gtsam.Pose3(pose.rotation(), xyz))
    np.testing.assert_allclose(problem.c(moved), 0.0, atol=1e-12)
    assert problem.e(moved) > problem.e()


def test_gps_key_absent_from_graph(parts):
    graph, values, _, fixed = parts
    with pytest.raises(InvalidProblemError, match="not a variable with a position"):
        FusionProblem(graph, values, {X(999): np.zeros(3)}, fixed)


def test_gps_key_fixed(parts):
    graph, values, gps, fixed = parts
    key = next(iter(fixed))
    with pytest.raises(InvalidProblemError, match="fixed"):
        FusionProblem(graph, values, {key: np.zeros(3)}, fixed)


def test_nan_gps_position(parts):
    graph, values, gps, fixed = parts
    (key, _), = gps.items()
    with pytest.raises(InvalidProblemError, match="not finite"):
        FusionProblem(graph, values, {key: np.array([0.0, np.nan, 0.0])}, fixed)


def test_nan_in_values(parts):
    graph, values, gps, fixed = parts
    bad = gtsam.Values(values)
    (key, _), = gps.items()
    bad.update(key, gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0.0, 0.0])))
    with pytest.raises(InvalidProblemError, match="not finite"):
        FusionProblem(graph, bad, gps, fixed)


def test_empty_graph(parts):
    _, values, gps, fixed = parts
    with pytest.raises(InvalidProblemError, match="empty"):
        FusionProblem(gtsam.NonlinearFactorGraph(), values, gps, fixed)


def test_no_gps(parts):
    graph, values, _, fixed = parts
    with pytest.raises(InvalidProblemError, match="no GPS"):
        FusionProblem(graph, values, {}, fixed)


def test_zero_error(small_window):
    """Noise-free measurements give e(x*) = 0, which e_t and Eq. 22 cannot scale."""
    truth = small_window.true_state
    model = small_window.problem.model
    values = model.to_values(truth)
    graph = gtsam.NonlinearFactorGraph()
    cal = model.factors.calibration.to_gtsam()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    for pk, lk in zip(model.factors.pose_keys[:200], model.factors.point_keys[:200]):
        camera = gtsam.PinholeCameraCal3_S2(values.atPose3(int(pk)), cal)
        graph.add(gtsam.GenericProjectionFactorCal3_S2(camera.project(values.atPoint3(int(lk))), noise,
                                                       int(pk), int(lk), cal))
    key = int(model.factors.pose_keys[199])
    with pytest.raises(InvalidProblemError, match="e\\(x\\*\\) = 0"):
        FusionProblem(graph, values, {key: np.zeros(3)}, small_window.problem.fixed)


def test_values_missing_a_key(parts):
    graph, values, gps, fixed = parts
    partial = gtsam.Values()
    partial.insert(next(iter(gps)), values.atPose3(next(iter(gps))))
    with pytest.raises(FusionError, match="no entry|values"):
        FusionProblem(graph, partial, gps, fixed)
