"""Argument checks shared by the controller modules (shapes, finiteness, boxes, horizons).

Each raises ``ValueError`` naming the argument.
"""

from __future__ import annotations

import operator

import numpy as np


def real_array(name, value) -> np.ndarray:
    """``value`` as a float64 array, else ValueError naming ``name``.

    Rejects what ``np.asarray(value, dtype=float)`` would turn into a crash deep inside numpy
    or silently change: strings, ``None``, objects, ragged nesting, integers beyond float
    range and complex numbers (whose imaginary part numpy would drop).
    """
    if type(value) is np.ndarray and value.dtype == np.float64:
        return value
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError, OverflowError):  # ragged nesting
        raise ValueError(f"{name} must be an array of real numbers, got {value!r:.80}") from None
    if arr.dtype.kind not in "biuf":
        raise ValueError(
            f"{name} must be an array of real numbers, got {value!r:.80} (dtype {arr.dtype})"
        )
    return arr.astype(np.float64, copy=False)


def choice(name, value, options):
    """``value`` if it is one of the strings ``options``, else ValueError naming ``name``."""
    if not isinstance(value, str) or value not in options:
        valid = ", ".join(repr(o) for o in options)
        raise ValueError(f"{name} must be one of {valid}, got {value!r:.80}")
    return value


def as_array(name, value, shape):
    """Float array of an exact shape (``None`` entries are free), finite, else ValueError."""
    arr = real_array(name, value)
    check_shape(name, arr, shape)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    return arr


def check_shape(name, arr, shape):
    if arr.ndim != len(shape) or any(
        s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)
    ):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")


#: Largest prediction horizon accepted: the stacked system (33)/(35) has N^2 (ny + nu) nu
#: entries, 28 million at N = 1000 for the machine.
MAX_HORIZON = 1000


def horizon(N):
    """``N`` as an int in ``[1, MAX_HORIZON]`` (bool, float, str rejected), else ValueError."""
    if isinstance(N, bool):
        raise ValueError("N must be an integer >= 1")
    try:
        N = operator.index(N)
    except TypeError:
        raise ValueError(f"N must be an integer >= 1, got {N!r}") from None
    if not 1 <= N <= MAX_HORIZON:
        raise ValueError(f"N must be an integer in [1, {MAX_HORIZON}], got {str(N):.80}")
    return N


def model_matrices(A, B, C):
    A = real_array("A", A)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square (nx, nx), got {A.shape}")
    nx = A.shape[0]
    A = as_array("A", A, (nx, nx))
    B = as_array("B", B, (nx, None))
    C = as_array("C", C, (None, nx))
    return A, B, C


def box(lower, upper, nx):
    lo = as_array("lower", lower, (nx,))
    hi = as_array("upper", upper, (nx,))
    if (lo > hi).any():
        raise ValueError("lower must be <= upper elementwise")
    return lo, hi
