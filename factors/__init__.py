"""GTSAM-facing factors: the reprojection factors as arrays (a compiled form of GTSAM's
``GenericProjectionFactorCal3_S2``, convertible both ways) and UBA's GPS term as a ``gtsam.GPSFactor``."""

from .gps import gps_factor
from .projection import Calibration, ProjectionFactors

__all__ = ["Calibration", "ProjectionFactors", "gps_factor"]
