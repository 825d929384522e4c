"""The study: its statistics on numbers with a known answer, resuming, identical measurements across
methods, bad input, and the fixed-lag baseline's bounded window."""

import json
from dataclasses import replace

import numpy as np
import pytest

from benchmarks.cli import main
from benchmarks.reproduce import REFERENCE
from benchmarks.study import (StudyConfig, bootstrap_mean_ci, load_study_config, paired_statistics, study)


def test_a_constant_shift_is_better_and_identical_numbers_are_no_difference():
    rng = np.random.default_rng(0)
    b = rng.uniform(3.0, 6.0, 10)
    better = paired_statistics(b - 0.5 + rng.normal(0.0, 0.05, 10) - b, seed=1)
    assert better["verdict"] == "better" and better["ci_high"] < 0 and better["p_wilcoxon"] < 0.01
    worse = paired_statistics(np.full(10, 0.3) + rng.normal(0.0, 0.01, 10), seed=1)
    assert worse["verdict"] == "worse" and worse["ci_low"] > 0
    same = paired_statistics(np.zeros(10), seed=1)
    assert same["verdict"] == "no difference" and same["p_wilcoxon"] == 1.0
    assert same["ci_low"] == same["ci_high"] == 0.0


def test_the_bootstrap_ci_covers_the_median_of_a_known_distribution():
    """95 % CIs of the mean of N(5, 1) samples (mean = median = 5) cover 5 about 95 % of the time."""
    covered = 0
    for i in range(40):
        sample = np.random.default_rng(100 + i).normal(5.0, 1.0, 30)
        low, high = bootstrap_mean_ci(sample, seed=i, resamples=1999)
        covered += low <= 5.0 <= high
    assert covered >= 34  # binomial(40, 0.95): at least 34 with probability > 0.99


def test_the_bootstrap_is_seeded():
    sample = np.random.default_rng(3).normal(0.0, 1.0, 12)
    assert bootstrap_mean_ci(sample, seed=7) == bootstrap_mean_ci(sample, seed=7)


TINY_STUDY = """
seeds = 2
drives = ["tiny"]
methods = ["sfm", "gps", "eba", "isam2-window"]
k = [20, 15]
sigma_sweep = []
bootstrap_resamples = 999
[drive.tiny]
config = "{config}"
"""


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    directory = tmp_path_factory.mktemp("study")
    drive = directory / "tiny.toml"
    drive.write_text('route = [["straight", 90], ["turn", 90, 10], ["straight", 60]]\n[scene]\nvehicles = 2\n')
    config_path = directory / "study.toml"
    config_path.write_text(TINY_STUDY.format(config=drive))
    out = directory / "out"
    lines = []
    config = load_study_config(config_path, False, None, None, None, None)
    written = study(out, config, jobs=2, dask_scheduler=None, report=lines.append)
    return config, out, written, lines


@pytest.mark.slow
def test_the_study_writes_its_tables(tiny_study):
    import pandas as pd

    config, out, written, _ = tiny_study
    assert {"study.csv", "summary.csv", "paired.csv", "report.md"} <= set(written)
    rows = pd.read_csv(out / "study.csv")
    assert len(rows) == 2 * (4 + 2)  # 2 worlds x (4 methods at k = 20 + sfm and eba at k = 15)
    for column in ("drive", "seed", "method", "k", "m_gps", "sigma_gps", "max_gps", "m_gt", "sigma_gt", "max_gt",
                   "gt_ratio_to_gps", "image_ratio", "failures", "map_resets", "wall_s", "measurements_hash"):
        assert column in rows.columns
    assert (rows[rows.method == "gps"]["gt_ratio_to_gps"] == 1.0).all()
    eba = rows[rows.method == "eba"]["image_ratio"]
    assert eba.notna().all() and (eba > 0.9).all() and (eba < 1.5).all()
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary.drive) == {"tiny", "all"}
    paired = pd.read_csv(out / "paired.csv")
    assert set(paired.verdict) <= {"better", "worse", "no difference"}
    verdicts = [line for line in (out / "report.md").read_text().splitlines() if " vs " in line]
    assert verdicts and len(verdicts) == len(set(verdicts))  # each verdict said once
    # the world every method read, and a run's own summary, are the rows' sources
    from benchmarks.runner import measurements_hash
    from fusion.sequence import read_scenario

    world = read_scenario(out / "worlds" / "tiny-s1")
    assert rows[rows.seed == 1].measurements_hash.unique().tolist() == [measurements_hash(world)]
    run = json.loads((out / "runs" / "tiny-s2" / "eba_k15" / "summary.json").read_text())
    eba_k15 = rows[(rows.seed == 2) & (rows.method == "eba") & (rows.k == 15)]
    assert run["location_error_gt_m"]["mean"] == pytest.approx(eba_k15.m_gt.item(), rel=1e-5)


