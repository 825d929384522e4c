"""Speed of one fusion window like the paper's (k = 40, ~600 matches per keyframe pair, tracks of
at most 5 views, 640x352 camera, 1 px noise, oldest keyframes fixed).

    python -m benchmarks.window_speed [--k 40] [--repeats 15] [--seed 2011] [--generic]

Prints the median time of each strategy's ``refine`` and of ``gtsam.LevenbergMarquardtOptimizer``
(4 iterations, the paper's lambda0 = 1e-3 with diagonal damping) on the same window with UBA's cost,
measured in the same run, and the ratios. Figures, not assertions: timings belong to benchmarks.
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np

from factors import gps_factor
from fusion import EBA, IBA, UBA, FusionProblem

from . import program
from fusion.synthetic import make_window


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up (compiled kernels, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def gtsam_uba_optimizer(problem, beta: float, iterations: int):
    """GTSAM's LM on the image factors + GPSFactor (sigma beta^-1/2); fixed keys by NonlinearEquality."""
    graph = problem.graph.clone()
    for key, xyz in problem.gps.items():
        graph.add(gps_factor(key, xyz, beta))
    for key in problem.fixed:
        graph.add(gtsam.NonlinearEqualityPose3(key, problem.x_star.atPose3(key)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    params.setlambdaInitial(1e-3)
    params.setDiagonalDamping(True)
    values = problem.x_star

    def run():
        return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()

    return run


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--seed", type=int, default=2011)
    parser.add_argument("--generic", action="store_true",
                        help="also the generic path (GTSAM's own linearisation) on the same window")
    args = parser.parse_args(argv)
    program.start()

    window = make_window(np.random.default_rng(args.seed), k=args.k)
    problem = window.problem
    model = problem.model
    n_obs = len(model.factors)
    print(f"window: k = {args.k} free keyframes + {len(problem.fixed)} fixed, {len(model.point_keys)} points, "
          f"{n_obs} observations, ||c(x*)|| = {np.linalg.norm(problem.c()):.2f} m")

    rows = []
    uba_beta = None
    for strategy in (UBA(), IBA(), EBA()):
        result = strategy.refine(problem)
        uba_beta = result.beta if strategy.name == "uba" else uba_beta
        t = median_time(lambda: strategy.refine(problem), args.repeats)
        rows.append((strategy.name, t, result))
    if args.generic:
        generic = FusionProblem(problem.graph, problem.x_star, problem.gps, problem.fixed, fast_path=False)
        for strategy in (UBA(), IBA(), EBA()):
            result = strategy.refine(generic)
            rows.append((strategy.name + " (generic)", median_time(lambda: strategy.refine(generic), args.repeats),
                         result))
    t_gtsam = median_time(gtsam_uba_optimizer(problem, uba_beta, 4), max(3, args.repeats // 3))

    print(f"{'method':<28}{'median s':>10}{'vs GTSAM LM':>14}{'e/e*':>9}{'|c| m':>8}")
    for name, t, result in rows:
        print(f"{name + '.refine':<28}{t:>10.4f}{t_gtsam / t:>13.1f}x{result.e_final / result.e_star:>9.4f}"
              f"{result.gps_distance_final:>8.2f}")
    print(f"{'gtsam LM (4 it., UBA cost)':<28}{t_gtsam:>10.4f}{1.0:>13.1f}x")


if __name__ == "__main__":
    main()
