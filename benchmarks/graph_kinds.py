"""Which path each kind of GTSAM graph takes through the strategies, and the time of a refine.

    python -m benchmarks.graph_kinds [--repeats 5]

The graphs are those of examples/ (each script's ``build()``): projection (compiled fast path),
distortion, stereo, smart factors, BAL camera variables, an IMU graph of NavStates (GTSAM's generic
linearisation). Each one is refined as built (dense reduced system, these graphs are small) and again
with the sparse reduced system forced (every ``models.DENSE_LIMIT`` 0, the path a graph above
DENSE_LIMIT reduced unknowns takes); the two must agree. Prints the median time of each strategy's
refine, measured in the same run. The large-graph sparse case is ``benchmarks.large_graph``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from . import program

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
KINDS = ("projection", "distortion", "stereo", "smart_factors", "bal", "imu_navstate")


def _median_time(run, repeats: int) -> float:
    run()  # compiled kernels, caches
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def measure(kind: str, repeats: int) -> list[dict]:
    """One row per (path, strategy) of the example graph ``kind``."""
    from fusion import EBA, IBA, UBA, FusionProblem, minimise
    from fusion.solver import models

    sys.path.insert(0, str(EXAMPLES))  # the examples import their shared ``common`` module
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # gtsam's KITTI loader prints as it reads
            arguments = importlib.import_module(kind).build()
    finally:
        sys.path.remove(str(EXAMPLES))
    graph, fixed, key = arguments["graph"], arguments["fixed"], arguments["key"]
    x_star = minimise(graph, arguments["start"], fixed)
    gps = arguments["gps"]
    if gps is None:
        probe = FusionProblem(graph, x_star, {key: np.zeros(3)}, fixed)
        gps = probe.position(key) + np.asarray(arguments["gps_offset"])
    rows, finals = [], {}
    dense_limit = models.DENSE_LIMIT
    for sparse in (False, True):
        models.DENSE_LIMIT = dict.fromkeys(dense_limit, 0) if sparse else dense_limit
        try:
            problem = FusionProblem(graph, x_star, {key: gps}, fixed)
            linear = problem.model.linearize(problem._x_star)
            for strategy in (UBA(), IBA(), EBA()):
                result = strategy.refine(problem)
                finals.setdefault(strategy.name, []).append(result.gps_distance_final)
                rows.append({
                    "graph": kind, "factors": graph.size(), "unknowns": linear.U.shape[0] + 3 * linear.V.shape[0],
                    "path": ("fast" if problem.fast_path else "generic")
                    + ("/sparse" if linear.sparse else "/dense"),
                    "strategy": strategy.name, "refine_ms": 1e3 * _median_time(lambda s=strategy, p=problem: s.refine(p),
                                                                               repeats),
                    "gps_distance_m": result.gps_distance_final,
                })
        finally:
            models.DENSE_LIMIT = dense_limit
    for name, (dense, sparse) in finals.items():
        if abs(dense - sparse) > 1e-6 * max(1.0, dense):
            raise RuntimeError(f"{kind}/{name}: the sparse path ends {sparse} m from the GPS, the dense {dense} m")
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    program.start()
    table = pd.DataFrame([row for kind in KINDS for row in measure(kind, args.repeats)])
    wide = table.pivot_table(index=["graph", "factors", "unknowns", "path"], columns="strategy",
                             values="refine_ms", sort=False)[["uba", "iba", "eba"]]
    print("time per refine (ms, median of", args.repeats, "runs); sparse and dense paths agree to 1e-6")
    print(wide.round(2).to_string())


if __name__ == "__main__":
    main()
