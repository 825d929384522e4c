"""``gpsfusion study``: every method on many worlds, on identical windows, with confidence intervals.

A *world* is (drive, seed): the route or the real trajectory from the drive, the scene, the GPS
realisation and the measurement noise from the seed. Every method runs on the same worlds (a paired
design: same keyframes, same measurements; ``measurements_hash`` in study.csv shows it).

    OUT/worlds/<drive>-s<seed>/               the scenario of a world (written whole, then renamed)
    OUT/runs/<drive>-s<seed>/<method>_k<k>/   one run (trajectory.tum, keyframes.csv, summary.json, map.npz)
    OUT/study.csv      one row per world x method x k
    OUT/summary.csv    per drive x method x k, and pooled over drives as drive "all": medians, IQR,
                       means with 95 % bootstrap CIs (scipy.stats.bootstrap, seeded), failure rates
    OUT/paired.csv     every ordered pair of methods at one k, per drive and pooled: the difference
                       a - b of m_gt over the same worlds, its bootstrap CI, the Wilcoxon p-value, a verdict
    OUT/sigma_sweep.csv  the baselines' GPS sigma x 0.5 ... 4 over the sweep worlds (default study)
    OUT/report.md      the tables, box plots per drive, the paired differences, each verdict with its CI

Resumable (a finished world is never redone, a finished run only if the code its method imports
changed: ``benchmarks.fingerprint``; files are written atomically), parallel by
``--jobs`` or on a Dask cluster. A run that diverges (a map reset, or a maximum error against ground
truth above 30 m) is a failure: reported and counted, never dropped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from scipy import stats

from fusion import InputError
from fusion.sequence.run import squared_reprojection_errors
from fusion.sequence.scenario import read_scenario, write_scenario
from fusion.sequence.sfm import SfMMap

from .config import dataclass_from_dict, list_of, load_toml, read_results
from .parallel import RunJob, Task, run_after
from .methods import METHODS, method
from .runner import RunSpec, atomic_write, read_map, versions

log = logging.getLogger(__name__)

CONFIGS = Path(__file__).parent / "configs"
DIVERGED_M = 30.0  # a run whose error against ground truth ever exceeds this (or whose map was reset) failed
CONFIDENCE = 0.95


# --- configuration -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Drive:
    """A drive: a simulate config (relative to benchmarks/configs/; "" is the default "paper" drive)
    or a real trajectory to drive along (relative to the data folder)."""

    config: str = ""
    trajectory: str = ""
    duration: float = 0.0  # s of the trajectory driven (0: all of it)
    description: str = ""


@dataclass(frozen=True)
class StudyConfig:
    seeds: int = 10
    drives: tuple[str, ...] = ("paper", "kitti00", "suburban", "kitti07", "quick")
    methods: tuple[str, ...] = METHODS
    k: tuple[int, ...] = (40, 30)
    sigma_sweep: tuple[float, ...] = (0.5, 2.0, 4.0)
    sweep_drives: tuple[str, ...] = ("quick", "kitti07")
    sweep_seeds: int = 3
    # one world's result is itself a random draw: the first ``replicate_seeds`` worlds of each drive run
    # ``replicate_methods`` again on ``replicates`` copies whose pixels differ by rounding (replicates.csv)
    replicates: int = 0
    replicate_seeds: int = 1
    replicate_methods: tuple[str, ...] = ()
    bootstrap_resamples: int = 9999
    drive: dict = field(default_factory=dict)  # name -> Drive
    quick: dict = field(default_factory=dict)  # what --quick overrides

    @classmethod
    def from_dict(cls, data: dict, where: str = "study config") -> "StudyConfig":
        strings, numbers = list_of(str), list_of(float)
        config = dataclass_from_dict(cls, data, where, {
            "drives": strings, "methods": strings, "k": list_of(int), "sigma_sweep": numbers,
            "sweep_drives": strings, "replicate_methods": strings, "drive": _drives,
            "quick": lambda v, w: _table(v, w)})
        config.validate(where)
        return config

    def validate(self, where: str = "study") -> None:
        for m in self.methods:
            try:
                run_spec(m, self.k[0] if self.k else 40)
            except InputError as exc:
                raise InputError(f"{where}: {exc}") from None
        missing = [d for d in self.drives if d not in self.drive]
        if missing:
            raise InputError(f"{where}: unknown drive(s) {missing}; known: {', '.join(sorted(self.drive))}")
        if self.seeds < 1:
            raise InputError(f"{where}: seeds must be at least 1, got {self.seeds}")
        if not self.k or min(self.k) < 2:
            raise InputError(f"{where}: k must be a list of window sizes of 2 or more, got {list(self.k)}")
        if not self.drives or not self.methods:
            raise InputError(f"{where}: no drive or no method to study")


def _table(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected a table")
    return value


def _drives(value, where: str) -> dict:
    return {name: dataclass_from_dict(Drive, spec, f"{where}.{name}") for name, spec in _table(value, where).items()}


def load_study_config(path: Path | None, quick: bool, seeds: int | None, drives: list[str] | None,
                      methods: list[str] | None, k: list[int] | None) -> StudyConfig:
    """The default study (benchmarks/configs/study.toml) or ``path``, --quick and the options applied."""
    config = StudyConfig.from_dict(load_toml(path or CONFIGS / "study.toml"), str(path or "study.toml"))
    if quick:
        quick_fields = set(config.quick) - set(StudyConfig.__dataclass_fields__)
        if quick_fields:
            raise InputError(f"study config [quick]: unknown key(s) {sorted(quick_fields)}")
        config = StudyConfig.from_dict({**_as_dict(config), **config.quick, "quick": {}})
    overrides = {name: tuple(value) for name, value in (("drives", drives), ("methods", methods), ("k", k))
                 if value is not None}
    if seeds is not None:
        overrides["seeds"] = seeds
    config = replace(config, **overrides)
    config.validate("study")
    return config


def _as_dict(config: StudyConfig) -> dict:
    out = {name: getattr(config, name) for name in StudyConfig.__dataclass_fields__}
    out["drive"] = {name: vars(d) for name, d in config.drive.items()}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


# --- the plan ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class World:
    drive: str
    seed: int
    replicate: int = 0  # > 0: the world's pixels perturbed by rounding (``perturbed``)

    @property
    def name(self) -> str:
        return f"{self.drive}-s{self.seed}" + (f"-r{self.replicate}" if self.replicate else "")


def replicate_specs(config: StudyConfig) -> list[tuple[World, RunSpec]]:
    """The replicate worlds' runs: those of ``replicate_methods`` that the study runs, at the first k
    (``--methods sfm`` runs no replicate of IBA)."""
    chosen = [m for m in config.replicate_methods if m in config.methods]
    return [(World(d, s, r), run_spec(m, config.k[0])) for s in range(1, config.replicate_seeds + 1)
            for d in config.drives for r in range(1, config.replicates + 1) for m in chosen]


def perturbed(scenario, replicate: int):
    """The scenario with every pixel moved by a few units of its last place (a relative 2^-52 times
    a standard normal draw seeded by the replicate): inputs that differ only by rounding."""
    m = scenario.measurements
    rng = np.random.default_rng([scenario.seed, replicate])
    uv = m.obs_uv * (1.0 + np.finfo(float).eps * rng.standard_normal(m.obs_uv.shape))
    return replace(scenario, measurements=replace(m, obs_uv=uv))


def worlds(config: StudyConfig) -> list[World]:
    """Seed by seed, every drive within a seed: an interrupted study has whole seeds done."""
    return [World(d, s) for s in range(1, config.seeds + 1) for d in config.drives]


def run_spec(label: str, k: int, **options) -> RunSpec:
    """The run of a method label: a method and its options joined by "+" (``iba+warm+global+fw30``:
    ``RunSpec.from_label``) at window size ``k``."""
    return RunSpec.from_label(label, k=k, **options)


def _is_fusion(label: str) -> bool:
    return method(label.split("+")[0]).is_fusion


def specs(config: StudyConfig) -> list[tuple[str, RunSpec]]:
    """(label, run) of every method at the first k; the fusion BAs and sfm (the image reference) at
    the others."""
    out = [(m, run_spec(m, config.k[0])) for m in config.methods]
    for k in config.k[1:]:
        out += [(m, run_spec(m, k)) for m in config.methods if _is_fusion(m) or m == "sfm"]
    return out


def run_seconds(config: StudyConfig, rows: pd.DataFrame) -> float:
    """The study's run time: each row's ``wall_s`` but those of the online variants whose offline
    run (the same options with a final pass) also ran, since that run wrote them (its estimate before
    the pass, ``parallel._with_online``) and its time includes theirs."""
    runs = specs(config)
    labels = {label for label, _ in runs}
    twins = {(spec.online().label, spec.k) for _, spec in runs
             if spec.config.final != "none" and spec.online().label in labels}
    counted = [(m, k) not in twins for m, k in zip(rows.method, rows.k)]
    return float(rows.wall_s[counted].sum())


def sweep_specs(config: StudyConfig) -> list[tuple[World, RunSpec]]:
    """The baselines with their GPS sigma scaled, over the first ``sweep_seeds`` worlds of the sweep drives
    that the study runs (``--drives paper`` runs no sweep)."""
    out = []
    for drive in config.sweep_drives:
        if drive not in config.drive:
            raise InputError(f"study: unknown sweep drive {drive!r}")
        if drive not in config.drives:
            continue
        for seed in range(1, config.sweep_seeds + 1):
            out += [(World(drive, seed), run_spec(m, config.k[0], gps_sigma_scale=s))
                    for m in config.methods if method(m.split("+")[0]).is_baseline for s in config.sigma_sweep]
    return out


# --- worlds ------------------------------------------------------------------------------------------
def simulate_world(drive: dict, seed: int, directory: str, data: str | None, replicate: int = 0) -> str:
    """A worker: the world's scenario (a replicate: perturbed by rounding), written to a temporary
    directory and renamed (all or nothing)."""
    from fusion.sequence.trajectory import read_kitti_poses

    from .datasets import data_root
    from .program import single_threaded_blas
    from .simulate import SimulationConfig, simulate

    single_threaded_blas()
    spec = Drive(**drive)
    settings = load_toml(CONFIGS / spec.config) if spec.config else {}
    config = SimulationConfig.from_dict({**settings, "seed": seed})
    trajectory = None
    if spec.trajectory:
        trajectory = read_kitti_poses(data_root(Path(data) if data else None) / spec.trajectory)
        if spec.duration > 0:
            trajectory = trajectory.at(trajectory.t[trajectory.t <= trajectory.t[0] + spec.duration])
    target = Path(directory)
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    scenario = simulate(config, trajectory=trajectory)
    write_scenario(tmp, perturbed(scenario, replicate) if replicate else scenario)
    os.replace(tmp, target)
    return directory


# --- the study ---------------------------------------------------------------------------------------
def study(out: Path, config: StudyConfig, jobs: int, dask_scheduler: str | None, report: Callable[[str], None],
          progress: Callable[[int, int], None] | None = None, data: Path | None = None) -> list[str]:
    """Simulate the missing worlds, run the missing runs, write the tables, plots and report.
    ``progress(done, total)`` after each run replaces the line per run that ``report`` gets otherwise."""
    t0 = time.perf_counter()
    out = Path(out)
    (out / "worlds").mkdir(parents=True, exist_ok=True)
    all_worlds = worlds(config)
    sweep = sweep_specs(config) if config.sigma_sweep else []
    replicas = replicate_specs(config)
    needed = all_worlds + sorted({w for w, _ in sweep + replicas} - set(all_worlds),
                                 key=lambda w: (w.seed, w.drive, w.replicate))
    missing = [w for w in needed if not (out / "worlds" / w.name / "scenario.json").exists()]
    if missing:
        report(f"simulating {len(missing)} world(s) into {out / 'worlds'}/ (each world's runs start once it is ready)")
    simulations = [Task(simulate_world, (vars(config.drive[w.drive]), w.seed, str(out / "worlds" / w.name),
                                         str(data) if data else None, w.replicate), w.name) for w in missing]
    runs = [RunJob(spec, out / "worlds" / w.name, out / "runs" / w.name / spec.name)
            for w in all_worlds for _, spec in specs(config)]
    runs += [RunJob(spec, out / "worlds" / w.name, out / "runs" / w.name / spec.name) for w, spec in sweep + replicas]
    report(f"{len(runs)} runs over {len(needed)} worlds ({', '.join(config.drives)}; seeds 1-{config.seeds})")
    summaries = run_after(simulations, runs, lambda r: r.scenario_dir.name, jobs, dask_scheduler,
                          report if progress is None else (lambda line: None),
                          progress=None if progress is None else (lambda n: progress(n, len(runs))),
                          label=lambda r: f"{r.scenario_dir.name}/{r.spec.name}")
    report("runs complete: writing the tables and the report")
    rows = study_rows(out, config, all_worlds, summaries)
    written = write_tables(out, config, rows, sweep_rows(out, sweep, summaries), t0,
                           replicate_rows(out, config, rows, replicas, summaries))
    return written


def replicate_rows(out: Path, config: StudyConfig, rows: pd.DataFrame, replicas: list[tuple[World, RunSpec]],
                   summaries: dict[Path, dict]) -> pd.DataFrame:
    """m_gt of the replicated worlds' runs: replicate 0 (the world itself) and its perturbed copies."""
    if not replicas:
        return pd.DataFrame()
    out_rows = []
    for w, spec in replicas:
        label = next(m for m in config.replicate_methods if run_spec(m, config.k[0]).name == spec.name)
        if w.replicate == 1:
            base = rows[(rows.drive == w.drive) & (rows.seed == w.seed) & (rows.method == label) & (rows.k == spec.k)]
            out_rows += [{"drive": w.drive, "seed": w.seed, "method": label, "replicate": 0, "m_gt": v}
                         for v in base.m_gt]
        s = summaries[out / "runs" / w.name / spec.name]
        out_rows.append({"drive": w.drive, "seed": w.seed, "method": label, "replicate": w.replicate,
                         "m_gt": s["location_error_gt_m"]["mean"]})
    return pd.DataFrame(out_rows)


