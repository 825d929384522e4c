"""What any fusion of this camera with this GPS can reach: the SfM's error model, fitted, and the limits.

    python -m benchmarks.limit --study DIR [--replicates 40] [--seed 2011] [--lag 39]

Over every world of a study directory (``gpsfusion study --out DIR``) with the run ``sfm_k40``:

1. The SfM's shape: the RMS residual of its keyframe positions after the horizontal similarity that
   best fits them to the ground truth over each window of L seconds (windows every L / 2), for L in
   10, 30, 60, 120, 240 s (``shape_rms``).
2. Its error model (``fusion.sequence.drift_filter.SfMDrift``): random walks per metre driven of
   the heading and of the log-scale of the SfM's motion, and a white position error per metre,
   fitted per drive to those shape residuals by the *same* fit applied to the model's own
   trajectories along each world's true path (Monte Carlo; the expected squared residual is linear
   in the three variances, so the fit is a non-negative least squares on the unit responses). The
   fit is shown: measured against modelled shape RMS at each L. A world whose SfM broke (its 10 s
   shape mean square ``BROKEN`` times the model of the drive's other worlds, or more) is left out of
   the fit and named in limit.csv (``broken_worlds``); the model is the other worlds'.
3. The limits, by Monte Carlo of the models over each world's true path, keyframe times and real fix
   times: the SfM's motion drawn from the fitted model, the GPS's error from the world's
   ``GPSModel`` as simulated (urban-canyon excursions included), and the extended Kalman filter and
   its Rauch-Tung-Striebel smoother of that model (``DriftFilter``) run on them. ``smoother_limit``
   (offline, the whole drive), ``lag_limit`` (the fixed-lag smoother of ``lag_keyframes``: what a
   window method can reach, whose keyframe is final when it leaves its window of k, k - 1 keyframes
   later) and ``filter_limit`` (causal: what a filter can reach at each keyframe) are the ratio of
   their mean horizontal error at the keyframes to the GPS's own (interpolated at the keyframes, as
   the "gps" method), per world, the median over the drive's worlds: the metric of the study's
   ``median / GPS``.

4. The tails: the share of the 10 s windows' squared shape residual in their worst 5 %, measured
   and for the fitted model (``worst_share``), over the worlds of the fit. The model is Gaussian;
   where a few windows hold most of the measured error, its limits are pessimistic (the SfM is
   better than the model elsewhere) and a method can go below them, as the study's report then says.

Writes DIR/limit.csv (one row per drive: the fit, the tails and the limits), DIR/limit_fit.csv (measured and
modelled shape RMS per drive and horizon) and DIR/truth_image.csv (the image side of the truth:
the RMS reprojection error of the true poses and points over the observations the SfM's final map
kept, against the map's own; the SfM's points absorb part of the pixel noise, so a bound e < e_t
that excludes the truth keeps a fusion near the SfM's own shape).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import nnls

from fusion.errors import FusionError
from fusion.sequence.config import PipelineConfig
from fusion.sequence.drift_filter import DriftFilter, GPSNoise, SfMDrift
from fusion.sequence.registration import fit_heading_scale
from fusion.sequence.run import squared_reprojection_errors
from fusion.sequence.scenario import Scenario, read_scenario
from fusion.sequence.sfm import SfMMap
from fusion.sequence.trajectory import read_tum

from . import program
from .gps_model import GPSModel
from .runner import read_map
from .simulate import SimulationConfig

HORIZONS = (10.0, 30.0, 60.0, 120.0, 240.0)
UNIT = 1e-3  # the unit responses' rates: small enough for the response to be linear in the variance
# The tails of the SfM's shape error: the share of the 10 s windows' squared residual in their worst
# 5 %, measured and for the fitted model. A model fitted to mean squares that a few windows dominate
# (the SfM losing its scale in a slow turn, say) makes the SfM worse than it is elsewhere: its limits
# are then pessimistic, and a method can go below them.
TAIL_HORIZON, WORST_FRACTION = 10.0, 0.05
# A world whose SfM broke (lost its scale at the start, say) is not of the drive's error model: its
# 10 s shape mean square is this many times the model of the drive's other worlds (or more). Under the
# model itself, the largest of 10 worlds was at most 3.6 times it in 45 simulated studies along the
# quick and suburban drives' paths (tests/test_limit.py checks half of BROKEN); an SfM that maps its first 20 s at
# five times their length is at 48.
BROKEN = 10.0
KINDS = ("smoother", "lag", "filter")  # the limits: offline, a window method's (fixed-lag), online (causal)
# A window method's keyframe is final when it leaves the window, k - 1 keyframes after it was added
# (the paper's k = 40, the study's): its limit is the fixed-lag smoother's of that lag.
LAG = PipelineConfig().k - 1
TAIL = f"shape_{TAIL_HORIZON:.0f}s_worst{100 * WORST_FRACTION:.0f}pc_share"  # limit.csv's columns


# --- the SfM's shape ---------------------------------------------------------------------------------
def _windows(t: np.ndarray, horizon: float):
    """Boolean masks of the windows of ``horizon`` seconds, every half horizon."""
    for start in np.arange(t[0], max(t[-1] - horizon, t[0]) + 1e-9, horizon / 2.0):
        yield (t >= start) & (t < start + horizon)


def _window_residuals(t: np.ndarray, xy: np.ndarray, truth: np.ndarray, horizon: float):
    """Per window of ``horizon`` seconds (every half horizon) and trajectory of ``xy`` ((m, 3), or
    (n, m, 3)): the window's mask and the horizontal residuals (k, 2) after the best similarity onto
    ``truth``. A window without horizontal motion (a stop) has no similarity and is left out."""
    batch = xy if xy.ndim == 3 else xy[None]
    for m in _windows(t, horizon):
        if m.sum() < 3:
            continue
        for trajectory in batch:
            try:
                fit = fit_heading_scale(trajectory[m], truth[m])
            except FusionError:
                continue
            yield m, (fit.apply(trajectory[m]) - truth[m])[:, :2]


def shape_squares(t: np.ndarray, xy: np.ndarray, truth: np.ndarray, horizon: float) -> tuple[np.ndarray, int]:
    """The sums of squared residuals (m^2) of ``xy`` after the best horizontal similarity onto
    ``truth`` per window of ``horizon`` seconds, along and across the true path's direction (2,),
    and the number of positions in them (0: a horizon longer than the drive). ``xy`` may carry a
    leading axis of trajectories (n, m, 3)."""
    if horizon > t[-1] - t[0]:
        return np.full(2, np.nan), 0
    tangent = np.gradient(truth[:, :2], axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    squared, n = np.zeros(2), 0
    for m, residual in _window_residuals(t, np.asarray(xy), truth, horizon):
        squared += [np.sum(np.einsum("ij,ij->i", residual, tangent[m]) ** 2),
                    np.sum(np.einsum("ij,ij->i", residual, normal[m]) ** 2)]
        n += int(m.sum())
    return squared, n


def window_squares(t: np.ndarray, xy: np.ndarray, truth: np.ndarray, horizon: float) -> np.ndarray:
    """Each window's (and trajectory's) sum of squared shape residuals (m^2), as ``shape_squares``
    pools them."""
    return np.array([np.sum(r**2) for _, r in _window_residuals(t, np.asarray(xy), truth, horizon)])


def worst_share(squares: np.ndarray, fraction: float = WORST_FRACTION) -> float:
    """The share of the squared shape residual held by the worst ``fraction`` of the windows: near
    ``fraction`` for errors alike in every window, near 1 when a few windows hold them all."""
    squares = np.sort(np.asarray(squares, float))[::-1]
    if not len(squares) or squares.sum() <= 0:
        return float("nan")
    return float(squares[: max(1, round(fraction * len(squares)))].sum() / squares.sum())


def shape_rms(t: np.ndarray, xy: np.ndarray, truth: np.ndarray, horizon: float) -> float:
    """The RMS residual (m) of ``xy`` after the best horizontal similarity onto ``truth`` per window
    of ``horizon`` seconds (NaN for a horizon longer than the drive)."""
    squared, n = shape_squares(t, xy, truth, horizon)
    return float(np.sqrt(squared.sum() / n)) if n else float("nan")


# --- the model: the SfM's motion along a true path ----------------------------------------------------
@dataclass(frozen=True)
class Path2D:
    """A world's true horizontal path at its keyframes: times, positions, body headings, and the
    motion between consecutive keyframes in the frame of the previous heading."""

    t: np.ndarray  # (m,)
    xy: np.ndarray  # (m, 2)
    heading: np.ndarray  # (m,)

    @property
    def steps(self) -> np.ndarray:
        d = np.diff(self.xy, axis=0)
        c, s = np.cos(self.heading[:-1]), np.sin(self.heading[:-1])
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])

    @property
    def turns(self) -> np.ndarray:
        return np.angle(np.exp(1j * np.diff(self.heading)))

    @classmethod
    def of_scenario(cls, scenario: Scenario) -> "Path2D":
        truth = scenario.keyframe_groundtruth()
        R = truth.rotations.as_matrix()
        return cls(truth.t, truth.positions[:, :2], np.arctan2(R[:, 1, 0], R[:, 0, 0]))


def sfm_motion(path: Path2D, drift: SfMDrift, rng: np.random.Generator, n: int,
               scale0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` draws of the SfM's measured motion along ``path``: heading changes (n, m - 1) and steps
    (n, m - 1, 2), the true motion with the model's errors (``scale0``: the deviation of the
    log-scale error at the start)."""
    steps, turns = path.steps, path.turns
    d = np.linalg.norm(steps, axis=1)
    k = len(d)
    heading_error = rng.standard_normal((n, k)) * drift.heading * np.sqrt(d)
    scale = np.cumsum(rng.standard_normal((n, k)) * drift.scale * np.sqrt(d), axis=1)
    scale += scale0 * rng.standard_normal((n, 1))
    position = rng.standard_normal((n, k, 2)) * (drift.position * np.sqrt(d))[None, :, None]
    measured_turns = turns[None] + heading_error
    measured_steps = np.exp(scale)[:, :, None] * steps[None] + position
    return measured_turns, measured_steps


