"""One BLAS/OpenMP thread per process, the default of every study (why: ``docs/architecture.md``).

The variables take effect only if set before numpy is imported: ``python -m
experiments.<name>`` imports the package, which calls :func:`one_thread_default`, first.
"""

import os

__all__ = ["THREAD_VARS", "one_thread_default"]

#: Environment variables that set the thread count of the numerical libraries.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_thread_default() -> None:
    """Ask for one thread per process, unless the user chose otherwise."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
