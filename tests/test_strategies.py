"""Behaviour of UBA, IBA and EBA that the paper states (Sec. 2-5), on a paper-like window."""

import dataclasses

import gtsam
import numpy as np
import pytest

from factors import gps_factor
from fusion import EBA, IBA, UBA, FusionError, FusionProblem, InvalidProblemError, make_strategy
from fusion.solver.models import GraphModel, ProjectionModel
from fusion.solver.strategies import STRATEGIES

ALL = [UBA(), IBA(), EBA()]


@pytest.mark.parametrize("strategy", ALL, ids=lambda s: s.name)
def test_e_t_equal_to_e_star_returns_x_star(window, strategy):
    """Sec. 5.1: with e_t = e(x*) the fusion result equals the SfM result (GPS ignored)."""
    result = dataclasses.replace(strategy, e_t_ratio=1.0).refine(window.problem)
    assert not result.accepted
    assert result.values.equals(window.problem.x_star, 0.0)
    assert result.e_final == window.problem.e_star


@pytest.mark.parametrize("strategy", ALL, ids=lambda s: s.name)
def test_fusion_moves_towards_gps_within_e_t(window, strategy):
    result = strategy.refine(window.problem)
    assert result.accepted
    assert result.e_final < result.e_t == pytest.approx(1.05**2 * window.problem.e_star)
    assert result.gps_distance_final < 0.9 * result.gps_distance_star
    assert result.iterations <= strategy.max_iterations
    assert window.problem.e(result.values) == pytest.approx(result.e_final, rel=1e-9)


def test_iba_keeps_e_below_e_t_at_every_accepted_step(window):
    result = IBA(max_iterations=12).refine(window.problem)
    assert result.gps_distance_final < 0.5 * result.gps_distance_star
    accepted = [r for r in result.trace if r.accepted]
    assert accepted
    assert all(r.e < result.e_t for r in result.trace)
    costs = [r.cost for r in accepted]
    assert all(b < a for a, b in zip(costs, costs[1:]))  # e_I decreases


@pytest.mark.parametrize("gps_offset", [3.0, 12.0])
def test_eba_alpha_and_constraint(gps_offset):
    """alpha in [0, 1], non-increasing; c(x) - alpha c(x*) = 0 after every E-iteration; e < e_t."""
    from fusion.synthetic import make_window

    problem = make_window(np.random.default_rng(5), k=20, matches=300, gps_offset=gps_offset).problem
    result = EBA(max_iterations=8).refine(problem)
    alphas = [1.0] + [r.alpha for r in result.trace]
    assert all(0.0 <= a <= 1.0 for a in alphas)
    assert all(b <= a for a, b in zip(alphas, alphas[1:]))
    e_iterations = [r for r in result.trace if r.kind == "E" and r.accepted]
    assert e_iterations
    assert all(r.c_alpha_norm <= 1e-9 for r in e_iterations)
    assert all(r.e < result.e_t for r in result.trace)
    assert result.alpha == alphas[-1]
    np.testing.assert_allclose(problem.c(result.values), result.alpha * problem.c(), atol=1e-9)


def with_gps_offset(problem, offset):
    gps = {k: v + offset for k, v in problem.gps.items()}
    return problem.with_gps(gps)


def test_uba_output_discarded_above_e_t(window):
    """Sec. 2.5: the UBA output is ignored if e(x) > e_t; here the GPS is 40 m off and beta x 10."""
    problem = with_gps_offset(window.problem, np.array([40.0, 0.0, 0.0]))
    result = UBA(beta_scale=10.0, max_iterations=10).refine(problem)
    assert not result.accepted
    assert result.values.equals(problem.x_star, 0.0)
    assert "e_t" in result.reason
    assert any(r.accepted for r in result.trace)  # UBA did move; its output was discarded


