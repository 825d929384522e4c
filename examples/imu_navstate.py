"""An IMU graph with NavState variables (GTSAM's ImuFactor2) and GTSAM's bundled real KITTI IMU and GPS
data (the data of its IMUKittiExampleGPS.py): every GPS fix but the last is a GPSFactor2 of the
graph; the last one is fused by the strategies, the IMU and GPS errors bounded as e(x) < e_t. A
NavState's position moves by R dp in GTSAM's chart, by dp in ours (C1 = I).

    python examples/imu_navstate.py
"""

import gtsam
import numpy as np
from gtsam.examples.IMUKittiExampleGPS import getImuParams, loadKittiData
from gtsam.symbol_shorthand import B, N

from common import arguments, fuse

EPOCHS = 12  # GPS fixes (about 1 s apart) from the first one


def build() -> dict:
    """The graph, its start, the fixed keys, the GPS key and its GPS (the arguments of ``fuse``)."""
    calibration, imu, gps = loadKittiData()
    params = getImuParams(calibration)
    gps_noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.5)
    graph, start = gtsam.NonlinearFactorGraph(), gtsam.Values()
    first = 1
    start.insert(B(0), gtsam.imuBias.ConstantBias())
    graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(),
                                            gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.1), np.full(3, 5e-5)])))
    j = 0
    for i in range(EPOCHS):
        fix = gps[first + i]
        velocity = (gps[first + i + 1].position - fix.position) / (gps[first + i + 1].time - fix.time)
        start.insert(N(i), gtsam.NavState(gtsam.Rot3(), fix.position, velocity))
        if i < EPOCHS - 1:
            graph.add(gtsam.GPSFactor2(N(i), fix.position, gps_noise))
        if i == 0:
            graph.add(gtsam.PriorFactorNavState(N(0), start.atNavState(N(0)),
                                                gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 1.0), np.full(3, 1e3),
                                                                                       np.full(3, 10.0)])))
            continue
        t0, t1 = gps[first + i - 1].time, fix.time
        pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
        while j < len(imu) and imu[j].time <= t1:
            if imu[j].time >= t0:
                pim.integrateMeasurement(imu[j].accelerometer, imu[j].gyroscope, imu[j].dt)
            j += 1
        graph.add(gtsam.ImuFactor2(N(i - 1), N(i), B(0), pim))
    last = gps[first + EPOCHS - 1].position
    # the last fix is 2 m off: a GPS error the IMU, bounded, can only partly follow
    return arguments("IMU (NavState) with GPS", graph, start, set(), N(EPOCHS - 1), last + np.array([2.0, -1.0, 0.0]))


def main() -> None:
    fuse(**build())


if __name__ == "__main__":
    main()
