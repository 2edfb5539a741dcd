"""aeroswarm autopilot: the per-aircraft inner loop, its MAVLink server, and the shared message and
parameter packages (PX4's ``msg/`` and parameter tables) that every aeroswarm process uses."""

import os as _os

# One BLAS thread per process, set before numpy loads (every process starts in this package).
# A swarm runs several processes per core; OpenBLAS's worker threads busy-wait after each
# threaded product (the MPC's condensed matrices are just above its threading threshold), which
# cost a companion about a quarter of its CPU and doubled the DMPC step's p99 (docs/performance.md).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

# The control math compiled (mypyc), or its sources when the build is stale or absent.
from autopilot._native import install_guard as _install_guard  # noqa: E402

_install_guard()

__version__ = "0.1.0"
