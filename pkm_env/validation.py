"""Argument validation for every public entry point of ``pkm_env`` and ``controllers``.

Each function returns the validated value in canonical form or raises ``ValueError`` whose
message starts with the argument's name, so a user sees what is wrong and where — never a
NaN, a silent clip, or an exception from deep inside numpy.

:func:`array`, :func:`fixed_array` and :func:`bound` return new arrays;
:func:`real_array` and :func:`finite_array` return the caller's own array when it already is
float64, for the per-step paths of the controllers that only read their arguments.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

__all__ = [
    "array",
    "fixed_array",
    "bound",
    "real_array",
    "numbers_array",
    "finite_array",
    "square_matrix",
    "rows",
    "box",
    "choice",
    "real",
    "positive",
    "non_negative",
    "positive_int",
    "period",
    "options",
    "seed",
    "render_mode",
]


def _float_array(value, name: str) -> np.ndarray:
    return np.array(real_array(value, name))  # a copy


def array(value, name: str, last: int) -> np.ndarray:
    """A finite float64 array of shape ``(..., last)`` (a new array, never the caller's)."""
    arr = _float_array(value, name)
    if arr.ndim == 0 or arr.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def fixed_array(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A finite float64 array of exactly ``shape``."""
    arr = _float_array(value, name)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def bound(value, size: int, name: str) -> np.ndarray:
    """A scalar or a (size,) vector of finite non-negative numbers, as a new (size,) array."""
    arr = _float_array(value, name)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise ValueError(f"{name} must be a scalar or have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name} must be finite and non-negative, got {arr}")
    return arr


def real(value, name: str) -> float:
    """A finite real number (not a bool, not a string) as a Python float."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    try:
        out = float(value)
    except OverflowError as err:
        raise ValueError(f"{name} must be a finite number, got {value!r}") from err
    if not np.isfinite(out):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return out


def positive(value, name: str) -> float:
    """A finite number > 0."""
    out = real(value, name)
    if out <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return out


def non_negative(value, name: str) -> float:
    """A finite number >= 0."""
    out = real(value, name)
    if out < 0:
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
    return out


def positive_int(value, name: str, maximum: int | None = None) -> int:
    """An integer >= 1 (an integral float such as 2.0 is accepted), at most ``maximum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if isinstance(value, (int, np.integer)):
        ok = value >= 1
    else:
        ok = math.isfinite(value) and value == int(value) and value >= 1
    if not ok:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be at most {maximum}, got {value!r}")
    return int(value)


def period(value, name: str = "Ts") -> float:
    """A sample period or time step: a positive finite number [s]."""
    return positive(value, name)


def options(value, allowed: tuple[str, ...], name: str = "options") -> dict:
    """``None`` or a dict of reset options whose keys are among ``allowed``, as a new dict."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be a dict or None, got {type(value).__name__}")
    unknown = sorted(str(k) for k in set(value) - set(allowed))
    if unknown:
        raise ValueError(f"{name}: unknown reset options {unknown}; allowed: {list(allowed)}")
    return dict(value)


def seed(value, name: str = "seed") -> int | None:
    """``None`` or a non-negative integer (numpy integers accepted, bools not)."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be None or a non-negative integer, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be None or a non-negative integer, got {value!r}")
    return int(value)


def render_mode(value, modes: list[str], name: str = "render_mode") -> str | None:
    """``None`` or one of ``modes``."""
    if value is not None and (not isinstance(value, str) or value not in modes):
        choices = " or ".join(repr(m) for m in modes)
        raise ValueError(f"{name} must be None or {choices}, got {value!r}")
    return value


def real_array(value, name: str) -> np.ndarray:
    """``value`` as a float64 array of any shape (not checked finite); no copy if it is one.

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


def numbers_array(value, name: str) -> np.ndarray:
    """:func:`real_array` that also refuses bools anywhere in ``value`` (``True`` is no
    quantity: numpy would read it as 1)."""
    if not (isinstance(value, np.ndarray) and value.dtype.kind in "iuf") and any(
            isinstance(v, (bool, np.bool_)) for v in np.ravel(np.asarray(value, dtype=object))):
        raise ValueError(f"{name} must be an array of real numbers, not of bools, got "
                         f"{value!r:.80}")
    return real_array(value, name)


def _check_shape(arr: np.ndarray, name: str, shape: tuple) -> None:
    if arr.ndim != len(shape) or any(
        s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)
    ):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + \
            ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")


def finite_array(value, name: str, shape: tuple | None = None, *,
                 non_negative: bool = False) -> np.ndarray:
    """:func:`real_array`, finite, of ``shape`` (``None`` entries match any length; no
    ``shape``: any), and ``>= 0`` everywhere if ``non_negative``."""
    arr = real_array(value, name)
    if shape is not None:
        _check_shape(arr, name, shape)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    if non_negative and (arr < 0).any():
        raise ValueError(f"{name} must be non-negative, got {arr}")
    return arr


def square_matrix(value, name: str) -> np.ndarray:
    """A finite square matrix, as :func:`finite_array`."""
    arr = real_array(value, name)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {arr.shape}")
    return finite_array(arr, name)


def rows(value, name: str, dim: int) -> np.ndarray:
    """One vector ``(dim,)`` or a batch ``(n, dim)`` of finite numbers, as :func:`finite_array`
    (a policy's observation: one env or a vector env)."""
    arr = real_array(value, name)
    if arr.ndim not in (1, 2) or arr.shape[-1] != dim:
        raise ValueError(f"{name} must have shape ({dim},) or (n, {dim}), got {arr.shape}")
    return finite_array(arr, name)


def box(lower, upper, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``lower <= upper`` of a box: new finite (n,) arrays (any length if no ``n``)."""
    lo = finite_array(lower, "lower", (n,))
    hi = finite_array(upper, "upper", lo.shape)
    if (lo > hi).any():
        raise ValueError("lower must be <= upper elementwise")
    return lo.copy(), hi.copy()


def choice(value, allowed: tuple[str, ...], name: str) -> str:
    """``value`` if it is one of the strings ``allowed``."""
    if not isinstance(value, str) or value not in allowed:
        valid = ", ".join(repr(o) for o in allowed)
        raise ValueError(f"{name} must be one of {valid}, got {value!r:.80}")
    return value
