"""Figures (matplotlib, files only): top views of trajectories and location errors over keyframes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLE = {  # the paper's colours (Fig. 2-4), and ours for the baselines
    "sfm": dict(color="black", lw=0.8), "uba": dict(color="red", lw=0.8), "iba": dict(color="green", lw=0.8),
    "eba": dict(color="blue", lw=0.8), "isam2": dict(color="orange", lw=0.8), "ekf": dict(color="purple", lw=0.8),
    "gps": dict(color="gray", lw=0.6), "gt": dict(color="black", lw=1.2, ls="--"),
}


def top_view(path: Path, tracks: dict[str, np.ndarray], title: str = "", window: tuple | None = None,
             markers: bool = False) -> None:
    """x-y view of several (n, 3) position arrays; ``window`` = (xmin, xmax, ymin, ymax) zooms."""
    fig, ax = plt.subplots(figsize=(8, 8))
    for name, xyz in tracks.items():
        style = dict(STYLE.get(name, {}))
        if markers:
            marker = "x" if name == "gps" else "."
            ax.plot(xyz[:, 0], xyz[:, 1], marker, ms=3, color=style.get("color"), label=name)
        else:
            ax.plot(xyz[:, 0], xyz[:, 1], label=name, **style)
    if window is not None:
        ax.set_xlim(window[0], window[1])
        ax.set_ylim(window[2], window[3])
    ax.set_aspect("equal", adjustable="box" if window is not None else "datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_curves(path: Path, curves: dict[str, np.ndarray], title: str, ymax: float = 15.0) -> None:
    """Location error (m) over keyframe number, one curve per method (the paper's Fig. 3 and 4)."""
    fig, ax = plt.subplots(figsize=(10, 4))
    for name, err in curves.items():
        ax.plot(np.arange(len(err)), err, label=name, **STYLE.get(name, {}))
    ax.set_ylim(0, ymax)
    ax.set_xlabel("keyframe")
    ax.set_ylabel("location error (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", ncol=4)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
