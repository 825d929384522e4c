"""The three fusion bundle adjustments of Lhuillier (CVPR 2011): UBA, IBA and EBA.

Each strategy is a frozen dataclass whose fields are its parameters (``dataclasses.asdict`` is the
provenance of a result) and whose ``refine(problem)`` returns a ``FusionResult``. All three start from
x*, the minimiser of e, and accept an output only if e(x) < e_t = e_t_ratio * e(x*) (Sec. 2.5).

- UBA (Eq. 1) and IBA (Eq. 2, 6, 15-17) share one Levenberg-Marquardt loop (Sec. 3.1: accept on
  decrease, lambda / 10, else lambda * 10; the Sec. 4.1 listing's stop when the cost decreases by
  less than 0.01 %); each supplies its cost and its step.
- EBA (Eq. 8-14, 18-19) has its own loop, which follows the Sec. 4.2 listing line by line.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from factors.position import Barrier, GPSPrior, PositionConstraint

from .errors import SingularSystemError
from .models import ResidualModel
from .normal import NormalEquations, Step
from .problem import FusionProblem, FusionResult, IterationRecord

log = logging.getLogger(__name__)

# The listings' "convergence is too slow" test: stop once a step gains less than 0.01 %.
SLOW_CONVERGENCE = 1e-4


@dataclass(frozen=True)
class Strategy:
    """Parameters shared by the three fusion BAs, with the paper's defaults (Sec. 4, 5.1)."""

    e_t_ratio: float = 1.05**2  # e_t = 1.05^2 e(x*): a 5 % RMS increase is accepted (Sec. 5.1)
    max_iterations: int = 4  # It_max (Sec. 5.2)
    lambda_init: float = 1e-3  # initial LM damping (Sec. 4.1 listing)
    lambda_factor: float = 10.0  # lambda / 10 on success, lambda * 10 on failure (Sec. 3.1)
    min_decrease: float = SLOW_CONVERGENCE  # stop when a step gains less (listings: 0.9999 err < err')

    name = "strategy"

    def __post_init__(self) -> None:
        if not self.e_t_ratio >= 1.0:
            raise ValueError(f"e_t_ratio must be >= 1 (e_t >= e(x*)), got {self.e_t_ratio}")
        if self.max_iterations < 0 or self.lambda_init <= 0 or self.lambda_factor <= 1:
            raise ValueError("need max_iterations >= 0, lambda_init > 0 and lambda_factor > 1")

    def refine(self, problem: FusionProblem) -> FusionResult:
        e_t = self.e_t_ratio * problem.e_start
        c_start = problem.c()
        if e_t <= problem.e_start:  # Sec. 5.1: e_t = e(x*) means GPS ignored
            return _unchanged(self.name, problem, e_t, "e_t <= e(x*): GPS ignored (Sec. 5.1)")
        if not np.any(c_start):
            return _unchanged(self.name, problem, e_t, "cameras already at their GPS positions")
        return self._refine(problem, e_t, c_start)

    def _refine(self, problem: FusionProblem, e_t: float, c_start: np.ndarray) -> FusionResult:
        raise NotImplementedError


def _unchanged(name: str, problem: FusionProblem, e_t: float, reason: str, **extra: Any) -> FusionResult:
    d = float(np.linalg.norm(problem.c()))
    return FusionResult(
        strategy=name, state=problem.state, e_start=problem.e_start, e_final=problem.e_start, e_t=e_t,
        gps_distance_start=d, gps_distance_final=d, iterations=extra.pop("iterations", 0), accepted=False,
        reason=reason, _model=problem.model, **extra,
    )


def _result(name, problem, state, e, e_t, iterations, trace, **extra) -> FusionResult:
    return FusionResult(
        strategy=name, state=state, e_start=problem.e_start, e_final=e, e_t=e_t,
        gps_distance_start=float(np.linalg.norm(problem.c())),
        gps_distance_final=float(np.linalg.norm(problem.c_of(state))),
        iterations=iterations, accepted=True, trace=tuple(trace), _model=problem.model, **extra,
    )