def replicate_spread(table: pd.DataFrame) -> pd.DataFrame:
    """Per drive and method: the spread of one world's m_gt over its replicates (the standard
    deviation and the range, averaged over the replicated worlds)."""
    grouped = table.groupby(["drive", "method", "seed"]).m_gt
    per_world = pd.DataFrame({"std": grouped.std(), "range": grouped.max() - grouped.min(), "n": grouped.count()})
    return per_world.groupby(["drive", "method"]).agg(worlds=("n", "size"), replicates=("n", "max"),
                                                      std_m_gt=("std", "mean"), range_m_gt=("range", "mean")).reset_index()


def study_rows(out: Path, config: StudyConfig, all_worlds: list[World], summaries: dict[Path, dict]) -> pd.DataFrame:
    rows = []
    for w in all_worlds:
        scenario = read_scenario(out / "worlds" / w.name)
        runs = {spec.name: out / "runs" / w.name / spec.name for _, spec in specs(config)}
        gps_m_gt = None
        reference = runs.get(RunSpec.of("gps", k=config.k[0]).name)
        if reference is not None:
            gps_m_gt = summaries[reference]["location_error_gt_m"]["mean"]
        sfm_map = read_map(runs.get(RunSpec.of("sfm", k=config.k[0]).name))
        for label, spec in specs(config):
            s = summaries[runs[spec.name]]
            g, t = s["location_error_gps_m"], s["location_error_gt_m"]
            failed = "error" in s  # the method raised: a counted failure, no positions
            keyframes = None if failed else pd.read_csv(runs[spec.name] / "keyframes.csv")
            map_resets = int(s["statuses"].get("map-reset", 0))
            rows.append({
                "drive": w.drive, "seed": w.seed, "method": label, "k": spec.k,
                "m_gps": g["mean"], "sigma_gps": g["std"], "max_gps": g["max"],
                "m_gt": t["mean"], "sigma_gt": t["std"], "max_gt": t["max"],
                "gt_ratio_to_gps": t["mean"] / gps_m_gt if gps_m_gt and t["mean"] is not None else np.nan,
                "image_ratio": np.nan if failed else final_image_ratio(scenario, sfm_map, read_map(runs[spec.name])),
                "image_ratio_window": np.nan if failed else _window_ratio(runs, spec, keyframes),
                "failures": s["failures"], "map_resets": map_resets,
                "diverged": bool(failed or map_resets > 0 or (t["max"] is not None and t["max"] > DIVERGED_M)),
                "rejected": int(s["statuses"].get("rejected", 0)),
                "wall_s": s["wall_s"], "time_per_keyframe_median_s": s["time_per_keyframe_s"]["median"],
                "update_flatness": _flatness(s.get("update_seconds"), spec.k),
                "reprojection_rms_px": s.get("reprojection_rms_px"),
                "rejected_step_fraction": s.get("rejected_step_fraction"),
                "final_pass_s": (s.get("final_pass") or {}).get("seconds"),
                "keyframes": s["keyframes"], "measurements_hash": s["measurements_hash"],
                "error": s.get("error", ""),
            })
    return pd.DataFrame(rows)


