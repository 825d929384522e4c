"""``gpsfusion``: the command line, a thin layer over the library that writes files. Bad input gives
one line on stderr and exit code 2; long runs show a progress bar on a terminal and end with a short
summary of what was written where."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fusion import FusionError, InputError
from fusion.sequence.config import choices, flag, option_fields, option_type, tuple_length

from . import program
from .config import load_toml

log = logging.getLogger("gpsfusion")


# --- simulate --------------------------------------------------------------------------------------
def cmd_simulate(args) -> None:
    from fusion.sequence.geodesy import LocalFrame
    from fusion.sequence.scenario import read_gps_csv, write_scenario
    from fusion.sequence.trajectory import from_positions, read_kitti_poses, read_tum

    from . import datasets
    from .simulate import SimulationConfig, simulate
    from .summary import scenario_summary

    t0 = time.perf_counter()
    data = load_toml(args.config) if args.config else {}
    if args.seed is not None:
        data["seed"] = args.seed
    if args.faults:
        from .faults import FaultConfig

        faults = load_toml(args.faults)
        try:
            FaultConfig.from_dict(faults)
        except InputError as exc:
            raise InputError(f"{args.faults}: {exc}") from None
        data["faults"] = faults
    try:
        config = SimulationConfig.from_dict(data)
        if args.config and not args.trajectory and not args.dataset:
            from .simulate import route_path

            route_path(config.route)  # a bad route is an error of the config file
    except InputError as exc:
        raise InputError(f"{args.config or 'config'}: {exc}") from None
    if args.dataset:
        if args.trajectory:
            raise InputError("--dataset and --trajectory cannot be combined")
        scenario = {
            "kitti00": lambda: datasets.kitti00_scenario(low_cost_gps=False, data=args.data),
            "kitti00-lowcost": lambda: datasets.kitti00_scenario(low_cost_gps=True, seed=config.seed, data=args.data),
            "kitti06-images": lambda: datasets.kitti06_images_scenario(seed=config.seed, data=args.data)[0],
            "kitti-raw": lambda: _kitti_raw(args.data, config.seed, args.gps_noise),
            "comma2k19": lambda: datasets.comma2k19_scenario(config, data=args.data),
        }[args.dataset]()
    else:
        trajectory = None
        if args.trajectory:
            fmt = args.trajectory_format
            if fmt == "tum":
                trajectory = read_tum(args.trajectory)
            elif fmt == "kitti":
                trajectory = read_kitti_poses(args.trajectory)
            else:
                track = read_gps_csv(args.trajectory).dropna()
                if len(track) < 2:
                    raise InputError(f"{args.trajectory}: fewer than 2 valid rows")
                origin = LocalFrame(float(track["lat"].iloc[0]), float(track["lon"].iloc[0]), float(track["alt"].iloc[0]))
                config = SimulationConfig.from_dict({**data, "origin": [origin.lat, origin.lon, origin.alt]})
                xyz = origin.to_local(track["lat"].to_numpy(), track["lon"].to_numpy(), track["alt"].to_numpy())
                t = track["t"].to_numpy()
                if np.any(np.diff(t) <= 0):
                    raise InputError(f"{args.trajectory}: times are not strictly increasing")
                trajectory = from_positions(t, xyz)
        with _progress("frames") as progress:
            scenario = simulate(config, trajectory=trajectory, progress=progress)
    out = Path(args.out)
    write_scenario(out, scenario)
    summary = scenario_summary(scenario)
    from .plots import top_view

    gt = scenario.groundtruth.positions
    top_view(out / "topview.png", {"gt": gt, "gps": scenario.gps_local()}, title="ground truth and GPS")
    wall = time.perf_counter() - t0
    print(f"scenario written to {out}/ (scenario.json, groundtruth.tum, gps.csv, measurements.npz"
          f"{', truth.npz' if scenario.truth is not None else ''}, topview.png) in {wall:.1f} s")
    for line in summary:
        print("  " + line)


# --- run -------------------------------------------------------------------------------------------
def cmd_run(args) -> None:
    from fusion.sequence.scenario import read_scenario

    from .runner import RunSpec, run

    spec = RunSpec.of(args.method, **options_of(args))
    if (args.calib or args.gps) and args.images is None:
        raise InputError("--calib and --gps go with --images (a scenario directory has its own)")
    if args.images is not None:
        scenario, fps = _image_scenario(args, spec.config.seed)
    elif args.kitti_raw is not None:
        from fusion.sequence.scenario import write_scenario

        scenario = _kitti_raw(args.kitti_raw, spec.config.seed, args.gps_noise)
        write_scenario(args.out / "scenario", scenario)
    else:
        scenario = read_scenario(args.scenario)
    with _progress("keyframes", scenario.measurements.n_keyframes) as progress:
        summary, result = run(spec, scenario, args.out, progress)
    print(format_run_summary(summary, args.out))
    if result.online is not None:
        online = json.loads((args.out / "online" / "summary.json").read_text())
        error = online["location_error_gt_m"]["mean"]
        print(f"  the estimate before the final pass ({online['run']}) in {args.out / 'online'}/ (the same files)"
              + ("" if error is None else f": location error vs ground truth mean {error:.2f} m"))
    if args.images is not None:
        from fusion.sequence.inputs import write_latlon

        from .plots import top_view

        trajectory = result.trajectory
        write_latlon(args.out / "trajectory_latlon.csv", trajectory.t, trajectory.positions, scenario.origin)
        top_view(args.out / "topview.png", {args.method: trajectory.positions, "gps": scenario.gps_local()},
                 title=f"{args.method}: fused trajectory and GPS", markers=True)
        print(f"  also trajectory_latlon.csv, topview.png and the scenario in {args.out}/scenario/ "
              f"(front end {fps:.1f} images/s)")


def _kitti_raw(drive: Path | None, seed: int, gps_noise: str):
    """A KITTI raw drive folder as a scenario (its images through the front end, with a progress bar)."""
    from .datasets import kitti_raw_scenario

    if drive is None:
        raise InputError("--dataset kitti-raw needs --data DRIVE_DIR (a KITTI raw YYYY_MM_DD_drive_NNNN_sync folder)")
    with _progress("images") as progress:
        return kitti_raw_scenario(drive, seed=seed, gps_noise=gps_noise, progress=progress)[0]


def _image_scenario(args, seed: int):
    """A user's frames, calibration and GPS log as a scenario (written to OUT/scenario/)."""
    from fusion.sequence.inputs import frame_times, image_scenario, open_frames, read_calibration, read_gps_log
    from fusion.sequence.scenario import write_scenario

    if args.calib is None or args.gps is None:
        raise InputError("--images needs --calib FILE and --gps FILE")
    frames = open_frames(args.images)
    calibration = read_calibration(args.calib)
    fmt = args.gps_format or {".gpx": "gpx", ".nmea": "nmea"}.get(args.gps.suffix.lower(), "csv")
    gps = read_gps_log(args.gps, fmt)
    times = frame_times(frames.count, args.fps if args.fps is not None else frames.fps, args.start_time,
                        args.times, gps)
    fixes = gps["t"][gps[["lat", "lon"]].notna().all(axis=1)]
    if fixes.empty or fixes.max() < times[0] or fixes.min() > times[-1]:
        raise InputError(f"{args.gps}: no GPS fix inside the frames' time span "
                         f"({times[0]:.3f} to {times[-1]:.3f} s; check --start-time / --times)")
    with _progress("images", frames.count) as progress:
        scenario, fps = image_scenario(frames, calibration, gps, times, seed=seed, progress=progress)
    write_scenario(args.out / "scenario", scenario)
    return scenario, fps


