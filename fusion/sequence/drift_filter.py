"""The GPS and the SfM's motion as a state-space model: the GPS's Gauss-Markov bias, the SfM's drift.

Beyond the paper. A low-cost GPS's error is a first-order Gauss-Markov bias (correlation time tau,
stationary standard deviation sigma_markov per horizontal axis) plus white noise (``GPSNoise``); a
monocular SfM's motion between keyframes is good over metres but its heading and scale drift, as
random walks per metre driven (``SfMDrift``; the model ``benchmarks.limit`` fits to the SfM's shape
errors). ``DriftFilter`` is the extended Kalman filter of the horizontal position, heading and
log-scale of the motion and the GPS bias,

    x = (p_e, p_n, theta, s, b_e, b_n)
    predict (the SfM's motion: a heading change dtheta and a step u in the frame of the previous heading):
        p <- p + exp(s) R(theta) u,   theta <- theta + dtheta,   s <- s,   b <- phi b,   phi = exp(-dt / tau)
        Q: theta sigma_heading^2 d, s sigma_scale^2 d, p sigma_position^2 d (d = |u| metres),
           b sigma_markov^2 (1 - phi^2)
    update (a GPS fix g at its own time): g = p + b + v,   v ~ N(0, sigma_white^2 I)

and ``smooth`` its Rauch-Tung-Striebel smoother. The filter is causal (the best online estimate of
each moment from the data up to it, for this model), the smoother uses the whole drive. The fusion
pipeline takes their positions as the GPS targets of its fusions (``--gps-bias markov``), the EKF
baseline its positions, and ``benchmarks.limit`` runs both on errors drawn from the models to
compute what any fusion of this camera with this GPS can reach.

The state is batched: every array has a leading axis of ``n`` independent filters (Monte Carlo
replicates; one for a run), updated by the same numpy calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from ..errors import InvalidProblemError

# a fix whose innovation is beyond this chi-square quantile (2 dof) is refused (a multipath jump),
# unless the filter has refused GATE_PATIENCE fixes in a row: then the GPS, not the motion, is believed
# and the filter re-acquires it, its position, heading and scale deviations widened by REACQUIRE (m,
# rad, log-scale): a monocular SfM's scale can run off faster than its random walk says
GATE = chi2.ppf(0.999, 2)
GATE_PATIENCE = 5
REACQUIRE = (10.0, 0.2, 0.3)

P, THETA, SCALE, B = slice(0, 2), 2, 3, slice(4, 6)

# With --gps-bias markov, the fusions' height targets (the GPS's altitude, as the paper takes it: a 2D
# receiver's fixes at altitude 0, Sec. 5.2) weigh this many times their horizontal ones (the filter's): the
# filter has no height, and the map's pitch drift is held by the heights alone. With equal weights the 40
# horizontal targets spent the window's image budget and the height ran away, 65 m on a suburban world
# (x4 did not hold it; docs/facts.md).
HEIGHT_WEIGHT = 100.0
TARGET_AXIS_WEIGHTS = (1.0, 1.0, HEIGHT_WEIGHT)  # east, north, up: the GPS term's diag(Q) at each target


@dataclass(frozen=True)
class GPSNoise:
    """A receiver's horizontal error per axis: a Gauss-Markov bias (``tau`` s, ``sigma_markov`` m)
    plus white noise (``sigma_white`` m). The default is the simulated receiver's
    (``benchmarks.gps_model.GPSModel``), whose error statistics are the paper's."""

    tau: float = 30.0
    sigma_markov: float = 3.2
    sigma_white: float = 1.0

    def __post_init__(self) -> None:
        if not (self.tau > 0 and self.sigma_markov >= 0 and self.sigma_white > 0
                and np.all(np.isfinite([self.tau, self.sigma_markov, self.sigma_white]))):
            raise InvalidProblemError(f"a GPS noise needs tau > 0, sigma_markov >= 0 and sigma_white > 0, got {self}")


