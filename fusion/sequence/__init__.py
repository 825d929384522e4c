"""The sequence application of Sec. 5.1: a monocular camera and a GPS along a drive.

    frontend.py      Harris corners matched by ZNCC, keyframes by match count (a user's frames)
    sfm.py           incremental SfM with local BA (Mouragnon et al.)
    registration.py  the SfM map in the GPS frame (Sec. 5.1), and its heading / scale refit
    pipeline.py      FusionPipeline: SfM + registration + a fusion BA per keyframe; GPSOnly; KeyframeStatus
    run.py           run_sequence(estimator, scenario) -> SequenceResult (trajectory, per-keyframe reports)
    scenario.py      the scenario format (what the camera and the GPS give, and the truth if known)
    trajectory.py    trajectories, TUM and KITTI formats
    inputs.py        readers of a user's data: calibrations, GPS logs, frames, frame times
    geodesy.py       WGS84 <-> local ENU (pyproj), GPS interpolation
"""

from .pipeline import Estimator, FusionPipeline, GPSOnly, Keyframe, KeyframeReport, KeyframeStatus, PipelineConfig
from .run import SequenceResult, run_sequence
from .scenario import Scenario, read_scenario, write_scenario
from .sfm import SfMConfig
from .trajectory import Trajectory

__all__ = ["Estimator", "FusionPipeline", "GPSOnly", "Keyframe", "KeyframeReport", "KeyframeStatus", "PipelineConfig",
           "Scenario", "SequenceResult", "SfMConfig", "Trajectory", "read_scenario", "run_sequence", "write_scenario"]
