"""A BAL graph as GTSAM's SFMExample_bal.py builds it: GeneralSFMFactorCal3Bundler over
PinholeCameraCal3Bundler variables (the GPS key is a camera: its position is the camera centre;
its calibration is an unknown too), on GTSAM's bundled dubrovnik-3-7-pre.

    python examples/bal.py
"""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import C, P

from common import arguments, fuse, perturbed


def build() -> dict:
    """The graph, its start, the fixed keys, the GPS key and its GPS (the arguments of ``fuse``)."""
    rng = np.random.default_rng(4)
    scene = gtsam.SfmData.FromBalFile(gtsam.findExampleDataFile("dubrovnik-3-7-pre"))
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    graph, start = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for j in range(scene.numberTracks()):
        track = scene.track(j)
        for m in range(track.numberMeasurements()):
            i, uv = track.measurement(m)
            graph.add(gtsam.GeneralSFMFactorCal3Bundler(uv, noise, C(i), P(j)))
        start.insert(P(j), track.point3())
    for i in range(scene.numberCameras()):
        start.insert(C(i), scene.camera(i))
    fixed = {C(0), P(0)}  # the gauge: a camera, and a point for the scale
    newest = C(scene.numberCameras() - 1)
    # a GPS 0.3 units from the camera's centre in x* (the scene's cameras are some 10 units apart)
    return arguments("BAL, camera variables", graph, perturbed(start, rng, [C(1), C(2)], 1e-4), fixed, newest,
                     gps_offset=0.3 * np.array([1.0, -0.5, 0.3]))


def main() -> None:
    fuse(**build())


if __name__ == "__main__":
    main()
