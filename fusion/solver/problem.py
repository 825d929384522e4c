"""A fusion problem is data (image factors, x*, GPS positions, gauge); a strategy is generic.

Notation of the paper (Sec. 2.1): x* minimises e, the sum of squared reprojection errors (px^2);
x1 stacks the world positions of the GPS-constrained cameras, c(x) = x1 - x1_gps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property
from typing import Mapping

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy.stats import chi2

from factors.projection import ProjectionFactors

from ..errors import InvalidProblemError
from ..errors import SingularSystemError
from .costs import GaussMarkovGPS
from .models import GraphModel, LeverArmModel, ProjectionModel, ProjectionState, ResidualModel, State, _skew
from .normal import Step

log = logging.getLogger(__name__)

# The fast path is used only if it reproduces GTSAM's e(x*) to this relative tolerance
# (it cannot see a body_P_sensor offset, which GTSAM's Python API does not expose).
_FAST_PATH_RTOL = 1e-9


def residual_model(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, fixed: frozenset[int],
                   fast_path: bool = True) -> tuple[ResidualModel, State]:
    """The model of e for ``graph`` and x in its representation: the compiled projection factors if
    every factor is a ``GenericProjectionFactorCal3_S2`` that they reproduce, else GTSAM's own."""
    if graph.size() == 0:
        raise InvalidProblemError("the graph is empty: e(x) needs at least one image factor")
    model = GraphModel(graph, values, fixed)
    factors = ProjectionFactors.from_graph(graph) if fast_path else None
    if factors is not None:
        fast = ProjectionModel(factors, np.unique(factors.pose_keys), np.unique(factors.point_keys), fixed)
        fast_state = fast.state_from_values(values)
        e_fast, e_gtsam = fast.error(fast_state), model.error(values)
        if abs(e_fast - e_gtsam) <= _FAST_PATH_RTOL * max(e_gtsam, 1.0):
            return fast, fast_state
        log.warning("projection factors differ from GTSAM's (e %.9g vs %.9g, a body_P_sensor?): "
                    "using the generic GTSAM path", e_fast, e_gtsam)
    return model, values


