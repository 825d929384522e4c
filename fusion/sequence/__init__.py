"""The sequence application of Sec. 5.1: a monocular camera and a GPS along a drive.

    frontend.py      Harris corners matched by ZNCC, keyframes by match count (a user's frames)
    sfm.py           incremental SfM with local BA (Mouragnon et al.)
    registration.py  the SfM map in the GPS frame (Sec. 5.1), and its heading / scale refit
    config.py        PipelineConfig: every option of a run, declared once
    estimator.py     the Estimator interface every method implements; Keyframe, KeyframeReport, KeyframeStatus
    pipeline.py      FrontEnd (SfM + registration), FusionPipeline (+ a fusion BA per keyframe), GPSOnly
    gate.py          the GPS gate and the divergence check
    global_pass.py   the constrained BA over the whole map at the end (beyond the paper)
    run.py           run_sequence(estimator, scenario) -> SequenceResult (trajectory, per-keyframe reports)
    scenario.py      the scenario format (what the camera and the GPS give, and the truth if known)
    trajectory.py    trajectories, TUM and KITTI formats
    inputs.py        readers of a user's data: calibrations, GPS logs, frames, frame times
    geodesy.py       WGS84 <-> local ENU (pyproj), GPS interpolation
"""

from .config import PipelineConfig
from .estimator import Estimator, Keyframe, KeyframeReport, KeyframeStatus
from .pipeline import FrontEnd, FusionPipeline, GPSOnly
from .run import SequenceResult, run_sequence
from .scenario import Scenario, read_scenario, write_scenario
from .sfm import SfMConfig
from .trajectory import Trajectory

__all__ = ["Estimator", "FrontEnd", "FusionPipeline", "GPSOnly", "Keyframe", "KeyframeReport", "KeyframeStatus", "PipelineConfig",
           "Scenario", "SequenceResult", "SfMConfig", "Trajectory", "read_scenario", "run_sequence", "write_scenario"]
