"""The reusable solver: any GTSAM graph of image factors, x*, GPS positions and a gauge.

``FusionProblem`` (problem.py) is the data; ``UBA``, ``IBA``, ``EBA`` (strategies.py) refine it; the
plain LM loop (lm.py), the GPS side of the costs (costs.py), the residual models (models.py: GTSAM's
generic linearisation or the compiled projection factors) and the Schur-complement normal equations
(normal.py) are what they are built from.
"""

from .costs import GaussMarkovGPS
from .lm import bundle_adjust, levenberg_marquardt
from .optimizer import FusionOptimizer, minimise
from .problem import FusionProblem, FusionResult, IterationRecord
from .strategies import EBA, IBA, STRATEGIES, UBA, Strategy, make_strategy

__all__ = ["EBA", "IBA", "STRATEGIES", "UBA", "FusionOptimizer", "FusionProblem", "FusionResult", "GaussMarkovGPS",
           "IterationRecord", "Strategy", "bundle_adjust", "levenberg_marquardt", "make_strategy", "minimise"]
