"""Compiled (numba) bounded-variable least squares: ``argmin ||z0 - Z x||`` on a box.

Lawson & Hanson's BVLS (1995, ch. 23) on the problem compressed by a Householder QR; the exact
point selection of the MPC (eq. 18, 28) and :func:`controllers.bvls.bvls` run it.  How it
works: ``docs/kernels.md``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["bvls_box", "residual"]

_EPS = np.finfo(np.float64).eps


# ---------------------------------------------------------------------------- small LS
@njit(cache=True)
def _householder_r(M):  # pragma: no cover - compiled
    """In-place Householder QR of M (p, k), p >= k: upper triangle = R; returns nothing.

    Columns beyond the first ``min(p, k)`` (e.g. an appended right-hand side) are transformed
    too, so ``[A b] -> [R Q^T b]``.
    """
    p, k = M.shape
    steps = min(p - 1, k)
    for j in range(steps):
        norm = 0.0
        for i in range(j, p):
            norm += M[i, j] * M[i, j]
        norm = math.sqrt(norm)
        if norm == 0.0:
            continue
        alpha = -norm if M[j, j] >= 0.0 else norm
        v0 = M[j, j] - alpha
        # v = [v0, M[j+1:, j]], H = I - 2 v v^T / (v^T v); v^T v = 2 norm (norm + |M_jj|)
        vtv = v0 * v0
        for i in range(j + 1, p):
            vtv += M[i, j] * M[i, j]
        for c in range(j + 1, k):
            s = v0 * M[j, c]
            for i in range(j + 1, p):
                s += M[i, j] * M[i, c]
            f = 2.0 * s / vtv
            M[j, c] -= f * v0
            for i in range(j + 1, p):
                M[i, c] -= f * M[i, j]
        M[j, j] = alpha
        for i in range(j + 1, p):
            M[i, j] = 0.0


@njit(cache=True)
def _gather(M, rhs, free, nf):  # pragma: no cover - compiled
    """``[M[:, free] rhs]`` (p, nf + 1)."""
    p, k = M.shape
    W = np.empty((p, nf + 1))
    c = 0
    for j in range(k):
        if free[j]:
            for i in range(p):
                W[i, c] = M[i, j]
            c += 1
    for i in range(p):
        W[i, nf] = rhs[i]
    return W


@njit(cache=True)
def _lstsq_free(M, rhs, free, min_norm):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Least squares ``min ||rhs - M[:, free] d||``; returns (d (k,) zero off ``free``, ok).

    Householder QR; a rank-deficient ``M[:, free]`` (a diagonal of R below 1e-12 of the
    largest) gives ``ok = False``, or with ``min_norm`` the minimum-norm solution (SVD, relative
    threshold 1e-13), which is what makes degenerate problems safe (eq. 19).
    """
    p, k = M.shape
    nf = 0
    for j in range(k):
        if free[j]:
            nf += 1
    d = np.zeros(k)
    if nf == 0:
        return d, True
    W = _gather(M, rhs, free, nf)
    full_rank = p >= nf
    if full_rank:
        _householder_r(W)
        rmax = 0.0
        for j in range(nf):
            rmax = max(rmax, abs(W[j, j]))
        for j in range(nf):
            if not abs(W[j, j]) > 1e-12 * rmax:
                full_rank = False
    if full_rank:
        sol = np.empty(nf)
        for j in range(nf - 1, -1, -1):
            s = W[j, nf]
            for c2 in range(j + 1, nf):
                s -= W[j, c2] * sol[c2]
            sol[j] = s / W[j, j]
    elif min_norm:
        W = _gather(M, rhs, free, nf)  # the QR above overwrote it
        sol = np.linalg.lstsq(W[:, :nf].copy(), W[:, nf].copy(), rcond=1e-13)[0]
    else:
        return d, False
    c = 0
    for j in range(k):
        if free[j]:
            d[j] = sol[c]
            c += 1
    return d, True


