"""Shared fixtures: synthetic windows built once per session, seeded."""

import os

# Single-threaded BLAS: small dense factorisations are faster, and results do not depend on threads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from fusion.synthetic import make_window  # noqa: E402


@pytest.fixture(scope="session")
def window():
    """A paper-like window: k = 40 free keyframes, ~600 matches per keyframe pair, 3 m GPS offset."""
    return make_window(np.random.default_rng(2011), k=40)


@pytest.fixture(scope="session")
def small_window():
    """A small window (k = 8, ~150 matches) for cross-checks against GTSAM's generic path."""
    return make_window(np.random.default_rng(7), k=8, n_fixed=2, matches=150, gps_offset=1.0)
