"""What a program of the benchmark side sets up when it starts (``start()``), never at import:

- single-threaded BLAS: the small dense systems of a window are faster so, and results do not depend
  on the thread count (docs/conventions.md); the environment variables for libraries not yet
  loaded, threadpoolctl for those already loaded (a worker process, a Dask worker);
- SIGINT / SIGTERM: a run stops between two keyframes (never inside compiled code or a file write);
  a second signal, or one outside a run, interrupts at once.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager

BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def start() -> None:
    """Set up a program: single-threaded BLAS and the signal handlers."""
    single_threaded_blas()
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def single_threaded_blas() -> None:
    """One BLAS thread, unless the environment asks for more."""
    for var in BLAS_VARIABLES:
        os.environ.setdefault(var, "1")
    from threadpoolctl import threadpool_limits

    import scipy.linalg  # noqa: F401  (load scipy's own BLAS too, so that it is limited as well)

    threadpool_limits(int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas")


class _State:
    in_run = False
    requested = False


def _handler(signum, frame) -> None:
    if _State.in_run and not _State.requested:
        _State.requested = True
        return
    raise KeyboardInterrupt


def stop_requested() -> bool:
    """True once a signal asked the current run to stop (``run_sequence``'s ``should_stop``)."""
    return _State.requested


@contextmanager
def during_run() -> Iterator[None]:
    """The span of one run: a first signal inside it is deferred to the next keyframe."""
    _State.in_run, _State.requested = True, False
    try:
        yield
    finally:
        _State.in_run = False