def _gps_gradient(problem: FusionProblem, lin: NormalEquations, x1_gradient: np.ndarray) -> Step:
    """A Step that is zero except on x1 (P^T applied to a vector over x1)."""
    reduced = np.zeros_like(lin.g.reduced)
    reduced[problem.x1_index] = x1_gradient
    return Step(reduced, np.zeros_like(lin.g.points))


def levenberg_marquardt(
    model: ResidualModel,
    state: Any,
    c_of: Callable[[Any], np.ndarray],
    cost: Callable[[float, np.ndarray], float],
    step: Callable[[NormalEquations, float, float, np.ndarray], Step],
    max_iterations: int,
    lambda_init: float,
    lambda_factor: float,
    min_decrease: float = SLOW_CONVERGENCE,
) -> tuple[Any, float, int, list[IterationRecord]]:
    """The LM loop of Sec. 3.1 / 4.1 for a cost of (e, c): returns (x, e(x), iterations, trace).

    ``c_of(x)`` gives c(x); ``cost(e, c)`` is inf where x is not admissible (IBA: e >= e_t);
    ``step(lin, lam, e, c)`` returns Delta from the normal equations of e at x."""
    e = model.error(state)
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
        except SingularSystemError:
            trace.append(IterationRecord("step", False, e, err, lam))
            lam *= lambda_factor
            continue
        candidate = model.retract(state, delta)
        e_new = model.error(candidate)
        c_new = c_of(candidate)
        err_new = cost(e_new, c_new) if np.isfinite(e_new) else np.inf
        if err_new < err:
            trace.append(IterationRecord("step", True, e_new, err_new, lam))
            state, e, c = candidate, e_new, c_new
            if (1.0 - min_decrease) * err < err_new:
                break
            err = err_new
            lin = None
            lam /= lambda_factor
        else:
            trace.append(IterationRecord("step", False, e, err, lam))
            lam *= lambda_factor
    return state, e, it, trace


@dataclass(frozen=True)
class UBA(Strategy):
    """Unconstrained fusion BA: minimise e_U(x) = e(x) + beta ||x1 - x1_gps||^2 (Eq. 1).

    beta = beta_scale * e(x*) / ||c(x*)||^2 (Eq. 22: image and GPS terms equal at x*). The output is
    discarded (x* returned, accepted = False) if e(x) >= e_t (Sec. 2.5)."""

    beta_scale: float = 1.0
    name = "uba"

    def _refine(self, problem, e_t, c_start):
        prior = GPSPrior(self.beta_scale * problem.e_start / float(c_start @ c_start))

        def cost(e, c):
            return e + prior.value(c)

        def step(lin, lam, e, c):
            # (H_U + lam diag(H_U)) Delta = -g_U with H_U = H + 2 beta P^T P, g_U = g + 2 beta P^T c
            gps_diag = _gps_gradient(problem, lin, prior.hessian_diagonal(c))
            damping = lin.diagonal() * lam + gps_diag * (1.0 + lam)
            return lin.solve(damping, -(lin.g + _gps_gradient(problem, lin, prior.gradient(c))))

        state, e, iterations, trace = levenberg_marquardt(
            problem.model, problem.state, problem.c_of, cost, step,
            self.max_iterations, self.lambda_init, self.lambda_factor, self.min_decrease)
        if not trace or not any(r.accepted for r in trace):
            return _unchanged(self.name, problem, e_t, "no step decreased e_U", iterations=iterations,
                              weight=prior.beta, trace=tuple(trace))
        if not e < e_t:
            return _unchanged(self.name, problem, e_t, f"e = {e:.6g} >= e_t = {e_t:.6g}: output discarded",
                              iterations=iterations, weight=prior.beta, trace=tuple(trace))
        return _result(self.name, problem, state, e, e_t, iterations, trace, weight=prior.beta)