def integrate(path: Path2D, turns: np.ndarray, steps: np.ndarray, heading0: np.ndarray | float = 0.0) -> np.ndarray:
    """The trajectories (n, m, 3) the measured motion gives from the true start (plus a heading error
    ``heading0``): what the SfM alone would map."""
    n = len(turns)
    heading = path.heading[0] + np.asarray(heading0, float) + np.concatenate(
        [np.zeros((n, 1)), np.cumsum(turns, axis=1)], axis=1)
    c, s = np.cos(heading[:, :-1]), np.sin(heading[:, :-1])
    world = np.stack([c * steps[..., 0] - s * steps[..., 1], s * steps[..., 0] + c * steps[..., 1]], -1)
    xy = path.xy[0] + np.concatenate([np.zeros((n, 1, 2)), np.cumsum(world, axis=1)], axis=1)
    return np.concatenate([xy, np.zeros((n, len(path.t), 1))], axis=2)


def unit_responses(path: Path2D, rng: np.random.Generator, n: int, horizons=HORIZONS) -> np.ndarray:
    """(3, len(horizons), 2) the expected squared shape residual along and across the path (sums and
    counts pooled over ``n`` draws) for a unit variance of each of the model's three terms
    (heading, scale, position)."""
    truth = np.column_stack([path.xy, np.zeros(len(path.t))])
    out = np.full((3, len(horizons), 2), np.nan)
    for term in range(3):
        rates = [0.0, 0.0, 0.0]
        rates[term] = UNIT
        trajectories = integrate(path, *sfm_motion(path, SfMDrift(*rates), rng, n))
        for h, horizon in enumerate(horizons):
            squared, count = shape_squares(path.t, trajectories, truth, horizon)
            out[term, h] = squared / count / UNIT**2 if count else np.nan
    return out


