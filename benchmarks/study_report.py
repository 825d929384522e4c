"""report.md of a study: the tables, box plots per drive, the paired differences, every verdict with its
CI. The README's claims about which method is better come from this report only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from fusion import InputError

from .limit import KINDS
from .runner import FUSION_METHODS, RunSpec, atomic_write, method
from .study import run_seconds


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{v:.3g}"
    return str(v)


def markdown_table(frame: pd.DataFrame) -> str:
    cols = list(frame.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines)


def verdict_line(paired: pd.DataFrame, drive: str, a: str, b: str, k: int) -> str:
    row = paired[(paired.drive == drive) & (paired.method_a == a) & (paired.method_b == b) & (paired.k == k)]
    if row.empty:
        return f"- {a} vs {b} (k = {k}, {drive}): not run"
    r = row.iloc[0]
    return (f"- {a} vs {b} (k = {k}, {drive}, n = {r.n}): mean difference {r.mean_diff_m_gt:+.2f} m "
            f"[95 % CI {r.ci_low:+.2f}, {r.ci_high:+.2f}], median {r.median_diff_m_gt:+.2f} m, "
            f"Wilcoxon p = {r.p_wilcoxon:.3g}: **{r.verdict}**")


def box_plots(path: Path, rows: pd.DataFrame, drives: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(drives), 1, figsize=(11, 3.2 * len(drives)), squeeze=False)
    for ax, drive in zip(axes[:, 0], drives):
        group = rows[(rows.drive == drive) & (rows.method != "sfm")]
        labels, data = [], []
        for (method, k), g in group.groupby(["method", "k"], sort=False):
            labels.append(f"{method}\nk{k}")
            data.append(g["m_gt"].to_numpy())
        if data:  # a study of the SfM alone has nothing to show on this scale
            ax.boxplot(data, tick_labels=labels)
        ax.set_ylabel("mean error vs ground truth (m)")
        ax.set_title(f"{drive} (sfm left out: its drift is off the scale)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def difference_plot(path: Path, paired: pd.DataFrame, drives: list[str], k: int) -> None:
    """Each method minus the GPS, mean difference of m_gt with its 95 % CI, per drive."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.5))
    chosen = paired[(paired.method_b == "gps") & (paired.k == k) & (paired.method_a != "sfm")]
    methods = list(dict.fromkeys(chosen.method_a))
    width = 0.8 / max(len(drives), 1)
    for i, drive in enumerate(drives):
        d = chosen[chosen.drive == drive].set_index("method_a").reindex(methods)
        x = np.arange(len(methods)) + (i - (len(drives) - 1) / 2) * width
        err = np.vstack([d.mean_diff_m_gt - d.ci_low, d.ci_high - d.mean_diff_m_gt])
        ax.errorbar(x, d.mean_diff_m_gt, yerr=err, fmt="o", capsize=3, label=drive)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(np.arange(len(methods)), methods)
    ax.set_ylabel("m_gt(method) - m_gt(gps), m")
    ax.set_title(f"paired difference to the GPS, k = {k}: mean and 95 % bootstrap CI (below 0: more accurate)")
    ax.legend(ncol=len(drives), fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def limit_kind(label: str, k: int) -> str | None:
    """Which of its drive's limits a study method is measured against (``benchmarks.limit``): "smoother"
    for an offline estimate (a final pass over the whole map, iSAM2 over the whole drive), "filter" for
    a causal one (the EKF's estimate at each keyframe), "lag" for a window method, whose keyframe is
    final when it leaves its window of k (k - 1 keyframes later); None for the GPS itself and the SfM.
    A plug-in is measured against the smoother limit, the lowest of the three."""
    try:
        spec = RunSpec.from_label(label, k=k)
    except InputError:  # a plug-in that no longer loads: what it did is not known
        return "smoother"
    if spec.method in ("gps", "sfm"):
        return None
    if method(spec.method).roles is None or spec.config.final != "none" or spec.method == "isam2":
        return "smoother"
    return "filter" if spec.method == "ekf" else "lag"


def limits_section(out: Path, summary: pd.DataFrame) -> list[str]:
    """Each drive's limits (``benchmarks.limit``: limit.csv, limit_fit.csv in the study directory) and
    every method's median ratio beside them and beside the limit of its kind (``limit_kind``); a method
    whose ratio's CI lies wholly below that limit is flagged: the model of the limit is wrong there."""
    path = out / "limit.csv"
    if not path.exists():
        return []
    limit = pd.read_csv(path, dtype={"broken_worlds": str}).set_index("drive")
    lag = int(limit.lag_keyframes.iloc[0]) if "lag_keyframes" in limit else None  # (a limit.csv of before the lag)
    kinds = [kind for kind in KINDS if f"{kind}_limit" in limit]
    parts = ["## The limits of this camera and this GPS", "",
             "`python -m benchmarks.limit --study DIR`: the SfM's error model (random walks per sqrt(m) of its "
             "heading and scale, a white position term) fitted to the SfM-alone runs' shape residuals (but those of "
             "a world whose SfM broke, listed), and by "
             "Monte Carlo of that model and of each world's GPS model the ratio to the GPS's error that the "
             "optimal smoother (offline), fixed-lag smoother (a window method's keyframe is final when it leaves "
             "its window" + (f", {lag} keyframes later" if lag is not None else "") + ") and filter (causal) "
             "reach (median over the drive's worlds).", "",
             markdown_table(limit.reset_index()[["drive", "worlds", "broken_worlds", "heading_rw_rad_per_sqrt_m",
                                                 "scale_rw_per_sqrt_m", "position_rw_m_per_sqrt_m",
                                                 *(f"{kind}_limit" for kind in kinds)]].fillna({"broken_worlds": ""})),
             ""]
    fit = out / "limit_fit.csv"
    if fit.exists():
        table = pd.read_csv(fit)
        wide = table.pivot(index="drive", columns="horizon_s", values=["measured_shape_rms_m", "modelled_shape_rms_m"])
        wide.columns = [f"{'measured' if a.startswith('measured') else 'modelled'} {h:g} s" for a, h in wide.columns]
        parts += ["The fit: the SfM's shape RMS (m) after the best horizontal similarity per window, measured "
                  "and modelled:", "", markdown_table(wide.reset_index()), ""]
    rows = summary[summary.drive.isin(limit.index) & (summary.method != "sfm")].copy()
    for kind in kinds:
        rows[f"{kind}_limit"] = rows.drive.map(limit[f"{kind}_limit"])
    rows["kind"] = [limit_kind(label, k) for label, k in zip(rows.method, rows.k)]
    # a window of another k than the limit's lag: measured against the smoother limit, the lowest
    rows.loc[(rows["kind"] == "lag") & (rows.k - 1 != lag), "kind"] = "smoother"  # (lag None: no lag limit)
    rows["its_limit"] = [rows.at[i, f"{kind}_limit"] if kind in kinds else np.nan for i, kind in rows["kind"].items()]
    of_median = "ci_high_median_ratio" in rows  # the median's CI (studies since), else the mean's
    low, high = ("ci_low_median_ratio", "ci_high_median_ratio") if of_median else ("ci_low_ratio", "ci_high_ratio")
    rows["below its limit"] = np.where(rows[high] < rows.its_limit, "yes: the model is wrong here", "")
    parts += ["Each method's median m_gt / GPS beside its drive's limits and the limit of its kind (the CI: of the "
              f"{'median' if of_median else 'mean'} ratio):", "",
              markdown_table(rows[["drive", "method", "k", "median_ratio", low, high,
                                   *(f"{kind}_limit" for kind in kinds), "kind", "its_limit",
                                   "below its limit"]].fillna({"kind": ""})), ""]
    return parts


def report_markdown(out: Path, config, rows: pd.DataFrame, summary: pd.DataFrame, paired: pd.DataFrame,
                    sweep: pd.DataFrame | None, wall: float, spread: pd.DataFrame | None = None) -> list[str]:
    drives = list(config.drives)
    k1 = config.k[0]
    box_plots(out / "boxplots.png", rows, drives)
    difference_plot(out / "differences.png", paired, drives + ["all"], k1)
    median_ci = [c for c in ("ci_low_median_ratio", "ci_high_median_ratio") if c in summary]  # (studies since)
    cols = ["method", "k", "n", "median_m_gt", "iqr_m_gt", "mean_m_gt", "ci_low_m_gt", "ci_high_m_gt",
            "median_ratio", *median_ci, "ci_low_ratio", "ci_high_ratio", "failure_rate", "mean_m_gps",
            "mean_image_ratio"]
    parts = [
        "# Study: every method on many worlds", "",
        f"{len(rows)} runs: drives {', '.join(drives)}; seeds 1-{config.seeds} per drive; "
        f"methods {', '.join(config.methods)}; k = {', '.join(map(str, config.k))} "
        f"(every method at k = {k1}, the fusion BAs and sfm at the others). Wall time {wall:.0f} s; the runs "
        f"took {run_seconds(config, rows):.0f} s in all (a resumed study's wall time counts only what it ran; an "
        "online variant is its offline run's estimate before the final pass, its time counted there).", "",
        "m_gt: mean location error against ground truth (m) of a run; ratio: m_gt over the GPS's m_gt in "
        "the same world; CIs: 95 % bootstrap (BCa) of the mean over worlds, and (ci_*_median_ratio) the "
        "distribution-free 95 % CI of the median ratio (order statistics: for 10 worlds the 2nd and 9th "
        "smallest; blank for fewer than 6 worlds); failure: a map reset or a "
        "maximum error above 30 m (counted, never dropped); image ratio: the RMS reprojection error of the "
        "final poses and points over the SfM's observations, over the SfM's (Table 2 for every method).", "",
    ]
    for drive in drives + ["all"]:
        d = summary[summary.drive == drive][cols]
        title = config.drive[drive].description if drive in config.drive else "pooled over every drive"
        parts += [f"## {drive}: {title}", "", markdown_table(d), ""]
    parts += ["![box plots](boxplots.png)", "", "![paired differences to the GPS](differences.png)", ""]
    parts += ["## The paper's claims, with their CIs", "", f"IBA the most accurate at k = {k1} (Table 1):", ""]
    for drive in drives + ["all"]:
        parts += [verdict_line(paired, drive, "iba", "uba", k1), verdict_line(paired, drive, "iba", "eba", k1)]
    if len(config.k) > 1:
        k2 = config.k[1]
        parts += ["", f"Only EBA still fuses at k = {k2} (Table 3): failure rates at k = {k2}, and EBA against "
                  "the others:", ""]
        fr = summary[(summary.k == k2) & summary.method.isin(FUSION_METHODS)]
        parts += [markdown_table(fr[["drive", "method", "n", "failure_rate", "mean_m_gt", "ci_low_m_gt",
                                     "ci_high_m_gt"]]), ""]
        for drive in drives + ["all"]:
            parts += [verdict_line(paired, drive, "eba", "uba", k2), verdict_line(paired, drive, "eba", "iba", k2)]
    parts += ["", f"The fusion BAs are not more accurate than the GPS (k = {k1}):", ""]
    for drive in drives + ["all"]:
        parts += [verdict_line(paired, drive, m, "gps", k1) for m in FUSION_METHODS]
    parts += ["", f"The baselines on the same windows and on the whole sequence (k = {k1}):", ""]
    for drive in drives + ["all"]:
        parts += [verdict_line(paired, drive, "eba", "isam2-window", k1),
                  verdict_line(paired, drive, "iba", "isam2-window", k1),
                  verdict_line(paired, drive, "isam2", "isam2-window", k1),
                  verdict_line(paired, drive, "isam2-window", "gps", k1)]
    variants = [m for m in dict.fromkeys(rows.method) if "+" in m]
    if variants:
        parts += ["", f"Beyond the paper (k = {k1}): each variant against the GPS, the global iSAM2 and its own "
                  "method with the paper's defaults:", ""]
        for drive in drives + ["all"]:
            for v in variants:  # isam2+markov's own method is the global iSAM2: its line once
                parts += [verdict_line(paired, drive, v, other, k1)
                          for other in dict.fromkeys(["gps", "isam2", v.split("+")[0]])]
    flat = rows[rows.method == "isam2-window"].dropna(subset=["update_flatness"])
    if len(flat):
        parts += ["", "isam2-window update time, median of the last tenth of a drive over that of the second "
                  "tenth, once the window is full (its first k updates left out):", ""]
        for drive, group in flat.groupby("drive", sort=False):
            f = group["update_flatness"]
            parts.append(f"- {drive}: median {f.median():.2f}, max {f.max():.2f} over {len(f)} runs")
        parts.append("")
    if sweep is not None:
        parts += ["## The weight question: the baselines' GPS sigma", "",
                  "EBA takes no weight; iSAM2, the fixed-lag window and the EKF take a GPS sigma that a user "
                  "never knows exactly. Their sigma times 0.5 ... 4 of the GPS model's stationary error, over "
                  f"the worlds of {', '.join(config.sweep_drives)} (seeds 1-{config.sweep_seeds}):", "",
                  markdown_table(sweep), ""]
    if spread is not None and len(spread):
        parts += ["## One world is a random draw", "",
                  f"The first {config.replicate_seeds} world(s) of each drive run again on {config.replicates} "
                  "copies whose pixels differ only by rounding (a relative 2^-52, seeded): the standard deviation "
                  "and the range of one world's m_gt over them (m; replicates.csv), beside the differences "
                  "between methods above:", "", markdown_table(spread), ""]
    parts += limits_section(out, summary)
    parts += ["## Every pair", "", "paired.csv holds every ordered pair of methods, per drive and pooled.", ""]
    text = "\n".join(parts) + "\n"
    atomic_write(out / "report.md", lambda p: p.write_text(text))
    return ["report.md", "boxplots.png", "differences.png"]