def format_run_summary(summary: dict, out) -> str:
    g, t = summary["location_error_gps_m"], summary["location_error_gt_m"]

    def stats(d):
        return "n/a" if d["mean"] is None else f"mean {d['mean']:.2f}, std {d['std']:.2f}, max {d['max']:.2f} m"

    tk = summary["time_per_keyframe_s"]
    stages = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in summary["stage_median_s"].items())
    return "\n".join([
        f"{summary['run']}: {summary['keyframes']} keyframes, {summary['failures']} failures, "
        f"written to {out}/ (trajectory.tum, trajectory.kitti, trajectory.geojson, trajectory.gpx, keyframes.csv, "
        "summary.json)",
        f"  location error vs GPS: {stats(g)}",
        f"  location error vs ground truth: {stats(t)}",
        f"  time per keyframe: median {tk['median']:.3f} s, mean {tk['mean']:.3f} s (median stages, ms: {stages})",
        f"  statuses: {summary['statuses']}",
    ])


# --- reproduce and check ------------------------------------------------------------------------
def cmd_reproduce(args) -> None:
    from .reproduce import ReproduceConfig, reproduce

    config = ReproduceConfig.from_dict(load_toml(args.config) if args.config else {})
    config = replace(config, options=replace(config.options, **options_of(args)))
    jobs = _jobs(args.jobs)
    t0 = time.perf_counter()
    written = reproduce(args.out, config, args.scenario, args.quick, jobs, args.dask_scheduler,
                        report=lambda line: print(line, flush=True))
    print(f"reproduce finished in {time.perf_counter() - t0:.0f} s; wrote to {args.out}/: {', '.join(written)} "
          f"and runs/<run>/ (trajectory.tum, trajectory.kitti, keyframes.csv, summary.json)")
    if args.update_reference is not None:
        from .reproduce import update_reference

        target = update_reference(args.out, args.update_reference, quick=args.quick)
        print(f"reference results updated in {target}/")


