"""``gpsfusion reproduce``: the paper's experimental section (Sec. 5.3-5.4) as files.

Runs sfm, gps, uba, iba, eba, isam2, ekf at k = 40 (and the fusion methods and sfm at k = 30), and
the weight sweep of Table 4 (UBA beta and IBA gamma x 1/10, 1/2, 2, 10 at k = 40), in parallel, each
run in its own directory; then writes the tables (CSV, one header line), the figures and report.md.

Resumable: a run whose summary.json exists is not run again, and every file is written atomically,
so an interrupted ``reproduce`` started again with the same ``--out`` recomputes only what is missing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from fusion import InputError
from fusion.sequence import PipelineConfig

from .config import dataclass_from_dict, list_of, load_toml, options_from_toml, read_results
from .methods import FUSION_METHODS, method
from .parallel import RunJob, run_jobs
from .runner import RunSpec, atomic_write, versions

log = logging.getLogger(__name__)

CONFIGS = Path(__file__).parent / "configs"
SWEEP = (0.1, 0.5, 2.0, 10.0)
WEIGHT_LABEL = {0.1: "/10", 0.5: "/2", 2.0: "x2", 10.0: "x10"}

# The paper's published numbers (Tables 1-4), set beside ours in report.md.
PAPER_TABLE1 = pd.DataFrame([
    ["sfm", 165, 172, 591, 163, 172, 592], ["uba", 2.62, 2.39, 11.2, 5.58, 3.18, 14.0],
    ["iba", 1.23, 1.50, 8.46, 4.57, 2.83, 12.1], ["eba", 2.48, 2.27, 10.5, 5.49, 3.11, 14.0],
    ["gps", 0, 0, 0, 4.28, 2.34, 12.2]],
    columns=["method", "m_gps", "sigma_gps", "max_gps", "m_gt", "sigma_gt", "max_gt"])
PAPER_TABLE2 = pd.DataFrame([
    ["uba", 1.037, 0.043, 1.29, 1.054, 0.062, 1.34], ["iba", 1.049, 0.046, 1.29, 1.021, 0.040, 1.50],
    ["eba", 1.038, 0.045, 1.29, 1.071, 0.067, 1.40]],
    columns=["method", "k40_m", "k40_sigma", "k40_max", "k30_m", "k30_sigma", "k30_max"])
PAPER_TABLE3 = pd.DataFrame([
    ["uba", 22.7, 38.5, 195, 24.4, 37.3, 193], ["iba", 43.2, 47.1, 250, 43.3, 46.7, 248],
    ["eba", 1.80, 1.7, 8.3, 4.99, 3.09, 13.1]],
    columns=["method", "m_gps", "sigma_gps", "max_gps", "m_gt", "sigma_gt", "max_gt"])
PAPER_TABLE4 = pd.DataFrame([
    ["uba", "/10", 135, 409, 133, 409, 1.00, 1.11], ["uba", "/2", 2.66, 11.3, 5.62, 14.0, 1.04, 1.31],
    ["uba", "x2", 2.55, 10.8, 5.55, 14.9, 1.04, 1.29], ["uba", "x10", 405, 1300, 405, 1300, 1.02, 1.19],
    ["iba", "/10", 22.4, 80.7, 22.9, 80.9, 1.06, 1.43], ["iba", "/2", 1.88, 9.84, 4.88, 12.3, 1.06, 1.32],
    ["iba", "x2", 1.64, 12.5, 4.78, 12.1, 1.05, 1.26], ["iba", "x10", 195, 690, 193, 691, 1.00, 1.10]],
    columns=["method", "weight", "m_gps", "max_gps", "m_gt", "max_gt", "m_2d", "max_2d"])


@dataclass(frozen=True)
class ReproduceConfig:
    """What ``reproduce`` runs (a TOML file may override any field; its ``[options]`` table, like the
    command line's option flags, any option of ``PipelineConfig``)."""

    scenario_config: str = ""  # a simulate TOML (relative to benchmarks/configs/ or absolute); "" = default paper
    methods: tuple[str, ...] = ("sfm", "gps", "uba", "iba", "eba", "isam2", "ekf")
    k: tuple[int, ...] = (40, 30)
    sweep: tuple[float, ...] = SWEEP
    options: PipelineConfig = PipelineConfig()  # every run's options, each run taking those that apply to it

    @classmethod
    def from_dict(cls, data: dict) -> "ReproduceConfig":
        return dataclass_from_dict(cls, data, "reproduce config",
                                   {"methods": list_of(str), "k": list_of(int), "sweep": list_of(float),
                                    "options": options_from_toml})

    def spec(self, name: str, k: int, **options) -> RunSpec:
        """The run of method ``name`` at window size ``k`` with the options that apply to it."""
        roles = method(name).roles
        config = replace(self.options, k=k, **options)
        return RunSpec(name, config if roles is None else config.for_method(roles))


def plan(config: ReproduceConfig) -> list[RunSpec]:
    """The runs of Tables 1-4: every method at the first k; fusion methods and sfm (the image-error
    reference of Table 2) at every k; the weight sweep at the first k. The tables need no per-keyframe
    uncertainty (it changes no result)."""
    k_main = config.k[0]
    specs = [config.spec(m, k_main) for m in config.methods]
    for k in config.k[1:]:
        specs += [config.spec(m, k) for m in config.methods if m in (*FUSION_METHODS, "sfm")]
    for m in ("uba", "iba"):
        if m in config.methods:
            specs += [config.spec(m, k_main, weight_scale=w) for w in config.sweep]
    return specs


def run_all(specs: list[RunSpec], scenario_dir: Path, out: Path, jobs: int, dask_scheduler: str | None,
            report=print) -> dict[str, dict]:
    """Every run not yet complete, in parallel; returns the summaries of all runs by name."""
    runs = [RunJob(s, scenario_dir, out / "runs" / s.name) for s in specs]
    summaries = run_jobs(runs, jobs, dask_scheduler, report)
    return {r.spec.name: summaries[r.out_dir] for r in runs}


# --- tables ------------------------------------------------------------------------------------------
def _keyframes(out: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(out / "runs" / name / "keyframes.csv")


def location_row(method: str, summary: dict) -> dict:
    g, t = summary["location_error_gps_m"], summary["location_error_gt_m"]
    return {"method": method, "m_gps": g["mean"], "sigma_gps": g["std"], "max_gps": g["max"],
            "m_gt": t["mean"], "sigma_gt": t["std"], "max_gt": t["max"]}


def image_ratio(out: Path, name: str, k: int) -> np.ndarray:
    """e_method^i / e_sfm^i over keyframes (RMS reprojection errors of the fusion window, Sec. 5.2)."""
    method = _keyframes(out, name)["rms_px"].to_numpy()
    sfm = _keyframes(out, RunSpec.of("sfm", k=k).name)["rms_px"].to_numpy()
    ratio = method / sfm
    return ratio[np.isfinite(ratio)]


def tables(specs: list[RunSpec], summaries: dict[str, dict], out: Path, config: ReproduceConfig) -> dict[str, pd.DataFrame]:
    k_main = config.k[0]
    fusion = [m for m in FUSION_METHODS if m in config.methods]
    table1 = pd.DataFrame([location_row(m, summaries[config.spec(m, k_main).name]) for m in config.methods])
    rows2 = []
    for m in fusion:
        row = {"method": m}
        for k in config.k:
            r = image_ratio(out, config.spec(m, k).name, k)
            row.update({f"k{k}_m": r.mean(), f"k{k}_sigma": r.std(), f"k{k}_max": r.max()})
        rows2.append(row)
    table2 = pd.DataFrame(rows2)
    k_second = config.k[1] if len(config.k) > 1 else k_main
    table3 = pd.DataFrame([location_row(m, summaries[config.spec(m, k_second).name]) for m in fusion])
    rows4 = []
    for spec in specs:
        if spec.config.weight_scale != 1.0:
            s = summaries[spec.name]
            r = image_ratio(out, spec.name, spec.k)
            rows4.append({"method": spec.method, "weight": WEIGHT_LABEL.get(spec.config.weight_scale, f"x{spec.config.weight_scale:g}"),
                          "m_gps": s["location_error_gps_m"]["mean"], "max_gps": s["location_error_gps_m"]["max"],
                          "m_gt": s["location_error_gt_m"]["mean"], "max_gt": s["location_error_gt_m"]["max"],
                          "m_2d": r.mean(), "max_2d": r.max()})
    table4 = pd.DataFrame(rows4)
    return {"table1": table1, "table2": table2, "table3": table3, "table4": table4}


def runs_table(specs: list[RunSpec], summaries: dict[str, dict], scenario_hash: str, out: Path) -> pd.DataFrame:
    rows = []
    names = {spec.name for spec in specs}
    for spec in specs:
        s = summaries[spec.name]
        v = s["versions"]
        has_reference = spec.method in FUSION_METHODS and RunSpec.of("sfm", k=spec.k).name in names
        ratio = image_ratio(out, spec.name, spec.k) if has_reference else np.array([np.nan])
        rows.append({
            "run": spec.name, **spec.to_dict(),
            "m_gps": s["location_error_gps_m"]["mean"], "max_gps": s["location_error_gps_m"]["max"],
            "m_gt": s["location_error_gt_m"]["mean"], "max_gt": s["location_error_gt_m"]["max"],
            "m_2d": float(np.mean(ratio)), "max_2d": float(np.max(ratio)),
            "keyframes": s["keyframes"], "failures": s["failures"],
            "time_per_keyframe_median_s": s["time_per_keyframe_s"]["median"],
            "time_per_keyframe_mean_s": s["time_per_keyframe_s"]["mean"], "wall_s": s["wall_s"],
            "package_version": v.get("gps-sfm-fusion"), "gtsam_version": v.get("gtsam"),
            "numpy_version": v.get("numpy"), "config_hash": _hash({"scenario": scenario_hash, "run": spec.to_dict()}),
        })
    return pd.DataFrame(rows)


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def write_csv(path: Path, frame: pd.DataFrame) -> None:
    atomic_write(path, lambda p: frame.to_csv(p, index=False, float_format="%.6g"))


# --- figures and report ------------------------------------------------------------------------------
def figures(out: Path, scenario, config: ReproduceConfig) -> list[str]:
    from .plots import error_curves, top_view

    k_main = config.k[0]
    written = []
    curves_methods = [m for m in ("sfm", *FUSION_METHODS) if m in config.methods]
    for fig, k in (("fig3.png", k_main), ("fig4.png", config.k[1] if len(config.k) > 1 else None)):
        if k is None:
            continue
        curves = {m: _keyframes(out, config.spec(m, k).name)["error_gps_m"].to_numpy() for m in curves_methods}
        error_curves(out / fig, curves, f"location error relative to GPS, k = {k} (paper Fig. {fig[3]})")
        written.append(fig)
    gt = scenario.keyframe_groundtruth().positions
    tracks = {m: _keyframes(out, config.spec(m, k_main).name)[["x", "y", "z"]].to_numpy()
              for m in config.methods if m not in ("sfm",)}
    tracks["gt"] = gt
    if "sfm" in config.methods:
        tracks_with_sfm = {**tracks, "sfm": _keyframes(out, RunSpec.of("sfm", k=k_main).name)[["x", "y", "z"]].to_numpy()}
    else:
        tracks_with_sfm = tracks
    top_view(out / "topview.png", tracks_with_sfm, title="all methods, whole drive")
    written.append("topview.png")
    # Fig. 2: a local view where the drive turns sharply
    heading = np.unwrap(np.arctan2(np.gradient(gt[:, 1]), np.gradient(gt[:, 0])))
    turn = np.abs(np.gradient(heading))
    i = int(np.argmax(np.convolve(turn, np.ones(15), mode="same")))
    c = gt[i]
    top_view(out / "fig2.png", tracks, title="local view at a sharp turn (paper Fig. 2)",
             window=(c[0] - 40, c[0] + 40, c[1] - 40, c[1] + 40), markers=True)
    written.append("fig2.png")
    return written


def report_md(out: Path, produced: dict[str, pd.DataFrame], config: ReproduceConfig, scenario_summary: list[str],
              wall: float) -> str:
    def md(frame: pd.DataFrame) -> str:
        cols = list(frame.columns)
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for _, row in frame.iterrows():
            lines.append("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in row) + " |")
        return "\n".join(lines)

    k1 = config.k[0]
    k2 = config.k[1] if len(config.k) > 1 else k1
    parts = [
        "# Reproduction of Lhuillier (CVPR 2011), Sec. 5", "",
        "Scenario: " + "; ".join(scenario_summary), "",
        f"Wall time of this reproduction: {wall:.0f} s.", "",
        f"## Table 1: location errors (m), k = {k1}", "", "Ours:", "", md(produced["table1"]), "",
        "Paper:", "", md(PAPER_TABLE1), "",
        f"## Table 2: image errors e_method / e_sfm, k = {k1} and k = {k2}", "", "Ours:", "",
        md(produced["table2"]), "", "Paper:", "", md(PAPER_TABLE2), "",
        f"## Table 3: location errors (m), k = {k2}", "", "Ours:", "", md(produced["table3"]), "",
        "Paper:", "", md(PAPER_TABLE3), "",
        f"## Table 4: weights of UBA (beta) and IBA (gamma), k = {k1}", "", "Ours:", "",
        md(produced["table4"]) if len(produced["table4"]) else "(no sweep run)", "", "Paper:", "", md(PAPER_TABLE4), "",
        "## Figures", "", "![Fig. 2](fig2.png)", "", "![Fig. 3](fig3.png)", "", "![Fig. 4](fig4.png)", "",
        "![top view](topview.png)", "",
    ]
    return "\n".join(parts)


def reproduce(out: Path, config: ReproduceConfig, scenario_dir: Path | None, quick: bool, jobs: int,
              dask_scheduler: str | None, report=print) -> list[str]:
    """Everything; returns the list of files written."""
    from fusion.sequence.scenario import read_scenario, write_scenario

    from .simulate import SimulationConfig, simulate
    from .summary import scenario_summary

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if scenario_dir is None:
        scenario_dir = out / "scenario"
        if not (scenario_dir / "measurements.npz").exists():
            name = config.scenario_config or ("quick.toml" if quick else "")
            data = {}
            if name:
                path = Path(name) if Path(name).is_absolute() else CONFIGS / name
                data = load_toml(path)
            report(f"simulating the {'quick' if quick else 'default'} scenario into {scenario_dir}/")
            write_scenario(scenario_dir, simulate(SimulationConfig.from_dict(data)))
    scenario = read_scenario(scenario_dir)
    scenario_hash = _hash(scenario.config)
    specs = plan(config)
    summaries = run_all(specs, scenario_dir, out, jobs, dask_scheduler, report)
    produced = tables(specs, summaries, out, config)
    written = []
    for name, frame in produced.items():
        write_csv(out / f"{name}.csv", frame)
        written.append(f"{name}.csv")
    write_csv(out / "runs.csv", runs_table(specs, summaries, scenario_hash, out))
    written.append("runs.csv")
    written += figures(out, scenario, config)
    wall = time.perf_counter() - t0
    text = report_md(out, produced, config, scenario_summary(scenario), wall)
    atomic_write(out / "report.md", lambda p: p.write_text(text))
    written.append("report.md")
    return written


REFERENCE = Path(__file__).parent / "reference"  # the committed references (read by ``check`` in CI)


def update_reference(out: Path, target: Path, quick: bool) -> Path:
    """Copy runs.csv and the tables of ``out`` into ``target`` (a checkout's benchmarks/reference, to
    commit), with meta.json recording the versions and seeds they came from. ``target`` must exist:
    references are written into a source tree only when asked, never into an installed package."""
    import shutil

    target = Path(target)
    if not target.is_dir():
        raise InputError(f"{target}: no such reference folder (run from the repository's root, or give "
                         "--update-reference DIR)")
    for name in ("runs", "table1", "table2", "table3", "table4"):
        shutil.copyfile(Path(out) / f"{name}.csv", target / f"{name}.csv")
    runs = pd.read_csv(Path(out) / "runs.csv")
    from fusion.sequence.scenario import read_scenario

    scenario_dir = Path(out) / "scenario"
    seed = read_scenario(scenario_dir).seed if scenario_dir.exists() else None
    meta = {"command": f"gpsfusion reproduce {'--quick ' if quick else ''}--out OUT --update-reference",
            "scenario_seed": seed, "run_seeds": sorted(set(int(s) for s in runs["seed"])), "versions": versions(),
            "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS")}
    (target / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return target


# --- check against reference results ------------------------------------------------------------------
ACCURACY = ("m_gps", "max_gps", "m_gt", "max_gt", "m_2d", "max_2d")
EXACT = ("keyframes", "failures")
RATIOS = ("m_2d", "max_2d")


def check(runs_csv: Path, reference_csv: Path, rtol: float, atol: float, atol_ratio: float) -> list[str]:
    """Mismatches (one readable line each) between a runs.csv and a reference one; timing columns are
    ignored. Also the paper's qualitative claims that must survive any re-baseline."""

    ours, ref = (read_results(p, "runs.csv", ["run"]) for p in (runs_csv, reference_csv))
    problems = []
    for run in ref.index:
        if run not in ours.index:
            problems.append(f"{run}: missing from {runs_csv}")
            continue
        for col in ACCURACY + EXACT:
            if col not in ref.columns:
                continue
            a, b = ours.at[run, col], ref.at[run, col]
            if pd.isna(a) and pd.isna(b):
                continue
            if col in EXACT:
                if a != b:
                    problems.append(f"{run} {col}: {a} != reference {b}")
                continue
            tol = (atol_ratio if col in RATIOS else atol) + rtol * abs(b)
            if pd.isna(a) or pd.isna(b) or abs(a - b) > tol:
                problems.append(f"{run} {col}: {a:.4g} vs reference {b:.4g} (|diff| > {tol:.3g})")
    problems += claims(ours)
    return problems


def claims(runs: pd.DataFrame, k: int = 40) -> list[str]:
    """The paper's qualitative claims (Sec. 5.3), which must survive any re-baseline:
    - every fusion method cuts SfM's mean location error (vs ground truth) at k = 40 by more than 10x
      on a long drive (SfM error above 100 m), by more than 3x on a short one;
    - the fusion BAs keep the image error near SfM's (mean ratio e_method / e_sfm below 1.10)."""
    problems = []
    sfm_run = RunSpec.of("sfm", k=k).name
    if sfm_run not in runs.index:
        return problems
    sfm = runs.at[sfm_run, "m_gt"]
    factor = 10.0 if sfm > 100.0 else 3.0
    main = runs[runs["method"].isin(FUSION_METHODS) & (runs["k"] == k) & (runs["weight_scale"] == 1.0)]
    for name in main.index:
        if not runs.at[name, "m_gt"] * factor < sfm:
            problems.append(f"claim: {name} mean error vs ground truth {runs.at[name, 'm_gt']:.3g} m is not "
                            f"{factor:g}x below SfM's {sfm:.3g} m")
        if "m_2d" in runs.columns and not runs.at[name, "m_2d"] < 1.10:
            problems.append(f"claim: {name} mean image-error ratio {runs.at[name, 'm_2d']:.3g} is not below 1.10")
    return problems
