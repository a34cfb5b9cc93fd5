"""femseg: finite-element prediction of size and density segregation in granular flows.

Importing femseg

* pins OpenMP/OpenBLAS to one thread per process unless the user has set these variables: MPI
  ranks already occupy the cores, and threaded BLAS calls on every rank oversubscribe them
  (measured: a 2-rank tumbler step 2.2x slower). It takes effect when femseg is imported before
  NumPy, which the demos, benchmarks and tests do;
* switches off CPython 3.13.0's leaking ``singledispatchmethod`` cache (gh-127750), which kept
  every UFL derivative dispatcher — and the mesh and MPI communicators it refers to — alive
  (:mod:`femseg.communicators`), so long parallel runs that remesh do not run out of MPICH's 2048
  communicators.
"""

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

from femseg.communicators import patch_singledispatchmethod_cache  # noqa: E402

patch_singledispatchmethod_cache()
