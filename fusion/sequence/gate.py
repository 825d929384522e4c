"""The checks of the GPS against the fused SfM (beyond the paper's Sec. 5.1, documented in the README's
"When things go wrong"): ``GPSGate`` refuses a fix that jumps against the SfM's motion (a multipath
jump); ``Divergence`` tells when GPS and fused SfM have disagreed for too long (a broken map)."""

from __future__ import annotations

import numpy as np

from .config import PipelineConfig


class GPSGate:
    """Gating of GPS fixes against the motion of an estimate; ``innovation`` returns the innovation
    (m) of an outlier, else None.

    With o_i the GPS-minus-estimate offset at keyframe i before its update and p_i the displacement
    the update gave keyframe i, o_(i+1) = o_i - p_i + d_i, where d_i is what the GPS error and the
    drift of the estimate added between i and i + 1. Both change slowly (a correlated GPS error, a
    smooth drift), so the innovation o_j - o_r + sum(p_r ... p_(j-1)) = sum(d) over the last
    ``interval`` seconds is small, whatever the updates pulled; beyond ``threshold`` metres the fix
    is an outlier (multipath jump, also one interpolated over several keyframes). After ``max_age``
    seconds without a recorded fix, or ``patience`` rejections in a row, the GPS is believed again
    (the estimate, not the GPS, may have drifted or jumped)."""

    def __init__(self, threshold: float, interval: float, max_age: float, patience: int):
        self.threshold, self.interval, self.max_age, self.patience = threshold, interval, max_age, patience
        self._history: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t, offset, pull) of accepted fixes
        self._rejected = 0

    @classmethod
    def from_config(cls, config: PipelineConfig) -> "GPSGate":
        return cls(config.gps_gate, config.gate_interval, config.gate_max_age, config.gate_patience)

    def innovation(self, t: float, offset: np.ndarray) -> float | None:
        history = [h for h in self._history if h[0] >= t - self.max_age]
        self._history = history
        if not history or self._rejected >= self.patience:
            self.reset()
            return None
        r = max([i for i, h in enumerate(history) if h[0] <= t - self.interval], default=0)
        innovation = float(np.linalg.norm(offset - history[r][1] + sum(h[2] for h in history[r:])))
        if innovation <= self.threshold:
            self._rejected = 0
            return None
        self._rejected += 1
        return innovation

    def record(self, t: float, offset: np.ndarray, pull: np.ndarray) -> None:
        """A fix the gate let through: its offset before the update and the update's pull."""
        self._history.append((t, np.asarray(offset, float), np.asarray(pull, float)))

    def reset(self) -> None:
        """Forget the history (a new frame: registration, refit, re-initialised map)."""
        self._history, self._rejected = [], 0


class Divergence:
    """GPS and the fused SfM more than ``distance`` metres apart for ``duration`` seconds: the SfM is
    broken (its scale or heading lost, e.g. after a turn in place), not the GPS (a multipath
    excursion lasts seconds, and the gate refuses it meanwhile)."""

    def __init__(self, distance: float, duration: float):
        self.distance, self.duration = distance, duration
        self._since: float | None = None

    @classmethod
    def from_config(cls, config: PipelineConfig) -> "Divergence":
        return cls(config.divergence_distance, config.divergence_time)

    def __call__(self, t: float, distance: float) -> bool:
        """Whether the map has diverged, at time ``t`` with the GPS ``distance`` metres away."""
        if distance <= self.distance:
            self._since = None
            return False
        if self._since is None:
            self._since = t
        return t - self._since > self.duration

    def reset(self) -> None:
        self._since = None