class FusionProblem:
    """Image factors ``graph`` (e(x) = 2 * graph.error(x)), their minimiser ``x_star`` (x*),
    ``gps = {pose key: world position}`` (x1_gps) and the ``fixed`` keys (gauge, not unknowns).

    ``lever_arm``: the GPS antenna in the body frame of the GPS-keyed variables (m); the GPS then
    measures t + R l (``models.LeverArmModel``). ``fast_path=False`` keeps GTSAM's generic
    linearisation even for a graph the compiled path could take (cross-checks). ``gps_error``: a GPS
    error correlated in time (beyond the paper), with ``gps_times`` = {GPS key: time (s)}; UBA's and
    IBA's GPS term is then c^T Q c (``gps_precision``) instead of ||c||^2."""

    def __init__(
        self,
        graph: gtsam.NonlinearFactorGraph | None,
        x_star: gtsam.Values | None,
        gps: Mapping[int, np.ndarray],
        fixed: frozenset[int] | set[int] = frozenset(),
        lever_arm: np.ndarray | None = None,
        fast_path: bool = True,
        gps_error: GaussMarkovGPS | None = None,
        gps_times: Mapping[int, float] | None = None,
        *,
        _arrays: tuple[ResidualModel, State, float | None] | None = None,
    ) -> None:
        if _arrays is None:  # a user's graph: the compiled path if it reproduces GTSAM's e, else GTSAM's
            fixed = frozenset(int(k) for k in fixed)
            model, state = residual_model(graph, x_star, fixed, fast_path)
            e_star = None
        else:  # ``_from_arrays``: the model and x* as arrays; the GTSAM objects are built when asked for
            model, state, e_star = _arrays
            fixed = model.fixed
            if isinstance(model, ProjectionModel) and len(model.factors) == 0:
                raise InvalidProblemError("no image factors: e(x) needs at least one")
        self._graph, self._x_star_values = graph, x_star
        if not gps:
            raise InvalidProblemError("no GPS position given")
        self.gps = {}
        for k, v in gps.items():
            xyz = np.asarray(v, float).ravel()
            name = gtsam.DefaultKeyFormatter(int(k))
            if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
                raise InvalidProblemError(f"GPS position of {name} is not finite, or not 3 numbers: {v!r}")
            if int(k) in fixed:
                raise InvalidProblemError(f"GPS key {name} is fixed: its position cannot move")
            if int(k) not in model.position_index:
                raise InvalidProblemError(f"GPS key {name} is not a variable with a position (Pose3, "
                                          "PinholeCamera*, NavState) among the graph's unknowns")
            self.gps[int(k)] = xyz
        if lever_arm is not None:
            try:
                lever = np.asarray(lever_arm, float).ravel()
            except (TypeError, ValueError):
                lever = np.zeros(0)
            if lever.shape != (3,) or not np.all(np.isfinite(lever)):
                raise InvalidProblemError(f"the lever arm must be 3 finite numbers (m, body frame), got {lever_arm!r}")
            model = LeverArmModel(model, lever, set(self.gps))
        # package-internal: the model of e and x* as it represents it (arrays on the compiled path)
        self.model, self._x_star, self.fixed = model, state, fixed
        self.lever_arm = None if lever_arm is None else model.lever_arm
        for k in self.gps:
            name = gtsam.DefaultKeyFormatter(k)
            if not np.all(np.isfinite(model.position(state, k))):
                raise InvalidProblemError(f"position of {name} in x* is not finite")
        self.x1_index = np.concatenate([model.position_index[k] for k in self.gps])
        self.x1_gps = np.concatenate(list(self.gps.values()))
        self.gps_precision = None  # Q of the GPS term c^T Q c; None: the paper's ||c||^2
        if gps_error is not None:
            missing = [gtsam.DefaultKeyFormatter(k) for k in self.gps if gps_times is None or k not in gps_times]
            if missing:
                raise InvalidProblemError(f"a GPS error model needs the time of every GPS key; missing: {missing[:5]}")
            try:
                self.gps_precision = gps_error.precision(np.array([float(gps_times[k]) for k in self.gps]))
            except ValueError as exc:
                raise InvalidProblemError(str(exc)) from exc
        self.e_star = model.error(state) if e_star is None else float(e_star)
        if not np.isfinite(self.e_star):
            raise InvalidProblemError("e(x*) is not finite (NaN values?)")
        if self.e_star <= 0.0:
            raise InvalidProblemError("e(x*) = 0: e_t and the weights of Eq. 22 are relative to e(x*)")

    @classmethod
    def _from_arrays(cls, model: ProjectionModel, x_star: ProjectionState, gps: Mapping[int, np.ndarray],
                     lever_arm: np.ndarray | None = None, gps_error: GaussMarkovGPS | None = None,
                     gps_times: Mapping[int, float] | None = None, e_star: float | None = None,
                     axis_weights: tuple[float, float, float] | None = None) -> "FusionProblem":
        """The same problem over arrays: a ``ProjectionModel`` (which holds the fixed keys) and x* as
        a ``ProjectionState``; no GTSAM object is built (``graph`` and ``x_star`` on demand). How the
        sequence pipeline builds one problem per keyframe (package-internal); ``e_star``: e(x*), if
        the caller has it (the local BA that gave x* does). ``axis_weights`` (3,): the GPS term is
        c^T Q c with Q = diag(axis_weights) at every GPS key (east, north, up)."""
        problem = cls(None, None, gps, lever_arm=lever_arm, gps_error=gps_error, gps_times=gps_times,
                      _arrays=(model, x_star, e_star))
        if axis_weights is not None:
            weights = np.asarray(axis_weights, float)
            if gps_error is not None or weights.shape != (3,) or not np.all(np.isfinite(weights) & (weights > 0)):
                raise InvalidProblemError(f"axis weights must be 3 positive numbers, without a GPS error model: {axis_weights!r}")
            problem.gps_precision = sp.diags(np.tile(weights, len(problem.gps)), format="csr")
        return problem

    def with_gps(self, gps: Mapping[int, np.ndarray], lever_arm: np.ndarray | None = None,
                 gps_error: GaussMarkovGPS | None = None, gps_times: Mapping[int, float] | None = None) -> "FusionProblem":
        """The same image factors and x*, other GPS positions (and lever arm, GPS error model)."""
        model = self.model.model if isinstance(self.model, LeverArmModel) else self.model
        return FusionProblem(self._graph, self._x_star_values, gps, lever_arm=lever_arm, gps_error=gps_error,
                             gps_times=gps_times, _arrays=(model, self._x_star, self.e_star))

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        if self._graph is None:
            self._graph = self.model.factors.to_graph()
        return self._graph

    @property
    def x_star(self) -> gtsam.Values:
        """x*, the minimiser of e the strategies start from."""
        if self._x_star_values is None:
            self._x_star_values = self.model.to_values(self._x_star)
        return self._x_star_values

    def statistical_bound(self, quantile: float = 0.99) -> float:
        """e_t / e(x*) of a bound set by the statistics of e (beyond the paper): the truth's e is
        sigma^2 chi2(m) over the m whitened residuals and sigma^2 = e(x*) / (m - n) with n unknowns,
        so e_t = sigma^2 times chi2(m)'s ``quantile`` holds the truth with that probability. The
        paper's 1.05^2 e(x*) excludes it (docs/facts.md). Never below 1.05^2; the paper's ratio if the
        problem has no redundancy."""
        m, n = self.model.n_residuals, self.model.n_unknowns
        paper = 1.05**2
        if m - n <= 0:
            return paper
        return max(float(chi2.ppf(quantile, m)) / (m - n), paper)

    @property
    def fast_path(self) -> bool:
        """Whether e is evaluated by the compiled projection factors (else by GTSAM's linearisation)."""
        inner = self.model.model if isinstance(self.model, LeverArmModel) else self.model
        return isinstance(inner, ProjectionModel)

    def position(self, key: int, values: gtsam.Values | None = None) -> np.ndarray:
        """The world position of variable ``key`` (a pose's, a camera's or a NavState's; with a lever
        arm, a GPS key's antenna) at x* or at ``values``."""
        return np.array(self.model.position(self._state_of(values), int(key)))

    # --- the paper's e and c ----------------------------------------------------------------------
    def _state_of(self, values: gtsam.Values | None) -> State:
        if values is None:
            return self._x_star
        inner = self.model.model if isinstance(self.model, LeverArmModel) else self.model
        if isinstance(inner, ProjectionModel) and isinstance(values, gtsam.Values):
            return inner.state_from_values(values)
        return values

    def e(self, values: gtsam.Values | None = None) -> float:
        """e(x) in px^2 (x* by default): the plain sum of squared reprojection errors (= 2 * graph.error)."""
        return self.model.error(self._state_of(values))

    def c(self, values: gtsam.Values | None = None) -> np.ndarray:
        """c(x) = x1 - x1_gps (x* by default), stacked over the GPS keys (3 per key)."""
        return self.c_of(self._state_of(values))

    def c_of(self, state: State) -> np.ndarray:
        return np.concatenate([self.model.position(state, k) for k in self.gps]) - self.x1_gps

    # --- Sec. 4.3: why a large k makes fusion easier ------------------------------------------------
    def minimising_step(self, delta1: np.ndarray) -> Step:
        """Delta = (Delta_1, -H2^-1 H21 Delta_1): the best x2 correction for a move Delta_1 of x1 (Eq. 21)."""
        lin = self.model.linearize(self._x_star)
        delta1 = np.asarray(delta1, float).reshape(len(self.x1_index))
        rhs = -sum((lin.column(int(i)) * d for i, d in zip(self.x1_index, delta1)), Step.zeros_like(lin.g))
        step = lin.solve(Step.zeros_like(lin.g), rhs, frozen=self.x1_index)
        step.reduced[self.x1_index] = delta1
        return step

    def predicted_increase(self, delta1: np.ndarray) -> float:
        """Eq. 20-21: e rises by 0.5 Delta_1^T (H1 - H12 H2^-1 H21) Delta_1 = 0.5 sigma^2 Delta_1^T C1^-1 Delta_1
        when x1 moves by Delta_1 and x2 follows (H = 2 J^T J at x*, a small Delta_1)."""
        step = self.minimising_step(delta1)
        lin = self.model.linearize(self._x_star)
        return 0.5 * step.dot(lin.times(step))