@dataclass(frozen=True)
class IBA(Strategy):
    """Fusion BA with inequality constraint: minimise e_I(x) = gamma / (e_t - e(x)) + ||c(x)||^2 (Eq. 2).

    gamma = gamma_scale * (e_t - e(x*)) ||c(x*)||^2 / 10 (Eq. 22). Gauss-Newton hessian of Eq. 6; the
    dense rank-one term g~ g~^T is handled by Sherman-Morrison (Eq. 15-17): one factorisation, two
    right-hand sides. Every accepted x has e(x) < e_t."""

    gamma_scale: float = 1.0
    name = "iba"

    def _refine(self, problem, e_t, c_start):
        barrier = Barrier(self.gamma_scale * (e_t - problem.e_start) * float(c_start @ c_start) / 10.0, e_t)
        unit = GPSPrior(1.0)  # ||c||^2, gradient 2 P^T c, hessian 2 P^T P

        def cost(e, c):
            return barrier.value(e) + unit.value(c)

        def step(lin, lam, e, c):
            return iba_step(problem, lin, barrier, lam, e, c)

        state, e, iterations, trace = levenberg_marquardt(
            problem.model, problem.state, problem.c_of, cost, step,
            self.max_iterations, self.lambda_init, self.lambda_factor, self.min_decrease)
        if not any(r.accepted for r in trace):
            return _unchanged(self.name, problem, e_t, "no step decreased e_I within e < e_t",
                              iterations=iterations, weight=barrier.gamma, trace=tuple(trace))
        return _result(self.name, problem, state, e, e_t, iterations, trace, weight=barrier.gamma)


def iba_step(problem: FusionProblem, lin: NormalEquations, barrier: Barrier, lam: float, e: float,
             c: np.ndarray) -> Step:
    """Delta solving (H_I + lam diag(H_I)) Delta = -g_I by Eq. 15-17 (Sec. 4.1 listing)."""
    s = barrier.gradient_scale(e)  # gamma / (e_t - e)^2
    g_tilde = lin.g * barrier.rank_one_scale(e)  # Eq. 15
    two_p = _gps_gradient(problem, lin, np.full(len(c), 2.0))  # diag(2 P^T P)
    g_i = lin.g * s + _gps_gradient(problem, lin, 2.0 * c)  # Eq. 6
    # H~ = s H + 2 P^T P + lam diag(s H + 2 P^T P + g~ g~^T); solved as s (H + damping / s)
    diag_h = lin.diagonal()
    g_sq = Step(g_tilde.reduced**2, g_tilde.points**2)
    damping = (two_p + (diag_h * s + two_p + g_sq) * lam) * (1.0 / s)
    rhs = Step(np.stack([-g_i.reduced, g_tilde.reduced], 1), np.stack([-g_i.points, g_tilde.points], 2))
    ab = lin.solve(damping, rhs * (1.0 / s))
    a, b = ab.column(0), ab.column(1)
    return a - b * (g_tilde.dot(a) / (1.0 + g_tilde.dot(b)))  # Eq. 17


@dataclass(frozen=True)
class EBA(Strategy):
    """Fusion BA with equality constraint c_alpha(x) = 0 by the reduction method (Sec. 3.4, 4.2).

    Alternates E-iterations (decrease alpha with e < e_t, Eq. 12, 14, 18) and U-iterations
    (decrease e at fixed alpha); Eq. 19 is solved once per damping for all tried alphas. No weight.
    The final alpha measures the fusion: 0 = x1 on the GPS, 1 = GPS ignored."""

    halvings: int = 10  # delta in {alpha, alpha/2, ..., alpha/2^10} (Sec. 4.2)
    name = "eba"

    def _refine(self, problem, e_t, c_start):
        return eba(problem, e_t, self.max_iterations, self.lambda_init, self.lambda_factor, self.halvings,
                   self.min_decrease)