def sweep_rows(out: Path, sweep: list[tuple[World, RunSpec]], summaries: dict[Path, dict]) -> pd.DataFrame:
    rows = []
    for w, spec in sweep:
        s = summaries[out / "runs" / w.name / spec.name]
        label = RunSpec(spec.method, replace(spec.config, gps_sigma_scale=1.0)).label  # the study's label
        rows.append({"drive": w.drive, "seed": w.seed, "method": label, "sigma_scale": spec.config.gps_sigma_scale,
                     "m_gt": s["location_error_gt_m"]["mean"], "max_gt": s["location_error_gt_m"]["max"]})
    return pd.DataFrame(rows)


def _window_ratio(runs: dict[str, Path], spec: RunSpec, keyframes: pd.DataFrame) -> float:
    """The paper's Table 2 ratio (RMS of the fusion window at fusion time over SfM's), fusion BAs."""
    sfm = runs.get(RunSpec.of("sfm", k=spec.k).name)
    if not method(spec.method).is_fusion or sfm is None:
        return np.nan
    ratio = keyframes["rms_px"].to_numpy() / pd.read_csv(sfm / "keyframes.csv")["rms_px"].to_numpy()
    ratio = ratio[np.isfinite(ratio)]
    return float(ratio.mean()) if len(ratio) else np.nan


