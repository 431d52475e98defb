"""One BLAS/OpenMP thread per process, the default of every study.

Every control step here multiplies matrices of size 10 or so.  Multi-threaded BLAS gains
nothing on them and, on a loaded machine or beside a second worker process, its spinning
threads make each step 10-50 times slower (measured: 0.6 ms -> 7.6 ms per MPC step).  The
variables take effect only if set before numpy is imported: ``python -m experiments.<name>``
imports the package, which calls :func:`one_thread_default`, before numpy.
"""

import os

__all__ = ["THREAD_VARS", "one_thread_default"]

#: Environment variables that set the thread count of the numerical libraries.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_thread_default() -> None:
    """Ask for one thread per process, unless the user chose otherwise."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
