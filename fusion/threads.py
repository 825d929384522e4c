"""Single-threaded BLAS for the duration of the library's hot entry points.

The fusion's linear algebra is small dense blocks (a window's 240 x 240 reduced system, 3 x 3 point
blocks): a second BLAS thread only fights the first over them (a quick drive's EBA run took twice
as long with two threads, docs/facts.md), and results should not depend on a thread count. So
``Strategy.refine``, ``FusionOptimizer.iterate``, ``minimise`` and ``run_sequence`` limit the BLAS
libraries to one thread while they run (threadpoolctl) and restore the caller's setting on return;
nothing changes at import, and nested calls limit once.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import ThreadpoolController

_controller: ThreadpoolController | None = None
_inside = threading.local()


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Limit the loaded BLAS libraries to one thread for the duration (a no-op when nested)."""
    global _controller
    if getattr(_inside, "depth", 0):
        yield
        return
    if _controller is None:
        _controller = ThreadpoolController()  # finds the loaded BLAS libraries once (a few ms)
    _inside.depth = 1
    try:
        with _controller.limit(limits=1, user_api="blas"):
            yield
    finally:
        _inside.depth = 0