def _flatness(update_seconds: list[float] | None, k: int) -> float:
    """A smoother's median update time over the last tenth of a drive over that of its second tenth,
    once its window is full (the first k updates, while the window fills, are left out: on a short
    drive they would be the whole second tenth)."""
    if not update_seconds or len(update_seconds) < k + 20:
        return np.nan
    u = np.asarray(update_seconds)[k:]
    n = len(u) // 10
    return float(np.median(u[-n:]) / np.median(u[n:2 * n]))


def final_image_ratio(scenario, sfm_map: SfMMap | None, method_map: SfMMap | None) -> float:
    """Table 2 for every method with points: per keyframe, the RMS reprojection error of the method's
    final poses and points over the SfM's, both over the same observations (those that both final
    maps hold as inliers); the mean over keyframes. NaN without points (EKF, GPS)."""
    if sfm_map is None or method_map is None:
        return np.nan
    width = int(scenario.measurements.obs_track.max()) + 1

    def keys(the_map: SfMMap) -> np.ndarray:
        return the_map.obs_keyframe.astype(np.int64) * width + the_map.obs_track

    common = np.intersect1d(keys(sfm_map), keys(method_map))
    if len(common) == 0:
        return np.nan
    keyframe, track = common // width, common % width
    n = len(sfm_map.R)
    count = np.bincount(keyframe, minlength=n)

    def rms(the_map: SfMMap) -> np.ndarray:
        sq = squared_reprojection_errors(scenario, the_map, keyframe, track)
        return np.sqrt(np.bincount(keyframe, sq, n) / np.maximum(count, 1))

    seen = count > 0
    method_rms, sfm_rms = rms(method_map)[seen], rms(sfm_map)[seen]
    ratio = method_rms[sfm_rms > 0] / sfm_rms[sfm_rms > 0]  # (an exact SfM keyframe has no ratio)
    return float(ratio.mean()) if len(ratio) else np.nan


