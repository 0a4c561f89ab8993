"""What runs on (or for) one drone: the controller, the fleet config schema, the neighbour bus,
the vehicle link and the runtime loop.

Imported before numpy by every entry point (`gcs` and `sitl_mock` import it first): numpy's
OpenBLAS runs a thread per core for every matrix product, and on a small matrix, on a machine
whose cores a fleet already keeps busy, the threads spin against each other. Measured on this
2-core machine beside a Monte-Carlo study: the planned detours' BFGS (`agents.control.plan`,
180 unknowns for the dense world's 20 agents) took 5.7 s in BLAS with two threads and 0.8 s
with one. So one thread, unless the environment sets any of these itself.
"""

import os

_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
if not any(v in os.environ for v in _THREADS):
    os.environ.update(dict.fromkeys(_THREADS, "1"))