def test_uba_converges_to_gtsam_levenberg_marquardt(small_window):
    """UBA to convergence minimises Eq. 1: the same minimum as GTSAM's LM on the image factors plus a
    GPSFactor of sigma beta^-1/2, with the fixed keys held by NonlinearEquality."""
    problem = small_window.problem
    result = UBA(max_iterations=60, min_decrease=0.0).refine(problem)
    (key, xyz), = problem.gps.items()
    graph = problem.graph.clone()
    graph.add(gps_factor(key, xyz, result.beta))
    for k in problem.fixed:
        graph.add(gtsam.NonlinearEqualityPose3(k, problem.x_star.atPose3(k)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(200)
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    expected = gtsam.LevenbergMarquardtOptimizer(graph, problem.x_star, params).optimize()
    ours = result.values
    for k in small_window.camera_keys:
        np.testing.assert_allclose(ours.atPose3(int(k)).translation(), expected.atPose3(int(k)).translation(),
                                   atol=1e-6)
    e_u_ours = result.e_final + result.beta * result.gps_distance_final**2
    assert e_u_ours == pytest.approx(2.0 * graph.error(expected), rel=1e-9)


def test_generic_gtsam_path_equals_fast_path(small_window):
    """The same problem through GTSAM's own linearisation (generic path) gives the same result."""
    fast = small_window.problem
    assert isinstance(FusionProblem(fast.graph, fast.x_star, fast.gps, fast.fixed).model,
                      ProjectionModel)  # the graph is recognised...
    generic = FusionProblem(fast.graph, fast.x_star, fast.gps, fast.fixed, fast_path=False)  # ...or not
    assert isinstance(generic.model, GraphModel)
    for name in STRATEGIES:
        a, b = make_strategy(name).refine(fast), make_strategy(name).refine(generic)
        assert a.accepted == b.accepted and a.iterations == b.iterations
        assert a.e_final == pytest.approx(b.e_final, rel=1e-9)
        key = int(small_window.newest)
        np.testing.assert_allclose(a.position(key), b.position(key), atol=1e-7)


def test_user_graph_with_other_factor_types(small_window):
    """A GTSAM user's graph with a factor type we do not vectorise goes through the generic path."""
    base = small_window.problem
    graph = base.graph.clone()
    first, second = (int(k) for k in small_window.camera_keys[-2:])
    rel = base.x_star.atPose3(first).between(base.x_star.atPose3(second))
    graph.add(gtsam.BetweenFactorPose3(first, second, rel, gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    problem = FusionProblem(graph, base.x_star, base.gps, base.fixed)
    assert isinstance(problem.model, GraphModel)
    for name in STRATEGIES:
        result = make_strategy(name).refine(problem)
        assert result.accepted and result.e_final < result.e_t
        assert result.gps_distance_final < result.gps_distance_star


def test_several_gps_keys():
    from fusion.synthetic import make_window

    problem = make_window(np.random.default_rng(3), k=20, matches=300, gps_keys=3).problem
    assert len(problem.x1_index) == 9
    for name in STRATEGIES:
        result = make_strategy(name).refine(problem)
        assert result.accepted and result.e_final < result.e_t
        assert result.gps_distance_final < 0.5 * result.gps_distance_star


def test_eq21_predicts_the_increase_of_e(window):
    """Eq. 21: moving x1 by a small Delta_1 and x2 by -H2^-1 H21 Delta_1 raises e by
    0.5 Delta_1^T (H1 - H12 H2^-1 H21) Delta_1 (within 5 %)."""
    problem = window.problem
    delta1 = 0.05 * np.array([1.0, -0.5, 0.2])  # 5 cm
    predicted = problem.predicted_increase(delta1)
    moved = problem.model.retract(problem._x_star, problem.minimising_step(delta1))
    increase = problem.model.error(moved) - problem.e_star
    assert predicted > 0
    assert increase == pytest.approx(predicted, rel=0.05)


def test_make_strategy_by_name_passes_parameters(window):
    result = make_strategy("EBA", max_iterations=2).refine(window.problem)
    assert result.strategy == "eba" and result.iterations <= 2
    with pytest.raises(FusionError, match="unknown strategy"):
        make_strategy("sqp")


def test_make_strategy_scales_the_weight_of_eq22():
    from fusion import make_strategy

    assert make_strategy("uba", 2.0) == UBA(beta_scale=2.0)
    assert make_strategy("iba", 0.5) == IBA(gamma_scale=0.5)
    assert make_strategy("eba") == EBA()
    with pytest.raises(FusionError, match="no weight"):
        make_strategy("eba", 2.0)


def test_eba_solving_each_tried_alpha_equals_eq19(monkeypatch):
    """With many GPS keys EBA solves each tried alpha on its own instead of Eq. 19's 1 + 3 n columns:
    the same iterations, the same result (to 1e-9)."""
    import fusion.solver.strategies as strategies
    from fusion.synthetic import make_window

    problem = make_window(np.random.default_rng(3), k=20, matches=300, gps_keys=3).problem
    together = EBA(max_iterations=6).refine(problem)
    monkeypatch.setattr(strategies, "EQ19_MAX_COLUMNS", 0)
    each = EBA(max_iterations=6).refine(problem)
    assert [(r.kind, r.accepted) for r in each.trace] == [(r.kind, r.accepted) for r in together.trace]
    assert each.alpha == together.alpha and each.e_final == pytest.approx(together.e_final, rel=1e-9)
    np.testing.assert_allclose(problem.c(each.values), problem.c(together.values), atol=1e-9)


@pytest.mark.parametrize("name", ["uba", "iba"])
def test_axis_weights_hold_the_weighted_axis_closer(name):
    """The GPS term c^T diag(1, 1, 100) c (``axis_weights``, the markov fusions' heights): the final
    height offsets are a fraction of those of the paper's ||c||^2, the horizontal ones larger; e < e_t."""
    from fusion.synthetic import make_window

    base = make_window(np.random.default_rng(3), k=20, matches=300, gps_keys=3).problem
    offsets = {}
    for weights in (None, (1.0, 1.0, 100.0)):
        problem = FusionProblem._from_arrays(base.model, base._x_star, base.gps, e_star=base.e_star, axis_weights=weights)
        result = make_strategy(name).refine(problem)
        assert result.accepted and result.e_final < result.e_t
        offsets[weights] = np.array([problem.model.position(result._state, k) - xyz for k, xyz in problem.gps.items()])
    paper, weighted = offsets[None], offsets[(1.0, 1.0, 100.0)]
    assert np.abs(weighted[:, 2]).sum() < 0.5 * np.abs(paper[:, 2]).sum()
    assert np.linalg.norm(weighted[:, :2]) > np.linalg.norm(paper[:, :2])
    with pytest.raises(InvalidProblemError, match="axis weights must be 3 positive numbers"):
        FusionProblem._from_arrays(base.model, base._x_star, base.gps, axis_weights=(1.0, 0.0, 1.0))
