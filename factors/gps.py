"""UBA's GPS term (Eq. 1) as a GTSAM factor, for GTSAM's own optimizers (and the cross-checks)."""

from __future__ import annotations

import gtsam
import numpy as np


def gps_factor(key: int, position: np.ndarray, beta: float) -> gtsam.GPSFactor:
    """``2 * error = beta ||t - position||^2``: a ``gtsam.GPSFactor`` with sigma = beta^-1/2."""
    return gtsam.GPSFactor(key, np.asarray(position, float), gtsam.noiseModel.Isotropic.Sigma(3, beta**-0.5))
