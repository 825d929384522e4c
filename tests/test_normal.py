"""The Schur-complement solver equals a dense solve of the same system (algebra tier, 1e-9)."""

import numpy as np
import pytest

from fusion.solver.costs import Barrier
from fusion import IBA
from fusion.solver.normal import Step
from fusion.solver.strategies import iba_step


def dense(lin):
    """H as a dense matrix (small windows only) and the flattening of a Step."""
    nr = lin.U.shape[0]
    npt = lin.V.shape[0]
    H = np.zeros((nr + 3 * npt, nr + 3 * npt))
    H[:nr, :nr] = lin.U
    W = lin.W.toarray()
    H[:nr, nr:] = W
    H[nr:, :nr] = W.T
    for p in range(npt):
        H[nr + 3 * p : nr + 3 * p + 3, nr + 3 * p : nr + 3 * p + 3] = lin.V[p]
    return H


def flat(step):
    return np.concatenate([step.reduced, step.points.reshape(-1)])


@pytest.fixture(scope="module")
def system(small_window):
    problem = small_window.problem
    lin = problem.model.linearize(problem.x_star)
    return problem, lin, dense(lin)


def test_hessian_is_symmetric_positive_definite(system):
    _, _, H = system
    np.testing.assert_allclose(H, H.T, atol=1e-9 * np.abs(H).max())
    assert np.linalg.eigvalsh(H).min() > 0


def test_solve_equals_dense_solve(system):
    _, lin, H = system
    damping = lin.diagonal() * 1e-3
    x = lin.solve(damping, -lin.g)
    expected = np.linalg.solve(H + np.diag(flat(damping)), -flat(lin.g))
    np.testing.assert_allclose(flat(x), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_several_right_hand_sides_and_frozen_unknowns(system):
    problem, lin, H = system
    rng = np.random.default_rng(0)
    rhs = Step(rng.standard_normal((lin.U.shape[0], 3)), rng.standard_normal((lin.V.shape[0], 3, 3)))
    frozen = problem.x1_index
    x = lin.solve(lin.diagonal() * 1e-2, rhs, frozen=frozen)
    keep = np.setdiff1d(np.arange(H.shape[0]), frozen)
    A = (H + np.diag(flat(lin.diagonal() * 1e-2)))[np.ix_(keep, keep)]
    for i in range(3):
        col = rhs.column(i)
        expected = np.zeros(H.shape[0])
        expected[keep] = np.linalg.solve(A, flat(col)[keep])
        got = flat(x.column(i))
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
        assert np.all(got[frozen] == 0)


def test_iba_sherman_morrison_step_equals_dense_solve(system):
    """Eq. 15-17 with one factorisation and two right-hand sides = a dense solve of
    (H_I + lambda diag(H_I)) Delta = -g_I with H_I of Eq. 6 (rank-one term included)."""
    problem, lin, H = system
    e = problem.e_star
    c = problem.c()
    e_t = IBA().e_t_ratio * e
    barrier = Barrier(gamma=(e_t - e) * float(c @ c) / 10.0, e_t=e_t)
    lam = 1e-3
    step = iba_step(problem, lin, barrier, lam, e, c)

    g = flat(lin.g)
    P = np.zeros((len(c), H.shape[0]))
    P[np.arange(len(c)), problem.x1_index] = 1.0
    s = barrier.gamma / (e_t - e) ** 2
    H_I = s * H + 2.0 * barrier.gamma / (e_t - e) ** 3 * np.outer(g, g) + 2.0 * P.T @ P  # Eq. 6
    g_I = s * g + 2.0 * P.T @ c
    expected = np.linalg.solve(H_I + lam * np.diag(np.diag(H_I)), -g_I)
    np.testing.assert_allclose(flat(step), expected, rtol=1e-8, atol=1e-9 * np.abs(expected).max())


def test_column_is_a_column_of_h(system):
    problem, lin, H = system
    for i in problem.x1_index:
        np.testing.assert_allclose(flat(lin.column(int(i))), H[:, i], atol=0)


def test_times_matches_dense_product(system):
    _, lin, H = system
    x = lin.g
    np.testing.assert_allclose(flat(lin.times(x)), H @ flat(x), rtol=1e-12, atol=1e-9 * np.abs(H @ flat(x)).max())


@pytest.mark.parametrize("generic", [False, True], ids=["compiled", "gtsam"])
def test_the_banded_sparse_path_equals_the_dense_one(small_window, monkeypatch, generic):
    """Above DENSE_LIMIT the reduced system stays sparse and is factorised as a band (RCM ordering):
    the same solution as the dense path, also with frozen unknowns (EBA's x1), to 1e-9."""
    import fusion.solver.models as models
    from fusion import FusionProblem

    problem = small_window.problem
    if generic:
        problem = FusionProblem(problem.graph, problem.x_star_values, problem.gps, problem.fixed, fast_path=False)
    x = problem.x_star
    dense_lin = problem.model.linearize(x)
    monkeypatch.setattr(models, "DENSE_LIMIT", 0)
    sparse_lin = problem.model.linearize(x)
    assert sparse_lin.sparse and not dense_lin.sparse
    damping = dense_lin.diagonal() * 1e-3
    rhs = Step.stack([-dense_lin.g] + [dense_lin.column(int(i)) for i in problem.x1_index])
    for frozen in (None, problem.x1_index):
        a, b = dense_lin.solve(damping, rhs, frozen), sparse_lin.solve(damping, rhs, frozen)
        scale = np.abs(a.reduced).max()
        np.testing.assert_allclose(b.reduced, a.reduced, atol=1e-9 * scale)
        np.testing.assert_allclose(b.points, a.points, atol=1e-9 * scale)
    np.testing.assert_allclose(sparse_lin.column(4).reduced, dense_lin.column(4).reduced, atol=1e-12)
