"""Bounded-variable least squares for few variables: the exact point selection of Sec. 4.3.

:func:`bvls` minimises ``||z0 - Z x||`` over a box ``lower <= x <= upper``; the MPC calls it
with the loss vector ``c_z(x_hat) = z0 - Z x_hat`` (eq. 37) and the set estimate (18).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.linalg import lapack

from controllers._checks import as_array, box, real_array

__all__ = ["bvls"]

_EPS = np.finfo(float).eps
_dgeqrf, _dgelsy = lapack.get_lapack_funcs(("geqrf", "gelsy"), dtype=np.float64)

# ufunc reductions called directly: ndarray.any()/np.clip go through Python wrappers that cost
# more than the arithmetic on these 6-vectors.
_any = np.logical_or.reduce
_all = np.logical_and.reduce


def _clip(x, lo, hi):
    """In-place clip of x to [lo, hi]."""
    np.maximum(x, lo, out=x)
    np.minimum(x, hi, out=x)


def _lstsq_min_norm(M, b):
    """Minimum-norm least-squares solution of ``M d = b`` (complete orthogonal factorisation).

    ``M`` has at least as many rows as columns here; LAPACK ?gelsy decides the rank by the
    column-pivoted QR with a relative threshold, which is what makes rank-deficient ``Z`` safe.
    """
    p, k = M.shape
    _, sol, _, _, info = _dgelsy(M, b, np.zeros(k, dtype=np.int32), 1e-13, 8 * (p + k) + 64)
    if info != 0:  # pragma: no cover - LAPACK argument errors only
        raise np.linalg.LinAlgError(f"dgelsy failed (info={info})")
    return sol[:k]


@functools.lru_cache(maxsize=16)
def _upper_mask(n):
    mask = np.triu(np.ones((n, n)))
    mask.setflags(write=False)
    return mask


def _compress(Z, z0):
    """``(M, v)`` with ``n + 1`` rows and ``||Z x - z0|| = ||M x - v||`` for every x.

    ``M, v`` are the columns of the triangular factor of ``[Z z0]``; fewer rows than ``n + 1``
    are zero-padded instead.
    """
    m, n = Z.shape
    aug = np.empty((max(m, n + 1), n + 1), order="F")
    aug[:m, :n] = Z
    aug[:m, n] = z0
    if m > n + 1:
        qr, _, _, info = _dgeqrf(aug, lwork=8 * (n + 1), overwrite_a=1)
        if info != 0:  # pragma: no cover
            raise np.linalg.LinAlgError(f"dgeqrf failed (info={info})")
        aug = qr[: n + 1] * _upper_mask(n + 1)
    else:
        aug[m:] = 0.0
    return aug[:, :n], aug[:, n]


def _bvls(Z, z0, lo, hi):
    """Exact minimiser of ``||z0 - Z x||`` on ``lo <= x <= hi`` (inputs already validated)."""
    M, v = _compress(Z, z0)
    x = _bvls_core(M, v, lo, hi)
    if x is None:  # pragma: no cover - cycling safety net, never seen in the tests
        x = _bvls_fallback(Z, z0, lo, hi)
    return x


def _bvls_core(M, v, lo, hi):
    """Lawson-Hanson BVLS (active set) for a small system ``min ||v - M x||``, lo <= x <= hi.

    Axes that are fixed (lo == hi) or do not enter the cost (zero column) are eliminated first;
    the latter are put at the box centre.  Sub-problems are solved on the masked matrix
    ``M diag(free)``, whose minimum-norm solution is zero on the bound variables: this avoids
    re-indexing, and numpy-call count (not flops) is what costs for n ~ 6.  Returns None if
    the iteration cap is hit.
    """
    x = 0.5 * (lo + hi)
    colnorm = np.sqrt(np.einsum("ij,ij->j", M, M))
    var = (hi > lo) & (colnorm > 0)
    if _all(var):
        idx = None
    else:
        if not _any(var):
            return x
        v = v - np.dot(M[:, ~var], x[~var])
        idx = np.flatnonzero(var)
        M = M[:, idx]
        colnorm = colnorm[idx]
        lo = lo[idx]
        hi = hi[idx]
        x_full = x
        x = x[idx]
    # Unconstrained minimum-norm step from the centre: if it is feasible we are done, and for a
    # rank-deficient M it picks, among the minimisers, one close to the centre (eq. 19).
    s = x + _lstsq_min_norm(M, v - np.dot(M, x))
    at_lo = s < lo
    at_hi = s > hi
    if _any(at_lo) or _any(at_hi):
        s = _active_set(M, v, lo, hi, colnorm, s, at_lo, at_hi)
        if s is None:
            return None
    if idx is None:
        return s
    x_full[idx] = s
    return x_full


def _active_set(M, v, lo, hi, colnorm, s, at_lo, at_hi):
    """Lawson-Hanson iterations from the clipped unconstrained solution ``s``."""
    k = M.shape[1]
    _clip(s, lo, hi)  # bound variables sit exactly on their bounds
    free = ~(at_lo | at_hi)
    # Optimality tolerance of gradient entry j: the round-off level of M_j^T (v - M s).
    scale = float(np.sqrt(np.dot(v, v))) + float(np.dot(colnorm, np.maximum(-lo, hi)))
    tol = (64.0 * _EPS * scale) * colnorm
    stuck = np.zeros(k, dtype=bool)
    any_stuck = False
    just_freed = -1
    solves = 0
    max_solves = 10 * k + 20
    while True:
        # ---- inner loop: optimise the free variables, the bound ones held fixed
        while _any(free):
            solves += 1
            if solves > max_solves:
                return None
            d = _lstsq_min_norm(M * free, v - np.dot(M, s))
            d *= free
            trial = s + d
            out = (trial < lo) | (trial > hi)
            if not _any(out):
                s = trial
                if any_stuck:
                    stuck[:] = False
                    any_stuck = False
                break
            # Only coordinates that end outside can block a step of length <= 1.
            steps = np.divide(np.where(d > 0, hi - s, lo - s), d, out=np.full(k, np.inf),
                              where=out)
            i = int(steps.argmin())
            alpha = min(max(float(steps[i]), 0.0), 1.0)
            if alpha == 0.0 and i == just_freed:
                # The variable just released leaves through its own bound at once: its
                # multiplier was round-off.  Pin it back and skip it until progress.
                free[i] = False
                at_lo[i] = d[i] < 0
                at_hi[i] = d[i] > 0
                stuck[i] = True
                any_stuck = True
                break
            if alpha > 0.0 and any_stuck:
                stuck[:] = False
                any_stuck = False
            s = s + alpha * d
            s[i] = hi[i] if d[i] > 0 else lo[i]
            _clip(s, lo, hi)
            # Whatever now sits on a bound (the blocking variable, ties) becomes bound.
            at_lo = s <= lo
            at_hi = s >= hi
            free = ~(at_lo | at_hi)
            just_freed = -1
        just_freed = -1
        # ---- optimality (KKT) test of the bound variables
        w = np.dot(v - np.dot(M, s), M)  # minus the gradient
        gain = np.where(at_lo, w, -w)
        np.copyto(gain, -np.inf, where=free | stuck)
        j = int(gain.argmax())
        if not gain[j] > tol[j]:
            return s
        at_lo[j] = False
        at_hi[j] = False
        free[j] = True
        just_freed = j


def _bvls_fallback(Z, z0, lo, hi):  # pragma: no cover - safety net for cycling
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
    sub-problem is a rank-revealing minimum-norm least-squares solve, so degenerate boxes
    (``lower == upper`` on some axes) and rank-deficient ``Z`` are handled.  The result
    agrees with ``scipy.optimize.lsq_linear(Z, z0, bounds=(lower, upper), method="bvls")``
    in cost; when the minimiser is not unique a point near the box centre is preferred.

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
    Z = real_array("Z", Z)
    if Z.ndim != 2:
        raise ValueError(f"Z must be 2-D (m, n), got shape {Z.shape}")
    Z = as_array("Z", Z, Z.shape)
    m, n = Z.shape
    z0 = as_array("z0", z0, (m,))
    lo, hi = box(lower, upper, n)
    return _bvls(Z, z0, lo, hi)
