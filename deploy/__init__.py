"""Launching the testbed: the `ddarm` command line, process launch, topologies, deploy scripts.

Everything started through here runs one BLAS thread per process (OPENBLAS_NUM_THREADS=1, set
before numpy loads unless the caller set it): nine processes share two cores, where a thread
pool per process only contends with the control loops, and a launcher with no threads besides
its own can fork its roles (deploy.prefork).
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
