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

from factors.projection import ProjectionFactors

from ..errors import InvalidProblemError
from .models import GraphModel, ProjectionModel, ProjectionState, ResidualModel, State
from .normal import Step

log = logging.getLogger(__name__)

# The fast path is used only if it reproduces GTSAM's e(x*) to this relative tolerance
# (it cannot see a body_P_sensor offset, which GTSAM's Python API does not expose).
_FAST_PATH_RTOL = 1e-9


class FusionProblem:
    """Image factors ``graph`` (e(x) = 2 * graph.error(x)), their minimiser ``x_star`` (x*),
    ``gps = {pose key: world position}`` (x1_gps) and the ``fixed`` keys (gauge, not unknowns).

    ``x_star`` holds x* as the residual model represents it (``gtsam.Values`` on the generic path,
    arrays on the compiled fast path); ``x_star_values`` is always a ``gtsam.Values``."""

    def __init__(
        self,
        graph: gtsam.NonlinearFactorGraph,
        x_star: gtsam.Values,
        gps: Mapping[int, np.ndarray],
        fixed: frozenset[int] | set[int] = frozenset(),
        fast_path: bool = True,
    ) -> None:
        """``fast_path=False`` keeps GTSAM's generic linearisation even for a graph the compiled
        path could take (cross-checks, and a user's wish to see GTSAM's own numbers)."""
        if graph.size() == 0:
            raise InvalidProblemError("the graph is empty: e(x) needs at least one image factor")
        fixed = frozenset(int(k) for k in fixed)
        model: ResidualModel = GraphModel(graph, x_star, fixed)
        state: State = x_star
        factors = ProjectionFactors.from_graph(graph) if fast_path else None
        if factors is not None:
            fast = ProjectionModel(factors, np.unique(factors.pose_keys), np.unique(factors.point_keys), fixed)
            fast_state = fast.state_from_values(x_star)
            e_fast, e_gtsam = fast.error(fast_state), model.error(x_star)
            if abs(e_fast - e_gtsam) <= _FAST_PATH_RTOL * max(e_gtsam, 1.0):
                model, state = fast, fast_state
            else:
                log.warning("projection factors differ from GTSAM's (e %.9g vs %.9g, a body_P_sensor?): "
                            "using the generic GTSAM path", e_fast, e_gtsam)
        self._setup(model, state, gps, fixed)
        self.__dict__["graph"] = graph
        self.__dict__["x_star_values"] = x_star

    @classmethod
    def from_model(cls, model: ProjectionModel, x_star: ProjectionState, gps: Mapping[int, np.ndarray]) -> "FusionProblem":
        """The same problem over arrays: a ``ProjectionModel`` (which holds the fixed keys) and x* as
        a ``ProjectionState``; no GTSAM object is built (``graph`` and ``x_star_values`` on demand).
        This is how the sequence pipeline builds one problem per keyframe."""
        if len(model.factors) == 0:
            raise InvalidProblemError("no image factors: e(x) needs at least one")
        problem = cls.__new__(cls)
        problem._setup(model, x_star, gps, model.fixed)
        return problem

    def _setup(self, model: ResidualModel, x_star: State, gps: Mapping[int, np.ndarray], fixed: frozenset[int]) -> None:
        if not gps:
            raise InvalidProblemError("no GPS position given")
        self.model, self.x_star, self.fixed = model, x_star, fixed
        self.gps = {int(k): np.asarray(v, float).reshape(3) for k, v in gps.items()}
        for k, xyz in self.gps.items():
            name = gtsam.DefaultKeyFormatter(k)
            if k in fixed:
                raise InvalidProblemError(f"GPS key {name} is fixed: its position cannot move")
            if k not in model.position_index:
                raise InvalidProblemError(f"GPS key {name} is not a pose of the graph")
            if not np.all(np.isfinite(xyz)):
                raise InvalidProblemError(f"GPS position of {name} is not finite: {xyz}")
            if not np.all(np.isfinite(model.position(x_star, k))):
                raise InvalidProblemError(f"position of {name} in x* is not finite")
        self.x1_index = np.concatenate([model.position_index[k] for k in self.gps])
        self.x1_gps = np.concatenate(list(self.gps.values()))
        self.e_star = model.error(x_star)
        if not np.isfinite(self.e_star):
            raise InvalidProblemError("e(x*) is not finite (NaN values?)")
        if self.e_star <= 0.0:
            raise InvalidProblemError("e(x*) = 0: e_t and the weights of Eq. 22 are relative to e(x*)")

    @cached_property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        return self.model.factors.to_graph()

    @cached_property
    def x_star_values(self) -> gtsam.Values:
        return self.model.to_values(self.x_star)

    # --- the paper's e and c ----------------------------------------------------------------------
    def _state_of(self, values: gtsam.Values | None) -> State:
        if values is None:
            return self.x_star
        if isinstance(self.model, ProjectionModel) and isinstance(values, gtsam.Values):
            return self.model.state_from_values(values)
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
        lin = self.model.linearize(self.x_star)
        delta1 = np.asarray(delta1, float).reshape(len(self.x1_index))
        rhs = -sum((lin.column(int(i)) * d for i, d in zip(self.x1_index, delta1)), Step.zeros_like(lin.g))
        step = lin.solve(Step.zeros_like(lin.g), rhs, frozen=self.x1_index)
        step.reduced[self.x1_index] = delta1
        return step

    def predicted_increase(self, delta1: np.ndarray) -> float:
        """Eq. 20-21: e rises by 0.5 Delta_1^T (H1 - H12 H2^-1 H21) Delta_1 = 0.5 sigma^2 Delta_1^T C1^-1 Delta_1
        when x1 moves by Delta_1 and x2 follows (H = 2 J^T J at x*, a small Delta_1)."""
        step = self.minimising_step(delta1)
        lin = self.model.linearize(self.x_star)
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
    """What a strategy returns: ``x`` (the model's representation; ``values`` as ``gtsam.Values``) is
    x* itself unless ``accepted``."""

    strategy: str
    x: State = field(repr=False)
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
        return self._model.to_values(self.x)

    def position(self, key: int) -> np.ndarray:
        return np.array(self._model.position(self.x, key))
