"""Bounded-variable least squares for few variables: the exact point selection of Sec. 4.3.

:func:`bvls` minimises ``||z0 - Z x||`` over a box ``lower <= x <= upper``; the MPC calls it
with the loss vector ``c_z(x_hat) = z0 - Z x_hat`` (eq. 37) and the set estimate (18).  The
algorithm is the compiled :func:`controllers.kernels.bvls_box` (the same code the compiled MPC
step runs); this module validates the arguments and keeps a scipy safety net.
"""

from __future__ import annotations

import numpy as np

from controllers import kernels
from pkm_env.validation import box, finite_array

__all__ = ["bvls", "bvls_unchecked", "bvls_fallback"]


def bvls_unchecked(Z, z0, lo, hi):
    """:func:`bvls` for callers that have validated ``Z``, ``z0`` and the box ``lo <= hi``.

    The compiled active set, with :func:`bvls_fallback` when it hits its iteration cap.
    """
    f64 = np.float64
    x, ok = kernels.bvls_box(np.ascontiguousarray(Z, f64), np.ascontiguousarray(z0, f64),
                             np.ascontiguousarray(lo, f64), np.ascontiguousarray(hi, f64), True)
    if not ok:  # pragma: no cover - cycling safety net (iteration cap), never seen in the tests
        x = bvls_fallback(Z, z0, lo, hi)
    return x


def bvls_fallback(Z, z0, lo, hi):  # pragma: no cover - safety net for cycling
    """``scipy.optimize.lsq_linear``'s BVLS on the free axes: the safety net of the compiled
    active set (validated inputs; axes with ``lo == hi`` fixed)."""
    from scipy.optimize import lsq_linear

    fixed = lo == hi
    x = 0.5 * (lo + hi)
    if fixed.all():
        return x
    keep = ~fixed
    res = lsq_linear(Z[:, keep], z0 - np.dot(Z[:, fixed], x[fixed]),
                     bounds=(lo[keep], hi[keep]), method="bvls")
    x[keep] = np.clip(res.x, lo[keep], hi[keep])
    return x


def bvls(Z, z0, lower, upper):
    """Bounded-variable least squares: ``argmin ||z0 - Z x||`` s.t. ``lower <= x <= upper``.

    An exact active-set method (Lawson & Hanson, 1995, ch. 23) specialised to few variables:
    the problem is first compressed to ``n + 1`` rows by a QR of ``[Z z0]``, and every
    sub-problem is a least-squares solve, in minimum norm when it is rank deficient, so
    degenerate boxes (``lower == upper`` on some axes) and rank-deficient ``Z`` are handled.
    The result agrees with ``scipy.optimize.lsq_linear(Z, z0, bounds=(lower, upper),
    method="bvls")`` in cost; when the minimiser is not unique a point near the box centre is
    preferred.

    Parameters
    ----------
    Z : array_like, shape (m, n)
    z0 : array_like, shape (m,)
    lower, upper : array_like, shape (n,)
        Box bounds, ``lower <= upper``.

    Returns
    -------
    x : ndarray, shape (n,)
    """
    Z = finite_array(Z, "Z", (None, None))
    m, n = Z.shape
    z0 = finite_array(z0, "z0", (m,))
    lo, hi = box(lower, upper, n)
    return bvls_unchecked(Z, z0, lo, hi)
