"""The tests (a package: its modules import each other's cases and helpers)."""

import os

# each xdist worker is one core's share: its in-process BLAS (IPOPT's MUMPS, numpy) uses one
# thread, as the service's workers do by default; two workers × two OpenBLAS threads on two cores
# spin against each other. Set here, before any test module or conftest imports numpy. numba
# keeps its threads: the kernels' parallel paths stay tested.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
