"""GenericProjectionFactorCal3DS2 (lens distortion: GTSAM's own linearisation, the generic path): the
SFMExample scene seen through a distorting lens.

    python examples/distortion.py
"""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from common import GPS_PULL, arguments, fuse, perturbed, sfm_example_scene


def build() -> dict:
    """The graph, its start, the fixed keys, the GPS key and its GPS (the arguments of ``fuse``)."""
    rng = np.random.default_rng(1)
    K = gtsam.Cal3DS2(50.0, 50.0, 0.0, 50.0, 50.0, -0.1, 0.01, 0.001, -0.001)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    points, poses, truth = sfm_example_scene()
    graph = gtsam.NonlinearFactorGraph()
    for i, pose in enumerate(poses):
        camera = gtsam.PinholeCameraCal3DS2(pose, K)
        for j, point in enumerate(points):
            graph.add(gtsam.GenericProjectionFactorCal3DS2(camera.project(point) + rng.normal(0.0, 1.0, 2), noise,
                                                           X(i), L(j), K))
    start = perturbed(truth, rng, [X(i) for i in range(2, len(poses))] + [L(j) for j in range(len(points))])
    return arguments("distorted projection factors", graph, start, {X(0), X(1)}, X(len(poses) - 1),
                     poses[-1].translation() + GPS_PULL)


def main() -> None:
    fuse(**build())


if __name__ == "__main__":
    main()
