"""GPS + Structure-from-Motion fusion by constrained bundle adjustment (Lhuillier, CVPR 2011).

    from fusion import FusionProblem, EBA
    result = EBA().refine(FusionProblem(graph, x_star, gps={X(39): xyz}, fixed={X(0), X(1)}))

Two parts: ``fusion.solver``, the fusion BAs for any GTSAM graph (what this module exports), and
``fusion.sequence``, the application of Sec. 5.1 (image front end, incremental SfM with local BA,
registration in the GPS frame, the fusion pipeline, trajectories and the readers of a user's data).
docs/symbols.md maps the paper's symbols to names in the code.
"""

from .errors import FusionError, InputError, InvalidProblemError, SingularSystemError
from .solver import (EBA, IBA, STRATEGIES, UBA, FusionOptimizer, FusionProblem, FusionResult, GaussMarkovGPS,
                     IterationRecord, Strategy, make_strategy, minimise)

__all__ = [
    "EBA", "IBA", "UBA", "STRATEGIES", "FusionError", "FusionOptimizer", "FusionProblem", "FusionResult",
    "GaussMarkovGPS", "InputError", "InvalidProblemError", "IterationRecord", "SingularSystemError", "Strategy",
    "make_strategy", "minimise",
]
