"""Order reduction of a constrained zonotope (Scott et al., Automatica 69, 2016), compiled.

``Z = {c + G xi : |xi| <= 1, A xi = b}`` (:mod:`controllers.zonotope`) is reduced to at most
``m`` generators and ``p`` constraints by :func:`reduce`, in three steps, each exact or an
outer approximation (the set never loses a point):

1. *rescaling* (exact): interval propagation of ``A xi = b`` over ``xi in [-1, 1]`` bounds
   each ``xi_j`` by the range the constraints imply, and ``xi_j`` is rescaled to it;
2. *constraint elimination* (their section 4.2): the variable of least estimated Hausdorff
   error (their eq. A.8, in closed form) is solved for from one row and substituted, dropping
   its bound; the error is zero, and the elimination exact, when the implied range of the
   variable lies in [-1, 1] (after step 1 every variable the propagation tightened);
3. *generator reduction* of the lifted zonotope ``[G; A]`` by Girard's method (their section
   4.3): the generators of smallest ``||g||_1 - ||g||_inf`` are replaced by their interval
   hull, one axis-aligned generator per row.

The state rows are weighed by the set's extent (``scale``) in steps 2 and 3, so that pose (m)
and velocity (m/s) errors are compared relative to the set, not in mixed units.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers.zonotope_hull import GUARD

__all__ = ["reduce", "normalise_rows"]

_MIN_PIVOT_RATIO = 1e-2  # elimination pivot at least this fraction of its row's max


@njit(cache=True)
def _row_extent(A, i):  # pragma: no cover - compiled
    """``(max_j |A[i, j]|, sum_j |A[i, j]|)`` of row ``i``."""
    s = 0.0
    t = 0.0
    for j in range(A.shape[1]):
        s = max(s, abs(A[i, j]))
        t += abs(A[i, j])
    return s, t


@njit(cache=True)
def normalise_rows(A, b):  # pragma: no cover - compiled
    """Rows scaled to unit max; numerically zero rows dropped (an outer approximation) unless
    they prove the set empty.  Returns ``(empty, A, b)``."""
    p, m = A.shape
    keep = np.ones(p, dtype=np.bool_)
    for i in range(p):
        s, t = _row_extent(A, i)
        if s <= 1e-12:
            if abs(b[i]) > t * (1.0 + GUARD) + 1e-12:
                return True, A, b
            keep[i] = False
            continue
        for j in range(m):
            A[i, j] /= s
        b[i] /= s
    if keep.all():
        return False, A, b
    return False, A[keep].copy(), b[keep].copy()


@njit(cache=True)
def _drop_columns(G, A, keep):  # pragma: no cover - compiled
    if keep.all():
        return G, A
    return G[:, keep].copy(), A[:, keep].copy()


@njit(cache=True)
def _tighten(c, G, A, b, sweeps):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Interval propagation of ``A xi = b`` on ``xi in [-1, 1]`` and rescaling of every
    variable to its implied range (exact: the range is implied), then removal of fixed and
    zero variables.  Returns ``(empty, c, G, A, b)``; works on copies."""
    n, m = G.shape
    p = A.shape[0]
    c = c.copy()
    G = G.copy()
    A = A.copy()
    b = b.copy()
    lo = -np.ones(m)
    hi = np.ones(m)
    for _ in range(sweeps):
        changed = False
        for i in range(p):
            slo = 0.0
            shi = 0.0
            mag = abs(b[i])
            for k in range(m):
                a = A[i, k]
                if a >= 0.0:
                    slo += a * lo[k]
                    shi += a * hi[k]
                else:
                    slo += a * hi[k]
                    shi += a * lo[k]
                mag += abs(a) * max(abs(lo[k]), abs(hi[k]))
            guard = GUARD * mag
            for j in range(m):
                a = A[i, j]
                if a == 0.0:
                    continue
                if a > 0.0:
                    rlo = slo - a * lo[j]
                    rhi = shi - a * hi[j]
                else:
                    rlo = slo - a * hi[j]
                    rhi = shi - a * lo[j]
                # a xi_j in [b - rhi, b - rlo]
                nlo = b[i] - rhi - guard
                nhi = b[i] - rlo + guard
                if a > 0.0:
                    qlo = nlo / a
                    qhi = nhi / a
                else:
                    qlo = nhi / a
                    qhi = nlo / a
                qlo -= GUARD * abs(qlo)
                qhi += GUARD * abs(qhi)
                if qlo > lo[j] + 1e-12:
                    lo[j] = qlo
                    changed = True
                if qhi < hi[j] - 1e-12:
                    hi[j] = qhi
                    changed = True
                if lo[j] > hi[j]:
                    if lo[j] > hi[j] + 1e-9:
                        return True, c, G, A, b
                    mid = 0.5 * (lo[j] + hi[j])
                    lo[j] = mid
                    hi[j] = mid
        if not changed:
            break
    keep = np.ones(m, dtype=np.bool_)
    for j in range(m):
        mid = 0.5 * (lo[j] + hi[j])
        half = 0.5 * (hi[j] - lo[j])
        if mid != 0.0:
            for k in range(n):
                c[k] += G[k, j] * mid
            for i in range(p):
                b[i] -= A[i, j] * mid
        if half != 1.0:
            for k in range(n):
                G[k, j] *= half
            for i in range(p):
                A[i, j] *= half
        nz = False
        for k in range(n):
            if G[k, j] != 0.0:
                nz = True
        for i in range(p):
            if A[i, j] != 0.0:
                nz = True
        keep[j] = nz
    G, A = _drop_columns(G, A, keep)
    empty, A, b = normalise_rows(A, b)
    return empty, c, G, A, b


