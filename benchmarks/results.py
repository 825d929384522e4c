"""docs/results.md and the README's results table, generated from the committed references.

    python -m benchmarks.results            # write docs/results.md and the README's table
    python -m benchmarks.results --check    # exit 1 if either is not what the references give (CI)

Every measured number in the documentation comes from ``benchmarks/reference/`` through this
module: the reproduction of the paper's Tables 1-4 (the full drive and the quick one CI checks), the
real cases, the fault sweep and every study (its summary, its paired verdicts, and its limits where
``benchmarks.limit`` wrote them). Hand-copied figures go stale; these are regenerated.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from .limit import KINDS, TAIL
from .reproduce import PAPER_TABLE1, PAPER_TABLE2, PAPER_TABLE3, PAPER_TABLE4, REFERENCE

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.md"
README = ROOT / "README.md"
LIMIT = "study_limit"  # the reference whose limit.csv the README's limits table shows
LIMIT_LONG = "study_limit_long"  # its methods of today on the two long drives

# The studies, in the order the page shows them: (folder under benchmarks/reference, title, command)
STUDIES = [
    ("study_quick", "The quick study (CI checks it)", "gpsfusion study --quick --jobs 2 --out DIR"),
    (LIMIT, "The limit study: every default method beside the limits of this camera and this GPS",
     "gpsfusion study --methods sfm --jobs 2 --out DIR; gpsfusion study --drives quick,kitti07,suburban --jobs 2 "
     "--out DIR; python -m benchmarks.limit --study DIR"),
    (LIMIT_LONG, "The long drives: the markov fusions beside the limits of the paper drive and KITTI-00",
     "gpsfusion study --drives paper,kitti00 --methods sfm,gps,iba,iba+markov,uba+markov,"
     "iba+markov+global+statistical,uba+markov+global+statistical,ekf+markov --jobs 2 --out DIR; "
     "python -m benchmarks.limit --study DIR"),
    ("study", "Short drives, the paper's methods and the white baselines at k = 40 and 30, 10 seeds",
     "gpsfusion study --drives quick,kitti07 --methods sfm,gps,uba,iba,eba,isam2,isam2-window,ekf --k 40,30 "
     "--jobs 2 --out DIR (and sigma_sweep = [0.5, 2, 4] in a --config)"),
    ("study_short", "Short drives, the options beyond the paper",
     "gpsfusion study --drives quick,kitti07 --k 40 --seeds 10 --methods sfm,gps,uba,iba,eba,isam2,uba+global,"
     "iba+global,eba+global,iba+warm+global,iba+warm+global+markov --jobs 2 --out DIR"),
    ("study_short/fw", "Short drives, the global pass's weight",
     "gpsfusion study --drives quick,kitti07 --methods sfm,gps,iba+warm+global,iba+warm+global+fw10,"
     "iba+warm+global+fw30,isam2 --jobs 2 --out DIR"),
    *[(f"study_long/{drive}", f"The {drive} drive, the options beyond the paper",
       f"gpsfusion study --drives {drive} --methods ... --k 40 --seeds 10 --jobs 2 --out DIR")
      for drive in ("paper", "kitti00", "suburban")],
    *[(f"study_long/{drive}/paper_defaults", f"The {drive} drive, the paper's defaults",
       f"gpsfusion study --drives {drive} --methods sfm,gps,uba,iba,eba,iba+warm+global+fw30,isam2 --k 40 "
       "--seeds 10 --jobs 2 --out DIR") for drive in ("paper", "kitti00", "suburban")],
    *[(f"study_long/{drive}/fw", f"The {drive} drive, the global pass's weight",
       f"gpsfusion study --drives {drive} --methods sfm,gps,iba+warm+global,iba+warm+global+fw10,"
       "iba+warm+global+fw30,isam2 --k 40 --seeds 10 --jobs 2 --out DIR") for drive in ("paper", "kitti00", "suburban")],
    ("study_long/paper_warm", "The paper drive, warm damping", "gpsfusion study --drives paper --methods "
     "sfm,gps,iba+warm+global --k 40 --seeds 10 --jobs 2 --out DIR"),
]


def _number(v) -> str:
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return ""
        return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"
    return str(v)


def markdown(frame: pd.DataFrame) -> str:
    lines = ["| " + " | ".join(map(str, frame.columns)) + " |", "|" + "---|" * len(frame.columns)]
    lines += ["| " + " | ".join(_number(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines)


def _ci(mean: float, low: float, high: float, digits: int = 2) -> str:
    if not np.isfinite(mean):
        return ""
    if not (np.isfinite(low) and np.isfinite(high)):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


# --- the reproduction ------------------------------------------------------------------------------
def table1(folder: Path) -> pd.DataFrame:
    """Table 1 of ``folder`` (a reproduce output) beside the paper's m_gps and m_gt."""
    ours = pd.read_csv(folder / "table1.csv")
    paper = PAPER_TABLE1.set_index("method")
    ours["paper m_gps"] = ours.method.map(paper.m_gps)
    ours["paper m_gt"] = ours.method.map(paper.m_gt)
    return ours


