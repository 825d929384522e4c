"""Plug-in methods: named as module:factory or path/to/file.py:factory, checked before any run
starts, run in a study beside the built-in ones, and a plug-in's failure is a counted failure of its
run with its message while the study goes on."""

from pathlib import Path

import pandas as pd
import pytest

from benchmarks.cli import main
from benchmarks.methods import method
from benchmarks.study import load_study_config, study

EXAMPLE = str(Path(__file__).resolve().parents[1] / "examples" / "plugin_method.py") + ":pose_graph"

STUDY = """
seeds = 2
drives = ["tiny"]
methods = ["gps", "eba", "{example}", "plugins:failing", "plugins:not_a_number"]
k = [20]
sigma_sweep = []
bootstrap_resamples = 199
[drive.tiny]
config = "{config}"
"""


@pytest.mark.parametrize("name, message", [
    ("no_such_module:factory", "does not import (ModuleNotFoundError"),
    ("plugins:missing", "has no factory 'missing'"),
    ("plugins:NOT_CALLABLE", "has no factory 'NOT_CALLABLE'"),
    ("plugins:no_positions", "without positions"),
    ("nosuchmethod", "unknown method 'nosuchmethod'"),
])
def test_bad_plugins_are_one_line_errors_before_any_run(tmp_path, capsys, name, message):
    assert main(["study", "--methods", f"gps,{name}", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists()  # nothing simulated, nothing run


def test_a_plugin_is_a_method_like_the_others():
    assert method(EXAMPLE).roles is None and method("eba").is_fusion
    estimator = method(EXAMPLE).factory(*_probe())
    assert callable(estimator.add_keyframe) and callable(estimator.positions)


def _probe():
    from factors import Calibration
    from fusion.sequence import PipelineConfig

    return Calibration(400.0, 400.0, 320.0, 176.0), PipelineConfig()


@pytest.mark.slow
def test_plugins_in_a_study(tmp_path):
    drive = tmp_path / "tiny.toml"
    drive.write_text('route = [["straight", 90], ["turn", 90, 10], ["straight", 60]]\n[scene]\nvehicles = 2\n')
    (tmp_path / "study.toml").write_text(STUDY.format(config=drive, example=EXAMPLE))
    config = load_study_config(tmp_path / "study.toml", False, None, None, None, None)
    out = tmp_path / "out"
    written = study(out, config, jobs=2, dask_scheduler=None, report=lambda line: None)
    rows = pd.read_csv(out / "study.csv")
    assert set(rows.method) == {"gps", "eba", EXAMPLE, "plugins:failing", "plugins:not_a_number"}
    example = rows[rows.method == EXAMPLE]
    assert len(example) == 2 and example.m_gt.notna().all() and not example.diverged.any()
    for name, text in (("plugins:failing", "the plug-in broke at keyframe 20"), ("plugins:not_a_number", "non-finite")):
        failed = rows[rows.method == name]
        assert failed.diverged.all() and failed.m_gt.isna().all() and failed.error.str.contains(text).all(), failed
    summary = pd.read_csv(out / "summary.csv")
    assert (summary[summary.method == "plugins:failing"].failure_rate == 1.0).all()
    assert not summary[(summary.method == EXAMPLE) & (summary.drive == "tiny")].empty
    paired = pd.read_csv(out / "paired.csv")
    assert ((paired.method_a == EXAMPLE) & (paired.method_b == "gps")).any()
    assert EXAMPLE in (out / "report.md").read_text()
    assert {"study.csv", "summary.csv", "paired.csv", "report.md"} <= set(written)
