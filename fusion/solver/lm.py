"""The Levenberg-Marquardt loop of the paper (Sec. 3.1, and the Sec. 4.1 listing) for a cost of (e, c).

One loop serves three callers: the plain bundle adjustment of e (``bundle_adjust``: the SfM's local BA,
and how x* is obtained, ``minimise``), UBA (Eq. 1) and IBA (Eq. 2), each of which supplies its cost and
its step. EBA has a loop of its own (``strategies.eba_iterations``), which follows the Sec. 4.2 listing.
The loops are generators that yield after every iteration (``FusionOptimizer.iterate``).
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import TypeVar

import numpy as np

from ..errors import SingularSystemError
from .models import ResidualModel, State
from .normal import NormalEquations, Step
from .problem import IterationRecord

# The listings' "convergence is too slow" test: stop once a step gains less than 0.01 %.
SLOW_CONVERGENCE = 1e-4

Cost = Callable[[float, np.ndarray], float]
StepFunction = Callable[[NormalEquations, float, float, np.ndarray], Step]
Iterations = Generator[tuple[IterationRecord, State], None, tuple[State, float, int, list[IterationRecord]]]
R = TypeVar("R")


def lm_iterations(
    model: ResidualModel,
    state: State,
    c_of: Callable[[State], np.ndarray],
    cost: Cost,
    step: StepFunction,
    max_iterations: int,
    lambda_init: float,
    lambda_factor: float,
    min_decrease: float = SLOW_CONVERGENCE,
    e_start: float | None = None,
) -> Iterations:
    """The LM loop of Sec. 3.1 / 4.1 for a cost of (e, c); yields (record, x) after every iteration and
    returns (x, e(x), iterations, trace).

    ``c_of(x)`` gives c(x); ``cost(e, c)`` is inf where x is not admissible (IBA: e >= e_t);
    ``step(lin, lam, e, c)`` returns Delta from the normal equations of e at x. A step that
    decreases the cost is accepted and lambda divided by ``lambda_factor``, else lambda is multiplied.
    ``e_start``: e(state), if the caller has it (one pass over the residuals less)."""
    e = model.error(state) if e_start is None else e_start
    c = c_of(state)
    err = cost(e, c)
    lam = lambda_init
    lin = None  # the listings' UpdateD
    trace: list[IterationRecord] = []
    it = 0
    for it in range(1, max_iterations + 1):
        if lin is None:
            lin = model.linearize(state)
        try:
            delta = step(lin, lam, e, c)
        except SingularSystemError:  # a larger damping makes the system definite
            trace.append(IterationRecord("step", False, e, err, lam))
            lam *= lambda_factor
            yield trace[-1], state
            continue
        candidate = model.retract(state, delta)
        e_new = model.error(candidate)
        c_new = c_of(candidate)
        err_new = cost(e_new, c_new) if np.isfinite(e_new) else np.inf
        if err_new < err:
            trace.append(IterationRecord("step", True, e_new, err_new, lam))
            state, e, c = candidate, e_new, c_new
            yield trace[-1], state
            if (1.0 - min_decrease) * err < err_new:
                break
            err = err_new
            lin = None
            lam /= lambda_factor
        else:
            trace.append(IterationRecord("step", False, e, err, lam))
            lam *= lambda_factor
            yield trace[-1], state
    return state, e, it, trace


def run_to_end(iterations: Generator[object, None, R]) -> R:
    """Exhaust a loop of this module and return what it returns."""
    while True:
        try:
            next(iterations)
        except StopIteration as stop:
            return stop.value


def levenberg_marquardt(model: ResidualModel, state: State, c_of: Callable[[State], np.ndarray], cost: Cost,
                        step: StepFunction, max_iterations: int, lambda_init: float, lambda_factor: float,
                        min_decrease: float = SLOW_CONVERGENCE) -> tuple[State, float, int, list[IterationRecord]]:
    """``lm_iterations`` to its end: (x, e(x), iterations, trace)."""
    return run_to_end(lm_iterations(model, state, c_of, cost, step, max_iterations, lambda_init, lambda_factor,
                                    min_decrease))


def bundle_adjust(model: ResidualModel, state: State, max_iterations: int, lambda_init: float = 1e-3,
                  lambda_factor: float = 10.0, min_decrease: float = SLOW_CONVERGENCE) -> tuple[State, float, int]:
    """Plain LM on e (Sec. 3.1): the local BA of the SfM, and how x* is obtained. Returns (x, e, its)."""
    no_gps = np.zeros(0)

    def step(lin: NormalEquations, lam: float, e: float, c: np.ndarray) -> Step:
        return lin.solve(lin.diagonal() * lam, -lin.g)

    state, e, iterations, _ = levenberg_marquardt(
        model, state, lambda x: no_gps, lambda e, c: e, step, max_iterations, lambda_init, lambda_factor,
        min_decrease)
    return state, e, iterations
