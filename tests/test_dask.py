"""The study on a Dask cluster (distributed.LocalCluster, two worker processes): the same results as
on the local cores; a worker killed mid-study loses no finished run, and running the study again
completes it."""

import threading
import time

import pandas as pd
import pytest

from benchmarks.study import load_study_config, study

distributed = pytest.importorskip("distributed")

STUDY = """
seeds = 2
drives = ["tiny"]
methods = ["sfm", "gps", "iba", "ekf"]
k = [20]
sigma_sweep = []
bootstrap_resamples = 199
[drive.tiny]
config = "{config}"
"""
ACCURACY = ["drive", "seed", "method", "k", "m_gps", "max_gps", "m_gt", "max_gt", "failures", "measurements_hash"]


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    directory = tmp_path_factory.mktemp("dask")
    drive = directory / "tiny.toml"
    drive.write_text('route = [["straight", 90], ["turn", 90, 10], ["straight", 60]]\n[scene]\nvehicles = 2\n')
    (directory / "study.toml").write_text(STUDY.format(config=drive))
    return load_study_config(directory / "study.toml", False, None, None, None, None)


@pytest.mark.slow
def test_a_study_on_a_local_cluster_equals_the_local_one_and_survives_a_killed_worker(config, tmp_path):
    local = tmp_path / "local"
    study(local, config, jobs=2, dask_scheduler=None, report=lambda line: None)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        remote = tmp_path / "dask"
        done = threading.Event()
        errors = []

        def run():
            try:
                study(remote, config, jobs=2, dask_scheduler=cluster.scheduler_address, report=lambda line: None)
            except Exception as exc:  # a killed worker may fail the study: the re-run below completes it
                errors.append(exc)
            done.set()

        thread = threading.Thread(target=run)
        thread.start()
        deadline = time.monotonic() + 600
        while not list((remote / "runs").glob("*/*/summary.json")) and time.monotonic() < deadline:
            time.sleep(0.2)
        finished = {p: p.stat().st_mtime_ns for p in (remote / "runs").glob("*/*/summary.json")}
        assert finished, "no run finished"
        worker = next(iter(cluster.workers.values()))
        worker.process.process.kill()  # a worker process dies mid-study (its nanny starts another)
        done.wait(900)
        thread.join()
        study(remote, config, jobs=2, dask_scheduler=cluster.scheduler_address, report=lambda line: None)
    for path, mtime in finished.items():  # nothing finished was lost or redone
        assert path.stat().st_mtime_ns == mtime
    ours, theirs = (pd.read_csv(d / "study.csv")[ACCURACY].sort_values(["seed", "method"]).reset_index(drop=True)
                    for d in (remote, local))
    pd.testing.assert_frame_equal(ours, theirs)
