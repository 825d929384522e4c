"""What every example shares: a noisy start, x* by ``fusion.minimise``, the three strategies and their
results printed (the examples are run by tests/test_examples.py)."""

from __future__ import annotations

import gtsam
import numpy as np

from gtsam.examples import SFMdata
from gtsam.symbol_shorthand import L, X

from fusion import EBA, IBA, UBA, FusionProblem, minimise

GPS_PULL = np.array([1.0, -0.5, 0.3])  # m: where the examples on GTSAM's SFMExample scene put the GPS


def sfm_example_scene(landmarks: bool = True) -> tuple[list, list[gtsam.Pose3], gtsam.Values]:
    """GTSAM's SFMExample scene: eight poses X(i) on a circle around a cube of landmarks L(j); the
    points, the poses and the true values (poses, and the landmarks if ``landmarks``)."""
    points, poses = SFMdata.createPoints(), SFMdata.createPoses()
    truth = gtsam.Values()
    for i, pose in enumerate(poses):
        truth.insert(X(i), pose)
    for j, point in enumerate(points if landmarks else []):
        truth.insert(L(j), point)
    return points, poses, truth


def fuse(title: str, graph: gtsam.NonlinearFactorGraph, start: gtsam.Values, fixed: set[int], key: int,
         gps: np.ndarray | None = None, gps_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> dict[str, float]:
    """x* from ``start``, then UBA, IBA and EBA pulling variable ``key`` towards ``gps`` (default:
    its position in x*, plus ``gps_offset``); prints one line per strategy and returns the final
    GPS distances by strategy."""
    x_star = minimise(graph, start, fixed)
    problem = FusionProblem(graph, x_star, {key: np.zeros(3)}, fixed)
    if gps is None:
        gps = problem.position(key) + np.asarray(gps_offset)
    problem = FusionProblem(graph, x_star, {key: gps}, fixed)
    path = "compiled fast path" if problem.fast_path else "GTSAM's linearisation"
    print(f"{title}: {graph.size()} factors, e(x*) = {problem.e_star:.4g} (whitened, squared), "
          f"||c(x*)|| = {np.linalg.norm(problem.c()):.3f} m ({path})")
    distances = {}
    for strategy in (UBA(), IBA(), EBA()):
        result = strategy.refine(problem)
        sigma = np.sqrt(np.diag(result.covariance(key))[3:6])
        alpha = "" if result.alpha is None else f", alpha {result.alpha:.3f}"
        print(f"  {strategy.name}: accepted {result.accepted}, e/e* {result.e_final / result.e_star:.4f} "
              f"(e_t/e* {result.e_t / result.e_star:.4f}), GPS distance {result.gps_distance_star:.3f} -> "
              f"{result.gps_distance_final:.3f} m{alpha}, 1-sigma position {np.round(sigma, 4)} m")
        distances[strategy.name] = result.gps_distance_final
    return distances


def arguments(title: str, graph: gtsam.NonlinearFactorGraph, start: gtsam.Values, fixed: set[int], key: int,
              gps: np.ndarray | None = None, gps_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> dict:
    """What an example's ``build()`` returns: the arguments of ``fuse``."""
    return {"title": title, "graph": graph, "start": start, "fixed": fixed, "key": key, "gps": gps,
            "gps_offset": gps_offset}


def perturbed(values: gtsam.Values, rng: np.random.Generator, keys: list[int], sigma: float = 0.05) -> gtsam.Values:
    """``values`` moved by noise of ``sigma`` in the tangent space of ``keys`` (a start for LM)."""
    zero = values.zeroVectors()
    delta = gtsam.VectorValues()
    moved = set(keys)
    for key in values.keys():
        size = zero.at(key).shape[0]
        delta.insert(key, sigma * rng.standard_normal(size) if key in moved else np.zeros(size))
    return values.retract(delta)
