"""A low-cost GPS: 1 Hz 2D fixes whose error is time-correlated, as real receivers' are.

Error per horizontal axis = first-order Gauss-Markov process (time constant ``tau``, stationary
standard deviation ``sigma_markov``) + white noise ``sigma_white`` + urban-canyon excursions (smooth
biases of a few metres over tens of seconds, which give the heavy tail of real errors: the paper's
maximum is 2.9 times its mean); optional multipath jumps and dropouts (faults). A correlated error is why the paper's fusion could
not beat the GPS (Sec. 5.3): white noise alone would average out over a window and be far too easy.

The defaults reproduce the paper's Ublox Antaris 4 (2D error mean 4.28, std 2.34, max 12.2 m):
over 20 seeds of a 594 s drive, mean 4.29, std 2.27, max 12.7 m; on the default "paper" scenario
4.20, 2.03, 13.0 m. (A Rayleigh error of per-axis sigma s has mean 1.25 s and std 0.66 s.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The GPS error per axis that the baselines (iSAM2, EKF) are told: the stationary error of the
# default model below, hypot(sigma_markov, sigma_white) = hypot(3.2, 1.0) = 3.353 m, to 0.01 m.
BASELINE_GPS_SIGMA = 3.35


@dataclass(frozen=True)
class GPSModel:
    rate: float = 1.0  # fixes per second
    tau: float = 30.0  # s, correlation time of the Gauss-Markov error
    sigma_markov: float = 3.2  # m, stationary std per horizontal axis
    sigma_white: float = 1.0  # m, white noise per horizontal axis
    three_d: bool = False  # 2D by default: altitude written as 0 (Sec. 5.2)
    sigma_vertical: float = 6.0  # m, Gauss-Markov std of the altitude when three_d
    excursions_per_hour: float = 12.0  # urban-canyon episodes: smooth biases of some metres
    excursion_size: tuple[float, float] = (3.0, 8.0)  # m
    excursion_duration: tuple[float, float] = (10.0, 40.0)  # s
    jumps_per_hour: float = 0.0  # multipath jumps (Poisson), a fault
    jump_size: tuple[float, float] = (20.0, 80.0)  # m
    jump_duration: tuple[float, float] = (2.0, 8.0)  # s
    dropouts_per_hour: float = 0.0
    dropout_duration: tuple[float, float] = (30.0, 120.0)  # s

    @property
    def stationary_sigma(self) -> float:
        """The horizontal error's standard deviation per axis, excursions aside (m)."""
        return float(np.hypot(self.sigma_markov, self.sigma_white))

    def errors(self, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) errors at fix times ``t`` (seconds, increasing)."""
        n = len(t)
        dt = np.diff(t, prepend=t[0])
        err = np.zeros((n, 3))
        sig = np.array([self.sigma_markov, self.sigma_markov, self.sigma_vertical if self.three_d else 0.0])
        state = rng.standard_normal(3) * sig
        for i in range(n):
            phi = np.exp(-dt[i] / self.tau)
            state = phi * state + np.sqrt(1.0 - phi**2) * sig * rng.standard_normal(3)
            err[i] = state
        err[:, :2] += self.sigma_white * rng.standard_normal((n, 2))
        if self.three_d:
            err[:, 2] += 1.5 * self.sigma_white * rng.standard_normal(n)
        duration_h = (t[-1] - t[0]) / 3600.0 if n else 0.0
        for _ in range(rng.poisson(self.excursions_per_hour * duration_h)):
            start = rng.uniform(t[0], t[-1])
            length = rng.uniform(*self.excursion_duration)
            angle = rng.uniform(0, 2 * np.pi)
            size = rng.uniform(*self.excursion_size)
            phase = np.clip((t - start) / length, 0.0, 1.0)
            envelope = 0.5 - 0.5 * np.cos(2 * np.pi * phase)  # raised cosine: 0 -> 1 -> 0
            err[:, :2] += (size * envelope)[:, None] * np.array([np.cos(angle), np.sin(angle)])
        for _ in range(rng.poisson(self.jumps_per_hour * duration_h)):
            start = rng.uniform(t[0], t[-1])
            length = rng.uniform(*self.jump_duration)
            angle = rng.uniform(0, 2 * np.pi)
            size = rng.uniform(*self.jump_size)
            hit = (t >= start) & (t < start + length)
            err[hit, :2] += size * np.array([np.cos(angle), np.sin(angle)])
        return err

    def dropout_mask(self, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """True where a fix is received."""
        keep = np.ones(len(t), bool)
        duration_h = (t[-1] - t[0]) / 3600.0 if len(t) else 0.0
        for _ in range(rng.poisson(self.dropouts_per_hour * duration_h)):
            start = rng.uniform(t[0], t[-1])
            keep &= ~((t >= start) & (t < start + rng.uniform(*self.dropout_duration)))
        return keep


@dataclass(frozen=True)
class GPSFixes:
    """Fixes in the local ENU frame (the simulator's side; written as lat / lon)."""

    t: np.ndarray
    xyz: np.ndarray  # measured positions, local ENU (altitude 0 for a 2D receiver)
    error: np.ndarray = field(repr=False)  # measured - true, for the summary


def simulate_gps(model: GPSModel, t_end: float, true_position, rng: np.random.Generator) -> GPSFixes:
    """Fixes at ``model.rate`` over [0, t_end]; ``true_position(t) -> (n, 3)`` gives the antenna
    (camera) positions. A 2D receiver reports altitude 0 (the frame's origin height)."""
    t = np.arange(0.0, t_end + 1e-9, 1.0 / model.rate)
    truth = true_position(t)
    err = model.errors(t, rng)
    keep = model.dropout_mask(t, rng)
    xyz = truth + err
    if not model.three_d:
        xyz[:, 2] = 0.0
    return GPSFixes(t[keep], xyz[keep], (xyz - truth)[keep])
