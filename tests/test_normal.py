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
    lin = problem.model.linearize(problem._x_star)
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


def test_combine_is_the_weighted_sum_of_the_columns():
    """Step.combine (Eq. 19's Delta_2^b c) on the columns EBA slices out of a solve (not contiguous)."""
    rng = np.random.default_rng(3)
    solution = Step(rng.standard_normal((12, 4)), rng.standard_normal((7, 3, 4)))
    columns = Step(solution.reduced[:, 1:], solution.points[:, :, 1:])
    c = rng.standard_normal(3)
    combined = columns.combine(c)
    expected = sum((columns.column(i) * c[i] for i in range(1, 3)), columns.column(0) * c[0])
    np.testing.assert_allclose(combined.reduced, expected.reduced, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(combined.points, expected.points, rtol=1e-14, atol=1e-15)
    assert combined.points.shape == (7, 3)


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
        problem = FusionProblem(problem.graph, problem.x_star, problem.gps, problem.fixed, fast_path=False)
    x = problem._x_star
    dense_lin = problem.model.linearize(x)
    monkeypatch.setattr(models, "DENSE_LIMIT", dict.fromkeys((1, 6), 0))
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


# --- a GPS error correlated in time (costs.GaussMarkovGPS, beyond the paper) --------------------------

def test_the_gauss_markov_precision_is_the_inverse_of_its_covariance():
    """Q of c^T Q c (the bias states eliminated) = Sigma^-1 with Sigma_ij = exp(-|t_i - t_j| / tau),
    per axis, the axes independent; keys may come in any order."""
    from fusion.solver.costs import GaussMarkovGPS

    t = np.random.default_rng(3).permutation(np.cumsum(np.random.default_rng(4).uniform(0.1, 20.0, 40)))
    Q = GaussMarkovGPS(tau=30.0).precision(t).toarray()
    sigma = np.exp(-np.abs(t[:, None] - t[None, :]) / 30.0)
    for axis in range(3):
        np.testing.assert_allclose(Q[axis::3, axis::3] @ sigma, np.eye(len(t)), atol=1e-9)
    assert np.all(Q[0::3, 1::3] == 0) and np.all(Q[0::3, 2::3] == 0)
    with pytest.raises(ValueError, match="all different"):
        GaussMarkovGPS(tau=30.0).precision(np.array([0.0, 1.0, 1.0]))


@pytest.fixture(scope="module")
def correlated(small_window):
    """The small window with GPS on every free keyframe, off by a smooth error (~1 m) plus 0.1 m of
    noise, and a 30 s Gauss-Markov GPS error model."""
    from fusion import FusionProblem
    from fusion.solver.costs import GaussMarkovGPS

    base = small_window.problem
    model, x = base.model, base._x_star
    keys = [int(k) for k in model.position_index if int(k) not in base.fixed]
    rng = np.random.default_rng(5)
    smooth = np.array([0.8, -0.5, 0.3])
    gps = {k: model.position(x, k) + smooth * (1.0 + 0.1 * i) + rng.normal(0.0, 0.1, 3) for i, k in enumerate(keys)}
    times = {k: 0.3 * i for i, k in enumerate(keys)}
    return base.with_gps(gps, gps_error=GaussMarkovGPS(30.0), gps_times=times)


@pytest.mark.parametrize("path", ["dense", "banded"])
def test_the_iba_step_with_a_correlated_gps_equals_dense_solve(correlated, monkeypatch, path):
    """IBA's step with the GPS term c^T Q c (Q couples the GPS keys: added to the reduced system) =
    a dense solve of (H_I + lambda diag(H_I)) Delta = -g_I, H_I = s H + g~ g~^T + 2 P^T Q P, to 1e-9;
    on the dense path and on the banded sparse one."""
    import fusion.solver.models as models
    from fusion.solver.costs import SquaredGPSDistance

    problem = correlated
    monkeypatch.setattr(models, "DENSE_LIMIT", dict.fromkeys((1, 6), 10**9 if path == "dense" else 0))
    lin = problem.model.linearize(problem._x_star)
    assert lin.sparse == (path == "banded")
    H = _dense_sparse(lin) if lin.sparse else dense(lin)
    e, c = problem.e_star, problem.c()
    Q = problem.gps_precision.toarray()
    assert np.count_nonzero(Q - np.diag(np.diag(Q))) > 0
    e_t = IBA().e_t_ratio * e
    distance = SquaredGPSDistance(1.0, problem.gps_precision)
    barrier = Barrier(gamma=(e_t - e) * distance.value(c) / 10.0, e_t=e_t)
    lam = 1e-3
    step = iba_step(problem, lin, barrier, lam, e, c, distance)

    g = flat(lin.g)
    P = np.zeros((len(c), H.shape[0]))
    P[np.arange(len(c)), problem.x1_index] = 1.0
    s = barrier.gamma / (e_t - e) ** 2
    H_I = s * H + 2.0 * barrier.gamma / (e_t - e) ** 3 * np.outer(g, g) + 2.0 * P.T @ Q @ P
    g_I = s * g + 2.0 * P.T @ Q @ c
    expected = np.linalg.solve(H_I + lam * np.diag(np.diag(H_I)), -g_I)
    np.testing.assert_allclose(flat(step), expected, rtol=1e-8, atol=1e-9 * np.abs(expected).max())


def _dense_sparse(lin):
    from dataclasses import replace
    return dense(replace(lin, U=lin.U.toarray()))


def test_uba_and_iba_with_a_correlated_gps_keep_e_below_e_t_and_approach_the_gps(correlated):
    """The strategies with c^T Q c: the output has e < e_t and a smaller c^T Q c than x* (UBA at
    beta x 0.3: at the paper's beta its output on this window has e >= e_t, with Q as without)."""
    from fusion import UBA
    from fusion.solver.costs import SquaredGPSDistance

    problem = correlated
    distance = SquaredGPSDistance(1.0, problem.gps_precision)
    for strategy in (UBA(max_iterations=20, beta_scale=0.3), IBA(max_iterations=20)):
        result = strategy.refine(problem)
        assert result.accepted, result.reason
        assert result.e_final < result.e_t
        assert distance.value(problem.c(result.values)) < 0.9 * distance.value(problem.c())


def test_plus_a_coupling_no_point_makes_grows_the_band(correlated, monkeypatch):
    """``NormalEquations.plus`` with a term coupling the first and last GPS-keyed cameras (no point
    sees both): on the banded path the pattern grows, and the solve equals the dense one to 1e-9."""
    import scipy.sparse as sp

    import fusion.solver.models as models

    problem = correlated
    monkeypatch.setattr(models, "DENSE_LIMIT", dict.fromkeys((1, 6), 0))
    lin = problem.model.linearize(problem._x_star)
    first, last = problem.x1_index[:3], problem.x1_index[-3:]
    n = len(lin.g.reduced)
    a = 0.3 * np.abs(lin.U.diagonal()).max()  # a (e_f - e_l)(e_f - e_l)^T per coordinate: positive semi-definite
    rows, cols = np.r_[first, last, first, last], np.r_[first, last, last, first]
    M = sp.coo_matrix((np.r_[np.full(6, a), np.full(6, -a)], (rows, cols)), shape=(n, n)).tocsr()
    pairs = lin.blocks.pairs[0]
    assert not np.any((pairs[:, 0] == first[0] // 6) & (pairs[:, 1] == last[0] // 6))
    coupled = lin.plus(M)
    assert coupled.blocks is not lin.blocks
    damping = lin.diagonal() * 1e-3
    x = coupled.solve(damping, -lin.g)
    H = _dense_sparse(lin)
    H[:n, :n] += M.toarray()
    expected = np.linalg.solve(H + np.diag(flat(damping)), -flat(lin.g))
    np.testing.assert_allclose(flat(x), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_the_point_elimination_equals_the_dense_schur_complement():
    """S = U + D - W (V + D_p)^-1 W^T and r = b_c - W (V + D_p)^-1 b_p (upper triangle, 1e-12), for
    points on consecutive cameras (BLAS spans), with a gap or without observations (scalar loops),
    and with a V_p that is invertible but not positive definite (the scalar fallback inside a span)."""
    import scipy.sparse as sp

    from fusion.solver.kernels import DGEMM, DSYRK, KERNELS
    from fusion.solver.normal import NormalEquations

    rng = np.random.default_rng(3)
    n_cams, tracks = 7, [(0, 3), (0, 3), (2, 4), (2, 4), (2, 4), (5, 7), (1, 2), (0, 7)]
    cams = [list(range(a, b)) for a, b in tracks] + [[0, 2, 3], [1, 4, 6], []]  # two gaps, one empty
    W = np.zeros((6 * n_cams, 3 * len(cams)))
    for p, seen in enumerate(cams):
        for c in seen:
            W[6 * c:6 * c + 6, 3 * p:3 * p + 3] = rng.standard_normal((6, 3))
    V = np.array([(lambda a: a @ a.T + np.eye(3))(rng.standard_normal((3, 3))) for _ in cams])
    V[3] = np.diag([2.0, 1.0, -0.5])  # invertible, indefinite: inside the span (2, 4)
    J = rng.standard_normal((6 * n_cams + 5, 6 * n_cams))
    U = J.T @ J
    g = Step(rng.standard_normal(6 * n_cams), rng.standard_normal((len(cams), 3)))
    lin = NormalEquations.from_bsr(U, sp.bsr_matrix(W, blocksize=(6, 3)), V, g)
    span_ptr, span_points, others = lin.blocks.spans
    assert len(span_ptr) - 1 == 5 and set(others) == {8, 9, 10}
    d_red, d_pts = rng.uniform(0.1, 1, 6 * n_cams), rng.uniform(0.1, 1, (len(cams), 3))
    bc, bp = rng.standard_normal((6 * n_cams, 2)), rng.standard_normal((len(cams), 3, 2))
    b = lin.blocks
    S, r, V_inv, ok = KERNELS[6][0](U, d_red, lin.W_blocks, b.row, b.point_ptr, V, d_pts, bc, bp,
                                    span_ptr, span_points, others, DSYRK, DGEMM)
    assert ok
    V_damped_inv = np.linalg.inv(V + d_pts[:, :, None] * np.eye(3))
    Vd = sp.block_diag(list(V_damped_inv)).toarray()
    S_expected = U + np.diag(d_red) - W @ Vd @ W.T
    upper = np.triu_indices(6 * n_cams)
    np.testing.assert_allclose(S[upper], S_expected[upper], rtol=0, atol=1e-12 * np.abs(S_expected).max())
    np.testing.assert_allclose(r, bc - W @ Vd @ bp.reshape(-1, 2), rtol=0, atol=1e-12 * np.abs(r).max())
    np.testing.assert_allclose(V_inv, V_damped_inv, rtol=1e-12, atol=1e-15)


def test_the_blocks_of_a_window_s_observations_are_those_of_w_s_sparse_pattern():
    """``PointBlocks.of_observations`` (two counting sorts) gives the blocks that ``of_pattern`` reads
    off W's BSR pattern (one block per distinct (row block, point) pair, repeated pairs merged,
    fixed cameras or points coupling nothing) and each observation's block, on random windows."""
    import scipy.sparse as sp

    from fusion.solver.normal import PointBlocks

    rng = np.random.default_rng(11)
    for _ in range(200):
        n_cams, n_points, m = int(rng.integers(1, 8)), int(rng.integers(1, 30)), int(rng.integers(0, 80))
        cam, point = rng.integers(-1, n_cams, m), rng.integers(-1, n_points, m)  # -1: fixed
        coupled = (cam >= 0) & (point >= 0)
        pattern = sp.coo_matrix((np.ones(coupled.sum()), (cam[coupled], point[coupled])),
                                shape=(n_cams, n_points)).tocsr()  # duplicates summed: one entry
        pattern.sort_indices()
        expected = PointBlocks.of_pattern(6, 6 * n_cams, pattern.indptr, pattern.indices, n_points)
        blocks, block = PointBlocks.of_observations(6, 6 * n_cams, cam, point, n_points)
        for field in ("row", "point_ptr", "indptr", "indices", "by_point"):
            np.testing.assert_array_equal(getattr(blocks, field), getattr(expected, field), err_msg=field)
        assert np.all(block[~coupled] == -1)
        q = block[coupled]  # observation i's block is its (camera, point) pair's
        assert np.array_equal(expected.row[q] // 6, cam[coupled])
        assert np.array_equal(expected.indices[expected.by_point[q]], point[coupled])
