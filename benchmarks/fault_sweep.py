"""Every method under each fault, one fault at a time, on the quick drive (issue: reliability).

    python -m benchmarks.fault_sweep --out DIR [--jobs 2]

Writes DIR/<fault>/ (scenario and runs, resumable as ``reproduce``) and DIR/faults.csv: one row per
(fault, method) with the location errors (m) against ground truth and GPS, the failures and the
keyframes by status (gps-outlier, no-gps, rejected, failed, pose-predicted).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import pandas as pd

from fusion.sequence.scenario import write_scenario

from . import program
from .config import load_toml
from .reproduce import CONFIGS, ReproduceConfig, plan, run_all, write_csv
from .runner import METHODS, RunSpec
from .simulate import SimulationConfig, simulate

QUICK = load_toml(CONFIGS / "quick.toml")
FAULTS = {
    "none": {},
    "gps_dropout_40s": {"faults": {"gps": {"dropouts": [[30.0, 40.0]]}}},
    "gps_jump_45m": {"faults": {"gps": {"jumps": [[55.0, 45.0, 6.0]]}}},
    "gps_bad_rows": {"faults": {"gps": {"nan_fixes": 6, "duplicate_fixes": 6, "out_of_order": 4}}},
    "gps_time_offset_1s": {"faults": {"gps": {"time_offset": 1.0}}},
    "long_stop_60s": {"faults": {"motion": {"stops": [[25.0, 60.0]]}}},
    "few_matches_6s": {"faults": {"motion": {"few_matches": [[50.0, 6.0, 0.55]]}}},
    "turn_in_place": {"route": QUICK["route"][:3] + [["turn", 150, 2.0]] + QUICK["route"][3:]},
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)
    program.start()
    config = ReproduceConfig(methods=METHODS, k=(40,), sweep=())
    rows = []
    for fault, override in FAULTS.items():
        out = args.out / fault
        scenario_dir = out / "scenario"
        if not (scenario_dir / "measurements.npz").exists():
            write_scenario(scenario_dir, simulate(SimulationConfig.from_dict({**QUICK, **override})))
        summaries = run_all(plan(config), scenario_dir, out, args.jobs, None, report=lambda line: None)
        for method in METHODS:
            s = summaries[RunSpec.of(method, k=40).name]
            statuses = s["statuses"]
            rows.append({
                "fault": fault, "method": method,
                "m_gt": s["location_error_gt_m"]["mean"], "max_gt": s["location_error_gt_m"]["max"],
                "m_gps": s["location_error_gps_m"]["mean"], "failures": s["failures"],
                **{f"n_{k}": statuses.get(k, 0) for k in ("gps-outlier", "no-gps", "rejected", "pose-predicted")},
                "gps_dropped": s.get("gps_dropped_nan", 0) + s.get("gps_dropped_duplicate", 0),
            })
        print(f"{fault}: " + ", ".join(f"{r['method']} {r['m_gt']:.1f}" for r in rows if r["fault"] == fault)
              + " (mean error vs ground truth, m)", flush=True)
    table = pd.DataFrame(rows)
    write_csv(args.out / "faults.csv", table)
    print(f"wrote {args.out / 'faults.csv'} ({len(table)} rows)")
    print(json.dumps({f: {r["method"]: round(r["m_gt"], 2) for r in rows if r["fault"] == f} for f in FAULTS}))


if __name__ == "__main__":
    main()