def fit_drift(measured: np.ndarray, responses: np.ndarray) -> SfMDrift:
    """The rates whose modelled mean squared shape residuals (along and across the path,
    ``responses`` (3, horizons, 2) times the three variances) best fit the ``measured`` ones
    (horizons, 2), in relative terms, by non-negative least squares over the finite horizons."""
    ok = np.all(np.isfinite(measured), axis=1) & np.all(np.isfinite(responses), axis=(0, 2)) & np.all(measured > 0, axis=1)
    A = (responses[:, ok] / measured[ok]).reshape(3, -1).T
    variances, _ = nnls(A, np.ones(len(A)))
    return SfMDrift(*np.sqrt(variances))


@dataclass(frozen=True)
class WorldShape:
    """One world's SfM shape residuals, measured (``squares``: their sums along and across the path
    (horizons, 2), over ``counts`` positions (horizons,)), and the model's unit responses along its
    path (``unit_responses``)."""

    squares: np.ndarray
    counts: np.ndarray
    responses: np.ndarray

    @classmethod
    def measure(cls, t: np.ndarray, xy: np.ndarray, truth: np.ndarray, responses: np.ndarray) -> "WorldShape":
        """The shape of a trajectory ``xy`` (m, 3) against ``truth`` at every horizon (``shape_squares``)."""
        fitted = [shape_squares(t, xy, truth, horizon) for horizon in HORIZONS]
        return cls(np.array([sq for sq, _ in fitted]), np.array([n for _, n in fitted], float), responses)

    def ratio(self, drift: SfMDrift) -> float:
        """The world's measured mean square at the shortest horizon over the ``drift`` model's."""
        modelled = modelled_squares(self.responses, drift)[0]
        return float(self.squares[0].sum() / self.counts[0] / modelled) if self.counts[0] and modelled > 0 else np.nan


