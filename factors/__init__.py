"""GTSAM-facing cost terms: reprojection factors as arrays, and the GPS terms of UBA, IBA and EBA."""

from .position import Barrier, GPSPrior, PositionConstraint, gps_factor
from .projection import Calibration, ProjectionFactors

__all__ = ["Barrier", "Calibration", "GPSPrior", "PositionConstraint", "ProjectionFactors", "gps_factor"]