def eba(problem: FusionProblem, e_t: float, max_iterations: int, lambda_init: float,
        lambda_factor: float, halvings: int, min_decrease: float = SLOW_CONVERGENCE) -> FusionResult:
    """The EBA listing of Sec. 4.2."""
    model, x1 = problem.model, problem.x1_index
    state = problem.state
    err = problem.e_start  # err = e(x)
    constraint = PositionConstraint(problem.c())  # c* = c(x)
    lin = None  # UpdateD = 1
    lam = lambda_init
    alpha = alpha_old = 1.0  # alpha_old alternates E- and U-iterations
    trace: list[IterationRecord] = []
    it = 0
    for it in range(1, max_iterations + 1):
        if lin is None:  # derivative update
            lin = model.linearize(state)
            # right-hand sides of Eq. 19: (-g2, H21), one column of H per x1 coordinate
            columns = [lin.column(i) for i in x1]
            rhs = Step(np.column_stack([-lin.g.reduced] + [col.reduced for col in columns]),
                       np.stack([-lin.g.points] + [col.points for col in columns], 2))
        try:  # solve (H2 + lam diag(H2)) (Delta_2^a Delta_2^b) = (-g2 H21), x1 rows and columns removed
            solution = lin.solve(lin.diagonal() * lam, rhs, frozen=x1)
        except SingularSystemError:
            trace.append(IterationRecord("U", False, err, err, lam, alpha, None))
            lam *= lambda_factor
            continue
        delta_a = solution.column(0)
        delta_b = Step(solution.reduced[:, 1:], solution.points[:, :, 1:])
        c = problem.c_of(state)

        # E-iteration: try to decrease alpha with bounded e
        if 0 < alpha and alpha_old == alpha:
            alpha_try = 0.0
            for _ in range(halvings):
                c_alpha = constraint(c, alpha_try)
                delta = delta_a + delta_b.combine(c_alpha)  # Delta_2 = Delta_2^a + Delta_2^b c_alpha
                delta.reduced[x1] = -c_alpha  # Delta_1 = -c_alpha(x) (Eq. 9)
                candidate = model.retract(state, delta)
                err_try = model.error(candidate)
                if err_try < e_t:  # Eq. 12
                    break
                alpha_try = 0.5 * (alpha + alpha_try)
            else:
                candidate = None
            if candidate is not None:
                alpha_old, alpha = alpha, alpha_try
                state, err, lin = candidate, err_try, None
                c_alpha_norm = float(np.linalg.norm(constraint(problem.c_of(state), alpha)))
                trace.append(IterationRecord("E", True, err, err, lam, alpha, c_alpha_norm))
                continue

        # U-iteration: try to decrease e without decreasing alpha
        candidate = model.retract(state, delta_a)  # Delta = (0, Delta_2^a)
        err_try = model.error(candidate)
        if err_try < err:
            state = candidate
            c_alpha_norm = float(np.linalg.norm(constraint(problem.c_of(state), alpha)))
            trace.append(IterationRecord("U", True, err_try, err_try, lam, alpha, c_alpha_norm))
            if alpha == 0 and (1.0 - min_decrease) * err < err_try:
                err = err_try
                break
            alpha_old, err, lin = alpha, err_try, None
            lam /= lambda_factor
        else:
            trace.append(IterationRecord("U", False, err, err, lam, alpha, None))
            lam *= lambda_factor

    if not any(r.accepted for r in trace):
        return _unchanged("eba", problem, e_t, "no E- or U-iteration succeeded", iterations=it, alpha=1.0,
                          trace=tuple(trace))
    return _result("eba", problem, state, err, e_t, it, trace, alpha=alpha)


def bundle_adjust(model: ResidualModel, state: Any, max_iterations: int, lambda_init: float = 1e-3,
                  lambda_factor: float = 10.0, min_decrease: float = SLOW_CONVERGENCE) -> tuple[Any, float, int]:
    """Plain LM on e (Sec. 3.1): the local BA of the SfM, and how x* is obtained. Returns (x, e, its)."""
    no_gps = np.zeros(0)

    def step(lin, lam, e, c):
        return lin.solve(lin.diagonal() * lam, -lin.g)

    state, e, iterations, _ = levenberg_marquardt(
        model, state, lambda x: no_gps, lambda e, c: e, step, max_iterations, lambda_init, lambda_factor,
        min_decrease)
    return state, e, iterations


STRATEGIES: dict[str, type[Strategy]] = {"uba": UBA, "iba": IBA, "eba": EBA}


def refine(problem: FusionProblem, strategy: str, **params: Any) -> FusionResult:
    """``refine(problem, "eba", max_iterations=4)``: the named strategy with the given parameters."""
    try:
        cls = STRATEGIES[strategy.lower()]
    except KeyError:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {sorted(STRATEGIES)}") from None
    return cls(**params).refine(problem)