def modelled_squares(responses: np.ndarray, drift: SfMDrift) -> np.ndarray:
    """The model's mean squared shape residual per horizon (along + across the path), from the unit
    ``responses`` (3, horizons, 2)."""
    return np.einsum("thc,t->h", responses, np.array([drift.heading, drift.scale, drift.position]) ** 2)


def fit_worlds(shapes: list[WorldShape]) -> tuple[SfMDrift, np.ndarray, np.ndarray]:
    """The drift fitted to the worlds' pooled shape (``fit_drift``), with the pooled measured mean
    squares (horizons, 2) and the mean unit responses it was fitted to."""
    squares = np.zeros((len(HORIZONS), 2))
    counts = np.zeros(len(HORIZONS))
    responses = np.zeros((3, len(HORIZONS), 2))
    for shape in shapes:
        squares[shape.counts > 0] += shape.squares[shape.counts > 0]
        counts += shape.counts
        responses += shape.responses / len(shapes)
    measured = np.where(counts[:, None] > 0, squares / np.maximum(counts, 1)[:, None], np.nan)
    return fit_drift(measured, responses), measured, responses


def broken_worlds(shapes: list[WorldShape], threshold: float = BROKEN) -> list[int]:
    """The worlds whose SfM broke (their indices): one at a time, the world furthest above the model
    fitted to the others, while its shape's mean square at 10 s is more than ``threshold`` times
    that model's. The drive's model is the other worlds'; a broken world's limits use it too (the
    drive's limit is a median over its worlds)."""
    broken: list[int] = []
    while len(shapes) - len(broken) > 2:
        kept = [i for i in range(len(shapes)) if i not in broken]
        ratios = {i: shapes[i].ratio(fit_worlds([shapes[j] for j in kept if j != i])[0]) for i in kept}
        worst = max(ratios, key=lambda i: np.nan_to_num(ratios[i], nan=-1.0))
        if not ratios[worst] > threshold:
            break
        broken.append(worst)
    return sorted(broken)


# --- the limits ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimates:
    """The model's optimal estimates of the positions (n, m, 2) at the keyframes: ``filtered``
    (causal: from the data up to each keyframe), ``lagged`` (from the data up to ``lag`` keyframes
    later, or to the drive's end: what a window method reaches, whose keyframe is final when it leaves
    a window of lag + 1) and ``smoothed`` (the whole drive); with their covariances (n, m, 2, 2) when
    asked for."""

    filtered: np.ndarray
    lagged: np.ndarray | None  # None: no lag asked for
    smoothed: np.ndarray
    filtered_P: np.ndarray | None = None
    lagged_P: np.ndarray | None = None
    smoothed_P: np.ndarray | None = None