# --- statistics --------------------------------------------------------------------------------------
def bootstrap_mean_ci(values: np.ndarray, seed: int, resamples: int = 9999) -> tuple[float, float]:
    """95 % BCa bootstrap CI of the mean (scipy.stats.bootstrap, seeded); a constant sample: that value."""
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    if len(values) < 2:
        return (np.nan, np.nan)
    if np.ptp(values) == 0:
        return (float(values[0]), float(values[0]))
    res = stats.bootstrap((values,), np.mean, confidence_level=CONFIDENCE, n_resamples=resamples,
                          method="BCa", random_state=np.random.default_rng(seed))
    low, high = res.confidence_interval
    if not (np.isfinite(low) and np.isfinite(high)):
        res = stats.bootstrap((values,), np.mean, confidence_level=CONFIDENCE, n_resamples=resamples,
                              method="percentile", random_state=np.random.default_rng(seed))
        low, high = res.confidence_interval
    return float(low), float(high)


def median_ci(values: np.ndarray) -> tuple[float, float]:
    """The distribution-free 95 % CI of the median (order statistics, ``scipy.stats.quantile_test``):
    for 10 worlds, the 2nd and 9th smallest; NaN when there are too few values for that confidence."""
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    if len(values) < 2:
        return (np.nan, np.nan)
    ci = stats.quantile_test(values, q=float(np.median(values)), p=0.5).confidence_interval(CONFIDENCE)
    return float(ci.low), float(ci.high)