@dataclass(frozen=True)
class IterationRecord:
    """One pass of a strategy's loop: what was tried and whether it was kept."""

    kind: str  # "step" (UBA / IBA), "E" or "U" (EBA)
    accepted: bool
    e: float  # e(x) after the pass (the current x, whether or not the trial was kept)
    cost: float  # the strategy's own cost (e_U, e_I, or e for EBA)
    lambda_: float  # damping used
    alpha: float | None = None  # EBA
    c_alpha_norm: float | None = None  # EBA: ||c_alpha(x)|| after the pass


@dataclass(frozen=True)
class FusionResult:
    """What a strategy returns: ``values`` is x* itself unless ``accepted``."""

    strategy: str
    _state: State = field(repr=False)  # package-internal: x as the model represents it
    e_star: float  # e(x*)
    e_final: float  # e(x) of the returned x
    e_t: float  # the threshold e_t
    gps_distance_star: float  # ||c(x*)|| (m)
    gps_distance_final: float  # ||c(x)||
    iterations: int
    accepted: bool
    alpha: float | None = None  # EBA's final alpha (Eq. 14); None for UBA / IBA
    beta: float | None = None  # UBA's weight (Eq. 22 times beta_scale)
    gamma: float | None = None  # IBA's barrier weight (Eq. 22 times gamma_scale)
    reason: str = ""
    trace: tuple[IterationRecord, ...] = field(default=(), repr=False)
    _model: ResidualModel | None = field(default=None, repr=False, compare=False)

    @cached_property
    def values(self) -> gtsam.Values:
        """The result as ``gtsam.Values`` (x* itself unless ``accepted``)."""
        return self._model.to_values(self._state)

    def position(self, key: int) -> np.ndarray:
        """The world position of GPS key ``key`` (its antenna, with a lever arm)."""
        return np.array(self._model.position(self._state, key))

    def covariance(self, key: int) -> np.ndarray:
        """The marginal covariance of variable ``key`` at the result under the image error: the
        inverse of the Gauss-Newton information J^T J of the whitened residuals (= 2 H^-1), the fixed
        keys constant; 6 x 6 for a pose in the project's chart (rotation, then world translation),
        3 x 3 for a point, the variable's own dimension otherwise."""
        return marginal_covariance(self._model, self._state, key)