@pytest.mark.slow
def test_a_study_of_one_method_writes_its_tables(tiny_study, tmp_path):
    """The SfM alone (what benchmarks.limit needs): no pair to compare, no box to draw, no traceback."""
    import shutil
    from dataclasses import replace

    import pandas as pd

    config, out, _, _ = tiny_study
    one = tmp_path / "sfm_only"
    shutil.copytree(out / "worlds", one / "worlds")
    for run in (out / "runs").glob("*/sfm_k20"):
        shutil.copytree(run, one / "runs" / run.parent.name / run.name)
    lines = []
    written = study(one, replace(config, methods=("sfm",), k=(20,)), jobs=1, dask_scheduler=None, report=lines.append)
    assert {"summary.csv", "paired.csv", "report.md"} <= set(written)
    assert not any("sfm_k20" in line and "done" in line for line in lines)  # resumed: nothing re-run
    assert len(pd.read_csv(one / "study.csv")) == 2


@pytest.mark.slow
def test_every_method_of_a_world_reads_the_same_measurements(tiny_study):
    import pandas as pd

    rows = pd.read_csv(tiny_study[1] / "study.csv")
    hashes = rows.groupby("seed")["measurements_hash"].nunique()
    assert (hashes == 1).all()
    assert rows.groupby("seed")["measurements_hash"].first().nunique() == 2  # two worlds, two drawings


@pytest.mark.slow
def test_resuming_redoes_nothing_and_an_interruption_loses_nothing(tiny_study):
    config, out, _, _ = tiny_study
    summaries = sorted((out / "runs").rglob("summary.json"))
    stamps = {p: p.stat().st_mtime_ns for p in summaries}
    lines = []
    study(out, config, jobs=1, dask_scheduler=None, report=lines.append)
    assert any(f"{len(summaries)} run(s) already complete, 0 to go" in line for line in lines)
    assert all(p.stat().st_mtime_ns == stamps[p] for p in summaries)
    victim = out / "runs" / "tiny-s1" / "eba_k20" / "summary.json"  # as if interrupted before its end
    before = json.loads(victim.read_text())
    victim.unlink()
    lines = []
    study(out, config, jobs=1, dask_scheduler=None, report=lines.append)
    assert any("1 to go" in line for line in lines)
    assert json.loads(victim.read_text())["location_error_gt_m"] == before["location_error_gt_m"]
    assert all(p.stat().st_mtime_ns == stamps[p] for p in summaries if p != victim)
    assert not list(out.rglob("*.tmp*"))


@pytest.mark.slow
def test_a_run_made_by_other_code_runs_again_and_an_unrecorded_one_is_kept(tiny_study):
    config, out, _, _ = tiny_study
    stale = out / "runs" / "tiny-s1" / "eba_k15" / "summary.json"
    unrecorded = out / "runs" / "tiny-s2" / "isam2-window_k20" / "summary.json"
    before = json.loads(stale.read_text())
    stale.write_text(json.dumps({**before, "code": "0" * 16, "location_error_gt_m": {"mean": -1.0}}))
    kept = {k: v for k, v in json.loads(unrecorded.read_text()).items() if k != "code"}
    unrecorded.write_text(json.dumps(kept))
    lines = []
    study(out, config, jobs=1, dask_scheduler=None, report=lines.append)
    assert any("1 to go (1 of them finished by other code than now: run again)" in line for line in lines)
    assert any("1 complete run(s) do not record the code" in line for line in lines)
    again = json.loads(stale.read_text())
    assert again["code"] == before["code"] and again["location_error_gt_m"] == before["location_error_gt_m"]
    assert json.loads(unrecorded.read_text()) == kept