def _seed(*parts) -> int:
    """A stable seed per statistic, so that every CI is reproducible on its own."""
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:4], "little")


def summary_table(rows: pd.DataFrame, resamples: int) -> pd.DataFrame:
    out = []
    for (drive, method, k), group in _by_drive(rows, ["method", "k"]):
        m, ratio = group["m_gt"].to_numpy(float), group["gt_ratio_to_gps"].to_numpy(float)
        ci_m = bootstrap_mean_ci(m, _seed("m", drive, method, k), resamples)
        ci_r = bootstrap_mean_ci(ratio, _seed("r", drive, method, k), resamples)
        ci_median = median_ci(ratio)
        q1, q3 = np.nanpercentile(m, [25, 75]) if np.isfinite(m).any() else (np.nan, np.nan)
        out.append({
            "drive": drive, "method": method, "k": k, "n": len(group),
            "median_m_gt": np.nanmedian(m), "iqr_m_gt": q3 - q1, "mean_m_gt": np.nanmean(m),
            "ci_low_m_gt": ci_m[0], "ci_high_m_gt": ci_m[1],
            "median_ratio": pd.Series(ratio).median(), "ci_low_median_ratio": ci_median[0],
            "ci_high_median_ratio": ci_median[1], "ci_low_ratio": ci_r[0], "ci_high_ratio": ci_r[1],
            "failure_rate": float(group["diverged"].mean()),
            "mean_m_gps": group["m_gps"].mean(), "mean_image_ratio": group["image_ratio"].mean(),
            "mean_image_ratio_window": group["image_ratio_window"].mean(),
            "mean_reprojection_rms_px": pd.to_numeric(group["reprojection_rms_px"], errors="coerce").mean(),
            "mean_rejected_step_fraction": pd.to_numeric(group["rejected_step_fraction"], errors="coerce").mean(),
            "median_time_per_keyframe_s": group["time_per_keyframe_median_s"].median(),
        })
    return pd.DataFrame(out)