@dataclass(frozen=True)
class SfMDrift:
    """The SfM's motion error per metre driven: random walks of its heading (rad / sqrt(m)) and of
    its log-scale (1 / sqrt(m)), and a white position error (m / sqrt(m))."""

    heading: float
    scale: float
    position: float = 0.0

    def __post_init__(self) -> None:
        values = [self.heading, self.scale, self.position]
        if not (np.all(np.isfinite(values)) and min(values) >= 0 and max(values) > 0):
            raise InvalidProblemError(f"an SfM drift needs non-negative rates, not all zero, got {self}")


def _rotation(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)


class DriftFilter:
    """The extended Kalman filter of the module docstring, ``n`` of them at once.

    Start it at a position and heading (``position``: (n, 2), ``heading``: (n,)), whose prior
    standard deviations are ``position_sigma`` (m), ``heading_sigma`` (rad) and ``scale_sigma``;
    the bias starts at 0 with its stationary deviation. Then ``predict`` over each motion and
    ``update`` with each fix, in time order; ``position`` is the current estimate, ``mark()`` names
    the current state for ``smooth()``."""

    def __init__(self, noise: GPSNoise, drift: SfMDrift, time: float, position: np.ndarray, heading: np.ndarray,
                 position_sigma: float = 1e3, heading_sigma: float = 0.1, scale_sigma: float = 0.1):
        position = np.atleast_2d(np.asarray(position, float))
        n = len(position)
        self.noise, self.drift, self.time = noise, drift, float(time)
        self.x = np.zeros((n, 6))
        self.x[:, P], self.x[:, THETA] = position, np.broadcast_to(np.asarray(heading, float), (n,))
        self.P = np.zeros((n, 6, 6))
        self.P[:] = np.diag([position_sigma**2] * 2 + [heading_sigma**2, scale_sigma**2] + [noise.sigma_markov**2] * 2)
        self.refused = np.zeros(n, int)  # fixes refused in a row
        self.refused_total = np.zeros(n, int)
        # for the smoother: per step the transition, the predicted and the updated state
        self._F: list[np.ndarray] = []
        self._predicted: list[tuple[np.ndarray, np.ndarray]] = []
        self._updated: list[tuple[np.ndarray, np.ndarray]] = [(self.x.copy(), self.P.copy())]

    @property
    def n(self) -> int:
        return len(self.x)

    @property
    def position(self) -> np.ndarray:
        """(n, 2) the current horizontal position estimate."""
        return self.x[:, P].copy()

    def mark(self) -> int:
        """The index of the current state (for ``smooth``)."""
        return len(self._updated) - 1

    def predict(self, time: float, heading_change: np.ndarray, step: np.ndarray) -> None:
        """The SfM's motion up to ``time``: a heading change (n,) and a step (n, 2) in the frame of
        the previous heading (metres, horizontal)."""
        dt = float(time) - self.time
        if dt < 0:
            raise InvalidProblemError(f"the filter's time goes back: {time} < {self.time}")
        step = np.broadcast_to(np.asarray(step, float), (self.n, 2))
        x, noise, drift = self.x, self.noise, self.drift
        scale = np.exp(x[:, SCALE])[:, None]
        R = _rotation(x[:, THETA])
        moved = scale * np.einsum("nij,nj->ni", R, step)
        turned = scale * np.einsum("nij,nj->ni", R @ np.array([[0.0, -1.0], [1.0, 0.0]]), step)  # d/dtheta
        phi = np.exp(-dt / noise.tau)
        F = np.zeros((self.n, 6, 6))
        F[:, np.arange(4), np.arange(4)] = 1.0
        F[:, 4, 4] = F[:, 5, 5] = phi
        F[:, P, THETA], F[:, P, SCALE] = turned, moved
        new = x.copy()
        new[:, P] += moved
        new[:, THETA] += np.broadcast_to(np.asarray(heading_change, float), (self.n,))
        new[:, B] *= phi
        d = np.linalg.norm(step, axis=1)
        Q = np.zeros((self.n, 6, 6))
        Q[:, 0, 0] = Q[:, 1, 1] = drift.position**2 * d
        Q[:, 2, 2], Q[:, 3, 3] = drift.heading**2 * d, drift.scale**2 * d
        Q[:, 4, 4] = Q[:, 5, 5] = noise.sigma_markov**2 * (1.0 - phi**2)
        self.x, self.P = new, F @ self.P @ F.transpose(0, 2, 1) + Q
        self.time = float(time)
        self._F.append(F)
        self._predicted.append((self.x.copy(), self.P.copy()))
        self._updated.append((self.x.copy(), self.P.copy()))

    def update(self, fix: np.ndarray, gate: bool = True) -> np.ndarray:
        """A GPS fix (n, 2) at the current time; returns which filters took it (the others refused
        it as an outlier: an innovation beyond the chi-square 99.9 % quantile, unless more than
        ``GATE_PATIENCE`` fixes in a row were refused)."""
        fix = np.broadcast_to(np.asarray(fix, float), (self.n, 2))
        H = np.zeros((2, 6))
        H[:, P], H[:, B] = np.eye(2), np.eye(2)
        y = fix - self.x[:, P] - self.x[:, B]
        S = H @ self.P @ H.T + self.noise.sigma_white**2 * np.eye(2)
        S_inv = np.linalg.inv(S)
        distance = np.einsum("ni,nij,nj->n", y, S_inv, y)
        take = (distance <= GATE) | (self.refused >= GATE_PATIENCE) if gate else np.ones(self.n, bool)
        lost = take & (self.refused >= GATE_PATIENCE)  # the motion, not the GPS, went wrong: re-acquire
        if lost.any():
            self.P[lost] += np.diag([REACQUIRE[0] ** 2] * 2 + [REACQUIRE[1] ** 2, REACQUIRE[2] ** 2, 0.0, 0.0])
            S = H @ self.P @ H.T + self.noise.sigma_white**2 * np.eye(2)
            S_inv = np.linalg.inv(S)
        K = self.P @ H.T @ S_inv  # (n, 6, 2)
        x = self.x + np.einsum("nij,nj->ni", K, y)
        I_KH = np.eye(6) - K @ H
        P_new = I_KH @ self.P @ I_KH.transpose(0, 2, 1) + self.noise.sigma_white**2 * K @ K.transpose(0, 2, 1)
        self.x = np.where(take[:, None], x, self.x)
        self.P = np.where(take[:, None, None], P_new, self.P)
        self.refused = np.where(take, 0, self.refused + 1)
        self.refused_total += ~take
        self._updated[-1] = (self.x.copy(), self.P.copy())
        return take

    def smooth(self, marks: list[int] | np.ndarray | None = None,
               given: dict[int, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The Rauch-Tung-Striebel smoother of the data so far: the smoothed states (n, m, 6) and
        covariances (n, m, 6, 6) at ``marks`` (default: every state). The backward pass goes down to
        the earliest mark only (a fixed-lag smoother when the marks are recent). ``given`` {mark:
        (n, 2) or (2,)}: the posterior given those horizontal positions too, as exact (``_given``)."""
        m = len(self._updated)
        given = {int(k): v for k, v in (given or {}).items()}
        wanted = list(range(m)) if marks is None else [int(k) for k in marks]
        first = min(wanted + list(given), default=m - 1)
        xs, Ps, Cs = [None] * m, [None] * m, [None] * m
        xs[-1], Ps[-1] = self._updated[-1]
        for k in range(m - 2, first - 1, -1):
            x_u, P_u = self._updated[k]
            x_p, P_p = self._predicted[k]  # the prediction of state k + 1
            F = self._F[k]
            C = P_u @ F.transpose(0, 2, 1) @ np.linalg.inv(P_p)
            xs[k] = x_u + np.einsum("nij,nj->ni", C, xs[k + 1] - x_p)
            Ps[k] = P_u + C @ (Ps[k + 1] - P_p) @ C.transpose(0, 2, 1)
            Cs[k] = C
        if given:
            return self._given(xs, Ps, Cs, wanted, given)
        return np.stack([xs[k] for k in wanted], 1), np.stack([Ps[k] for k in wanted], 1)

    def _given(self, xs: list, Ps: list, Cs: list, wanted: list[int], given: dict[int, np.ndarray]):
        """Gaussian conditioning of the smoothed states on exact positions at the ``given`` marks. The
        cross-covariances come from the smoother's gains C_k: Cov(x_a, x_b) = C_a C_(a+1) ... C_(b-1)
        P_b for a <= b (the RTS lag covariances), swept once forward and once backward per given mark."""
        anchors = sorted(given)
        cross = []  # per anchor a: {k: Cov(x_k, position at a)} (n, 6, 2) for k in wanted and anchors
        needed = set(wanted) | set(anchors)
        for a in anchors:
            cov, G = {}, np.broadcast_to(np.eye(6), Ps[a].shape).copy()
            for k in range(a, max(needed) + 1):  # k >= a: Cov(x_k, x_a) = P_k (C_a ... C_(k-1))^T
                if k in needed:
                    cov[k] = Ps[k] @ G[:, P, :].transpose(0, 2, 1)
                if k < len(Cs) and Cs[k] is not None:
                    G = G @ Cs[k]
            B = np.broadcast_to(np.eye(6), Ps[a].shape).copy()
            for k in range(a - 1, min(needed) - 1, -1):  # k < a: Cov(x_k, x_a) = C_k ... C_(a-1) P_a
                B = Cs[k] @ B
                if k in needed:
                    cov[k] = (B @ Ps[a])[:, :, P]
            cross.append(cov)
        S = np.concatenate([np.concatenate([cross[q][a][:, P, :] for q in range(len(anchors))], 2)
                            for a in anchors], 1)  # (n, 2A, 2A): the anchors' joint position covariance
        r = np.concatenate([np.broadcast_to(np.asarray(given[a], float), (self.n, 2)) - xs[a][:, P]
                            for a in anchors], 1)
        w = np.linalg.solve(S, r[..., None])[..., 0]
        states, covariances = [], []
        for k in wanted:
            K = np.concatenate([cross[q][k] for q in range(len(anchors))], 2)  # (n, 6, 2A)
            states.append(xs[k] + np.einsum("nij,nj->ni", K, w))
            covariances.append(Ps[k] - K @ np.linalg.solve(S, K.transpose(0, 2, 1)))
        return np.stack(states, 1), np.stack(covariances, 1)

    def correct_scale(self, factor: float) -> None:
        """The SfM's map was rescaled by ``factor`` (a refit of its registration): its steps from now
        on are ``factor`` times longer, which the log-scale state takes back."""
        self.x[:, SCALE] -= np.log(factor)


def camera_heading(R: np.ndarray) -> np.ndarray:
    """The heading (rad, from east towards north) of cameras looking along their z axis, R (..., 3, 3)
    camera-to-world."""
    forward = np.asarray(R)[..., :, 2]
    return np.arctan2(forward[..., 1], forward[..., 0])


class MotionAndGPS:
    """A ``DriftFilter`` fed one keyframe at a time by a map's motion and the GPS fixes received since
    the previous keyframe: what the fusion pipeline's ``--gps-bias markov`` and the EKF baseline's
    ``--baseline-gps markov`` run. The motion between two keyframes is taken relative (a heading
    change, and a step in the earlier keyframe's heading frame) from the two poses as the map has
    them now, so what a fusion did to the map's absolute poses does not feed back into it. A fix
    between two keyframes comes after the fraction of the motion up to its time. ``positions()``
    are the causal estimates at the keyframes, ``smoothed()`` the RTS ones."""

    def __init__(self, noise: GPSNoise, drift: SfMDrift):
        self.noise, self.drift = noise, drift
        self.filter: DriftFilter | None = None
        self.last: int | None = None  # the newest keyframe the filter saw
        self._time = 0.0
        self._marks: dict[int, int] = {}
        self._estimates: dict[int, np.ndarray] = {}

    @property
    def started(self) -> bool:
        return self.filter is not None

    def start(self, j: int, time: float, R: np.ndarray, position: np.ndarray) -> None:
        """At keyframe j, registered in the GPS frame: its pose starts the filter."""
        self.filter = DriftFilter(self.noise, self.drift, time, np.asarray(position, float)[None, :2],
                                  camera_heading(R)[None])
        self.last, self._time = j, float(time)
        self._marks = {j: self.filter.mark()}
        self._estimates = {j: self.filter.position[0]}

    def keyframe(self, j: int, time: float, previous: tuple[np.ndarray, np.ndarray], current: tuple[np.ndarray, np.ndarray],
                 fixes: np.ndarray) -> np.ndarray:
        """Keyframe j at ``time``: the poses (camera-to-world R, centre) of the last keyframe the filter
        saw and of keyframe j as the map has them now, and the fixes (m, 4: t, x, y, z) received
        since; returns the filter's horizontal position at j (2,)."""
        f = self.filter
        (R0, p0), (R1, p1) = previous, current
        heading0 = float(camera_heading(R0))
        turn = float(np.angle(np.exp(1j * (float(camera_heading(R1)) - heading0))))
        c, s = np.cos(heading0), np.sin(heading0)
        d = np.asarray(p1, float)[:2] - np.asarray(p0, float)[:2]
        step = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        t0, done = self._time, 0.0
        for t_fix, x, y, _ in np.asarray(fixes).reshape(-1, 4):
            if t_fix < t0:  # before the filter's start: where the vehicle was then is not in the state
                continue
            w = 1.0 if time <= t0 else float(np.clip((t_fix - t0) / (time - t0), 0.0, 1.0))
            f.predict(max(t_fix, f.time), np.array([turn * (w - done)]), (step * (w - done))[None])
            f.update(np.array([[x, y]]))
            done = w
        f.predict(max(time, f.time), np.array([turn * (1.0 - done)]), (step * (1.0 - done))[None])
        self.last, self._time = j, float(time)
        self._marks[j] = f.mark()
        self._estimates[j] = f.position[0]
        return self._estimates[j].copy()

    def rescaled(self, factor: float) -> None:
        """The map was rescaled by ``factor`` (a refit of its registration)."""
        if self.filter is not None:
            self.filter.correct_scale(factor)

    def positions(self) -> dict[int, np.ndarray]:
        """The filter's horizontal position at each keyframe it saw (causal)."""
        return {j: p.copy() for j, p in self._estimates.items()}

    def smoothed(self, keyframes: list[int] | None = None,
                 given: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """The smoother's horizontal position, given every fix so far, at each of ``keyframes`` that
        the filter saw (default: all of them, the whole drive); ``given`` {keyframe: (2,)}: given
        those keyframes' positions too, as exact (those the filter did not see are left out)."""
        keys = [j for j in (self._marks if keyframes is None else keyframes) if j in self._marks]
        if not keys:
            return {}
        known = {self._marks[j]: xy for j, xy in (given or {}).items() if j in self._marks}
        states, _ = self.filter.smooth([self._marks[j] for j in keys], known)
        return {j: states[0, i, :2].copy() for i, j in enumerate(keys)}

    @property
    def refused(self) -> int:
        """Fixes the filter refused as outliers."""
        return 0 if self.filter is None else int(self.filter.refused_total[0])
