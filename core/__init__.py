"""archer core: robot parameters, the S³/SO(3) toolkit, the wire schema, config loading (numpy + msgspec only).

Importing it pins BLAS to one thread per process unless the environment says otherwise (set
before numpy loads OpenBLAS; every archer entry point imports ``core`` first). With OpenBLAS's
default of one thread per core, the MPC's larger products (the condensed Hessian, the
exponential's coefficient blocks) woke a second BLAS thread that then spun between them: the
service's process burned 19.4 ms of CPU per 9.9 ms update instead of 4.7 ms for 4.7 ms, on the
two cores it shares with the real-time loops. Export ``OPENBLAS_NUM_THREADS`` to choose.
"""

import os as _os


def _one_blas_thread() -> None:
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        _os.environ.setdefault(name, "1")


_one_blas_thread()
