"""The three fusion bundle adjustments of Lhuillier (CVPR 2011): UBA, IBA and EBA.

Each strategy is a frozen dataclass whose fields are its parameters (``dataclasses.asdict`` is the
provenance of a result) and whose ``refine(problem)`` returns a ``FusionResult``. All three start from
x*, the minimiser of e, and accept an output only if e(x) < e_t = e_t_ratio * e(x*) (Sec. 2.5).

- UBA (Eq. 1) and IBA (Eq. 2, 6, 15-17) share the Levenberg-Marquardt loop of ``lm.py`` (Sec. 3.1:
  accept on decrease, lambda / 10, else lambda * 10; the Sec. 4.1 listing's stop when the cost
  decreases by less than 0.01 %); each supplies its cost and its step.
- EBA (Eq. 8-14, 18-19) has its own loop, which follows the Sec. 4.2 listing line by line.
"""

from __future__ import annotations

import logging
from collections.abc import Generator
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.sparse as sp

from ..errors import InputError, SingularSystemError
from ..threads import single_threaded_blas
from .costs import Barrier, PositionConstraint, SquaredGPSDistance
from .lm import SLOW_CONVERGENCE, lm_iterations, run_to_end
from .models import State
from .normal import NormalEquations, Step
from .problem import FusionProblem, FusionResult, IterationRecord

# EBA's Eq. 19 takes (-g2, H21) as right-hand sides of one solve up to this many H21 columns (8 GPS
# keys); beyond, each tried alpha is solved for on its own (``eba_iterations``).
EQ19_MAX_COLUMNS = 24

# A strategy's loop: yields (record, x) after every iteration, returns the FusionResult.
Iterations = Generator[tuple[IterationRecord, State], None, FusionResult]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Strategy:
    """Parameters shared by the three fusion BAs, with the paper's defaults (Sec. 4, 5.1)."""

    e_t_ratio: float = 1.05**2  # e_t = 1.05^2 e(x*): a 5 % RMS increase is accepted (Sec. 5.1)
    max_iterations: int = 4  # It_max (Sec. 5.2)
    lambda_init: float = 1e-3  # initial LM damping (Sec. 4.1 listing)
    lambda_factor: float = 10.0  # lambda / 10 on success, lambda * 10 on failure (Sec. 3.1)
    min_decrease: float = SLOW_CONVERGENCE  # stop when a step gains less (listings: 0.9999 err < err')

    name: ClassVar[str] = "strategy"
    weight_parameter: ClassVar[str | None] = None  # the field scaling the weight of Eq. 22 (Table 4)

    def __post_init__(self) -> None:
        if not self.e_t_ratio >= 1.0:
            raise InputError(f"e_t_ratio must be >= 1 (e_t >= e(x*)), got {self.e_t_ratio}")
        if self.max_iterations < 0 or self.lambda_init <= 0 or self.lambda_factor <= 1:
            raise InputError("need max_iterations >= 0, lambda_init > 0 and lambda_factor > 1")

    def refine(self, problem: FusionProblem) -> FusionResult:
        """The fusion BA from x* to its end (``FusionOptimizer`` runs it one iteration at a time),
        with single-threaded BLAS (``fusion.threads``)."""
        with single_threaded_blas():
            return run_to_end(self.iterations(problem))

    def iterations(self, problem: FusionProblem) -> Iterations:
        e_t = self.e_t_ratio * problem.e_star
        c_star = problem.c()
        if e_t <= problem.e_star:  # Sec. 5.1: e_t = e(x*) means GPS ignored
            return _unchanged(self.name, problem, e_t, "e_t <= e(x*): GPS ignored (Sec. 5.1)")
        if not np.any(c_star):
            return _unchanged(self.name, problem, e_t, "cameras already at their GPS positions")
        return (yield from self._iterations(problem, e_t, c_star))

    def _iterations(self, problem: FusionProblem, e_t: float, c_star: np.ndarray) -> Iterations:
        raise NotImplementedError(f"{type(self).__name__} is not a fusion strategy; use UBA, IBA or EBA")


def _unchanged(name: str, problem: FusionProblem, e_t: float, reason: str, iterations: int = 0,
               trace: list[IterationRecord] = (), **weights: float | None) -> FusionResult:
    d = float(np.linalg.norm(problem.c()))
    return FusionResult(
        strategy=name, _state=problem._x_star, e_star=problem.e_star, e_final=problem.e_star, e_t=e_t,
        gps_distance_star=d, gps_distance_final=d, iterations=iterations, accepted=False,
        reason=reason, trace=tuple(trace), _model=problem.model, **weights,
    )


