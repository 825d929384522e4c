"""Every method finishes a drive with GPS and motion faults, says what happened per keyframe and
never writes a non-finite position (issue: reliability)."""

import numpy as np
import pandas as pd
import pytest

from benchmarks.runner import METHODS, RunSpec, run
from benchmarks.simulate import SimulationConfig, simulate
from fusion.sequence.trajectory import read_tum

# ~5 s of driving, a 25 s stop inside a 30 s GPS dropout, a turn in place (2 m radius), a 40 m
# multipath jump, a stretch with few matches, and bad rows in the GPS log
FAULTY_DRIVE = {
    "route": [["straight", 140], ["turn", 150, 2.0], ["straight", 160]],
    "scene": {"vehicles": 2},
    "faults": {
        "gps": {"dropouts": [[6.0, 30.0]], "jumps": [[43.0, 40.0, 3.0]], "nan_fixes": 3, "duplicate_fixes": 3,
                "out_of_order": 2},
        "motion": {"stops": [[5.0, 25.0]], "few_matches": [[45.0, 2.0, 0.4]]},
    },
}


@pytest.fixture(scope="module")
def faulty_runs(tmp_path_factory):
    scenario = simulate(SimulationConfig.from_dict(FAULTY_DRIVE))
    out = tmp_path_factory.mktemp("faults")
    return scenario, {m: (run(RunSpec.of(m), scenario, out / m)[0], out / m) for m in METHODS}


@pytest.mark.slow
def test_every_method_finishes_with_finite_positions(faulty_runs):
    scenario, runs = faulty_runs
    n = scenario.measurements.n_keyframes
    for method, (summary, out) in runs.items():
        trajectory = read_tum(out / "trajectory.tum")
        assert len(trajectory.t) == n, method
        assert np.all(np.isfinite(trajectory.positions)), method
        assert summary["gps_dropped_nan"] == 3 and summary["gps_dropped_duplicate"] == 3, method


@pytest.mark.slow
def test_fusion_says_what_happened(faulty_runs):
    """Statuses, not accuracy: registered on 5 s of GPS, then 30 s without it, this drive is harder
    than the windowed BAs can recover from (their errors under each fault are measured by
    ``python -m benchmarks.fault_sweep``)."""
    _, runs = faulty_runs
    for method in ("uba", "iba", "eba"):
        summary, out = runs[method]
        rows = pd.read_csv(out / "keyframes.csv")
        t = rows["t"].to_numpy()
        in_dropout = (t > 7.0) & (t < 35.0)  # inside the dropout (interpolation is refused there)
        assert in_dropout.any() and set(rows["status"][in_dropout]) <= {"no-gps", "sfm", "failed",
                                                                         "fusion-failed"}, method
        jump = (t > 43.5) & (t < 45.5)
        assert (rows["status"][jump] == "gps-outlier").sum() >= 1, method  # gated, counted
        assert summary["statuses"].get("gps-outlier", 0) >= 1
        # a step is accepted only with e < e_t: accepted keyframes are fused, the others are not
        assert (rows["accepted"] == (rows["status"] == "fused")).all(), method
