"""Printed summaries of scenarios and runs."""

from __future__ import annotations

import numpy as np

from fusion.sequence.scenario import Scenario


def gps_errors(scenario: Scenario) -> np.ndarray:
    """Horizontal distance (m) between each GPS fix inside the drive and the ground truth."""
    gt = scenario.groundtruth
    if gt is None:
        return np.zeros(0)
    t = scenario.gps_t
    ok = np.isfinite(t) & (t >= gt.t[0]) & (t <= gt.t[-1]) & np.isfinite(scenario.gps_lat)
    xyz = scenario.origin.to_local(scenario.gps_lat[ok], scenario.gps_lon[ok], scenario.gps_alt[ok])
    return np.linalg.norm((xyz - gt.position_at(t[ok]))[:, :2], axis=1)


def scenario_summary(scenario: Scenario) -> list[str]:
    gt = scenario.groundtruth
    m = scenario.measurements
    pairs = m.matches_per_pair()
    err = gps_errors(scenario)
    frames = int(m.keyframe_frame[-1]) + 1 if m.n_keyframes else 0
    lines = [
        f"length {gt.length() / 1000:.2f} km, duration {gt.t[-1] - gt.t[0]:.1f} s, {frames} frames, "
        f"{m.n_keyframes} keyframes, {len(m.obs_uv)} observations",
        f"matches per keyframe pair (tracks in both): mean {pairs.mean():.0f}, min {pairs.min()}",
    ]
    if len(err):
        lines.append(f"GPS error (2D, vs ground truth): mean {err.mean():.2f} m, std {err.std():.2f} m, "
                     f"max {err.max():.2f} m over {len(err)} fixes")
    else:
        lines.append("GPS: no fix inside the drive")
    return lines
