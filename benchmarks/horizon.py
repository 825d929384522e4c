"""How far can a camera take this GPS? The SfM's shape against the GPS error's correlation time.

    python -m benchmarks.horizon --study DIR [--method sfm] [--horizons 10,30,60,120,240]

Over every world of a study directory (``gpsfusion study --out DIR``) that has the run
``<method>_k40`` (default: the SfM alone, no GPS), for each horizon L (seconds):

- shape: the RMS residual of the run's keyframe positions after the horizontal similarity that best
  fits them to the ground truth over each window of L (windows every L / 2): how well the images keep
  the true shape over L;
- aligned: each keyframe's position mapped by the horizontal similarity that best fits the run to the
  GPS over the window of L centred on it, as a ratio of its mean error against ground truth to the
  GPS's own. A crude fusion that trusts the image shape over L and the GPS's average over L.

If the images keep the shape only over horizons shorter than the GPS error's correlation time (30 s
for the default model), no such fusion averages the GPS error much: the aligned ratio stays near 1.

The bound: modelling the SfM's position error per axis as a drift of spectral density A / f^4 (a
heading random walk; its residual over a window of L after a linear fit has variance ~ (2/3) A L^3,
which gives A from the shape RMS) and the GPS's as the worlds' ``GPSModel`` (Gauss-Markov + white),
the best linear fusion of the two (the Wiener smoother) has error variance
integral S_gps S_sfm / (S_gps + S_sfm) df; its ratio to the GPS's error is printed per drive.
Writes DIR/horizon.csv; prints the means over the worlds of each drive.

The image side (simulated worlds): the RMS reprojection error of the true poses and points over the
observations the run's final map kept, against the map's own (DIR/truth_image.csv). The SfM's points
absorb part of the pixel noise (~3 unknowns per point against ~9 residuals), so the truth lies well
above e(x*): a bound e < e_t that excludes it keeps a fusion near the SfM's own shape.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.integrate import quad

from fusion.errors import FusionError
from fusion.sequence.registration import fit_heading_scale
from fusion.sequence.run import gps_at_keyframes, squared_reprojection_errors
from fusion.sequence.scenario import Scenario, read_scenario
from fusion.sequence.sfm import SfMMap
from fusion.sequence.trajectory import read_tum

from . import program
from .gps_model import GPSModel
from .runner import read_map
from .simulate import SimulationConfig


def _windows(t: np.ndarray, horizon: float):
    """Boolean masks of the windows of ``horizon`` seconds, every half horizon."""
    for start in np.arange(t[0], max(t[-1] - horizon, t[0]) + 1e-9, horizon / 2.0):
        yield (t >= start) & (t < start + horizon)


def shape_rms(t: np.ndarray, xy: np.ndarray, truth: np.ndarray, horizon: float) -> float:
    """RMS residual (m) of ``xy`` after the best horizontal similarity onto ``truth`` per window (NaN
    for a horizon longer than the drive)."""
    if horizon > t[-1] - t[0]:
        return float("nan")
    squared, n = 0.0, 0
    for m in _windows(t, horizon):
        if m.sum() < 3:
            continue
        try:
            fit = fit_heading_scale(xy[m], truth[m])
        except FusionError:  # a window without horizontal motion (a stop)
            continue
        squared += float(np.sum((fit.apply(xy[m]) - truth[m])[:, :2] ** 2))
        n += int(m.sum())
    return float(np.sqrt(squared / n)) if n else float("nan")


def aligned_to_gps(t: np.ndarray, xy: np.ndarray, gps: np.ndarray, horizon: float) -> np.ndarray:
    """Each position mapped by the similarity fitting ``xy`` to ``gps`` over the window of ``horizon``
    centred on it (NaN where that window cannot be fitted)."""
    out = np.full_like(xy, np.nan)
    ok = np.isfinite(gps).all(axis=1)
    for i in range(len(t)):
        m = ok & (np.abs(t - t[i]) <= horizon / 2.0)
        if m.sum() < 3:
            continue
        try:
            out[i] = fit_heading_scale(xy[m], gps[m]).apply(xy[i:i + 1])[0]
        except FusionError:
            continue
    return out


def drift_density(horizon_s: np.ndarray, shape_rms_m: np.ndarray) -> float:
    """A (m^2 Hz^3) of a per-axis drift of spectral density A / f^4 whose windowed residual over L has
    variance (2/3) A L^3, fitted (geometric mean) to 2D shape RMS values over horizons L."""
    keep = np.isfinite(shape_rms_m)
    per_axis = shape_rms_m[keep] ** 2 / 2.0
    horizon_s = horizon_s[keep]
    return float(np.exp(np.mean(np.log(1.5 * per_axis / horizon_s**3))))


def wiener_ratio(drift: float, gps: GPSModel = GPSModel()) -> float:
    """The best linear fusion's error over the GPS's, per axis, for the GPS model's Gauss-Markov +
    white error (fixes at ``gps.rate``) and an SfM drift of density ``drift`` / f^4."""
    nyquist = gps.rate / 2.0

    def s_gps(f):
        return 2.0 * gps.sigma_markov**2 * gps.tau / (1.0 + (2.0 * np.pi * f * gps.tau) ** 2) + gps.sigma_white**2 / gps.rate

    def s_fused(f):
        s_sfm = drift / f**4
        return s_gps(f) * s_sfm / (s_gps(f) + s_sfm)

    breaks = [1e-4, 1e-3, 1e-2, 1e-1]
    fused = quad(s_fused, 1e-9, nyquist, points=breaks, limit=500)[0]
    return float(np.sqrt(fused / quad(s_gps, 0.0, nyquist, points=breaks, limit=500)[0]))


def world_rows(scenario: Scenario, run: Path, horizons: list[float]) -> list[dict]:
    trajectory = read_tum(run / "trajectory.tum")
    t, xy = trajectory.t, trajectory.positions.copy()
    xy[:, 2] = 0.0
    truth = scenario.groundtruth.position_at(t)
    truth[:, 2] = 0.0
    gps_kf = gps_at_keyframes(scenario).xyz
    gps = np.column_stack([np.interp(t, scenario.measurements.keyframe_time, gps_kf[:, i]) for i in range(3)])
    gps[:, 2] = 0.0
    gps_error = np.linalg.norm(gps - truth, axis=1)
    rows = []
    for horizon in horizons:
        aligned = aligned_to_gps(t, xy, gps, horizon)
        error = np.linalg.norm(aligned - truth, axis=1)
        both = np.isfinite(error) & np.isfinite(gps_error)
        rows.append({"horizon_s": horizon, "shape_rms_m": shape_rms(t, xy, truth, horizon),
                     "aligned_m_gt": float(error[both].mean()), "gps_m_gt": float(gps_error[both].mean()),
                     "aligned_ratio_to_gps": float(error[both].mean() / gps_error[both].mean())})
    return rows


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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", type=Path, required=True, help="a study directory (gpsfusion study --out)")
    parser.add_argument("--method", default="sfm", help="the run to test: <method>_k40 (default sfm)")
    parser.add_argument("--horizons", default="10,30,60,120,240", help="L in seconds, comma-separated")
    args = parser.parse_args(argv)
    program.start()
    horizons = [float(h) for h in args.horizons.split(",")]
    runs = sorted((args.study / "runs").glob(f"*/{args.method}_k40/trajectory.tum"))
    if not runs:
        raise SystemExit(f"error: no {args.method}_k40 run under {args.study / 'runs'}")
    rows, images = [], []
    gps_models: dict[str, GPSModel] = {}  # the GPS model each drive's worlds were simulated with
    for path in runs:
        name = path.parent.parent.name  # <drive>-s<seed>
        drive, seed = name.rsplit("-s", 1)
        scenario = read_scenario(args.study / "worlds" / name)
        gps_models.setdefault(drive, SimulationConfig.from_dict(scenario.config).gps)
        for row in world_rows(scenario, path.parent, horizons):
            rows.append({"drive": drive, "seed": int(seed), "method": args.method, **row})
        image = truth_image(scenario, path.parent)
        if image is not None:
            images.append({"drive": drive, "seed": int(seed), "method": args.method, **image})
    table = pd.DataFrame(rows)
    table.to_csv(args.study / "horizon.csv", index=False, float_format="%.6g")
    means = table.groupby(["drive", "horizon_s"])[["shape_rms_m", "aligned_ratio_to_gps"]].agg(["mean", "min", "max"])
    print(means.round(3).to_string())
    for drive, rows_of_drive in table.groupby("drive"):
        fit = rows_of_drive[(rows_of_drive.horizon_s <= 120.0) & rows_of_drive.shape_rms_m.notna()]
        if fit.empty:
            print(f"{drive}: too short for any horizon; no bound")
            continue
        drift = drift_density(fit.horizon_s.to_numpy(), fit.shape_rms_m.to_numpy())
        print(f"{drive}: SfM drift A = {drift:.2e} m^2 Hz^3 (horizons <= 120 s); the best linear fusion with "
              f"its GPS model: {wiener_ratio(drift, gps_models[drive]):.3f} x the GPS's error per axis")
    written = [args.study / "horizon.csv"]
    if images:
        image_table = pd.DataFrame(images)
        image_table.to_csv(args.study / "truth_image.csv", index=False, float_format="%.6g")
        written.append(args.study / "truth_image.csv")
        for drive, of_drive in image_table.groupby("drive"):
            print(f"{drive}: the truth reprojects at {of_drive.truth_rms_px.mean():.2f} px RMS over the kept "
                  f"observations, the {args.method} map at {of_drive.map_rms_px.mean():.2f} px: image ratio of the "
                  f"truth {of_drive.truth_image_ratio.mean():.3f} ({of_drive.truth_image_ratio.min():.3f}-"
                  f"{of_drive.truth_image_ratio.max():.3f})")
    print(f"{len(runs)} worlds; wrote {', '.join(str(p) for p in written)}")


if __name__ == "__main__":
    main()
