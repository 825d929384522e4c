"""Compile the fusion's kernels into numba's on-disk cache, once, after installing.

    python -m fusion.precompile

The compiled kernels (``solver/kernels.py``, ``factors/projection.py``, ``solver/models.py``) are
compiled at their first call and cached on disk (``cache=True``). Without this step a fresh install's
first refine spends about 14 s compiling (docs/facts.md, "A first call's compilation"); after it, any
process loads them in about a second. This refines one small synthetic window down every path whose
kernels a program can reach: the compiled projection factors and GTSAM's generic linearisation (with
pose blocks, and with scalar rows for other variables), each with the dense and the banded reduced
system, with a white and with a Gauss-Markov GPS error, by IBA and by EBA (UBA shares IBA's
kernels): about 36 s, once. numba keeps the cache beside the sources, or in its user-wide cache
directory (``NUMBA_CACHE_DIR``) where those are read-only.
"""

from __future__ import annotations

import argparse
import logging
import time

import gtsam
import numpy as np

log = logging.getLogger(__name__)


PATHS = ("projection", "generic", "scalar")  # the paths of the module docstring (``_problems``)


def _problems(path: str) -> list:
    """The window's problem down ``path``, with a white and with a Gauss-Markov GPS error."""
    from .solver import FusionProblem, GaussMarkovGPS
    from .synthetic import make_window

    fast = make_window(np.random.default_rng(0), k=4, matches=80).problem
    if path == "projection":
        problem = fast
    elif path == "generic":
        problem = FusionProblem(fast.graph, fast.x_star, fast.gps, fast.fixed, fast_path=False)
    else:  # a variable that is neither a pose nor a point (a 2-vector with a prior): the generic path's
        # reduced blocks are scalar rows (H = 1), as for a BAL camera's or an IMU state's graph
        graph, values = gtsam.NonlinearFactorGraph(fast.graph), gtsam.Values(fast.x_star)
        extra = gtsam.symbol("z", 0)
        graph.add(gtsam.PriorFactorPoint2(extra, np.zeros(2), gtsam.noiseModel.Unit.Create(2)))
        values.insert(extra, np.ones(2))
        problem = FusionProblem(graph, values, fast.gps, fast.fixed)
    times = {k: float(i) for i, k in enumerate(sorted(problem.gps))}
    return [problem, problem.with_gps(problem.gps, gps_error=GaussMarkovGPS(30.0), gps_times=times)]


def precompile() -> float:
    """Run the refines of the module docstring; returns their wall time (s). (One process: the paths
    share most kernels, and two processes compiling them side by side took as long on two cores.)"""
    from .solver import EBA, IBA
    from .solver import models

    start = time.perf_counter()
    dense_limit = models.DENSE_LIMIT
    try:
        for banded in (False, True):
            models.DENSE_LIMIT = dict.fromkeys(dense_limit, 0) if banded else dense_limit
            for path in PATHS:
                for problem in _problems(path):
                    for strategy in (IBA(), EBA()):
                        strategy.refine(problem)
    finally:
        models.DENSE_LIMIT = dense_limit
    seconds = time.perf_counter() - start
    log.info("compiled (or loaded) the fusion's kernels in %.1f s", seconds)
    return seconds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.parse_args(argv)
    seconds = precompile()
    print(f"the fusion's kernels are compiled and cached ({seconds:.1f} s); a refine now starts without compiling")


if __name__ == "__main__":
    main()