def run_filter(path: Path2D, turns: np.ndarray, steps: np.ndarray, fix_t: np.ndarray, fixes: np.ndarray,
               noise: GPSNoise, drift: SfMDrift, heading0: np.ndarray, heading_sigma: float = 0.05,
               scale_sigma: float = 0.05, lag: int | None = None, covariances: bool = False) -> Estimates:
    """The filter's, the fixed-lag smoother's (with a ``lag`` in keyframes) and the smoother's
    positions at the keyframes (``Estimates``), from the measured motion, the fixes (n, f, 2) at times
    ``fix_t`` and the heading the map starts with (n,), off the truth by its registration's error. A
    fix between two keyframes comes after the fraction of the motion up to its time. The fixed-lag
    smoother is the filter's RTS pass back to each keyframe as it leaves the lag, about 50 states: it
    costs some 15 times the filter."""
    n = len(turns)
    f = DriftFilter(noise, drift, path.t[0], np.repeat(path.xy[:1], n, axis=0), heading0,
                    heading_sigma=heading_sigma, scale_sigma=scale_sigma)
    marks: list[int] = []
    filtered, filtered_P, lagged, lagged_P = [], [], [], []

    def keyframe() -> None:
        marks.append(f.mark())
        filtered.append(f.position)
        filtered_P.append(f.P[:, :2, :2].copy())
        if lag is not None and len(marks) > lag:  # keyframe j - lag leaves the window: the smoother back to it alone
            x, P = f.smooth([marks[-1 - lag]])
            lagged.append(x[:, 0, :2])
            lagged_P.append(P[:, 0, :2, :2])

    i = int(np.searchsorted(fix_t, path.t[0], side="right"))
    for k in np.flatnonzero(fix_t == path.t[0]):  # (a fix before the start is not of the state)
        f.update(fixes[:, k])
    keyframe()
    for j in range(1, len(path.t)):
        t0, t1 = path.t[j - 1], path.t[j]
        done = 0.0
        while i < len(fix_t) and fix_t[i] <= t1:
            w = (fix_t[i] - t0) / (t1 - t0)
            f.predict(fix_t[i], turns[:, j - 1] * (w - done), steps[:, j - 1] * (w - done))
            f.update(fixes[:, i])
            done, i = w, i + 1
        f.predict(t1, turns[:, j - 1] * (1.0 - done), steps[:, j - 1] * (1.0 - done))
        keyframe()
    smoothed, smoothed_P = f.smooth(marks)
    smoothed, smoothed_P = smoothed[:, :, :2], smoothed_P[:, :, :2, :2]
    last = range(len(lagged), len(marks))  # the last window's keyframes: final with the whole drive
    lagged_xy = None if lag is None else np.stack(lagged + [smoothed[:, k] for k in last], 1)
    if not covariances:
        return Estimates(np.stack(filtered, 1), lagged_xy, smoothed)
    lagged_cov = None if lag is None else np.stack(lagged_P + [smoothed_P[:, k] for k in last], 1)
    return Estimates(np.stack(filtered, 1), lagged_xy, smoothed, np.stack(filtered_P, 1), lagged_cov, smoothed_P)


def gps_draws(model: GPSModel, fix_t: np.ndarray, truth_at_fixes: np.ndarray, rng: np.random.Generator,
              n: int) -> np.ndarray:
    """``n`` draws (n, f, 2) of the horizontal fixes: the truth plus the model's error (excursions
    included), at the world's fix times."""
    return np.stack([truth_at_fixes + model.errors(fix_t, rng)[:, :2] for _ in range(n)])


def world_limits(scenario: Scenario, drift: SfMDrift, rng: np.random.Generator, n: int, lag: int = LAG) -> dict:
    """A world's limits (``path_limits``) along its true path, at its real fix times, with its GPS model."""
    path = Path2D.of_scenario(scenario)
    fix_t = scenario.gps_t[(scenario.gps_t >= path.t[0] - 1.0) & (scenario.gps_t <= path.t[-1] + 1.0)]
    truth_at_fixes = scenario.groundtruth.position_at(np.clip(fix_t, scenario.groundtruth.t[0],
                                                              scenario.groundtruth.t[-1]))[:, :2]
    return path_limits(path, fix_t, truth_at_fixes, SimulationConfig.from_dict(scenario.config).gps, drift, rng, n,
                       lag)