def marginal_covariance(model: ResidualModel, x: State, key: int) -> np.ndarray:
    """2 H^-1 restricted to ``key`` (H = 2 J^T J at x), through the Schur complement: the reduced
    system solved for the variable's unit vectors (a pose), or a point's column of H^-1 by
    elimination and back substitution."""
    key = int(key)
    name = gtsam.DefaultKeyFormatter(key)
    if key in model.fixed:
        raise InvalidProblemError(f"{name} is fixed (held constant): it has no covariance")
    where = model.index_of(key)
    if where is None:
        raise InvalidProblemError(f"{name} is not a variable of the problem")
    kind, index = where
    lin = model.linearize(x)
    zero = Step.zeros_like(lin.g)
    d = len(index) if kind == "reduced" else 3
    rhs = Step(np.zeros((len(lin.g.reduced), d)), np.zeros(lin.g.points.shape + (d,)))
    if kind == "reduced":
        rhs.reduced[index, np.arange(d)] = 1.0
    else:
        rhs.points[index[0], np.arange(d), np.arange(d)] = 1.0
    try:
        column = lin.solve(zero, rhs)
    except SingularSystemError as exc:
        raise SingularSystemError(f"the information of {name} is singular ({exc}): no covariance") from None
    block = column.reduced[index] if kind == "reduced" else column.points[index[0], :, :]
    covariance = 2.0 * 0.5 * (block + block.T)
    if not np.all(np.isfinite(covariance)) or np.any(np.linalg.eigvalsh(covariance) <= 0):
        raise SingularSystemError(f"the information of {name} is singular: no covariance")
    if isinstance(model, LeverArmModel) and key in model.keys:
        T = np.eye(d)
        T[3:6, :3] = model.rotation(x, key) @ _skew(model.lever_arm)  # antenna chart -> the project's
        covariance = T @ covariance @ T.T
    return covariance