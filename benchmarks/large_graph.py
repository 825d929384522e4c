"""A large graph through the strategies' sparse path, against GTSAM's LM on the same graph.

    python -m benchmarks.large_graph [--k 1000] [--matches 60] [--repeats 3]

A straight-street window of k keyframes (benchmarks/window.py) has a banded reduced camera system
(tracks of at most 5 views): above DENSE_LIMIT reduced unknowns the strategies keep it sparse and
factorise it as a band. Prints the time of each strategy's refine and of
``gtsam.LevenbergMarquardtOptimizer`` (4 iterations, the paper's damping, UBA's cost) and each one's
peak memory (the peak resident set of a process of its own while it refines, the graph built; Linux
/proc), measured in the same run.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from pathlib import Path

import numpy as np

from . import program
from fusion.synthetic import make_window
from .window_speed import gtsam_uba_optimizer


def _measure(name: str, k: int, matches: int, repeats: int, queue) -> None:
    from fusion import EBA, IBA, UBA

    window = make_window(np.random.default_rng(2011), k=k, matches=matches)
    problem = window.problem
    if name == "gtsam":
        beta = UBA().refine(problem).beta
        run = gtsam_uba_optimizer(problem, beta, 4)
    else:
        strategy = {"uba": UBA(), "iba": IBA(), "eba": EBA()}[name]
        run = lambda: strategy.refine(problem)  # noqa: E731
    run()  # compiled kernels, caches
    resident = _resident_mb()
    Path("/proc/self/clear_refs").write_text("5")  # Linux: the peak resident set starts again from here
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    queue.put((float(np.median(times)), resident, _peak_mb(), len(problem.model.factors),
               problem.model.linearize(problem._x_star).sparse))


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field):
            return int(line.split()[1]) / 1024
    return float("nan")


def _resident_mb() -> float:
    return _status_mb("VmRSS:")


def _peak_mb() -> float:
    return _status_mb("VmHWM:")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, default=1000)
    parser.add_argument("--matches", type=int, default=45, help="matches between consecutive keyframes (45: ~60k observations)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    program.start()
    context = multiprocessing.get_context("fork")
    rows = {}
    for name in ("uba", "iba", "eba", "gtsam"):
        queue = context.Queue()
        child = context.Process(target=_measure, args=(name, args.k, args.matches, args.repeats, queue))
        child.start()
        rows[name] = queue.get()
        child.join()
    observations, sparse = rows["uba"][3], rows["uba"][4]
    print(f"graph: {args.k} free keyframes + 3 fixed, {observations} observations; reduced system "
          f"{'sparse (banded Cholesky)' if sparse else 'dense'}")
    print(f"{'method':<28}{'median s':>10}{'vs GTSAM LM':>14}{'resident MB':>13}{'peak MB':>10}")
    t_gtsam = rows["gtsam"][0]
    for name, (t, resident, peak, _, _) in rows.items():
        label = "gtsam LM (4 it., UBA cost)" if name == "gtsam" else f"{name}.refine"
        print(f"{label:<28}{t:>10.3f}{t_gtsam / t:>13.1f}x{resident:>13.0f}{peak:>10.0f}")


if __name__ == "__main__":
    main()
