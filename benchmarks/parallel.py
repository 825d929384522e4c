"""Many independent tasks (runs, simulated worlds) on the cores of this machine or on a Dask cluster.

A task is a top-level function and its arguments (both picklable). ``execute`` runs them serially
(``jobs=1``), in a process pool, or on the Dask scheduler at ``dask_scheduler``, and calls
``on_done(label, result)`` as each one finishes, in the order they finish; it may return tasks that
depend on the one just done. Resuming is the caller's: a task whose output exists is not given again,
unless (a run) other code than now made it (``state``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fusion import InputError

from .runner import FUSION_METHODS, RunSpec, method


@dataclass(frozen=True)
class Task:
    function: Callable[..., Any]
    args: tuple
    label: str


def execute(tasks: Sequence[Task], jobs: int, dask_scheduler: str | None,
            on_done: Callable[[str, Any], Sequence[Task] | None]) -> None:
    """Run ``tasks``; ``on_done(label, result)`` as each finishes may return further tasks (a world's
    runs once the world is simulated), which join the queue at once."""
    if not tasks:
        return
    if dask_scheduler:
        from dask.distributed import as_completed as dask_completed

        with dask_client(dask_scheduler) as client:
            def submit(t: Task):
                return client.submit(t.function, *t.args, pure=False, key=f"gpsfusion-{t.label}")

            futures = {submit(t): t for t in tasks}
            pending = dask_completed(list(futures))
            for future in pending:
                for follow in on_done(futures.pop(future).label, future.result()) or ():
                    new = submit(follow)
                    futures[new] = follow
                    pending.add(new)
    elif jobs <= 1:
        queue = list(tasks)
        while queue:
            t = queue.pop(0)
            queue.extend(on_done(t.label, t.function(*t.args)) or ())
    else:
        pool = ProcessPoolExecutor(max_workers=jobs)
        try:
            futures = {pool.submit(t.function, *t.args): t for t in tasks}
            while futures:
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for future in done:
                    for follow in on_done(futures.pop(future).label, future.result()) or ():
                        futures[pool.submit(follow.function, *follow.args)] = follow
        finally:  # on an interrupt or an error, the queued tasks are dropped; the running ones end
            pool.shutdown(wait=True, cancel_futures=True)


DASK_TIMEOUT = 10.0  # s to reach a scheduler


def dask_client(address: str):
    """A client of the Dask scheduler at ``address``; InputError (one line) if none answers."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise InputError("--dask-scheduler needs dask's distributed package: pip install 'gps-sfm-fusion[dask]'") from None
    try:
        return Client(address, timeout=f"{DASK_TIMEOUT:g}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"no Dask scheduler answers at {address} within {DASK_TIMEOUT:g} s ({type(exc).__name__}); "
                         f"start one with `dask scheduler`, and workers with the package installed with "
                         f"`dask worker {address}`") from None


def run_one(spec_dict: dict, scenario_dir: str, out_dir: str, online_dir: str | None = None) -> dict[str, dict]:
    """A worker: one run, in its own process or on a Dask worker; returns its summary by its output
    directory, and that of its estimate before the final pass (the run of ``spec.online()``) if it
    writes it to ``online_dir``. A method that raises makes its run a counted failure with the message
    (``write_failure``), and the others go on; the online run then runs on its own."""
    from fusion.sequence.scenario import read_scenario

    from .program import single_threaded_blas
    from .runner import run, write_failure

    spec = RunSpec.from_dict(spec_dict)
    code = method(spec.method).fingerprint()
    summary = RunJob(spec, Path(scenario_dir), Path(out_dir)).summary()
    online = None if online_dir is None else RunJob(spec.online(), Path(scenario_dir), Path(online_dir))
    if state(summary, code) == "current" and (online is None or state(online.summary(), code) == "current"):
        # a task Dask re-runs because its worker died before reporting it
        return {out_dir: summary, **({} if online is None else {online_dir: online.summary()})}
    single_threaded_blas()
    scenario = read_scenario(scenario_dir)
    try:
        summary, _ = run(spec, scenario, Path(out_dir), maps=False, code=code, online_out=online_dir)
    except Exception as exc:  # a method's failure, not the study's: recorded, counted
        summary = write_failure(spec, scenario, exc, Path(out_dir), code)
    summaries = {out_dir: summary}
    if online is not None:
        if state(online.summary(), code) != "current":  # the run raised, or it had no final pass to run
            summaries.update(run_one(online.spec.to_dict(), scenario_dir, online_dir))
        summaries[online_dir] = online.summary()
    return summaries


# The order runs start in: the longest first (longest-processing-time scheduling), so that the last
# runs to start are short ones and no core idles at the end while a long one finishes. Ranks by
# method, from the measured wall times of a study (docs/facts.md): the fixed-lag smoother, then
# iSAM2 (over the whole map it grows faster than the drive), the fusion BAs, the rest.
START_RANK = {"isam2-window": 0, "isam2": 1, **{m: 2 for m in FUSION_METHODS}}


def longest_first(runs: Sequence["RunJob"]) -> list["RunJob"]:
    """``runs`` in the order to start them (stable within a rank)."""
    return sorted(runs, key=lambda r: START_RANK.get(r.spec.method, 3))  # 3: the EKF, the SfM, the GPS


