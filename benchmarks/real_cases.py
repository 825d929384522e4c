"""The real-data cases: SfM, UBA, IBA, EBA (and GPS alone) on real images and real features.

    python -m benchmarks.real_cases --out DIR

1. ``kitti06-images``: the 51 real KITTI-06 images through the image front end (Harris + ZNCC),
   GPS simulated from the ground truth by the low-cost model (1 Hz).
2. ``kitti00``: the gtsam wheel's real KITTI-00 features (first 112 m) with the car's real GPS/INS;
   ``kitti00-lowcost``: the same with the low-cost error added to that GPS.

Writes DIR/<case>/ (scenario and one run per method) and DIR/real_cases.csv: location errors (m)
against ground truth and against GPS, keyframes and statuses; prints the table and the front end's
images per second.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from fusion.sequence.scenario import write_scenario

from . import datasets, program
from .reproduce import write_csv
from .runner import RunSpec, run

METHODS = ("sfm", "gps", "uba", "iba", "eba")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=2011, help="of the simulated low-cost GPS error")
    parser.add_argument("--data", type=Path, help="the real data (default: $GPSFUSION_DATA, else the repository's data/)")
    args = parser.parse_args(argv)
    program.start()
    kitti06, fps = datasets.kitti06_images_scenario(seed=args.seed, data=args.data)
    print(f"kitti06-images front end: {kitti06.measurements.n_keyframes} keyframes from "
          f"{int(kitti06.measurements.keyframe_frame[-1]) + 1} images, {fps:.1f} images/s")
    cases = {"kitti06-images": kitti06, "kitti00": datasets.kitti00_scenario(low_cost_gps=False, data=args.data),
             "kitti00-lowcost": datasets.kitti00_scenario(low_cost_gps=True, seed=args.seed, data=args.data)}
    rows = []
    for case, scenario in cases.items():
        write_scenario(args.out / case / "scenario", scenario)
        for method in METHODS:
            s, _ = run(RunSpec.of(method), scenario, args.out / case / method)
            gt, gps = s["location_error_gt_m"], s["location_error_gps_m"]
            rows.append({"case": case, "method": method, "m_gt": gt["mean"], "sigma_gt": gt["std"], "max_gt": gt["max"],
                         "m_gps": gps["mean"], "max_gps": gps["max"], "keyframes": s["keyframes"],
                         "statuses": " ".join(f"{k}:{v}" for k, v in s["statuses"].items()),
                         "median_s_per_keyframe": s["time_per_keyframe_s"]["median"]})
    table = pd.DataFrame(rows)
    write_csv(args.out / "real_cases.csv", table)
    print(table.drop(columns=["statuses"]).to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    print(f"wrote {args.out / 'real_cases.csv'}")


if __name__ == "__main__":
    main()
