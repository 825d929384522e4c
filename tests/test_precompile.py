"""``python -m fusion.precompile`` leaves nothing for a refine to compile: in a fresh process with
its cache, refines of another window down every path load every kernel from numba's cache."""

import os
import subprocess
import sys
import textwrap

import pytest

CHECK = textwrap.dedent("""
    import numba
    import numpy as np
    from factors import projection
    from fusion import EBA, IBA, UBA, FusionProblem, GaussMarkovGPS
    from fusion.precompile import _problems
    from fusion.solver import kernels, models
    from fusion.synthetic import make_window

    window = make_window(np.random.default_rng(3), k=12).problem  # another size than precompile's
    times = {k: float(i) for i, k in enumerate(sorted(window.gps))}
    problems = [window, window.with_gps(window.gps, gps_error=GaussMarkovGPS(20.0), gps_times=times),
                FusionProblem(window.graph, window.x_star, window.gps, window.fixed, fast_path=False)]
    problems += _problems("scalar")
    limit = models.DENSE_LIMIT
    for banded in (False, True):
        models.DENSE_LIMIT = dict.fromkeys(limit, 0) if banded else limit
        for problem in problems:
            for strategy in (UBA(), IBA(), EBA()):
                strategy.refine(problem)
    dispatchers = [f for m in (kernels, models, projection) for f in vars(m).values()
                   if isinstance(f, numba.core.dispatcher.Dispatcher)]
    print(sum(sum(f.stats.cache_misses.values()) for f in dispatchers),
          sum(sum(f.stats.cache_hits.values()) for f in dispatchers))
""")


@pytest.mark.slow
def test_after_precompile_a_refine_compiles_nothing(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}  # an empty cache: a fresh install's
    subprocess.run([sys.executable, "-m", "fusion.precompile"], env=env, check=True, capture_output=True)
    out = subprocess.run([sys.executable, "-c", CHECK], env=env, check=True, capture_output=True, text=True)
    misses, hits = map(int, out.stdout.split())
    assert misses == 0
    assert hits >= 11  # the kernels the paths reach (solver/kernels.py, models.py, factors/projection.py)
