"""SmartProjectionPoseFactorCal3_S2 (the landmarks eliminated inside the factors: a graph of poses only).

    python examples/smart_factors.py
"""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from common import GPS_PULL, arguments, fuse, perturbed, sfm_example_scene


def build() -> dict:
    """The graph, its start, the fixed keys, the GPS key and its GPS (the arguments of ``fuse``)."""
    rng = np.random.default_rng(3)
    K = gtsam.Cal3_S2(50.0, 50.0, 0.0, 50.0, 50.0)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    points, poses, truth = sfm_example_scene(landmarks=False)
    graph = gtsam.NonlinearFactorGraph()
    for point in points:
        factor = gtsam.SmartProjectionPoseFactorCal3_S2(noise, K)
        for i, pose in enumerate(poses):
            factor.add(gtsam.PinholeCameraCal3_S2(pose, K).project(point) + rng.normal(0.0, 1.0, 2), X(i))
        graph.add(factor)
    start = perturbed(truth, rng, [X(i) for i in range(2, len(poses))])
    return arguments("smart projection factors", graph, start, {X(0), X(1)}, X(len(poses) - 1),
                     poses[-1].translation() + GPS_PULL)


def main() -> None:
    fuse(**build())


if __name__ == "__main__":
    main()