def cmd_study(args) -> None:
    from .study import load_study_config, study

    def names(text: str | None, what: str) -> list[str] | None:
        if text is None:
            return None
        items = [t.strip() for t in text.split(",") if t.strip()]
        if not items:
            raise InputError(f"--{what}: expected NAME[,NAME...], got {text!r}")
        return items

    if args.seeds is not None and args.seeds < 1:
        raise InputError(f"--seeds must be at least 1, got {args.seeds}")
    try:
        k = None if args.k is None else [int(v) for v in names(args.k, "k")]
    except ValueError:
        raise InputError(f"--k: expected window sizes K[,K...], got {args.k!r}") from None
    config = load_study_config(args.config, args.quick, args.seeds, names(args.drives, "drives"),
                               names(args.methods, "methods"), k)
    jobs = _jobs(args.jobs)
    t0 = time.perf_counter()
    with _progress("runs") as bar:  # on a terminal a bar, otherwise a line per finished run
        written = study(args.out, config, jobs, args.dask_scheduler, report=lambda line: print(line, flush=True),
                        progress=bar if bar.bar is not None else None, data=args.data)
    print(f"study finished in {time.perf_counter() - t0:.0f} s; wrote to {args.out}/: {', '.join(written)}, "
          f"worlds/<drive>-s<seed>/ and runs/<drive>-s<seed>/<run>/")


def _jobs(jobs: int | None) -> int:
    """--jobs: the number of parallel runs (default: the cores)."""
    if jobs is None:
        return max(1, os.cpu_count() or 1)
    if jobs < 1:
        raise InputError(f"--jobs must be at least 1 (parallel runs), got {jobs}")
    return jobs


def cmd_check(args) -> None:
    from .reproduce import check
    from .study import check_study

    try:
        is_study = "drive" in args.reference.read_text().split("\n", 1)[0].split(",")
    except (OSError, UnicodeDecodeError):
        is_study = False  # the check itself names the problem
    compare = check_study if is_study else check
    problems = compare(args.runs, args.reference, args.rtol, args.atol, args.atol_ratio)
    for line in problems:
        print(line)
    if problems:
        raise CheckFailed(f"{len(problems)} mismatch(es) against {args.reference}")
    print(f"{args.runs} matches {args.reference} (rtol {args.rtol}, atol {args.atol} m, ratio atol {args.atol_ratio})")


class CheckFailed(Exception):
    pass