def _accepted(name: str, problem: FusionProblem, x: State, e: float, e_t: float, iterations: int,
              trace: list[IterationRecord], **extra: float | None) -> FusionResult:
    return FusionResult(
        strategy=name, _state=x, e_star=problem.e_star, e_final=e, e_t=e_t,
        gps_distance_star=float(np.linalg.norm(problem.c())),
        gps_distance_final=float(np.linalg.norm(problem.c_of(x))),
        iterations=iterations, accepted=True, trace=tuple(trace), _model=problem.model, **extra,
    )


def _on_x1(problem: FusionProblem, lin: NormalEquations, x1_vector: np.ndarray) -> Step:
    """P^T v: a Step that is zero except on x1, where it is ``x1_vector``."""
    reduced = np.zeros_like(lin.g.reduced)
    reduced[problem.x1_index] = x1_vector
    return Step(reduced, np.zeros_like(lin.g.points))


def _coupled(problem: FusionProblem, lin: NormalEquations, gps: SquaredGPSDistance, scale: float) -> NormalEquations:
    """H + scale P^T M P with M the GPS term's off-diagonal hessian over x1 (a time-correlated GPS
    error, ``problem.gps_precision``); H itself for the paper's ||c||^2."""
    M = gps.hessian_off_diagonal()
    if M is None:
        return lin
    M = M.tocoo()
    n = len(lin.g.reduced)
    x1 = problem.x1_index
    return lin.plus(sp.csr_matrix((scale * M.data, (x1[M.row], x1[M.col])), shape=(n, n)))


@dataclass(frozen=True)
class UBA(Strategy):
    """Unconstrained fusion BA: minimise e_U(x) = e(x) + beta ||x1 - x1_gps||^2 (Eq. 1).

    beta = beta_scale * e(x*) / ||c(x*)||^2 (Eq. 22: image and GPS terms equal at x*). The output is
    discarded (x* returned, accepted = False) if e(x) >= e_t (Sec. 2.5). With ``problem.gps_precision``
    Q (a time-correlated GPS error, beyond the paper), ||c||^2 is c^T Q c throughout."""

    beta_scale: float = 1.0
    name: ClassVar[str] = "uba"
    weight_parameter: ClassVar[str] = "beta_scale"

    def _iterations(self, problem, e_t, c_star):
        Q = problem.gps_precision
        gps = SquaredGPSDistance(self.beta_scale * problem.e_star / SquaredGPSDistance(1.0, Q).value(c_star), Q)

        def cost(e, c):
            return e + gps.value(c)

        def step(lin, lam, e, c):
            # (H_U + lam diag(H_U)) Delta = -g_U with H_U = H + 2 beta P^T P, g_U = g + 2 beta P^T c
            gps_diag = _on_x1(problem, lin, gps.hessian_diagonal(c))
            damping = lin.diagonal() * lam + gps_diag * (1.0 + lam)
            return _coupled(problem, lin, gps, 1.0).solve(damping, -(lin.g + _on_x1(problem, lin, gps.gradient(c))))

        x, e, iterations, trace = yield from lm_iterations(
            problem.model, problem._x_star, problem.c_of, cost, step,
            self.max_iterations, self.lambda_init, self.lambda_factor, self.min_decrease, e_start=problem.e_star)
        if not any(r.accepted for r in trace):
            return _unchanged(self.name, problem, e_t, "no step decreased e_U", iterations, trace, beta=gps.weight)
        if not e < e_t:
            return _unchanged(self.name, problem, e_t, f"e = {e:.6g} >= e_t = {e_t:.6g}: output discarded",
                              iterations, trace, beta=gps.weight)
        return _accepted(self.name, problem, x, e, e_t, iterations, trace, beta=gps.weight)


@dataclass(frozen=True)
class IBA(Strategy):
    """Fusion BA with inequality constraint: minimise e_I(x) = gamma / (e_t - e(x)) + ||c(x)||^2 (Eq. 2).

    gamma = gamma_scale * (e_t - e(x*)) ||c(x*)||^2 / 10 (Eq. 22). Gauss-Newton hessian of Eq. 6; the
    dense rank-one term g~ g~^T is handled by Sherman-Morrison (Eq. 15-17): one factorisation, two
    right-hand sides. Every accepted x has e(x) < e_t. With ``problem.gps_precision`` Q (beyond the
    paper), ||c||^2 is c^T Q c throughout."""

    gamma_scale: float = 1.0
    name: ClassVar[str] = "iba"
    weight_parameter: ClassVar[str] = "gamma_scale"

    def _iterations(self, problem, e_t, c_star):
        distance = SquaredGPSDistance(1.0, problem.gps_precision)  # ||c||^2 (c^T Q c)
        barrier = Barrier(self.gamma_scale * (e_t - problem.e_star) * distance.value(c_star) / 10.0, e_t)

        def cost(e, c):
            return barrier.value(e) + distance.value(c)

        def step(lin, lam, e, c):
            return iba_step(problem, lin, barrier, lam, e, c, distance)

        x, e, iterations, trace = yield from lm_iterations(
            problem.model, problem._x_star, problem.c_of, cost, step,
            self.max_iterations, self.lambda_init, self.lambda_factor, self.min_decrease, e_start=problem.e_star)
        if not any(r.accepted for r in trace):
            return _unchanged(self.name, problem, e_t, "no step decreased e_I within e < e_t", iterations, trace,
                              gamma=barrier.gamma)
        return _accepted(self.name, problem, x, e, e_t, iterations, trace, gamma=barrier.gamma)