PAIRED_COLUMNS = ["drive", "method_a", "method_b", "k", "n", "median_diff_m_gt", "mean_diff_m_gt", "ci_low", "ci_high",
                  "p_wilcoxon", "verdict"]


def paired_table(rows: pd.DataFrame, resamples: int) -> pd.DataFrame:
    """For every ordered pair (a, b) at one k: a - b over the worlds both ran; the verdict by the CI
    of the mean difference alone: ``better`` (a has the lower error, ci_high < 0), ``worse``
    (ci_low > 0), else ``no difference``."""
    out = []
    for (drive, k), group in _by_drive(rows, ["k"]):
        table = group.pivot_table(index=["drive", "seed"], columns="method", values="m_gt")
        for a in table.columns:
            for b in table.columns:
                if a == b:
                    continue
                diff = (table[a] - table[b]).dropna().to_numpy()
                out.append({"drive": drive, "method_a": a, "method_b": b, "k": k, **paired_statistics(
                    diff, _seed("p", drive, k, a, b), resamples)})
    return pd.DataFrame(out, columns=PAIRED_COLUMNS)  # the columns even for a study of one method


def paired_statistics(diff: np.ndarray, seed: int, resamples: int = 9999) -> dict:
    low, high = bootstrap_mean_ci(diff, seed, resamples)
    if len(diff) and np.any(diff != 0):
        p = float(stats.wilcoxon(diff).pvalue)
    else:
        p = 1.0  # identical numbers: no evidence of any difference
    verdict = "better" if high < 0 else "worse" if low > 0 else "no difference"
    return {"n": len(diff), "median_diff_m_gt": float(np.median(diff)) if len(diff) else np.nan,
            "mean_diff_m_gt": float(np.mean(diff)) if len(diff) else np.nan,
            "ci_low": low, "ci_high": high, "p_wilcoxon": p, "verdict": verdict}


def _by_drive(rows: pd.DataFrame, keys: list[str]):
    """Groups per drive, then pooled over every drive as drive "all"."""
    for values, group in rows.groupby(["drive", *keys], sort=False):
        yield values, group
    for values, group in rows.groupby(keys, sort=False):
        values = values if isinstance(values, tuple) else (values,)
        yield ("all", *values), group


def sweep_table(rows: pd.DataFrame, resamples: int) -> pd.DataFrame:
    out = []
    for (method, scale), group in rows.groupby(["method", "sigma_scale"]):
        ci = bootstrap_mean_ci(group["m_gt"].to_numpy(), _seed("s", method, scale), resamples)
        out.append({"method": method, "sigma_scale": scale, "n": len(group), "mean_m_gt": group["m_gt"].mean(),
                    "ci_low_m_gt": ci[0], "ci_high_m_gt": ci[1], "median_m_gt": group["m_gt"].median()})
    return pd.DataFrame(out)


# --- output ------------------------------------------------------------------------------------------
def write_csv(path: Path, frame: pd.DataFrame) -> None:
    atomic_write(path, lambda p: frame.to_csv(p, index=False, float_format="%.6g"))