class _progress:
    """A tqdm bar on a terminal, nothing otherwise; call it with the current count."""

    def __init__(self, unit: str, total: int | None = None):
        self.unit, self.total, self.bar = unit, total, None

    def __enter__(self):
        if sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit=f" {self.unit}", leave=False)
        return self

    def __call__(self, n: int, total: int | None = None) -> None:
        if self.bar is not None:
            if total is not None and self.bar.total != total:
                self.bar.total = total
            self.bar.update(n - self.bar.n)

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()


# --- the options of a run, from PipelineConfig's fields ----------------------------------------------
def add_option_flags(parser: argparse.ArgumentParser, exclude: tuple[str, ...] = (),
                     title: str = "options of the run (every default is the paper's)") -> None:
    """A flag per option field of ``PipelineConfig`` (its help, choices, type and default); a flag not
    given is absent from the namespace (``options_of``)."""
    group = parser.add_argument_group(title)
    for f, opt in option_fields():
        if f.name in exclude:
            continue
        default = "none" if f.default is None else f"{f.default:g}" if isinstance(f.default, float) else f.default
        kwargs = {"dest": f.name, "default": argparse.SUPPRESS, "help": f"{opt.help} (default: {default})"}
        values, length = choices(f.name), tuple_length(f.name)
        if option_type(f.name) is bool:
            kwargs.update(action="store_true", help=f"{opt.help}")
        elif values is not None:
            kwargs.update(choices=values)
        elif length is not None:
            kwargs.update(type=float, nargs=length, metavar=opt.metavar)
        else:
            kwargs.update(type=option_type(f.name), metavar=opt.metavar)
        group.add_argument(flag(f.name), **kwargs)


def options_of(args: argparse.Namespace) -> dict:
    """The options given on the command line (``add_option_flags``), by field name."""
    out = {f.name: getattr(args, f.name) for f, _ in option_fields() if hasattr(args, f.name)}
    if out.get("lever_arm") is not None:
        out["lever_arm"] = tuple(out["lever_arm"])
    return out


