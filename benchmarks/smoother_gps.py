"""The smoother baselines' cost of the GPS model: each of ``isam2`` and ``isam2-window`` with
``--baseline-gps markov`` against ``white`` on the same drive.

    python -m benchmarks.smoother_gps [--scenario DIR] [--repeats 1]

Runs ``gpsfusion run`` of each smoother with each GPS model over the scenario (default: the quick
drive, simulated into a temporary directory), alternating white and markov, one process at a time,
and prints each run's time (``summary.json``'s ``wall_s``: the drive, not the imports), its mean
error against the ground truth, and the ratio markov / white per smoother (the target: at most 1.5;
best of ``--repeats``). The suburban drive (``gpsfusion simulate --config
benchmarks/configs/suburban.toml``) is the long one, where the markov graph is largest.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SMOOTHERS = ("isam2", "isam2-window")


def run(scenario: Path, method: str, gps: str, out: Path) -> dict:
    subprocess.run([sys.executable, "-m", "benchmarks.cli", "run", "--scenario", str(scenario), "--method", method,
                    "--baseline-gps", gps, "--out", str(out)], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return json.loads((out / "summary.json").read_text())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", type=Path, help="a scenario directory (default: the quick drive)")
    parser.add_argument("--smoothers", default=",".join(SMOOTHERS), help="isam2,isam2-window (default: both)")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        scenario, name = args.scenario, str(args.scenario)
        if scenario is None:
            from .reproduce import CONFIGS
            scenario, name = Path(tmp) / "quick", "the quick drive"
            subprocess.run([sys.executable, "-m", "benchmarks.cli", "simulate", "--config", str(CONFIGS / "quick.toml"),
                            "--out", str(scenario)], check=True, stdout=subprocess.DEVNULL)
        for method in args.smoothers.split(","):
            seconds: dict[str, list[float]] = {"white": [], "markov": []}
            error = {}
            for repeat in range(args.repeats):
                for gps in seconds:
                    summary = run(scenario, method, gps, Path(tmp) / f"{method}-{gps}-{repeat}")
                    seconds[gps].append(summary["wall_s"])
                    error[gps] = summary["location_error_gt_m"]["mean"]
            white, markov = min(seconds["white"]), min(seconds["markov"])
            print(f"{method} over {name}: white {', '.join(f'{s:.1f}' for s in seconds['white'])} s "
                  f"(m_gt {error['white']:.2f} m), markov {', '.join(f'{s:.1f}' for s in seconds['markov'])} s "
                  f"(m_gt {error['markov']:.2f} m); markov / white {markov / white:.2f} (best of {args.repeats})")


if __name__ == "__main__":
    main()