def iba_step(problem: FusionProblem, lin: NormalEquations, barrier: Barrier, lam: float, e: float,
             c: np.ndarray, distance: SquaredGPSDistance = SquaredGPSDistance(1.0)) -> Step:
    """Delta solving (H_I + lam diag(H_I)) Delta = -g_I by Eq. 15-17 (Sec. 4.1 listing)."""
    s = barrier.gradient_scale(e)  # gamma / (e_t - e)^2
    g_tilde = lin.g * barrier.rank_one_scale(e)  # Eq. 15
    two_p = _on_x1(problem, lin, distance.hessian_diagonal(c))  # diag(2 P^T P)
    g_i = lin.g * s + _on_x1(problem, lin, distance.gradient(c))  # Eq. 6
    # H~ = s H + 2 P^T P + lam diag(s H + 2 P^T P + g~ g~^T); solved as s (H + damping / s)
    damping = (two_p + (lin.diagonal() * s + two_p + g_tilde.square()) * lam) * (1.0 / s)
    ab = _coupled(problem, lin, distance, 1.0 / s).solve(damping, Step.stack([-g_i, g_tilde]) * (1.0 / s))
    a, b = ab.column(0), ab.column(1)
    return a - b * (g_tilde.dot(a) / (1.0 + g_tilde.dot(b)))  # Eq. 17


@dataclass(frozen=True)
class EBA(Strategy):
    """Fusion BA with equality constraint c_alpha(x) = 0 by the reduction method (Sec. 3.4, 4.2).

    Alternates E-iterations (decrease alpha with e < e_t, Eq. 12, 14, 18) and U-iterations
    (decrease e at fixed alpha); Eq. 19 is solved once per damping for all tried alphas (an
    iteration that tries no E-iteration, alpha = 0 or right after one, solves for Delta_2^a alone).
    No weight.
    The final alpha measures the fusion: 0 = x1 on the GPS, 1 = GPS ignored."""

    # E-iteration tries: delta in {alpha, alpha/2, ..., alpha/2^(tries-1)}. The Sec. 4.2 listing makes
    # 10 tries (It2 < 10, down to alpha/2^9); its text says "..., alpha/2^10" (11): the listing is followed.
    tries: int = 10
    name: ClassVar[str] = "eba"

    def _iterations(self, problem, e_t, c_star):
        return (yield from eba_iterations(problem, e_t, self.max_iterations, self.lambda_init, self.lambda_factor,
                                          self.tries, self.min_decrease))


