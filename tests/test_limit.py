"""The limit of this camera and this GPS: the GPS bias filter and smoother reach, on errors drawn from
their own model, the error their covariances predict; the SfM error model is recovered by its fit."""

import numpy as np
import pytest

from benchmarks.gps_model import GPSModel
from benchmarks.limit import (BROKEN, Path2D, WorldShape, broken_worlds, fit_drift, fit_worlds, gps_draws, integrate, run_filter,
                              sfm_motion, shape_squares, unit_responses, window_squares, worst_share)
from fusion.sequence.drift_filter import GPSNoise, SfMDrift


def city_path(seconds: float = 300.0, rate: float = 5.0, seed: int = 0) -> Path2D:
    """A drive at 10 m/s with smooth turns and two stops, keyframes at ``rate`` Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / rate)
    speed = np.where((t % 100.0) < 10.0, 0.0, 10.0)  # a 10 s stop every 100 s
    turn_rate = 0.08 * np.sin(2 * np.pi * t / 60.0 + rng.uniform(0, 2 * np.pi))
    heading = np.cumsum(turn_rate * speed / 10.0) / rate
    xy = np.cumsum(np.column_stack([np.cos(heading), np.sin(heading)]) * speed[:, None] / rate, axis=0)
    return Path2D(t, xy, heading)


def expected_norm(covariance: np.ndarray) -> np.ndarray:
    """E||e|| of e ~ N(0, covariance) in 2D (..., 2, 2): sqrt(pi / 2) times the mean of
    sqrt(l1 cos^2 + l2 sin^2) over the angle, l1, l2 the eigenvalues."""
    eigen = np.linalg.eigvalsh(covariance)
    angle = np.linspace(0.0, np.pi / 2, 801)
    radius = np.sqrt(eigen[..., :1] * np.cos(angle) ** 2 + eigen[..., 1:] * np.sin(angle) ** 2)
    return np.sqrt(np.pi / 2) * np.trapezoid(radius, angle, axis=-1) / (np.pi / 2)


@pytest.mark.parametrize("kind", ["filtered", pytest.param("lagged", marks=pytest.mark.slow), "smoothed"])
def test_the_filter_and_the_smoothers_reach_their_predicted_error_on_their_own_model(kind):
    """Errors drawn from the models (the SfM's drift, the GPS's Gauss-Markov bias and white noise, no
    excursions): the mean error at the keyframes over 300 draws is within 2 % of what the
    covariances predict; the filter's is below the GPS's, the fixed-lag (8 s) smoother's and the
    smoother's below 0.9 of it."""
    path, noise, drift = city_path(), GPSNoise(30.0, 3.2, 1.0), SfMDrift(0.002, 0.004, 0.0)
    rng = np.random.default_rng(1)
    n = 300
    fix_t = np.arange(0.0, path.t[-1], 1.0)
    truth_at_fixes = np.column_stack([np.interp(fix_t, path.t, path.xy[:, a]) for a in range(2)])
    model = GPSModel(tau=noise.tau, sigma_markov=noise.sigma_markov, sigma_white=noise.sigma_white,
                     excursions_per_hour=0.0)
    fixes = gps_draws(model, fix_t, truth_at_fixes, rng, n)
    turns, steps = sfm_motion(path, drift, rng, n, scale0=0.05)
    heading0 = path.heading[0] + 0.05 * rng.standard_normal(n)
    lag = 40 if kind == "lagged" else None
    estimate = getattr(run_filter(path, turns, steps, fix_t, fixes, noise, drift, heading0, lag=lag), kind)
    measured = np.linalg.norm(estimate - path.xy[None], axis=2).mean()
    # the error the covariances predict: the same filter on the noise-free motion and fixes
    exact = run_filter(path, path.turns[None], path.steps[None], fix_t, truth_at_fixes[None], noise, drift,
                       path.heading[:1], lag=lag, covariances=True)
    predicted = expected_norm(getattr(exact, f"{kind}_P")[0]).mean()
    assert measured == pytest.approx(predicted, rel=0.02)
    gps = np.linalg.norm(fixes - truth_at_fixes[None], axis=2).mean()
    assert measured < (1.0 if kind == "filtered" else 0.9) * gps


