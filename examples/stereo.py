"""GenericStereoFactor3D (a stereo rig: metric, so one fixed camera is the whole gauge).

    python examples/stereo.py
"""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from common import GPS_PULL, arguments, fuse, perturbed, sfm_example_scene


def build() -> dict:
    """The graph, its start, the fixed keys, the GPS key and its GPS (the arguments of ``fuse``)."""
    rng = np.random.default_rng(2)
    K = gtsam.Cal3_S2Stereo(50.0, 50.0, 0.0, 50.0, 50.0, 0.5)
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    points, poses, truth = sfm_example_scene()
    graph = gtsam.NonlinearFactorGraph()
    for i, pose in enumerate(poses):
        camera = gtsam.StereoCamera(pose, K)
        for j, point in enumerate(points):
            uvw = camera.project(point).vector() + rng.normal(0.0, 1.0, 3)
            graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(*uvw), noise, X(i), L(j), K))
    start = perturbed(truth, rng, [X(i) for i in range(1, len(poses))] + [L(j) for j in range(len(points))])
    return arguments("stereo factors", graph, start, {X(0)}, X(len(poses) - 1),
                     poses[-1].translation() + GPS_PULL)


def main() -> None:
    fuse(**build())


if __name__ == "__main__":
    main()