def eba_iterations(problem: FusionProblem, e_t: float, max_iterations: int, lambda_init: float,
                   lambda_factor: float, tries: int, min_decrease: float = SLOW_CONVERGENCE) -> Iterations:
    """The EBA listing of Sec. 4.2; yields (record, x) after every E- or U-iteration."""
    model, x1 = problem.model, problem.x1_index
    x = problem._x_star
    err = problem.e_star  # err = e(x)
    constraint = PositionConstraint(problem.c())  # c* = c(x)
    lin = None  # UpdateD = 1
    eq19_rhs = None  # Eq. 19's right-hand sides at lin, built on its first E-iteration
    lam = lambda_init
    alpha = alpha_old = 1.0  # alpha_old alternates E- and U-iterations
    trace: list[IterationRecord] = []
    it = 0
    # Eq. 19 solves (-g2, H21) together: 1 + 3 right-hand sides per GPS key, for all tried alphas at
    # once. With many GPS keys (a whole map's) that is thousands of columns: then each tried alpha
    # gets its own solve of (H2 + lam diag(H2)) Delta_2 = -g2 + H21 c_alpha instead (the same Delta_2).
    per_try = len(x1) > EQ19_MAX_COLUMNS
    for it in range(1, max_iterations + 1):
        if lin is None:  # derivative update
            lin = model.linearize(x)
            eq19_rhs = None
        # An E-iteration is tried only while alpha > 0 and right after a U-iteration (alpha_old ==
        # alpha); otherwise only Delta_2^a is used, and it is solved for alone. (BLAS and the back
        # substitution treat right-hand sides independently: the same Delta_2^a bit for bit.)
        e_iteration = 0 < alpha and alpha_old == alpha
        eq19 = e_iteration and not per_try  # Delta_2^b from the same solve
        if eq19 and eq19_rhs is None:
            # right-hand sides of Eq. 19: (-g2, H21), one column of H per x1 coordinate
            eq19_rhs = Step.stack([-lin.g] + [lin.column(i) for i in x1])
        rhs = eq19_rhs if eq19 else -lin.g
        damping = lin.diagonal() * lam
        try:  # solve (H2 + lam diag(H2)) (Delta_2^a Delta_2^b) = (-g2 H21), x1 rows and columns removed
            solution = lin.solve(damping, rhs, frozen=x1)
        except SingularSystemError:
            trace.append(IterationRecord("U", False, err, err, lam, alpha, None))
            lam *= lambda_factor
            yield trace[-1], x
            continue
        if eq19:
            delta_a = solution.column(0)
            delta_b = Step(solution.reduced[:, 1:], solution.points[:, :, 1:])
        else:
            delta_a = solution

        def delta_b_times(c_alpha: np.ndarray) -> Step:  # Delta_2^b c_alpha
            if not per_try:
                return delta_b.combine(c_alpha)
            along = Step.zeros_like(lin.g)
            along.reduced[x1] = c_alpha
            return lin.solve(damping, lin.times(along), frozen=x1)  # (H2 + lam D2)^-1 H21 c_alpha

        c = problem.c_of(x)

        # E-iteration: try to decrease alpha with bounded e
        if e_iteration:
            alpha_try = 0.0
            for _ in range(tries):
                c_alpha = constraint(c, alpha_try)
                try:
                    delta = delta_a + delta_b_times(c_alpha)  # Delta_2 = Delta_2^a + Delta_2^b c_alpha
                except SingularSystemError:
                    candidate = None
                    break
                delta.reduced[x1] = -c_alpha  # Delta_1 = -c_alpha(x) (Eq. 9)
                candidate = model.retract(x, delta)
                err_try = model.error(candidate)
                if err_try < e_t:  # Eq. 12
                    break
                alpha_try = 0.5 * (alpha + alpha_try)
            else:
                candidate = None
            if candidate is not None:
                alpha_old, alpha = alpha, alpha_try
                x, err, lin = candidate, err_try, None
                c_alpha_norm = float(np.linalg.norm(constraint(problem.c_of(x), alpha)))
                trace.append(IterationRecord("E", True, err, err, lam, alpha, c_alpha_norm))
                yield trace[-1], x
                continue

        # U-iteration: try to decrease e without decreasing alpha
        candidate = model.retract(x, delta_a)  # Delta = (0, Delta_2^a)
        err_try = model.error(candidate)
        if err_try < err:
            x = candidate
            c_alpha_norm = float(np.linalg.norm(constraint(problem.c_of(x), alpha)))
            trace.append(IterationRecord("U", True, err_try, err_try, lam, alpha, c_alpha_norm))
            yield trace[-1], x
            if alpha == 0 and (1.0 - min_decrease) * err < err_try:
                err = err_try
                break
            alpha_old, err, lin = alpha, err_try, None
            lam /= lambda_factor
        else:
            trace.append(IterationRecord("U", False, err, err, lam, alpha, None))
            lam *= lambda_factor
            yield trace[-1], x

    if not any(r.accepted for r in trace):
        return _unchanged("eba", problem, e_t, "no E- or U-iteration succeeded", it, trace, alpha=1.0)
    return _accepted("eba", problem, x, err, e_t, it, trace, alpha=alpha)


STRATEGIES: dict[str, type[Strategy]] = {cls.name: cls for cls in (UBA, IBA, EBA)}


def make_strategy(name: str, weight_scale: float = 1.0, **params: float | int) -> Strategy:
    """``make_strategy("iba", weight_scale=2.0)``: the named strategy with its Eq. 22 weight scaled
    (UBA's beta, IBA's gamma; EBA has none) and any other parameters."""
    try:
        cls = STRATEGIES[name.lower()]
    except KeyError:
        raise InputError(f"unknown strategy {name!r}; choose one of {sorted(STRATEGIES)}") from None
    if weight_scale != 1.0:
        if cls.weight_parameter is None:
            raise InputError(f"{cls.name} has no weight to scale (weight_scale={weight_scale:g})")
        if cls.weight_parameter in params:
            raise InputError(f"give weight_scale or {cls.weight_parameter}, not both")
        params[cls.weight_parameter] = weight_scale
    return cls(**params)