def reproduction(folder: Path, title: str, command: str) -> list[str]:
    parts = [f"## {title}", "", f"`{command}`", ""]
    report = folder / "report.md"
    if report.exists():
        scenario = [line for line in report.read_text().splitlines() if line.startswith("Scenario: ")]
        parts += [scenario[0], ""] if scenario else []
    parts += ["Table 1, location errors (m), k = 40 (the paper's m beside ours):", "", markdown(table1(folder)), ""]
    for name, paper, caption in (("table2", PAPER_TABLE2, "Table 2, image-error ratios e_method / e_sfm"),
                                 ("table3", PAPER_TABLE3, "Table 3, location errors (m), k = 30"),
                                 ("table4", PAPER_TABLE4, "Table 4, the weights of UBA (beta) and IBA (gamma), k = 40")):
        parts += [f"{caption}; ours, then the paper's:", "", markdown(pd.read_csv(folder / f"{name}.csv")), "",
                  markdown(paper), ""]
    return parts


def real_cases(path: Path) -> list[str]:
    cases = pd.read_csv(path)
    return ["## Real data", "", "`python -m benchmarks.real_cases --out DIR` (k = 40; errors in m):", "",
            markdown(cases[["case", "method", "m_gt", "max_gt", "m_gps", "keyframes", "statuses"]]), ""]


def faults(path: Path) -> list[str]:
    table = pd.read_csv(path)
    wide = table.pivot_table(index="fault", columns="method", values="m_gt", sort=False).reset_index()
    return ["## Faults", "", "`python -m benchmarks.fault_sweep --out DIR`: the quick drive with one injected "
            "fault at a time; mean location error against ground truth (m), one world per fault:", "",
            markdown(wide), ""]


# --- the studies -----------------------------------------------------------------------------------
def study_summary(summary: pd.DataFrame) -> pd.DataFrame:
    """The summary's headline columns: mean m_gt with its CI, the median ratio to the GPS (with the
    median's CI in the studies that have it)."""
    out = pd.DataFrame({
        "drive": summary.drive, "method": summary.method, "k": summary.k, "n": summary.n,
        "mean m_gt [95 % CI]": [_ci(m, lo, hi) for m, lo, hi in
                                zip(summary.mean_m_gt, summary.ci_low_m_gt, summary.ci_high_m_gt)],
        "median / GPS": summary.median_ratio if "ci_low_median_ratio" not in summary else  # (studies since)
        [_ci(m, lo, hi, 3) for m, lo, hi in zip(summary.median_ratio, summary.ci_low_median_ratio,
                                                summary.ci_high_median_ratio)],
        "failures": summary.failure_rate,
        "m_gps": summary.mean_m_gps,
        "image ratio": summary.mean_image_ratio,
        "s / keyframe": summary.median_time_per_keyframe_s,
    })
    return out


def study_verdicts(paired: pd.DataFrame, against: str) -> pd.DataFrame | None:
    rows = paired[(paired.method_b == against) & (paired.method_a != "sfm")]
    if rows.empty:
        return None
    return pd.DataFrame({
        "drive": rows.drive, "method": rows.method_a, "k": rows.k, "n": rows.n,
        f"- {against} (m) [95 % CI]": [_ci(m, lo, hi) for m, lo, hi in zip(rows.mean_diff_m_gt, rows.ci_low,
                                                                            rows.ci_high)],
        "verdict": rows.verdict,
    })


# the earlier studies' ``+markov`` rows: a Gauss-Markov GPS term of the global pass alone, before the
# GPS bias filter took the name (docs/methods.md); the page says so where such rows appear
EARLIER_MARKOV = ("The `+markov` rows of this study are the global pass with a Gauss-Markov GPS term and "
                  "white window fusions, not today's `--gps-bias markov` (the bias filter's targets in every "
                  "window, docs/methods.md); the limit study above measures today's.")