def test_the_fixed_lag_smoother_runs_from_the_filter_to_the_smoother():
    """The lagged estimate of lag 0 is the filter's, of a lag as long as the drive the smoother's
    (to 1e-9 m); in between its covariance lies between theirs at every keyframe (traces, 1e-9)
    and shrinks as the lag grows."""
    path, noise, drift = city_path(seconds=60.0), GPSNoise(30.0, 3.2, 1.0), SfMDrift(0.002, 0.004, 0.001)
    rng = np.random.default_rng(3)
    fix_t = np.arange(0.0, path.t[-1], 1.0)
    truth_at_fixes = np.column_stack([np.interp(fix_t, path.t, path.xy[:, a]) for a in range(2)])
    fixes = gps_draws(GPSModel(tau=30.0, sigma_markov=3.2, sigma_white=1.0), fix_t, truth_at_fixes, rng, 3)
    turns, steps = sfm_motion(path, drift, rng, 3, scale0=0.05)
    heading0 = path.heading[0] + 0.05 * rng.standard_normal(3)

    def run(lag: int):
        return run_filter(path, turns, steps, fix_t, fixes, noise, drift, heading0, lag=lag, covariances=True)

    at0, whole = run(0), run(len(path.t))
    np.testing.assert_allclose(at0.lagged, at0.filtered, atol=1e-9)
    np.testing.assert_allclose(whole.lagged, whole.smoothed, atol=1e-9)
    traces = [np.trace(run(lag).lagged_P, axis1=2, axis2=3) for lag in (0, 5, 20, 80, len(path.t))]
    assert np.all(np.diff(np.stack(traces), axis=0) <= 1e-9)
    assert np.all(traces[0] - np.trace(at0.filtered_P, axis1=2, axis2=3) <= 1e-9)
    assert np.all(np.trace(at0.smoothed_P, axis1=2, axis2=3) - traces[-1] <= 1e-9)
    assert np.mean(traces[2]) < 0.9 * np.mean(traces[0])  # 4 s of lag already tells the bias apart


def test_the_fit_recovers_the_drift_it_was_given():
    """Shape residuals of trajectories drawn from a known drift, fitted by the same similarity fit:
    the heading and scale rates come back within 20 %."""
    path = city_path(seconds=600.0)
    truth = np.column_stack([path.xy, np.zeros(len(path.t))])
    given = SfMDrift(0.003, 0.006, 0.0)
    rng = np.random.default_rng(4)
    drawn = integrate(path, *sfm_motion(path, given, rng, 40))
    horizons = (10.0, 30.0, 60.0, 120.0, 240.0)
    measured = np.array([shape_squares(path.t, drawn, truth, h)[0] / shape_squares(path.t, drawn, truth, h)[1]
                         for h in horizons])
    fitted = fit_drift(measured, unit_responses(path, rng, 40, horizons))
    assert fitted.heading == pytest.approx(given.heading, rel=0.2)
    assert fitted.scale == pytest.approx(given.scale, rel=0.2)
    assert fitted.position < 0.2 * given.heading * np.sqrt(10.0)  # no white term where there is none


def test_the_tails_tell_a_few_broken_windows_from_the_models_drift():
    """The share of the squared shape error in the worst 5 % of 10 s windows: two sets of
    trajectories drawn from one drift give the same share (within 0.05), well below 1; the same
    trajectories with the scale lost for 5 s in one place (the SfM in a slow turn) give most of it
    to the few windows there."""
    path = city_path(seconds=600.0)
    truth = np.column_stack([path.xy, np.zeros(len(path.t))])
    drift = SfMDrift(0.003, 0.006, 0.0)
    rng = np.random.default_rng(5)
    first, second = (integrate(path, *sfm_motion(path, drift, rng, 8)) for _ in range(2))
    share = worst_share(window_squares(path.t, first, truth, 10.0))
    assert share == pytest.approx(worst_share(window_squares(path.t, second, truth, 10.0)), abs=0.05)
    assert share < 0.6
    turns, steps = sfm_motion(path, drift, rng, 8)
    lost = (path.t[1:] >= 250.0) & (path.t[1:] < 255.0)  # on the move (the path stops in 200-210 s)
    steps[:, lost] *= 0.5  # half the motion for 5 s
    broken = window_squares(path.t, integrate(path, turns, steps), truth, 10.0)
    assert worst_share(broken) > 0.8