# --- entry point -----------------------------------------------------------------------------------
def _gps_noise_option(parser: argparse.ArgumentParser, where: str) -> None:
    parser.add_argument("--gps-noise", choices=["lowcost", "none"], default="lowcost",
                        help=f"{where}: the OXTS fixes degraded by the low-cost model at 1 Hz (seeded), or as they are")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gpsfusion", description="GPS + SfM fusion by constrained BA (Lhuillier 2011)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="write a scenario directory (simulated, or from real data)")
    sim.add_argument("--config", type=Path, help="TOML overriding the default 'paper' scenario")
    sim.add_argument("--trajectory", type=Path, help="drive along this trajectory instead of the route")
    sim.add_argument("--trajectory-format", choices=["tum", "kitti", "latlon"], default="tum")
    sim.add_argument("--dataset", choices=["kitti00", "kitti00-lowcost", "kitti06-images", "comma2k19", "kitti-raw"],
                     help="real data: KITTI-00 features with their GPS (or low-cost GPS), the 51 KITTI-06 "
                          "images through the front end, the comma2k19 minute, or a KITTI raw drive (--data "
                          "DRIVE_DIR: docs/kitti_raw.md)")
    sim.add_argument("--data", type=Path, help="the real data for --dataset (default: $GPSFUSION_DATA, else "
                     "the repository's data/; for kitti-raw the drive's *_sync folder)")
    _gps_noise_option(sim, "with --dataset kitti-raw")
    sim.add_argument("--seed", type=int)
    sim.add_argument("--faults", type=Path, help="TOML of injected faults (benchmarks/faults.py)")
    sim.add_argument("--out", type=Path, required=True)
    sim.set_defaults(func=cmd_simulate)

    from .methods import METHODS

    run = sub.add_parser("run", help="run one method over a scenario, or over your own images and GPS log")
    source = run.add_mutually_exclusive_group(required=True)
    source.add_argument("--scenario", type=Path, help="a scenario directory (gpsfusion simulate)")
    source.add_argument("--images", type=Path, help="a directory of frames (sorted by name) or a video file")
    source.add_argument("--kitti-raw", type=Path, metavar="DRIVE_DIR",
                        help="a KITTI raw YYYY_MM_DD_drive_NNNN_sync folder (docs/kitti_raw.md); the scenario is "
                             "written to OUT/scenario/")
    run.add_argument("--calib", type=Path, help="with --images: TOML with fx, fy, cx, cy[, distortion], or KITTI calib.txt")
    run.add_argument("--gps", type=Path, help="with --images: the GPS log")
    run.add_argument("--gps-format", choices=["csv", "nmea", "gpx"], help="default: from the file name (csv)")
    _gps_noise_option(run, "with --kitti-raw")
    run.add_argument("--fps", type=float, help="frame rate of --images (default: the video's own)")
    run.add_argument("--start-time", type=float, help="time of the first frame in the GPS log's clock "
                     "(POSIX s for NMEA / GPX; default: the first fix)")
    run.add_argument("--times", type=Path, help="one time per frame (s, GPS clock) instead of --fps/--start-time")
    run.add_argument("--method", required=True, help=f"one of {', '.join(METHODS)}")
    add_option_flags(run)
    run.add_argument("--out", type=Path, required=True)
    run.set_defaults(func=cmd_run)

    rep = sub.add_parser("reproduce", help="the paper's Tables 1-4 and Figures 2-4 on a scenario")
    rep.add_argument("--config", type=Path, help="TOML overriding the runs (methods, k, sweep, scenario_config)")
    rep.add_argument("--scenario", type=Path, help="an existing scenario directory (default: simulate one)")
    rep.add_argument("--quick", action="store_true", help="the short scenario (a few minutes)")
    rep.add_argument("--jobs", type=int, help="parallel runs (default: the number of cores)")
    rep.add_argument("--dask-scheduler", metavar="ADDRESS", help="send the runs to a Dask distributed cluster")
    add_option_flags(rep, exclude=("k",), title="options of every run (each run takes those that apply to its "
                     "method; default: the config's [options], else the paper's)")
    rep.add_argument("--out", type=Path, required=True)
    rep.add_argument("--update-reference", type=Path, nargs="?", const=Path("benchmarks/reference"),
                     metavar="DIR", help="copy the resulting CSVs into the checkout's reference folder "
                     "(default: ./benchmarks/reference, run from the repository's root): a re-baseline")
    rep.set_defaults(func=cmd_reproduce)

    stu = sub.add_parser("study", help="every method on many worlds (drive, seed), with confidence intervals")
    stu.add_argument("--config", type=Path, help="TOML of the study (default: benchmarks/configs/study.toml)")
    stu.add_argument("--quick", action="store_true", help="3 seeds on short drives (a few minutes)")
    stu.add_argument("--seeds", type=int, help="worlds per drive (seeds 1 .. N)")
    stu.add_argument("--drives", help="NAME[,NAME...] of the config's drives")
    stu.add_argument("--methods", help="NAME[,NAME...]")
    stu.add_argument("--k", help="K[,K...]: window sizes; every method at the first, the fusion BAs at all")
    stu.add_argument("--jobs", type=int, help="parallel runs (default: the number of cores)")
    stu.add_argument("--dask-scheduler", metavar="ADDRESS", help="send the runs to a Dask distributed cluster")
    stu.add_argument("--data", type=Path, help="the real data for the drives along real trajectories")
    stu.add_argument("--out", type=Path, required=True)
    stu.set_defaults(func=cmd_study)

    chk = sub.add_parser("check", help="compare a runs.csv (reproduce) or a summary.csv (study) with a reference")
    chk.add_argument("runs", type=Path, help="a reproduce runs.csv or a study summary.csv")
    chk.add_argument("reference", type=Path)
    chk.add_argument("--rtol", type=float, default=0.25)
    chk.add_argument("--atol", type=float, default=0.75, help="m")
    chk.add_argument("--atol-ratio", type=float, default=0.03, help="for the image-error ratios")
    chk.set_defaults(func=cmd_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    program.start()
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        args.func(args)
    except (InputError, FusionError) as exc:
        print(f"gpsfusion: error: {exc}", file=sys.stderr)
        return 2
    except CheckFailed as exc:
        print(f"gpsfusion: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("gpsfusion: interrupted; completed runs are kept, run the same command again to resume",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