def study(folder: Path, title: str, command: str) -> list[str]:
    parts = [f"### {title}", "", f"`{command}` (`benchmarks/reference/{folder.relative_to(REFERENCE)}/`)"]
    meta = folder / "study.json"
    if meta.exists():
        data = json.loads(meta.read_text())
        config = data["config"]
        # the runs' own time (a resumed study's wall_s is its last part's); a study older than that
        # record ran its online variants on their own: the sum of its rows
        run_s = data.get("run_s", pd.read_csv(folder / "study.csv").wall_s.sum())
        parts[-1] += (f": {', '.join(config['drives'])}, seeds 1-{config['seeds']}, {data['runs']} runs, "
                      f"{run_s / 3600:.1f} h of run time, one core per run")
    summary = pd.read_csv(folder / "summary.csv")
    if folder.name not in ("study_quick", LIMIT, LIMIT_LONG) and summary.method.str.contains("markov").any():
        parts += ["", EARLIER_MARKOV]
    parts += ["", markdown(study_summary(summary)), ""]
    paired = pd.read_csv(folder / "paired.csv")
    for against in ("gps", "isam2"):
        verdicts = study_verdicts(paired, against)
        if verdicts is not None:
            parts += [f"Paired against {against} over the same worlds (a - b):", "", markdown(verdicts), ""]
    limit = folder / "limit.csv"
    if limit.exists():
        parts += ["The limits of this camera and this GPS (`python -m benchmarks.limit`):", "",
                  markdown(pd.read_csv(limit)), ""]
    return parts


# --- what the full study costs ---------------------------------------------------------------------
FULL_STUDY_JOBS = 2


def run_cost(reference: Path = REFERENCE) -> tuple[pd.DataFrame, dict]:
    """Each default method's run time per keyframe (the runs' ``wall_s`` over their keyframes) in the
    two limit references, by drive; and the full default study's run time (s) estimated from them:
    every drive's keyframes (its SfM runs') times each method's rate there. Where a method did not run
    on a drive, its rate on the drives it ran on times the drive's factor: the median, over the
    methods that ran on both, of their rate there over theirs on the others (iSAM2 over the whole map
    slows as the map grows: for it, a lower bound). Replicates included; an online variant whose
    offline run also runs costs nothing (that run writes it, ``benchmarks.study.run_seconds``)."""
    from .runner import RunSpec
    from .study import load_study_config

    rows = pd.concat([pd.read_csv(reference / name / "study.csv") for name in (LIMIT, LIMIT_LONG)])
    config = load_study_config(None, False, None, None, None, None)
    k = config.k[0]
    specs = {label: RunSpec.from_label(label, k=k) for label in config.methods}
    twins = {spec.online().label for spec in specs.values() if spec.config.final != "none"} & set(specs)
    keyframes = rows[rows.method == "sfm"].groupby("drive").keyframes.sum()
    measured = rows[(rows.k == k) & rows.method.isin(config.methods) & (rows.method != "gps")]
    sums = measured.groupby(["method", "drive"])[["wall_s", "keyframes"]].sum()
    rate = (sums.wall_s / sums.keyframes).unstack("drive").reindex(columns=list(config.drives))
    everywhere = rate.dropna().index  # the methods that ran on every drive: the drives' factors
    base = rate.loc[everywhere].median(axis=1)
    factor = rate.loc[everywhere].div(base, axis=0).median()
    estimated = rate.copy()
    for label in rate.index:
        ran = rate.loc[label].notna()
        level = (rate.loc[label, ran] / factor[ran]).median()
        estimated.loc[label, ~ran] = level * factor[~ran]
    seconds = {}
    for label in config.methods:
        if label in twins or label not in estimated.index:  # (the GPS costs nothing)
            seconds[label] = 0.0
            continue
        per_world = estimated.loc[label] * keyframes[list(config.drives)] / config.seeds
        copies = config.seeds + config.replicates * (label in config.replicate_methods)
        seconds[label] = float((per_world * copies).sum())
    table = rate.reindex(list(config.methods)).reset_index()
    table.insert(1, "in its offline run", [label in twins for label in table.method])
    table["full study (h of runs, estimated)"] = [seconds[m] / 3600 for m in table.method]
    return table, seconds