def test_a_world_whose_sfm_broke_is_told_from_the_models_spread():
    """Five studies of 10 worlds drawn from one drift: no world is broken, and the largest world's
    10 s mean square is under half BROKEN times the model of the others. The same worlds with
    one SfM losing 70 % of its motion for 5 s: that world, and only it, is broken."""
    path = city_path(seconds=120.0)
    truth = np.column_stack([path.xy, np.zeros(len(path.t))])
    drift = SfMDrift(0.0015, 0.008, 0.0)
    rng = np.random.default_rng(8)
    responses = unit_responses(path, rng, 4)

    def shape(turns, steps):
        return WorldShape.measure(path.t, integrate(path, turns, steps)[0], truth, responses)

    for _ in range(5):
        motions = [sfm_motion(path, drift, rng, 1) for _ in range(10)]
        shapes = [shape(*motion) for motion in motions]
        assert broken_worlds(shapes) == []
        ratios = [shapes[i].ratio(fit_worlds([s for j, s in enumerate(shapes) if j != i])[0]) for i in range(10)]
        assert max(ratios) < BROKEN / 2
    turns, steps = motions[3]
    steps = steps.copy()
    steps[:, (path.t[1:] >= 40.0) & (path.t[1:] < 45.0)] *= 0.3  # 70 % of the motion lost for 5 s
    shapes[3] = shape(turns, steps)
    assert broken_worlds(shapes) == [3]


def test_the_pipelines_filter_is_the_limits_filter():
    """``MotionAndGPS``, fed keyframe by keyframe with the poses of a map and the fixes received since
    (as ``--gps-bias markov`` and the markov EKF feed it), gives the positions of the batch filter and
    smoother whose errors the limit is (``run_filter``, checked above against their covariances), to
    1e-9 m: the online fusion's targets reach the filter limit on the model's own errors."""
    from benchmarks.limit import integrate
    from fusion.sequence.drift_filter import MotionAndGPS

    path, noise, drift = city_path(seconds=120.0), GPSNoise(30.0, 3.2, 1.0), SfMDrift(0.002, 0.004, 0.001)
    rng = np.random.default_rng(2)
    fix_t = np.arange(0.5, path.t[-1], 1.0)  # after the first keyframe: both filters start at its pose
    truth_at_fixes = np.column_stack([np.interp(fix_t, path.t, path.xy[:, a]) for a in range(2)])
    model = GPSModel(tau=noise.tau, sigma_markov=noise.sigma_markov, sigma_white=noise.sigma_white)
    fixes = gps_draws(model, fix_t, truth_at_fixes, rng, 2)
    turns, steps = sfm_motion(path, drift, rng, 2, scale0=0.05)
    estimates = run_filter(path, turns, steps, fix_t, fixes, noise, drift, path.heading[:1].repeat(2),
                           heading_sigma=0.1, scale_sigma=0.1)  # MotionAndGPS's start (DriftFilter's)
    mapped = integrate(path, turns, steps)
    heading = path.heading[0] + np.concatenate([np.zeros((2, 1)), np.cumsum(turns, axis=1)], axis=1)
    for n in range(2):
        c, s = np.cos(heading[n]), np.sin(heading[n])  # cameras looking along their z, level
        R = np.stack([np.stack([s, -c, np.zeros_like(c)], -1), np.stack([np.zeros_like(c)] * 2 + [-np.ones_like(c)], -1),
                      np.stack([c, s, np.zeros_like(c)], -1)], -1)
        motion = MotionAndGPS(noise, drift)
        motion.start(0, path.t[0], R[0], mapped[n, 0])
        bounds = np.searchsorted(fix_t, path.t, side="right")
        received = np.column_stack([fix_t, fixes[n], np.zeros(len(fix_t))])
        for j in range(1, len(path.t)):
            motion.keyframe(j, path.t[j], (R[j - 1], mapped[n, j - 1]), (R[j], mapped[n, j]),
                            received[bounds[j - 1]:bounds[j]])
        online = motion.positions()
        np.testing.assert_allclose(np.array([online[j] for j in range(len(path.t))]), estimates.filtered[n], atol=1e-9)
        offline = motion.smoothed()
        np.testing.assert_allclose(np.array([offline[j] for j in range(len(path.t))]), estimates.smoothed[n], atol=1e-9)


