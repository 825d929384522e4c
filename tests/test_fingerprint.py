"""The code fingerprint a run records: it follows project imports, ignores comments and
docstrings, and separates the methods whose code differs."""

from pathlib import Path

from benchmarks.fingerprint import RUN_MODULES, fingerprint, sources
from benchmarks.methods import method


def _package(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_fingerprint_follows_imports_and_ignores_comments_and_docstrings(tmp_path):
    _package(tmp_path, {
        "fusion/__init__.py": "",
        "fusion/a.py": '"""A."""\nfrom . import b\n\ndef f():\n    from fusion.c import g\n    return b.h() + g()\n',
        "fusion/b.py": "def h():\n    return 1\n",
        "fusion/c.py": "def g():\n    return 2\n",
        "fusion/d.py": "x = 3\n",
    })
    assert set(sources(["fusion.a"], tmp_path)) == {"fusion/__init__.py", "fusion/a.py", "fusion/b.py", "fusion/c.py"}
    before = fingerprint(["fusion.a"], tmp_path)
    _package(tmp_path, {"fusion/d.py": "x = 4\n"})  # not imported
    _package(tmp_path, {"fusion/b.py": '"""Now documented."""\n\n\ndef h():  # one\n    """One."""\n    return 1\n'})
    assert fingerprint(["fusion.a"], tmp_path) == before
    _package(tmp_path, {"fusion/c.py": "def g():\n    return 3\n"})  # imported inside a function
    assert fingerprint(["fusion.a"], tmp_path) != before


def test_each_baseline_has_its_own_code_and_the_fusions_share_none_of_it():
    fusion = set(sources(RUN_MODULES))
    assert not any(path.startswith("baselines/") for path in fusion)
    assert "fusion/solver/kernels.py" in fusion and "benchmarks/runner.py" in fusion
    assert "benchmarks/study.py" not in fusion  # the tables are made from the runs, not by them
    assert set(sources((*RUN_MODULES, *method("ekf").code))) - fusion == {"baselines/__init__.py", "baselines/ekf.py"}
    prints = {name: method(name).fingerprint() for name in ("sfm", "iba", "eba", "isam2", "isam2-window", "ekf")}
    assert prints["sfm"] == prints["iba"] == prints["eba"]
    assert prints["isam2"] == prints["isam2-window"] != prints["ekf"] != prints["iba"]


def test_a_plugin_runs_record_its_own_file(tmp_path):
    plugin = tmp_path / "my_method.py"
    plugin.write_text("from fusion.sequence import GPSOnly\n\n\ndef factory(calibration, config):\n    return GPSOnly()\n")
    found = method(f"{plugin}:factory")
    assert [p.resolve() for p in found.code] == [plugin.resolve()]
    before = found.fingerprint()
    plugin.write_text(plugin.read_text() + "\n\ndef other():\n    return 1\n")
    assert found.fingerprint() != before
