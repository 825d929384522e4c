"""GenericProjectionFactorCal3_S2 (the compiled fast path): GTSAM's SFMExample scene, eight cameras on
a circle around a cube of landmarks, the newest camera pulled to a GPS 1 m off.

    python examples/projection.py
"""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from common import GPS_PULL, arguments, fuse, perturbed, sfm_example_scene


def build() -> dict:
    """The graph, its start, the fixed keys, the GPS key and its GPS (the arguments of ``fuse``)."""
    rng = np.random.default_rng(0)
    K = gtsam.Cal3_S2(50.0, 50.0, 0.0, 50.0, 50.0)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    points, poses, truth = sfm_example_scene()
    graph = gtsam.NonlinearFactorGraph()
    for i, pose in enumerate(poses):
        camera = gtsam.PinholeCameraCal3_S2(pose, K)
        for j, point in enumerate(points):
            uv = camera.project(point) + rng.normal(0.0, 1.0, 2)
            graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, noise, X(i), L(j), K))
    fixed = {X(0), X(1)}  # the gauge, scale included
    start = perturbed(truth, rng, [X(i) for i in range(2, len(poses))] + [L(j) for j in range(len(points))])
    newest = X(len(poses) - 1)
    return arguments("projection factors", graph, start, fixed, newest,
                     poses[-1].translation() + GPS_PULL)


def main() -> None:
    fuse(**build())


if __name__ == "__main__":
    main()
