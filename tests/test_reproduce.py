"""The benchmark: tables shaped like the paper's, resumable runs, the reference check, Dask."""

import json

import numpy as np
import pandas as pd
import pytest

from benchmarks.cli import main
from benchmarks.reproduce import ReproduceConfig, plan, reproduce
from fusion.sequence import PipelineConfig
from benchmarks.simulate import SimulationConfig, simulate
from fusion.sequence.scenario import write_scenario

TINY = {"route": [["straight", 110], ["turn", 90, 10], ["straight", 70]], "scene": {"vehicles": 2}}
CONFIG = ReproduceConfig(methods=("sfm", "gps", "uba", "iba", "eba", "ekf"), k=(20, 15), sweep=(0.5,))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    directory = tmp_path_factory.mktemp("tiny")
    write_scenario(directory, simulate(SimulationConfig.from_dict(TINY)))
    return directory


@pytest.fixture(scope="module")
def result(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    written = reproduce(out, CONFIG, tiny, quick=True, jobs=2, dask_scheduler=None, report=lambda s: None)
    return out, written


def test_plan_covers_tables_1_to_4():
    names = {s.name for s in plan(ReproduceConfig())}
    assert {"sfm_k40", "gps_k40", "uba_k40", "iba_k40", "eba_k40", "isam2_k40", "ekf_k40",
            "sfm_k30", "uba_k30", "iba_k30", "eba_k30"} <= names
    assert {f"{m}_k40_w{w:g}" for m in ("uba", "iba") for w in (0.1, 0.5, 2, 10)} <= names


@pytest.mark.slow
def test_tables_have_the_papers_rows_and_columns(result):
    out, written = result
    for name in ("table1", "table2", "table3", "table4", "runs", "report"):
        assert any(w.startswith(name) for w in written)
    t1 = pd.read_csv(out / "table1.csv")
    assert list(t1.columns) == ["method", "m_gps", "sigma_gps", "max_gps", "m_gt", "sigma_gt", "max_gt"]
    assert list(t1.method) == list(CONFIG.methods)
    assert t1.set_index("method").at["gps", "m_gps"] == 0
    t2 = pd.read_csv(out / "table2.csv")
    assert list(t2.columns) == ["method", "k20_m", "k20_sigma", "k20_max", "k15_m", "k15_sigma", "k15_max"]
    assert (t2["k20_m"] > 0.9).all() and (t2["k20_m"] < 1.3).all()
    t4 = pd.read_csv(out / "table4.csv")
    assert list(t4.columns) == ["method", "weight", "m_gps", "max_gps", "m_gt", "max_gt", "m_2d", "max_2d"]
    assert set(t4.weight) == {"/2"}
    for fig in ("fig2.png", "fig3.png", "fig4.png", "topview.png"):
        assert (out / fig).stat().st_size > 1000
    runs = pd.read_csv(out / "runs.csv")
    assert {"gtsam_version", "config_hash", "time_per_keyframe_median_s"} <= set(runs.columns)


@pytest.mark.slow
def test_resumes_only_missing_runs(result, tiny, tmp_path):
    import shutil

    out = tmp_path / "copy"  # the shared result stays as it was for the other tests
    shutil.copytree(result[0], out)
    victim = out / "runs" / "eba_k20"
    summary = victim / "summary.json"
    kept = (out / "runs" / "uba_k20" / "summary.json").stat().st_mtime_ns
    before = json.loads(summary.read_text())
    summary.unlink()  # as if interrupted before its end
    lines = []
    reproduce(out, CONFIG, tiny, quick=True, jobs=1, dask_scheduler=None, report=lines.append)
    assert any("to go" in line and " 1 to go" in line for line in lines)
    assert (out / "runs" / "uba_k20" / "summary.json").stat().st_mtime_ns == kept
    after = json.loads(summary.read_text())
    assert after["location_error_gt_m"] == before["location_error_gt_m"]  # deterministic
    assert not list(out.rglob("*.tmp*"))


@pytest.mark.slow
def test_check_against_itself_and_a_perturbed_reference(result, tmp_path, capsys):
    out, _ = result
    assert main(["check", str(out / "runs.csv"), str(out / "runs.csv")]) == 0
    assert "matches" in capsys.readouterr().out
    ref = pd.read_csv(out / "runs.csv")
    ref.loc[ref.run == "eba_k20", "m_gt"] *= 3.0
    ref.loc[ref.run == "uba_k20", "time_per_keyframe_median_s"] *= 10  # timing: ignored
    ref.to_csv(tmp_path / "ref.csv", index=False)
    assert main(["check", str(out / "runs.csv"), str(tmp_path / "ref.csv")]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("eba_k20 m_gt")


def test_check_bad_file(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["check", str(bad), str(bad)]) == 2
    assert "runs.csv" in capsys.readouterr().err


@pytest.mark.slow
def test_dask_local_cluster(tiny, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        config = ReproduceConfig(methods=("sfm", "gps", "eba"), k=(20,), sweep=())
        written = reproduce(tmp_path, config, tiny, quick=True, jobs=1, dask_scheduler=cluster.scheduler_address,
                            report=lambda s: None)
    t1 = pd.read_csv(tmp_path / "table1.csv")
    assert list(t1.method) == ["sfm", "gps", "eba"] and np.isfinite(t1.m_gt).all()
    assert "table1.csv" in written


def test_paper_claims_are_checked():
    from benchmarks.reproduce import claims

    runs = pd.DataFrame({"run": ["sfm_k40", "uba_k40", "eba_k40_global"], "method": ["sfm", "uba", "eba"],
                         "k": 40, "weight_scale": 1.0, "m_gt": [300.0, 5.0, 40.0],
                         "m_2d": [np.nan, 1.04, 1.2]}).set_index("run")
    problems = claims(runs)
    assert len(problems) == 2 and all(p.startswith("claim: eba_k40_global") for p in problems)
    runs.loc["eba_k40_global", ["m_gt", "m_2d"]] = [5.0, 1.04]
    assert claims(runs) == []


def test_plan_carries_the_options_beyond_the_paper_to_the_fusion_runs():
    """reproduce --damping warm --final global --gps-bias markov --baseline-gps markov: every run takes
    the options that apply to its method (the fusion BAs and the weight sweep the fusion options, the
    baselines theirs, final-weight-scale UBA and IBA only); the others run as they are."""
    options = PipelineConfig(damping="warm", final="global", gps_bias="markov", baseline_gps="markov")
    names = {s.name for s in plan(ReproduceConfig(options=options))}
    assert {"sfm_k40", "gps_k40", "isam2_k40_markov", "ekf_k40_markov", "uba_k40_warm_global_markov",
            "iba_k30_warm_global_markov", "eba_k40_warm_global_markov", "iba_k40_w0.1_warm_global_markov"} <= names
    names = {s.name for s in plan(ReproduceConfig(options=PipelineConfig(final="global", final_weight_scale=10.0)))}
    assert {"uba_k40_global_fw10", "iba_k30_global_fw10", "eba_k40_global", "iba_k40_w0.1_global_fw10"} <= names
    assert main(["reproduce", "--final-weight-scale", "10", "--out", "unused"]) == 2
