"""GPS + Structure-from-Motion fusion by constrained bundle adjustment (Lhuillier, CVPR 2011).

    from fusion import FusionProblem, EBA
    result = EBA().refine(FusionProblem(graph, values, gps={X(39): xyz}, fixed={X(0), X(1)}))

See README.md for the map from the paper's symbols to names in the code.
"""

from .errors import FusionError, InvalidProblemError, SingularSystemError
from .problem import FusionProblem, FusionResult, IterationRecord
from .strategies import EBA, IBA, STRATEGIES, UBA, Strategy, refine

__all__ = [
    "EBA", "IBA", "UBA", "STRATEGIES", "FusionError", "FusionProblem", "FusionResult",
    "InvalidProblemError", "IterationRecord", "SingularSystemError", "Strategy", "refine",
]