@dataclass(frozen=True)
class RunJob:
    """A run of ``spec`` on the scenario in ``scenario_dir``, written to ``out_dir``; with ``online``,
    a run with a final pass that writes its estimate before that pass as that run (``RunSpec.online``)."""

    spec: RunSpec
    scenario_dir: Path
    out_dir: Path
    online: "RunJob | None" = None

    @property
    def summary_path(self) -> Path:
        return self.out_dir / "summary.json"

    def summary(self) -> dict | None:
        """Its summary.json, None while it is not complete."""
        return json.loads(self.summary_path.read_text()) if self.summary_path.exists() else None

    def task(self, label: str) -> Task:
        online = None if self.online is None else str(self.online.out_dir)
        return Task(run_one, (self.spec.to_dict(), str(self.scenario_dir), str(self.out_dir), online), label)


def state(summary: dict | None, code: str) -> str:
    """A run's state from its summary: "missing"; "current": finished by the code whose fingerprint is
    ``code``; "stale": by other code (it runs again); "unrecorded": finished before runs recorded
    their code (kept: reported, delete it to run it again)."""
    if summary is None:
        return "missing"
    made_by = summary.get("code")
    return "unrecorded" if made_by is None else "current" if made_by == code else "stale"


def _pending(runs: Sequence[RunJob], report: Callable[[str], None]) -> tuple[list[RunJob], dict[Path, dict]]:
    """The runs to do, the longest first (missing, or finished by other code than now), and the
    summaries of the others by output directory."""
    codes = {name: method(name).fingerprint() for name in {r.spec.method for r in runs}}
    summaries = [r.summary() for r in runs]
    states = [state(summary, codes[r.spec.method]) for r, summary in zip(runs, summaries)]
    todo = _with_online([r for r, s in zip(runs, states) if s in ("missing", "stale")])
    done = {r.out_dir: summary for r, summary, s in zip(runs, summaries, states) if s in ("current", "unrecorded")}
    stale, unrecorded = states.count("stale"), states.count("unrecorded")
    if done or stale:
        report(f"{len(done)} run(s) already complete, {len(todo)} to go"
               + (f" ({stale} of them finished by other code than now: run again)" if stale else ""))
    if unrecorded:
        report(f"{unrecorded} complete run(s) do not record the code that made them: kept (delete one to run it again)")
    return todo, done


def _with_online(todo: list[RunJob]) -> list[RunJob]:
    """``todo`` in the order to start them, a run with a final pass doing as well the run without it
    on the same world when that one is to do too (its estimate before the pass is that run's:
    ``RunSpec.online``): a study's online and offline variants cost one run."""
    by_spec = {(r.scenario_dir, r.spec): r for r in todo}
    online_of: dict[Path, RunJob] = {}  # an offline run's directory: the online run it does
    for r in todo:
        twin = by_spec.get((r.scenario_dir, r.spec.online())) if r.spec.config.final != "none" else None
        if twin is not None and twin not in online_of.values():
            online_of[r.out_dir] = twin
    taken = {twin.out_dir for twin in online_of.values()}
    return longest_first([replace(r, online=online_of.get(r.out_dir)) for r in todo if r.out_dir not in taken])


def _record(done: dict[Path, dict], summaries: dict[str, dict]) -> int:
    """Adds a task's summaries (``run_one``) to ``done``; returns how many runs are done."""
    done.update({Path(directory): summary for directory, summary in summaries.items()})
    return len(done)


def _done(run: RunJob, name: str) -> str:
    return f"{name} done" + ("" if run.online is None else f" (and {run.online.spec.name}, its estimate before the final pass)")


def run_jobs(runs: Sequence[RunJob], jobs: int, dask_scheduler: str | None,
             report: Callable[[str], None] = print, progress: Callable[[int], None] | None = None,
             label: Callable[[RunJob], str] = lambda r: r.spec.name) -> dict[Path, dict]:
    """Every run not complete (no summary.json) or not current (finished by other code than now:
    ``state``), in parallel, the longest first; returns every run's summary by its output
    directory."""
    todo, done = _pending(runs, report)
    by_label = {label(r): r for r in todo}
    t0 = time.perf_counter()

    def finished(name: str, summaries: dict[str, dict]) -> None:
        report(f"[{_record(done, summaries)}/{len(runs)}] {_done(by_label[name], name)} ({time.perf_counter() - t0:.0f} s)")
        if progress is not None:
            progress(len(done))

    execute([r.task(name) for name, r in by_label.items()], jobs, dask_scheduler, finished)
    return done


def run_after(prerequisites: Sequence[Task], runs: Sequence[RunJob], needs: Callable[[RunJob], str], jobs: int,
              dask_scheduler: str | None, report: Callable[[str], None] = print,
              progress: Callable[[int], None] | None = None,
              label: Callable[[RunJob], str] = lambda r: r.spec.name) -> dict[Path, dict]:
    """As ``run_jobs``, each run waiting for the prerequisite task labelled ``needs(run)`` (a world to
    simulate) only, not for all of them; a world's runs start the longest first."""
    todo, done = _pending(runs, report)
    waiting: dict[str, list[RunJob]] = {}
    labels = {t.label for t in prerequisites}
    ready = []
    for r in todo:
        (waiting.setdefault(needs(r), []) if needs(r) in labels else ready).append(r)
    by_label = {label(r): r for r in todo}
    t0 = time.perf_counter()

    def finished(name: str, result: Any) -> list[Task]:
        if name in labels:
            report(f"{name} ready ({time.perf_counter() - t0:.0f} s)")
            return [r.task(label(r)) for r in waiting.pop(name, [])]
        report(f"[{_record(done, result)}/{len(runs)}] {_done(by_label[name], name)} ({time.perf_counter() - t0:.0f} s)")
        if progress is not None:
            progress(len(done))
        return []

    execute(list(prerequisites) + [r.task(label(r)) for r in ready], jobs, dask_scheduler, finished)
    return done
