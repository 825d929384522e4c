"""Fault injection for scenarios (``gpsfusion simulate --faults FILE.toml``).

Low-cost GPS in a city fails in known ways, monocular SfM too; a faults file lists them:

    [gps]
    dropouts = [[120.0, 60.0]]          # start (s), duration (s): no fix (urban canyon)
    jumps = [[200.0, 45.0, 6.0]]        # start (s), size (m), duration (s): multipath
    nan_fixes = 4                       # fixes written as NaN
    duplicate_fixes = 4                 # fixes written twice
    out_of_order = 3                    # neighbouring fixes swapped in the file
    time_offset = 0.0                   # s added to every fix time (a receiver clock offset)
    [motion]
    stops = [[150.0, 90.0]]             # extra stop: drive time (s), seconds
    few_matches = [[250.0, 15.0, 0.3]]  # stretch: start (s), duration (s), detection rate in it

Turns in place are route pieces (``["turn", 180, 1.0]``: a one-metre radius). Draws come from the
scenario seed (its own stream).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from fusion import InputError

from .config import count, dataclass_from_dict, rows_of


@dataclass(frozen=True)
class GPSFaults:
    dropouts: tuple = ()
    jumps: tuple = ()
    nan_fixes: int = 0
    duplicate_fixes: int = 0
    out_of_order: int = 0
    time_offset: float = 0.0


@dataclass(frozen=True)
class MotionFaults:
    stops: tuple = ()
    few_matches: tuple = ()


@dataclass(frozen=True)
class FaultConfig:
    gps: GPSFaults = field(default_factory=GPSFaults)
    motion: MotionFaults = field(default_factory=MotionFaults)

    @classmethod
    def from_dict(cls, data: dict, where: str = "faults") -> "FaultConfig":
        if not isinstance(data, dict):
            raise InputError(f"{where}: expected a table, got {type(data).__name__}")
        unknown = set(data) - {"gps", "motion"}
        if unknown:
            raise InputError(f"{where}: unknown table(s) {sorted(unknown)}; known: ['gps', 'motion']")
        gps = dataclass_from_dict(GPSFaults, data.get("gps", {}), f"{where}.gps",
                                  {"dropouts": rows_of(2), "jumps": rows_of(3), "nan_fixes": count,
                                   "duplicate_fixes": count, "out_of_order": count})
        motion = dataclass_from_dict(MotionFaults, data.get("motion", {}), f"{where}.motion",
                                     {"stops": rows_of(2), "few_matches": rows_of(3)})
        return cls(gps, motion)

    def to_dict(self) -> dict:
        return {k: {kk: [list(x) for x in vv] if isinstance(vv, tuple) else vv for kk, vv in v.items()}
                for k, v in asdict(self).items()}


def gps_errors_with_faults(faults: GPSFaults, t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Extra error (n, 3) for multipath jumps and the mask of fixes kept (dropouts)."""
    extra = np.zeros((len(t), 3))
    for start, size, duration in faults.jumps:
        angle = rng.uniform(0, 2 * np.pi)
        hit = (t >= start) & (t < start + duration)
        extra[hit, :2] += size * np.array([np.cos(angle), np.sin(angle)])
    keep = np.ones(len(t), bool)
    for start, duration in faults.dropouts:
        keep &= ~((t >= start) & (t < start + duration))
    return extra, keep


def corrupt_log(faults: GPSFaults, t, lat, lon, alt, rng: np.random.Generator):
    """The file-level faults: NaN, duplicated and out-of-order rows, a time offset."""
    t, lat, lon, alt = (np.array(a, float) for a in (t, lat, lon, alt))
    n = len(t)
    if faults.nan_fixes and n:
        bad = rng.choice(n, min(faults.nan_fixes, n), replace=False)
        lat[bad] = np.nan
        lon[bad] = np.nan
    if faults.duplicate_fixes and n:
        dup = np.sort(rng.choice(n, min(faults.duplicate_fixes, n), replace=False))
        order = np.sort(np.r_[np.arange(n), dup], kind="stable")
        t, lat, lon, alt = t[order], lat[order], lon[order], alt[order]
    n = len(t)
    for i in rng.choice(max(n - 1, 1), min(faults.out_of_order, max(n - 1, 0)), replace=False) if n > 1 else []:
        for a in (t, lat, lon, alt):
            a[i], a[i + 1] = a[i + 1], a[i]
    return t + faults.time_offset, lat, lon, alt