def write_tables(out: Path, config: StudyConfig, rows: pd.DataFrame, sweep: pd.DataFrame, t0: float,
                 replicas: pd.DataFrame = pd.DataFrame()) -> list[str]:
    summary = summary_table(rows, config.bootstrap_resamples)
    paired = paired_table(rows, config.bootstrap_resamples)
    write_csv(out / "study.csv", rows)
    write_csv(out / "summary.csv", summary)
    write_csv(out / "paired.csv", paired)
    written = ["study.csv", "summary.csv", "paired.csv"]
    sweep_summary = None
    if len(sweep):
        k = config.k[0]
        main = rows[(rows.k == k) & rows.method.isin(sweep.method.unique()) & rows.drive.isin(config.sweep_drives)
                    & (rows.seed <= config.sweep_seeds)]
        sweep = pd.concat([sweep, main.assign(sigma_scale=1.0)[sweep.columns]], ignore_index=True)
        write_csv(out / "sigma_sweep.csv", sweep)
        sweep_summary = sweep_table(sweep, config.bootstrap_resamples)
        written.append("sigma_sweep.csv")
    spread = None
    if len(replicas):
        write_csv(out / "replicates.csv", replicas)
        spread = replicate_spread(replicas)
        written.append("replicates.csv")
    meta = {"config": _as_dict(config), "versions": versions(), "wall_s": time.perf_counter() - t0,
            "run_s": run_seconds(config, rows),
            "runs": int(len(rows)) + int(len(sweep))}
    atomic_write(out / "study.json", lambda p: p.write_text(json.dumps(meta, indent=2, default=str) + "\n"))
    written.append("study.json")
    from .study_report import report_markdown

    written += report_markdown(out, config, rows, summary, paired, sweep_summary, time.perf_counter() - t0, spread)
    return written


# --- check against a reference study -----------------------------------------------------------------
METRES = ("median_m_gt", "mean_m_gt", "mean_m_gps")
RATIOS = ("median_ratio",)


def check_study(summary_csv: Path, reference_csv: Path, rtol: float, atol: float, atol_ratio: float) -> list[str]:
    """Mismatches (one line each) between a study's summary.csv and a reference one: every row of
    the reference present, n and the failure rate equal, the medians and means within tolerance."""

    ours, ref = (read_results(p, "study summary.csv", ["drive", "method", "k"], ("n",)) for p in (summary_csv, reference_csv))
    problems = []
    for key in ref.index:
        name = "/".join(map(str, key))
        if key not in ours.index:
            problems.append(f"{name}: missing from {summary_csv}")
            continue
        for col in ("n", "failure_rate"):
            if abs(ours.at[key, col] - ref.at[key, col]) > 1e-9:
                problems.append(f"{name} {col}: {ours.at[key, col]:.4g} != reference {ref.at[key, col]:.4g}")
        for col, base in [(c, atol) for c in METRES] + [(c, atol_ratio) for c in RATIOS]:
            a, b = ours.at[key, col], ref.at[key, col]
            if pd.isna(a) and pd.isna(b):
                continue
            tol = base + rtol * abs(b)
            if pd.isna(a) or pd.isna(b) or abs(a - b) > tol:
                problems.append(f"{name} {col}: {a:.4g} vs reference {b:.4g} (|diff| > {tol:.3g})")
    return problems


def rewrite_report(out: Path) -> list[str]:
    """report.md of a finished study again from its tables (after ``benchmarks.limit`` added
    limit.csv, say)."""
    out = Path(out)
    meta = json.loads((out / "study.json").read_text())
    config = StudyConfig.from_dict(meta["config"])
    rows, summary, paired = (pd.read_csv(out / f"{name}.csv") for name in ("study", "summary", "paired"))
    sweep = sweep_table(pd.read_csv(out / "sigma_sweep.csv"), config.bootstrap_resamples) \
        if (out / "sigma_sweep.csv").exists() else None
    spread = replicate_spread(pd.read_csv(out / "replicates.csv")) if (out / "replicates.csv").exists() else None
    from .study_report import report_markdown

    return report_markdown(out, config, rows, summary, paired, sweep, meta["wall_s"], spread)