def cost_sentences(seconds: dict) -> str:
    """What the full study costs in wall time, from ``run_cost``'s seconds per method."""
    hours = sum(seconds.values()) / FULL_STUDY_JOBS / 3600
    slow = sorted(seconds, key=seconds.get, reverse=True)
    isam2 = [m for m in seconds if m.startswith("isam2")]
    markov = [m for m in seconds if "markov" in m and not m.startswith(("isam2", "ekf"))]
    without = lambda dropped: sum(v for m, v in seconds.items() if m not in dropped) / FULL_STUDY_JOBS / 3600  # noqa: E731
    return (f"At the run times of the two limit references, the full default study needs about {hours:.1f} h "
            f"on {FULL_STUDY_JOBS} cores (`--jobs {FULL_STUDY_JOBS}`; the iSAM2 baselines' share, from the short "
            f"drives, is a lower bound: iSAM2 slows as its map grows). Its costliest runs are "
            f"{', '.join(slow[:3])}. Without the {len(isam2)} iSAM2 baselines it needs about "
            f"{without(isam2):.1f} h, without the markov fusions too {without(isam2 + markov):.1f} h")


def readme_cost(reference: Path = REFERENCE) -> str:
    """The README's sentences on the full study's wall time."""
    return (cost_sentences(run_cost(reference)[1])
            + " ([docs/results.md](docs/results.md): each method's run time per keyframe and drive).")


# --- the page --------------------------------------------------------------------------------------
def results_page(reference: Path = REFERENCE) -> str:
    parts = ["# Results", "",
             "Generated by `python -m benchmarks.results` from the committed references in "
             "`benchmarks/reference/`; do not edit by hand (CI checks that this page is current). "
             "One world's figures reproduce the paper's tables; which method beats which comes from the "
             "studies (many worlds, paired, with confidence intervals).", ""]
    parts += reproduction(reference / "full", "The paper's drive (4.07 km, one world)",
                          "gpsfusion reproduce --jobs 2 --out DIR")
    parts += reproduction(reference, "The quick drive (0.49 km, one world; CI checks it)",
                          "gpsfusion reproduce --quick --out DIR")
    if (reference / "full" / "real_cases.csv").exists():
        parts += real_cases(reference / "full" / "real_cases.csv")
    if (reference / "full" / "faults.csv").exists():
        parts += faults(reference / "full" / "faults.csv")
    parts += ["## Studies", ""]
    if all((reference / name / "study.csv").exists() for name in (LIMIT, LIMIT_LONG)):
        table, seconds = run_cost(reference)
        parts += ["### What the full study costs", "",
                  "Seconds of run time per keyframe, per method and drive, in the two limit references (the runs' "
                  "`wall_s` over their keyframes; one core per run), and the full default study's hours of runs "
                  "estimated from them (`benchmarks.results.run_cost`: where a method did not run on a drive, its "
                  "rate times the drive's factor). " + cost_sentences(seconds) + ".", "",
                  markdown(table), ""]
    for name, title, command in STUDIES:
        if (reference / name / "summary.csv").exists():
            parts += study(reference / name, title, command)
    return "\n".join(parts).rstrip() + "\n"


def readme_table(reference: Path = REFERENCE) -> str:
    """The README's results table: Table 1 of the full drive beside the paper's."""
    return markdown(table1(reference / "full"))


def readme_limits(reference: Path = REFERENCE) -> str:
    """The README's limits table: per drive, the SfM drift model fitted to the SfM-alone runs (random
    walks per metre driven of its heading and log-scale, a white position error per metre; the worlds
    whose SfM broke, left out of the fit), its fit (shape RMS after a horizontal similarity, measured /
    modelled), its tails (the share of the squared shape error in the worst 5 % of 10 s windows,
    measured / modelled) and the limits: offline, a window method's (fixed-lag), causal."""
    limit = pd.read_csv(reference / LIMIT / "limit.csv", dtype={"broken_worlds": str})
    fit = {s: [f"{m:.2f} / {d:.2f}" if np.isfinite(m) else "" for m, d in
               zip(limit[f"shape_rms_{s}s_measured"], limit[f"shape_rms_{s}s_modelled"])] for s in (10, 30, 60, 120)}
    return markdown(pd.DataFrame({
        "drive": limit.drive, "worlds": limit.worlds, "SfM broke": limit.broken_worlds.fillna(""),
        "heading (mrad/sqrt m)": 1e3 * limit.heading_rw_rad_per_sqrt_m, "scale (1/sqrt m)": limit.scale_rw_per_sqrt_m,
        "position (m/sqrt m)": limit.position_rw_m_per_sqrt_m,
        **{f"shape {s} s (m)": v for s, v in fit.items()},
        "worst 5 % of 10 s windows": [f"{m:.0%} / {d:.0%}" for m, d in zip(limit[f"{TAIL}_measured"],
                                                                        limit[f"{TAIL}_modelled"])],
        "smoother limit": limit.smoother_limit,
        **({f"lag limit ({int(limit.lag_keyframes.iloc[0])} kf)": limit.lag_limit} if "lag_limit" in limit else {}),
        "filter limit": limit.filter_limit}))


