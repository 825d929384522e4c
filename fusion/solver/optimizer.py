"""An optimizer-style interface to the strategies, in the manner of ``gtsam.NonlinearOptimizer``, and
``minimise``: x*, the minimiser of e that every fusion BA starts from.

    optimizer = FusionOptimizer(problem, EBA(), callback=lambda record: print(record.e))
    while optimizer.iterate() is not None:      # one iteration at a time
        values = optimizer.values()             # the current estimate
    result = optimizer.optimize()               # or all at once: the FusionResult
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Set

import gtsam

from ..threads import single_threaded_blas
from .lm import SLOW_CONVERGENCE, bundle_adjust
from .problem import FusionProblem, FusionResult, IterationRecord, residual_model
from .strategies import Strategy

log = logging.getLogger(__name__)


class FusionOptimizer:
    """A strategy on a problem, one iteration at a time. ``iterate()`` runs one iteration of the
    strategy's loop (an LM step of UBA / IBA, an E- or U-iteration of EBA) and returns its record, or
    None once the strategy has finished; ``optimize()`` runs to the end and returns the FusionResult.
    ``callback(record)`` is called after every iteration; ``verbosity >= 1`` logs each at INFO."""

    def __init__(self, problem: FusionProblem, strategy: Strategy, verbosity: int = 0,
                 callback: Callable[[IterationRecord], None] | None = None) -> None:
        self.problem, self.strategy = problem, strategy
        self.verbosity, self.callback = verbosity, callback
        self.records: list[IterationRecord] = []
        self.result: FusionResult | None = None
        self._x = problem._x_star
        self._loop = strategy.iterations(problem)

    def iterate(self) -> IterationRecord | None:
        if self.result is not None:
            return None
        try:
            with single_threaded_blas():
                record, self._x = next(self._loop)
        except StopIteration as stop:
            self.result = stop.value
            self._x = self.result._state
            return None
        self.records.append(record)
        if self.verbosity >= 1:
            log.info("%s iteration %d: %s%s, e = %.6g, cost = %.6g, lambda = %.3g%s", self.strategy.name,
                     len(self.records), record.kind, " accepted" if record.accepted else " rejected", record.e,
                     record.cost, record.lambda_, "" if record.alpha is None else f", alpha = {record.alpha:.4g}")
        if self.callback is not None:
            self.callback(record)
        return record

    def optimize(self) -> FusionResult:
        while self.iterate() is not None:
            pass
        return self.result

    def values(self) -> gtsam.Values:
        """The current estimate (the last accepted iterate; after the end, the result's values)."""
        return self.problem.model.to_values(self._x)

    def iterations(self) -> int:
        return len(self.records)


def minimise(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, fixed: Set[int] = frozenset(),
             max_iterations: int = 100, min_decrease: float = 1e-10) -> gtsam.Values:
    """x*: ``values`` moved to the minimiser of e(x) = 2 graph.error(x) by the paper's LM (Sec. 3.1),
    ``fixed`` keys held constant, until a step gains less than ``min_decrease`` (relative) or after
    ``max_iterations``. The start every strategy assumes (FusionProblem's ``x_star``)."""
    with single_threaded_blas():
        model, state = residual_model(graph, values, frozenset(int(k) for k in fixed))
        state, e, iterations = bundle_adjust(model, state, max_iterations, min_decrease=min_decrease)
    log.info("minimise: e = %.6g after %d iterations", e, iterations)
    return model.to_values(state)


__all__ = ["FusionOptimizer", "SLOW_CONVERGENCE", "minimise"]