# ---------------------------------------------------------------------------- BVLS
@njit(cache=True)
def bvls_box(Z, z0, lo, hi, min_norm=False):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``argmin ||z0 - Z x||`` on ``lo <= x <= hi``; returns ``(x, ok)``.

    Lawson-Hanson BVLS (active set, Lawson & Hanson 1995, ch. 23) on the problem compressed to
    ``n + 1`` rows by a QR of ``[Z z0]``.  Axes that are fixed (``lo == hi``) or do not enter
    the cost (zero column) are eliminated first, the latter put at the box centre; the
    unconstrained step is taken from the centre, so that for a rank-deficient ``Z`` a minimiser
    close to the centre is picked (eq. 19).  ``ok`` is False if the iteration cap is hit, or,
    without ``min_norm``, if a sub-problem is rank deficient (then ``x`` is the centre and the
    caller must fall back); with ``min_norm`` rank-deficient sub-problems are solved in
    minimum norm.  :func:`controllers.bvls.bvls` is the validated entry point.
    """
    m, n = Z.shape
    x_full = 0.5 * (lo + hi)
    # Compress to n + 1 rows: R of [Z z0].
    p = max(m, n + 1)
    aug = np.zeros((p, n + 1))
    for i in range(m):
        for j in range(n):
            aug[i, j] = Z[i, j]
        aug[i, n] = z0[i]
    _householder_r(aug)
    colnorm_all = np.empty(n)
    for j in range(n):
        s = 0.0
        for i in range(m):
            s += Z[i, j] * Z[i, j]
        colnorm_all[j] = math.sqrt(s)
    nv = 0
    for j in range(n):
        if hi[j] > lo[j] and colnorm_all[j] > 0.0:
            nv += 1
    if nv == 0:
        return x_full, True
    idx = np.empty(nv, dtype=np.int64)
    c = 0
    for j in range(n):
        if hi[j] > lo[j] and colnorm_all[j] > 0.0:
            idx[c] = j
            c += 1
    q = n + 1
    M = np.empty((q, nv))
    v = np.empty(q)
    for i in range(q):
        s = aug[i, n]
        for j in range(n):
            if not (hi[j] > lo[j] and colnorm_all[j] > 0.0):
                s -= aug[i, j] * x_full[j]
        v[i] = s
        for c in range(nv):
            M[i, c] = aug[i, idx[c]]
    lo_v = np.empty(nv)
    hi_v = np.empty(nv)
    colnorm = np.empty(nv)
    x = np.empty(nv)
    for c in range(nv):
        lo_v[c] = lo[idx[c]]
        hi_v[c] = hi[idx[c]]
        colnorm[c] = colnorm_all[idx[c]]
        x[c] = x_full[idx[c]]
    # Unconstrained step from the centre.
    res = residual(M, v, x)
    allfree = np.ones(nv, dtype=np.bool_)
    d, ok = _lstsq_free(M, res, allfree, min_norm)
    if not ok:
        return x_full, False
    s = x + d
    at_lo = s < lo_v
    at_hi = s > hi_v
    if at_lo.any() or at_hi.any():
        s, ok = _active_set(M, v, lo_v, hi_v, colnorm, s, at_lo, at_hi, min_norm)
        if not ok:
            return x_full, False
    for c in range(nv):
        x_full[idx[c]] = s[c]
    return x_full, True


@njit(cache=True)
def residual(M, v, s):  # pragma: no cover - compiled
    q, k = M.shape
    out = np.empty(q)
    for i in range(q):
        acc = v[i]
        for j in range(k):
            acc -= M[i, j] * s[j]
        out[i] = acc
    return out


@njit(cache=True)
def _active_set(M, v, lo, hi, colnorm, s, at_lo, at_hi,  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
                min_norm):  # pragma: no cover - compiled
    """Lawson-Hanson iterations from the unconstrained solution ``s`` (clipped here)."""
    k = M.shape[1]
    for j in range(k):  # bound variables sit exactly on their bounds
        s[j] = min(max(s[j], lo[j]), hi[j])
    free = ~(at_lo | at_hi)
    # Optimality tolerance of gradient entry j: the round-off level of M_j^T (v - M s).
    vnorm = 0.0
    for i in range(v.shape[0]):
        vnorm += v[i] * v[i]
    scale = math.sqrt(vnorm)
    for j in range(k):
        scale += colnorm[j] * max(-lo[j], hi[j])
    tol = (64.0 * _EPS * scale) * colnorm
    stuck = np.zeros(k, dtype=np.bool_)
    any_stuck = False
    just_freed = -1
    solves = 0
    max_solves = 10 * k + 20
    while True:
        # ---- inner loop: optimise the free variables, the bound ones held fixed
        while free.any():
            solves += 1
            if solves > max_solves:
                return s, False
            d, ok = _lstsq_free(M, residual(M, v, s), free, min_norm)
            if not ok:
                return s, False
            trial = s + d
            out = (trial < lo) | (trial > hi)
            if not out.any():
                s = trial
                if any_stuck:
                    stuck[:] = False
                    any_stuck = False
                break
            # Only coordinates that end outside can block a step of length <= 1.
            i = 0
            best = np.inf
            for j in range(k):
                if out[j]:
                    step = ((hi[j] - s[j]) if d[j] > 0 else (lo[j] - s[j])) / d[j]
                    if step < best:
                        best = step
                        i = j
            alpha = min(max(best, 0.0), 1.0)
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
            for j in range(k):
                s[j] = min(max(s[j], lo[j]), hi[j])
            # Whatever now sits on a bound (the blocking variable, ties) becomes bound.
            at_lo = s <= lo
            at_hi = s >= hi
            free = ~(at_lo | at_hi)
            just_freed = -1
        just_freed = -1
        # ---- optimality (KKT) test of the bound variables
        r = residual(M, v, s)
        j_best = -1
        g_best = -np.inf
        for j in range(k):
            if free[j] or stuck[j]:
                continue
            w = 0.0
            for i2 in range(M.shape[0]):
                w += r[i2] * M[i2, j]
            gain = w if at_lo[j] else -w
            if gain > g_best:
                g_best = gain
                j_best = j
        if j_best < 0 or not g_best > tol[j_best]:
            return s, True
        at_lo[j_best] = False
        at_hi[j_best] = False
        free[j_best] = True
        just_freed = j_best