# the README's standing table: the paper's IBA, the markov fusions and the markov baselines
STANDING = [("iba", "the paper's IBA"), ("iba+markov", "online markov IBA"),
            ("iba+markov+global+statistical", "offline markov IBA"), ("isam2-window+markov", "isam2-window markov"),
            ("isam2+markov", "isam2 markov"), ("ekf+markov", "ekf markov")]


def readme_standing(reference: Path = REFERENCE) -> str:
    """The README's table of where the methods stand: per drive, the three limits and the median
    m_gt / GPS over the worlds (with the failed runs: a method's error, a map reset, or more than 30 m
    off at some keyframe, ``benchmarks.study.DIVERGED_M``) of the
    paper's IBA, the markov fusions and the markov baselines, from the two limit references (a blank:
    not run on that drive)."""
    from .study import load_study_config

    limit = pd.read_csv(reference / LIMIT / "limit.csv").set_index("drive")
    summary = pd.concat([pd.read_csv(reference / name / "summary.csv") for name in (LIMIT, LIMIT_LONG)])
    summary = summary[summary.k == 40].drop_duplicates(["drive", "method"]).set_index(["drive", "method"])
    kinds = [kind for kind in KINDS if f"{kind}_limit" in limit]
    rows = []
    order = list(load_study_config(None, False, None, None, None, None).drives)  # the default study's
    for drive in sorted(limit.index, key=lambda d: order.index(d) if d in order else len(order)):
        row = {"drive": drive, **{f"{kind} limit": f"{limit.at[drive, f'{kind}_limit']:.3f}" for kind in kinds}}
        for label, title in STANDING:
            if (drive, label) in summary.index:
                s = summary.loc[(drive, label)]
                failures = int(round(s.failure_rate * s.n))
                row[title] = f"{s.median_ratio:.3f}" + (f" ({failures} failed)" if failures else "")
            else:
                row[title] = ""
        rows.append(row)
    return markdown(pd.DataFrame(rows))


def with_readme_block(readme: str, name: str, text: str) -> str:
    """``readme`` with the generated block ``name`` replaced by ``text``."""
    begin, end = f"<!-- {name}: generated by python -m benchmarks.results -->", f"<!-- /{name} -->"
    if begin not in readme or end not in readme:
        raise SystemExit(f"error: {README.name} has no '{begin}' ... '{end}' block")
    head, rest = readme.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{text}\n{end}{tail}"


def readme(text: str, reference: Path = REFERENCE) -> str:
    """The README with its generated tables current."""
    for name, block in (("results", readme_table), ("limits", readme_limits), ("standing", readme_standing),
                        ("cost", readme_cost)):
        text = with_readme_block(text, name, block(reference))
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/results.md or the README's tables "
                        "are not what the references give")
    args = parser.parse_args(argv)
    page = results_page()
    readme_text = readme(README.read_text())
    if args.check:
        stale = [p.relative_to(ROOT) for p, text in ((RESULTS, page), (README, readme_text))
                 if not p.exists() or p.read_text() != text]
        if stale:
            print(f"stale: {', '.join(map(str, stale))}; run python -m benchmarks.results", file=sys.stderr)
            return 1
        print("docs/results.md and the README's tables are current")
        return 0
    RESULTS.write_text(page)
    README.write_text(readme_text)
    print(f"wrote {RESULTS.relative_to(ROOT)} ({len(page.splitlines())} lines) and the README's tables")
    return 0


if __name__ == "__main__":
    sys.exit(main())