@pytest.mark.parametrize("argv, message", [
    (["--drives", "moon"], "unknown drive"),
    (["--methods", "sqp"], "unknown method"),
    (["--methods", "sfm+markov"], "unknown option +markov"),
    (["--methods", "isam2+warm"], "unknown option +warm"),
    (["--methods", "iba+markov+window"], "--gps-bias markov gives the fusions their GPS target"),
    (["--methods", "eba+global+fw10"], "unknown option +fw10"),
    (["--methods", "iba+warm+fw10"], "--final-weight-scale needs --final global"),
    (["--methods", "iba+global+fw0"], "--final-weight-scale must be > 0"),
    (["--methods", "iba+global+fwx"], "unknown option +fwx"),
    (["--seeds", "0"], "--seeds must be at least 1"),
    (["--k", "forty"], "--k"),
    (["--config", "/nonexistent/study.toml"], "no such config file"),
])
def test_bad_study_options_are_one_line_errors(tmp_path, capsys, argv, message):
    assert main(["study", *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0], err


def test_a_method_label_carries_its_options():
    from benchmarks.study import run_spec

    spec = run_spec("iba+warm+global+fw10", 40)
    assert (spec.config.damping, spec.config.final, spec.config.final_weight_scale) == ("warm", "global", 10.0)
    assert spec.name == "iba_k40_warm_global_fw10"
    assert run_spec("uba+global+markov+fw0.5", 30).name == "uba_k30_global_markov_fw0.5"
    assert run_spec("iba+global", 40).config.final_weight_scale == 1.0


def test_the_run_time_counts_an_online_variant_inside_its_offline_run():
    import pandas as pd

    from benchmarks.study import run_seconds

    config = StudyConfig(methods=("iba", "iba+markov", "iba+markov+global+statistical", "uba+markov"), k=(40,),
                         drive={"paper": {}}, drives=("paper",))
    rows = pd.DataFrame({"method": list(config.methods), "k": 40, "wall_s": [1.0, 2.0, 3.0, 4.0]})
    assert run_seconds(config, rows) == 1.0 + 3.0 + 4.0  # iba+markov is iba+markov+global's first 2 s
    assert run_seconds(replace(config, methods=("iba", "iba+markov")), rows[:2]) == 3.0  # nothing wrote it


def test_the_replicates_run_the_chosen_methods_that_the_study_runs():
    from benchmarks.study import replicate_specs

    config = StudyConfig(methods=("sfm", "iba", "eba"), k=(40,), drive={"paper": {}, "quick": {}},
                         drives=("paper", "quick"), replicates=2, replicate_methods=("iba", "iba+markov"))
    runs = replicate_specs(config)
    assert sorted((w.drive, w.replicate, spec.name) for w, spec in runs) == [
        ("paper", 1, "iba_k40"), ("paper", 2, "iba_k40"), ("quick", 1, "iba_k40"), ("quick", 2, "iba_k40")]
    assert replicate_specs(replace(config, methods=("sfm",))) == []


def test_an_unreadable_study_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"seeds = [\x00")
    assert main(["study", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_the_default_and_quick_studies():
    full = load_study_config(None, False, None, None, None, None)
    assert full.seeds >= 10 and len(full.drives) >= 4 and full.k[0] == 40
    assert {"sfm", "gps", "uba", "iba", "eba", "isam2", "isam2-window", "ekf"} <= set(full.methods)
    assert {"paper", "quick", "kitti00", "kitti07"} <= set(full.drives)
    quick = load_study_config(None, True, None, None, None, None)
    assert quick.seeds == 3 and not quick.sigma_sweep and "paper" not in quick.drives
    assert isinstance(quick, StudyConfig)


@pytest.mark.slow
def test_the_fixed_lag_window_stays_bounded_over_a_long_drive():
    """600 keyframes: the window never holds more than k + MARGINALISE_EVERY - 1 keyframes (the block
    marginalisation), exactly k right after each block, and its size does not grow."""
    from baselines.isam2 import MARGINALISE_EVERY, FixedLagEstimator
    from benchmarks.gps_model import BASELINE_GPS_SIGMA
    from benchmarks.simulate import SimulationConfig, simulate
    from fusion.sequence import PipelineConfig, run_sequence

    route = [["straight", 300], ["turn", 90, 10], ["straight", 250], ["turn", 90, 10], ["straight", 300],
             ["turn", -90, 10], ["straight", 250]]
    scenario = simulate(SimulationConfig.from_dict({"route": route, "scene": {"vehicles": 2}}))
    assert scenario.measurements.n_keyframes >= 600
    estimator = FixedLagEstimator(scenario.calibration, BASELINE_GPS_SIGMA, PipelineConfig(k=10))
    run_sequence(estimator, scenario)
    poses = np.array([v[0] for v in estimator.variables])
    points = np.array([v[1] for v in estimator.variables])
    full = np.argmax(poses >= 10)  # the window has filled
    assert poses.max() <= 10 + MARGINALISE_EVERY - 1 and poses[full:].min() >= 10
    assert (poses[-3 * MARGINALISE_EVERY:] == 10).sum() == 3  # one update a block ends at exactly k
    third = len(points) // 3
    assert points[-third:].max() <= 1.5 * points[third:2 * third].max()


def _mark(directory: str, index: int) -> int:
    import time
    from pathlib import Path

    time.sleep(0.3)
    (Path(directory) / f"{index}.done").touch()
    return index


def test_an_interrupt_drops_the_queued_tasks_of_the_pool(tmp_path):
    """Ctrl-C during a parallel study: the runs under way end, the queued ones are not started
    (the pool used to run the whole queue before the interrupt got through)."""
    from benchmarks.parallel import Task, execute

    def on_done(label, result):
        raise KeyboardInterrupt

    tasks = [Task(_mark, (str(tmp_path), i), str(i)) for i in range(12)]
    with pytest.raises(KeyboardInterrupt):
        execute(tasks, jobs=2, dask_scheduler=None, on_done=on_done)
    started = len(list(tmp_path.glob("*.done")))
    assert 1 <= started <= 8, started  # those running and the pool's look-ahead (jobs + 1), never all 12


def test_runs_start_the_longest_first_and_keep_their_order_within_a_rank(tmp_path):
    """The fixed-lag smoother, then iSAM2, then the fusion BAs (in the given order), then the rest."""
    from benchmarks.parallel import RunJob, longest_first
    from benchmarks.runner import RunSpec

    methods = ["gps", "sfm", "eba", "uba", "isam2", "ekf", "iba", "isam2-window"]
    runs = [RunJob(RunSpec.of(m), tmp_path, tmp_path / m) for m in methods]
    assert [r.spec.method for r in longest_first(runs)] == [
        "isam2-window", "isam2", "eba", "uba", "iba", "gps", "sfm", "ekf"]


def test_the_shape_fit_on_exact_shapes():
    """A path that is the truth up to a similarity keeps its shape (0 m at every horizon); one bent
    across the path leaves a residual across it, not along."""
    from benchmarks.limit import shape_rms, shape_squares

    t = np.arange(0.0, 120.0, 0.5)
    truth = np.column_stack([10.0 * t, 40.0 * np.sin(t / 15.0), np.zeros_like(t)])
    c, s = np.cos(0.3), np.sin(0.3)
    xy = 0.5 * truth @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + np.array([7.0, -3.0, 0.0])
    for horizon in (10.0, 60.0):
        assert shape_rms(t, xy, truth, horizon) < 1e-9
    straight = np.column_stack([10.0 * t, np.zeros_like(t), np.zeros_like(t)])
    bent = straight + np.column_stack([np.zeros_like(t), 0.002 * (t - 60.0) ** 2, np.zeros_like(t)])
    (along, across), n = shape_squares(t, bent, straight, 60.0)
    assert n > 0 and across > 0.1 * n and along < 1e-3 * across


@pytest.mark.slow
def test_the_truth_reprojects_worse_than_the_sfm_map(tiny_study, tmp_path):
    """The SfM's points absorb part of the pixel noise, so the true poses and points reproject worse
    than the SfM's own map over its kept observations; a map that is the truth has ratio 1."""
    from benchmarks.limit import truth_image
    from fusion.sequence.scenario import read_scenario, save_npz

    _, out, _, _ = tiny_study
    world = sorted((out / "worlds").iterdir())[0]
    scenario = read_scenario(world)
    run = out / "runs" / world.name / "sfm_k20"
    image = truth_image(scenario, run)
    assert image["observations"] > 1000 and 1.1 < image["truth_image_ratio"] < 2.0
    with np.load(run / "map.npz") as data:
        arrays = dict(data)
    truth = scenario.truth
    arrays.update(R=truth.keyframe_trajectory(scenario.measurements.keyframe_time).camera_rotations,
                  t=truth.keyframe_position, point=truth.track_point[arrays["track"]])
    (tmp_path / "true_map").mkdir()
    save_npz(tmp_path / "true_map" / "map.npz", **arrays)
    assert truth_image(scenario, tmp_path / "true_map")["truth_image_ratio"] == pytest.approx(1.0, abs=1e-12)


def test_the_sigma_sweep_runs_only_on_the_chosen_drives():
    from benchmarks.study import sweep_specs

    full = replace(load_study_config(None, False, None, None, None, None), sigma_sweep=(0.5, 2.0))
    assert {w.drive for w, _ in sweep_specs(full)} == set(full.sweep_drives)
    paper = replace(load_study_config(None, False, None, ["paper"], None, None), sigma_sweep=(0.5, 2.0))
    assert sweep_specs(paper) == []


def test_a_run_with_a_final_pass_does_its_online_run_when_both_are_to_do(tmp_path):
    """The study's online and offline variants cost one run: a run with a final pass takes over the
    run without it on the same world (only that one, once), and the others stay as they were."""
    from benchmarks.parallel import RunJob, _with_online
    from benchmarks.runner import RunSpec

    labels = ["iba", "iba+global", "iba+markov", "iba+markov+global+statistical", "iba+markov+global",
              "uba+markov+global+statistical"]
    runs = [RunJob(RunSpec.from_label(label), world, tmp_path / world.name / label)
            for world in (tmp_path / "w1", tmp_path / "w2") for label in labels]
    jobs = _with_online(runs[:-1])  # w2's last run not to do
    doing = {(j.scenario_dir.name, j.spec.label): None if j.online is None else j.online.spec.label for j in jobs}
    for world in ("w1", "w2"):
        assert doing[(world, "iba+global")] == "iba"
        assert doing[(world, "iba+global+markov+statistical")] == "iba+markov"  # (labels in field order)
        assert doing[(world, "iba+global+markov")] is None  # its online run is taken
        assert (world, "iba") not in doing and (world, "iba+markov") not in doing
    assert doing[("w1", "uba+global+markov+statistical")] is None  # no uba+markov to do
    assert len(jobs) == 2 * len(labels) - 1 - 4


@pytest.mark.slow
def test_the_online_run_a_final_pass_writes_is_that_run(tiny_study, tmp_path):
    """A study of a method with and without its final pass runs once per world; the run without it
    is bitwise the one made on its own (trajectory and positions' errors), and resuming redoes nothing."""
    import shutil
    from dataclasses import replace

    from benchmarks.parallel import run_one
    from benchmarks.runner import RunSpec

    config, out, _, _ = tiny_study
    both = tmp_path / "both"
    shutil.copytree(out / "worlds", both / "worlds")
    lines = []
    study(both, replace(config, methods=("iba", "iba+global"), k=(20,), seeds=1), jobs=1, dask_scheduler=None,
          report=lines.append)
    assert any("iba_k20_global done (and iba_k20, its estimate before the final pass)" in line for line in lines)
    assert not any("/iba_k20 done" in line for line in lines)
    alone = tmp_path / "alone"
    world = both / "worlds" / "tiny-s1"
    run_one(RunSpec.from_label("iba", k=20).to_dict(), str(world), str(alone))
    paired = both / "runs" / "tiny-s1" / "iba_k20"
    assert (paired / "trajectory.tum").read_bytes() == (alone / "trajectory.tum").read_bytes()
    one, other = (json.loads((d / "summary.json").read_text()) for d in (paired, alone))
    assert one["location_error_gt_m"] == other["location_error_gt_m"] and one["spec"] == other["spec"]
    assert one["code"] == other["code"]
    final = json.loads((both / "runs" / "tiny-s1" / "iba_k20_global" / "summary.json").read_text())
    assert final["location_error_gt_m"] != one["location_error_gt_m"]
    lines = []
    study(both, replace(config, methods=("iba", "iba+global"), k=(20,), seeds=1), jobs=1, dask_scheduler=None,
          report=lines.append)
    assert any("0 to go" in line for line in lines)


def test_each_method_is_measured_against_the_limit_of_its_kind(tmp_path):
    """The report's limits section: an offline pass and iSAM2 against the smoother limit, a window
    method against the fixed-lag one (at the limit's lag, k - 1), the EKF against the filter's; a CI
    wholly below the method's own limit is flagged, one below only a lower limit is not."""
    import pandas as pd

    from benchmarks.study_report import limit_kind, limits_section

    assert [limit_kind(label, 40) for label in ("gps", "sfm", "iba", "iba+markov", "iba+markov+global+statistical",
                                                "isam2", "isam2-window+markov", "ekf+markov")] == \
        [None, None, "lag", "lag", "smoother", "smoother", "lag", "filter"]
    pd.DataFrame([{"drive": "quick", "worlds": 10, "broken_worlds": "", "heading_rw_rad_per_sqrt_m": 1e-3,
                   "scale_rw_per_sqrt_m": 1e-2, "position_rw_m_per_sqrt_m": 0.0, "lag_keyframes": 39,
                   "smoother_limit": 0.80, "lag_limit": 0.85, "filter_limit": 0.90}]).to_csv(tmp_path / "limit.csv")
    summary = pd.DataFrame([{"drive": "quick", "method": m, "k": k, "median_ratio": high - 0.05,
                             "ci_low_ratio": high - 0.1, "ci_high_ratio": high}
                            for m, k, high in [("iba+markov", 40, 0.84), ("iba+markov+global+statistical", 40, 0.84),
                                               ("ekf", 40, 0.89), ("iba", 30, 0.84)]])
    lines = "\n".join(limits_section(tmp_path, summary)).splitlines()
    table = [line.split(" | ") for line in lines if line.startswith("| quick | ")]
    flagged = {(cells[1], cells[2]): cells[-1].rstrip(" |") for cells in table[1:]}
    assert flagged == {("iba+markov", "40"): "yes: the model is wrong here",  # 0.84 < its lag limit 0.85
                       ("iba+markov+global+statistical", "40"): "",  # above the smoother limit
                       ("ekf", "40"): "yes: the model is wrong here",  # 0.89 < the filter limit 0.90
                       ("iba", "30"): ""}  # another lag than the limit's: the smoother limit


def test_the_median_ci_is_distribution_free_and_covers_the_median():
    """The median's CI (``median_ci``): for 10 worlds the 2nd and 9th smallest values, whatever they
    are; none below 6; over 2000 samples of 10 from a skewed distribution it covers the true median
    at least 95 % of the time (97.9 % by the binomial law)."""
    from benchmarks.study import median_ci

    rng = np.random.default_rng(5)
    values = rng.lognormal(size=10)
    assert median_ci(values) == tuple(np.sort(values)[[1, 8]])
    assert all(np.isnan(median_ci(values[:5])))
    covered = [low <= 1.0 <= high for low, high in (median_ci(rng.lognormal(size=10)) for _ in range(2000))]
    assert np.mean(covered) >= 0.95


@pytest.mark.parametrize("drive", ["quick", "kitti07-30s"])
def test_a_simulated_world_is_the_same_bytes_on_every_machine(drive, tmp_path):
    """A world is its seed's, bit for bit, whatever the CPU: its measurements hash to the value the
    committed quick study recorded (on another machine). numpy's vectorised exp and sin differ in
    the last bits between CPUs with and without AVX-512; a drive simulated through them was another
    world on each (docs/conventions.md)."""
    import pandas as pd

    from benchmarks.runner import measurements_hash
    from benchmarks.study import load_study_config, simulate_world
    from fusion.sequence.scenario import read_scenario

    reference = pd.read_csv(REFERENCE / "study_quick" / "study.csv")
    recorded = reference[(reference.drive == drive) & (reference.seed == 1)].measurements_hash.unique()
    config = load_study_config(None, True, None, None, None, None)
    world = simulate_world(vars(config.drive[drive]), 1, str(tmp_path / drive), None)
    assert list(recorded) == [measurements_hash(read_scenario(world))]