def path_limits(path: Path2D, fix_t: np.ndarray, truth_at_fixes: np.ndarray, model: GPSModel, drift: SfMDrift,
                rng: np.random.Generator, n: int, lag: int = LAG) -> dict:
    """The mean horizontal errors at the keyframes (m): the GPS's (interpolated), the filter's, the
    fixed-lag smoother's and the smoother's, averaged over ``n`` draws of the models; and their
    ratios to the GPS's."""
    noise = GPSNoise(model.tau, model.sigma_markov, model.sigma_white)
    fixes = gps_draws(model, fix_t, truth_at_fixes, rng, n)
    turns, steps = sfm_motion(path, drift, rng, n, scale0=0.05)
    heading0 = path.heading[0] + 0.05 * rng.standard_normal(n)  # the map's heading at the start (registered)
    estimates = run_filter(path, turns, steps, fix_t, fixes, noise, drift, heading0, lag=lag)
    gps = np.stack([np.column_stack([np.interp(path.t, fix_t, fx[:, a]) for a in range(2)]) for fx in fixes])
    m = {name: np.linalg.norm(est - path.xy[None], axis=2).mean(axis=1)
         for name, est in (("gps", gps), ("filter", estimates.filtered), ("lag", estimates.lagged),
                           ("smoother", estimates.smoothed))}
    return {"gps_m": float(m["gps"].mean()),
            **{f"{name}_m": float(m[name].mean()) for name in KINDS},
            **{f"{name}_ratio": float(np.mean(m[name] / m["gps"])) for name in KINDS}}


# --- the image side --------------------------------------------------------------------------------
def truth_image(scenario: Scenario, run: Path) -> dict | None:
    """RMS reprojection error (px) of the truth and of the run's final map over the map's kept
    observations (those of moving objects, with no fixed true point, left out); None without both."""
    the_map = read_map(run)
    if scenario.truth is None or the_map is None:
        return None
    truth = scenario.truth
    true_map = SfMMap(truth.keyframe_trajectory(scenario.measurements.keyframe_time).camera_rotations,
                      truth.keyframe_position, the_map.track, truth.track_point[the_map.track],
                      the_map.obs_keyframe, the_map.obs_track)
    e_map, e_true = (squared_reprojection_errors(scenario, m, the_map.obs_keyframe, the_map.obs_track)
                     for m in (the_map, true_map))
    static = np.isfinite(e_true)
    rms_map, rms_true = np.sqrt(e_map[static].mean()), np.sqrt(e_true[static].mean())
    return {"observations": int(static.sum()), "map_rms_px": rms_map, "truth_rms_px": rms_true,
            "truth_image_ratio": rms_true / rms_map}