def test_the_smoother_given_positions_is_the_gaussian_conditional_of_the_whole_drive():
    """``DriftFilter.smooth(marks, given)``: exact positions at some states (the markov window's fixed
    end and newest keyframe) condition the smoothed states as the joint Gaussian of the whole
    linearised drive does, built here densely from the filter's own transitions, process noises and
    fixes (its information matrix, inverted): the covariances to 1e-9, the given positions exactly,
    and given the smoother's own means nothing moves."""
    from fusion.sequence.drift_filter import DriftFilter, P as POS

    noise, drift = GPSNoise(30.0, 3.2, 1.0), SfMDrift(0.002, 0.004, 0.01)  # a position term: Q invertible
    f = DriftFilter(noise, drift, 0.0, np.zeros((1, 2)), np.zeros(1), position_sigma=10.0)
    rng = np.random.default_rng(3)
    updated = []
    for k in range(1, 60):
        f.predict(0.2 * k, rng.normal(0.0, 0.05, 1), np.array([[1.0 + 0.2 * rng.random(), 0.1 * rng.normal()]]))
        if k % 4 == 0:
            f.update(rng.normal(0.0, 3.0, (1, 2)) + f.position, gate=False)
            updated.append(k)
    m = len(f._updated)
    H = np.zeros((2, 6))
    H[:, POS], H[:, 4:6] = np.eye(2), np.eye(2)
    info = np.zeros((6 * m, 6 * m))
    info[:6, :6] = np.linalg.inv(f._updated[0][1][0])
    for k in range(m - 1):
        F = f._F[k][0]
        Q = f._predicted[k][1][0] - F @ f._updated[k][1][0] @ F.T
        Qi = np.linalg.inv(Q)
        a, b = slice(6 * k, 6 * k + 6), slice(6 * k + 6, 6 * k + 12)
        info[a, a] += F.T @ Qi @ F
        info[a, b] -= F.T @ Qi
        info[b, a] -= Qi @ F
        info[b, b] += Qi
    for k in updated:
        info[6 * k:6 * k + 6, 6 * k:6 * k + 6] += H.T @ H / noise.sigma_white**2
    joint = np.linalg.inv(info)

    marks, ends = list(range(20, 45)), [19, 44]
    states, covariances = f.smooth(marks)
    for i, k in enumerate(marks):  # the smoother is the dense posterior
        np.testing.assert_allclose(covariances[0, i], joint[6 * k:6 * k + 6, 6 * k:6 * k + 6], atol=1e-9)
    mean_at = dict(zip(marks, states[0]))
    same, _ = f.smooth(marks, {e: f.smooth([e])[0][0, 0, POS] for e in ends})
    np.testing.assert_allclose(same[0], states[0], atol=1e-9)

    given = {19: f.smooth([19])[0][0, 0, POS] + [2.0, -1.0], 44: mean_at[44][POS]}
    conditioned, conditioned_cov = f.smooth(marks, given)
    np.testing.assert_allclose(conditioned[0, -1, POS], given[44], atol=1e-9)
    rows = np.concatenate([np.arange(6 * e, 6 * e + 2) for e in ends])  # the ends' positions
    residual = np.concatenate([given[e] - f.smooth([e])[0][0, 0, POS] for e in ends])
    for i, k in enumerate(marks):
        block = np.arange(6 * k, 6 * k + 6)
        gain = joint[np.ix_(block, rows)] @ np.linalg.inv(joint[np.ix_(rows, rows)])
        np.testing.assert_allclose(conditioned[0, i], states[0, i] + gain @ residual, atol=1e-9)
        np.testing.assert_allclose(conditioned_cov[0, i], joint[np.ix_(block, block)] - gain @ joint[np.ix_(rows, block)],
                                   atol=1e-9)
    assert np.linalg.norm(conditioned[0, 0, POS] - states[0, 0, POS]) > 1.0  # next to the moved end: moved with it
