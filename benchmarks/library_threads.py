"""A library caller's run against the CLI's: the BLAS threads the library limits itself.

    python -m benchmarks.library_threads [--scenario DIR] [--method eba]

Runs ``run_sequence`` of the method over the scenario (default: the quick drive, simulated into a
temporary directory) in a fresh Python process with the default environment (no
``OPENBLAS_NUM_THREADS``: every core a BLAS thread), and ``gpsfusion run`` (which sets one thread
where it starts), each twice, alternating, and prints their wall times and the ratio library / CLI.
The library's hot entry points limit the BLAS threads for their own duration (``fusion.threads``),
so the ratio should be near 1 (the target: at most 1.1).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LIBRARY = """
import sys
from fusion import make_strategy
from fusion.sequence import FusionPipeline, read_scenario, run_sequence
scenario = read_scenario(sys.argv[1])
run_sequence(FusionPipeline(scenario.calibration, make_strategy(sys.argv[2])), scenario)
"""


def timed(command: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", type=Path, help="a scenario directory (default: the quick drive)")
    parser.add_argument("--method", default="eba", help="uba, iba or eba (default eba)")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    default_env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                                    "MKL_NUM_THREADS")}
    with tempfile.TemporaryDirectory() as tmp:
        scenario = args.scenario
        if scenario is None:
            scenario = Path(tmp) / "quick"
            from .reproduce import CONFIGS
            subprocess.run([sys.executable, "-m", "benchmarks.cli", "simulate", "--config", str(CONFIGS / "quick.toml"),
                            "--out", str(scenario)], check=True, stdout=subprocess.DEVNULL, env=default_env)
        library = [sys.executable, "-c", LIBRARY, str(scenario), args.method]
        cli = [sys.executable, "-m", "benchmarks.cli", "run", "--scenario", str(scenario), "--method", args.method,
               "--out", str(Path(tmp) / "run")]
        timed(library, default_env)  # compile and cache first
        times = {"library": [], "cli": []}
        for _ in range(args.repeats):
            times["library"].append(timed(library, default_env))
            times["cli"].append(timed(cli, default_env))
    lib, cli_s = min(times["library"]), min(times["cli"])
    print(f"{args.method} over {scenario}: library (default environment, {os.cpu_count()} cores) "
          f"{', '.join(f'{t:.1f}' for t in times['library'])} s; gpsfusion run {', '.join(f'{t:.1f}' for t in times['cli'])} s; "
          f"library / CLI {lib / cli_s:.2f} (best of {args.repeats})")


if __name__ == "__main__":
    main()