# --- the command -----------------------------------------------------------------------------------
def limits(study: Path, replicates: int, seed: int, method: str = "sfm",
           lag: int = LAG) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(limit.csv, limit_fit.csv, truth_image.csv) of a study directory."""
    runs = sorted((study / "runs").glob(f"*/{method}_k40/trajectory.tum"))
    if not runs:
        raise SystemExit(f"error: no {method}_k40 run under {study / 'runs'} (gpsfusion study --methods sfm,...)")
    by_drive: dict[str, list[tuple[int, Scenario, Path]]] = {}
    for path in runs:
        drive, world_seed = path.parent.parent.name.rsplit("-s", 1)
        if not world_seed.isdigit():  # a replicate (<drive>-s<seed>-r<i>): the fit takes each world once
            continue
        by_drive.setdefault(drive, []).append((int(world_seed), read_scenario(study / "worlds" / path.parent.parent.name),
                                               path.parent))
    rng = np.random.default_rng(seed)
    tail_rng = np.random.default_rng([seed, 1])  # the tails' model draws, apart from the limits' own
    rows, fit_rows, images = [], [], []
    for drive, worlds in sorted(by_drive.items()):
        shapes, measured_windows, paths = [], [], []
        for world_seed, scenario, run in worlds:
            trajectory = read_tum(run / "trajectory.tum")
            truth = scenario.keyframe_groundtruth().positions.copy()
            xy = trajectory.positions.copy()
            xy[:, 2], truth[:, 2] = 0.0, 0.0
            measured_windows.append(window_squares(trajectory.t, xy, truth, TAIL_HORIZON))
            paths.append(Path2D.of_scenario(scenario))
            shapes.append(WorldShape.measure(trajectory.t, xy, truth, unit_responses(paths[-1], rng, 4)))
            image = truth_image(scenario, run)
            if image is not None:
                images.append({"drive": drive, "seed": world_seed, "method": method, **image})
        broken = broken_worlds(shapes)
        kept = [i for i in range(len(worlds)) if i not in broken]
        drift, measured, responses = fit_worlds([shapes[i] for i in kept])
        modelled = modelled_squares(responses, drift)
        measured = measured.sum(axis=1)  # along + across: the shape's mean square
        for h, horizon in enumerate(HORIZONS):
            fit_rows.append({"drive": drive, "horizon_s": horizon, "measured_shape_rms_m": np.sqrt(measured[h]),
                             "modelled_shape_rms_m": np.sqrt(modelled[h]) if np.isfinite(measured[h]) else np.nan})
        modelled_windows = [window_squares(paths[i].t, integrate(paths[i], *sfm_motion(paths[i], drift, tail_rng, 4)),
                                           np.column_stack([paths[i].xy, np.zeros(len(paths[i].t))]), TAIL_HORIZON)
                            for i in kept]
        world_rows = [world_limits(scenario, drift, rng, replicates, lag) for _, scenario, _ in worlds]
        frame = pd.DataFrame(world_rows)
        rows.append({
            "drive": drive, "worlds": len(worlds), "replicates": replicates,
            "heading_rw_rad_per_sqrt_m": drift.heading, "scale_rw_per_sqrt_m": drift.scale,
            "position_rw_m_per_sqrt_m": drift.position,
            **{f"shape_rms_{int(h)}s_measured": np.sqrt(measured[i]) for i, h in enumerate(HORIZONS)},
            **{f"shape_rms_{int(h)}s_modelled": np.sqrt(modelled[i]) if np.isfinite(measured[i]) else np.nan
               for i, h in enumerate(HORIZONS)},
            "broken_worlds": " ".join(str(worlds[i][0]) for i in broken),
            f"{TAIL}_measured": worst_share(np.concatenate([measured_windows[i] for i in kept])),
            f"{TAIL}_modelled": worst_share(np.concatenate(modelled_windows)),
            "gps_m": frame.gps_m.mean(), **{f"{kind}_m": frame[f"{kind}_m"].mean() for kind in KINDS},
            "lag_keyframes": lag,
            **{f"{kind}_limit": float(frame[f"{kind}_ratio"].median()) for kind in KINDS},
            **{f"{kind}_limit_mean": float(frame[f"{kind}_ratio"].mean()) for kind in KINDS},
        })
    return pd.DataFrame(rows), pd.DataFrame(fit_rows), pd.DataFrame(images)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", type=Path, required=True, help="a study directory (gpsfusion study --out)")
    parser.add_argument("--replicates", type=int, default=40, help="draws of the models per world (default 40)")
    parser.add_argument("--seed", type=int, default=2011, help="seed of the draws")
    parser.add_argument("--lag", type=int, default=LAG,
                        help=f"keyframes after which a window method's keyframe is final (default {LAG}: k = 40)")
    args = parser.parse_args(argv)
    program.start()
    table, fit, images = limits(args.study, args.replicates, args.seed, lag=args.lag)
    table.to_csv(args.study / "limit.csv", index=False, float_format="%.6g")
    fit.to_csv(args.study / "limit_fit.csv", index=False, float_format="%.6g")
    written = [args.study / "limit.csv", args.study / "limit_fit.csv"]
    if len(images):
        images.to_csv(args.study / "truth_image.csv", index=False, float_format="%.6g")
        written.append(args.study / "truth_image.csv")
    for row in table.itertuples():
        print(f"{row.drive}: SfM drift per sqrt(m) heading {row.heading_rw_rad_per_sqrt_m:.2e} rad, scale "
              f"{row.scale_rw_per_sqrt_m:.2e}, position {row.position_rw_m_per_sqrt_m:.2e} m; limits (median over "
              f"{row.worlds} worlds, x the GPS's error): smoother {row.smoother_limit:.3f}, lag {row.lag_keyframes} "
              f"keyframes {row.lag_limit:.3f}, filter {row.filter_limit:.3f}; "
              f"the worst 5 % of 10 s windows hold {getattr(row, TAIL + '_measured'):.0%} of the SfM's squared shape "
              f"error ({getattr(row, TAIL + '_modelled'):.0%} for the model)"
              + (f"; worlds whose SfM broke (not of the model): {row.broken_worlds}" if row.broken_worlds else ""))
    print(fit.pivot(index="drive", columns="horizon_s", values=["measured_shape_rms_m", "modelled_shape_rms_m"])
          .round(2).to_string())
    if (args.study / "study.json").exists():  # the study's report shows the limits beside its methods
        from .study import rewrite_report

        rewrite_report(args.study)
        written.append(args.study / "report.md")
    print(f"wrote {', '.join(str(p) for p in written)}")


if __name__ == "__main__":
    main()
