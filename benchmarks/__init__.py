"""The benchmark side: scenarios, runs, the paper's tables and figures, the command line.

Importing the package pins BLAS to one thread (unless the environment already says otherwise),
before numpy is loaded: the small dense systems of a window are faster so, and the incremental
pipeline's results do not depend on the thread count (README, "Single-threaded BLAS")."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