@njit(cache=True)
def _excess(A, b):  # pragma: no cover - compiled
    """Per variable: ``max(0, max |R_j| - 1)`` with ``R_j`` the range of ``xi_j`` implied by
    the constraint rows with every other variable in [-1, 1] (0: ``|xi_j| <= 1`` is implied,
    so dropping it is exact; inf: ``xi_j`` is in no row), and the row of its largest
    coefficient (the elimination pivot)."""
    p, m = A.shape
    lo = np.full(m, -np.inf)
    hi = np.full(m, np.inf)
    piv_row = np.full(m, -1)
    piv_abs = np.zeros(m)
    for i in range(p):
        amax, tot = _row_extent(A, i)
        for j in range(m):
            a = abs(A[i, j])
            if a == 0.0:
                continue
            half = (tot - a) / a
            mid = b[i] / A[i, j]
            lo[j] = max(lo[j], mid - half)
            hi[j] = min(hi[j], mid + half)
            if a >= _MIN_PIVOT_RATIO * amax and a > piv_abs[j]:
                piv_abs[j] = a
                piv_row[j] = i
    r = np.empty(m)
    for j in range(m):
        r[j] = max(0.0, max(abs(lo[j]), abs(hi[j])) - 1.0)
    return r, piv_row


@njit(cache=True)
def _cholesky(K):  # pragma: no cover - compiled
    """Lower Cholesky factor of a small symmetric positive definite matrix (in a copy); a
    non-positive pivot is replaced by a tiny one (the callers add ridges)."""
    n = K.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = K[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(s) if s > 1e-300 else 1e-150
            else:
                L[i, j] = s / L[j, j]
    return L


@njit(cache=True)
def _forward(L, X):  # pragma: no cover - compiled
    """``L^-1 X`` for lower-triangular ``L`` (n, n) and ``X`` (n, k)."""
    n, k = X.shape
    Y = np.empty((n, k))
    for c in range(k):
        for i in range(n):
            s = X[i, c]
            for t in range(i):
                s -= L[i, t] * Y[t, c]
            Y[i, c] = s / L[i, i]
    return Y


@njit(cache=True)
def _hausdorff(Gw, A, r, piv_row):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Scott et al.'s estimate of the Hausdorff error of dropping ``|xi_j| <= 1``:
    ``min ||Gw x||^2 + ||x||^2`` s.t. ``A x = 0``, ``x_j = r_j`` (their eq. A.8), in closed
    form ``r_j^2 / q_j`` with ``q = diag(M^-1 - M^-1 A^T (A M^-1 A^T)^-1 A M^-1)``,
    ``M = I + Gw^T Gw``; by Woodbury, with ``V = L^-1 Gw`` (``L L^T = I + Gw Gw^T``),
    ``M^-1 = I - V^T V``, ``P = M^-1 A^T = A^T - V^T (V A^T)`` and
    ``A M^-1 A^T = A A^T - (V A^T)^T (V A^T)``: O(m (n^2 + n p + p^2)) work."""
    n, m = Gw.shape
    p = A.shape[0]
    K = np.eye(n)
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for k in range(m):
                s += Gw[i, k] * Gw[j, k]
            K[i, j] += s
            if j != i:
                K[j, i] = K[i, j]
    V = _forward(_cholesky(K), Gw)  # (n, m)
    W = np.zeros((n, p))  # V A^T
    for i in range(n):
        for t in range(p):
            s = 0.0
            for k in range(m):
                s += V[i, k] * A[t, k]
            W[i, t] = s
    PT = np.empty((p, m))  # P^T = A - W^T V
    for t in range(p):
        for k in range(m):
            s = A[t, k]
            for i in range(n):
                s -= W[i, t] * V[i, k]
            PT[t, k] = s
    S = np.empty((p, p))
    tr = 0.0
    for t in range(p):
        for u in range(t + 1):
            s = 0.0
            for k in range(m):
                s += A[t, k] * PT[u, k]
            S[t, u] = s
            S[u, t] = s
        tr += S[t, t]
    for t in range(p):
        S[t, t] += 1e-12 * tr / p + 1e-300  # dependent rows: a tiny ridge
    Zs = _forward(_cholesky(S), PT)  # (p, m)
    H = np.empty(m)
    for j in range(m):
        if piv_row[j] < 0:
            H[j] = np.inf
            continue
        if r[j] == 0.0:
            H[j] = 0.0
            continue
        minv = 1.0
        for i in range(n):
            minv -= V[i, j] * V[i, j]
        q = minv
        for t in range(p):
            q -= Zs[t, j] * Zs[t, j]
        H[j] = r[j] * r[j] / q if q > 1e-12 * minv else np.inf
    return H


@njit(cache=True)
def _eliminate(c, G, A, b, p_target, scale):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Constraint elimination (Scott et al. 2016, section 4.2) down to ``p_target`` rows.

    Each round eliminates the variable of least estimated Hausdorff error
    (:func:`_hausdorff`, with ``G`` rows divided by ``scale``; zero when the constraints
    imply ``|xi_j| <= 1``, i.e. its implied range is within [-1, 1]): the row of its largest
    coefficient is solved for it and substituted, and its bound is dropped.  Expects
    rescaled variables (:func:`_tighten`)."""
    n = G.shape[0]
    while A.shape[0] > p_target:
        m = G.shape[1]
        p = A.shape[0]
        r, piv_row = _excess(A, b)
        Gw = np.empty((n, m))
        for k in range(n):
            for j in range(m):
                Gw[k, j] = G[k, j] / scale[k]
        H = _hausdorff(Gw, A, r, piv_row)
        bj = -1
        best = np.inf
        for j in range(m):
            if piv_row[j] >= 0 and (bj < 0 or H[j] < best):
                best = H[j]
                bj = j
        if bj < 0:  # no usable pivot: drop the last row (an outer approximation)
            A = A[: p - 1].copy()
            b = b[: p - 1].copy()
            continue
        bi = piv_row[bj]
        piv = A[bi, bj]
        gcol = G[:, bj].copy() / piv
        acol = A[:, bj].copy() / piv
        row = A[bi].copy()
        rb = b[bi]
        c = c.copy()
        G = G.copy()
        A = A.copy()
        b = b.copy()
        for k in range(n):
            c[k] += gcol[k] * rb
            for j in range(m):
                G[k, j] -= gcol[k] * row[j]
        for i in range(p):
            b[i] -= acol[i] * rb
            for j in range(m):
                A[i, j] -= acol[i] * row[j]
        keep_c = np.ones(m, dtype=np.bool_)
        keep_c[bj] = False
        keep_r = np.ones(p, dtype=np.bool_)
        keep_r[bi] = False
        G = G[:, keep_c].copy()
        A = A[keep_r][:, keep_c].copy()
        b = b[keep_r].copy()
        empty, A, b = normalise_rows(A, b)
        if empty:  # cannot happen for a non-empty set; the caller re-checks emptiness
            return c, G, A, b
    return c, G, A, b


@njit(cache=True)
def _girard(G, A, m_target, scale):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Girard's reduction of the lifted zonotope ``[G; A]`` to at most ``m_target`` columns:
    the generators with the smallest ``||g||_1 - ||g||_inf`` (rows weighted by the extent of
    the set and of the constraints) are replaced by their interval hull (one axis-aligned
    generator per non-zero row).  Needs ``m_target >= nx + p``."""
    n, m = G.shape
    p = A.shape[0]
    if m <= m_target:
        return G, A
    q = n + p
    wq = np.empty(q)
    for k in range(n):
        wq[k] = 1.0 / scale[k]
    for i in range(p):
        s = 0.0
        for j in range(m):
            s += abs(A[i, j])
        wq[n + i] = 1.0 / s if s > 0.0 else 0.0
    score = np.empty(m)
    for j in range(m):
        s1 = 0.0
        smax = 0.0
        for k in range(n):
            v = abs(G[k, j]) * wq[k]
            s1 += v
            smax = max(smax, v)
        for i in range(p):
            v = abs(A[i, j]) * wq[n + i]
            s1 += v
            smax = max(smax, v)
        score[j] = s1 - smax
    order = np.argsort(score)
    acc = np.zeros(q)
    nnz = 0
    s_box = 0
    for s in range(1, m + 1):
        j = order[s - 1]
        for k in range(n):
            v = abs(G[k, j])
            if v > 0.0 and acc[k] == 0.0:
                nnz += 1
            acc[k] += v
        for i in range(p):
            v = abs(A[i, j])
            if v > 0.0 and acc[n + i] == 0.0:
                nnz += 1
            acc[n + i] += v
        if (m - s) + nnz <= m_target:
            s_box = s
            break
    boxed = np.zeros(m, dtype=np.bool_)
    for s in range(s_box):
        boxed[order[s]] = True
    keep = m - s_box
    Gn = np.zeros((n, keep + nnz))
    An = np.zeros((p, keep + nnz))
    col = 0
    for j in range(m):
        if not boxed[j]:
            Gn[:, col] = G[:, j]
            An[:, col] = A[:, j]
            col += 1
    for k in range(n):
        if acc[k] > 0.0:
            Gn[k, col] = acc[k] * (1.0 + GUARD)
            col += 1
    for i in range(p):
        if acc[n + i] > 0.0:
            An[i, col] = acc[n + i] * (1.0 + GUARD)
            col += 1
    return Gn, An


@njit(cache=True)
def reduce(c, G, A, b, m_target, p_target, scale):  # pragma: no cover - compiled
    """Tighten, eliminate constraints to ``p_target``, reduce generators to ``m_target``;
    ``scale`` (nx,), positive, is the extent per state axis that weighs the choices.
    Returns ``(empty, c, G, A, b)``; an outer approximation of the input set."""
    empty, c, G, A, b = _tighten(c, G, A, b, 2)
    if empty:
        return True, c, G, A, b
    if A.shape[0] > p_target:
        c, G, A, b = _eliminate(c, G, A, b, p_target, scale)
    G, A = _girard(G, A, m_target, scale)
    return False, c, G, A, b
