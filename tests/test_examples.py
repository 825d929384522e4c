"""Every script of examples/ runs and prints the three strategies' results (a GTSAM user's graphs:
projection, distortion, stereo, smart factors, BAL camera variables, an IMU graph of NavStates)."""

import re
import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# plugin_method.py is a study plug-in, not a graph (tests/test_plugins.py)
SCRIPTS = sorted(p for p in EXAMPLES.glob("*.py") if p.name not in ("common.py", "plugin_method.py"))


def test_there_is_an_example_per_graph_kind():
    assert {p.stem for p in SCRIPTS} >= {"projection", "distortion", "stereo", "smart_factors", "bal", "imu_navstate"}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_example_runs_and_fuses(script, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.setattr(sys, "argv", [str(script)])
    runpy.run_path(str(script), run_name="__main__")
    out = capsys.readouterr().out
    lines = {name: line for name in ("uba", "iba", "eba") for line in out.splitlines()
             if line.strip().startswith(f"{name}:")}
    assert set(lines) == {"uba", "iba", "eba"}, out
    for name, line in lines.items():
        before, after = map(float, re.search(r"GPS distance ([\d.]+) -> ([\d.]+) m", line).groups())
        e_ratio, e_t_ratio = map(float, re.search(r"e/e\* ([\d.]+) \(e_t/e\* ([\d.]+)\)", line).groups())
        assert "accepted True" in line and after < before and e_ratio < e_t_ratio, line
