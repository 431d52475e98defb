"""Interval hull of a constrained zonotope by linear programming, compiled.

For ``Z = {c + G xi : |xi| <= 1, A xi = b}`` (:mod:`controllers.zonotope`) each face of the
interval hull is one LP, ``min / max G[k] xi`` s.t. ``A xi = b``, ``-1 <= xi <= 1``; the 2 nx
LPs share their constraints and are solved by one warm-started bounded dual simplex
(:func:`hull`).  Boxed variables make every basis dual feasible, so there is no phase one and
any basis warm-starts the next LP; an infeasible ``A xi = b`` shows up as a dual ray (Farkas
certificate checked).  Soundness does not rest on the simplex: every face is evaluated by
weak duality from the final dual vector ``y``,

    min {g.xi : A xi = b, |xi| <= 1}  >=  b.y - ||g - A^T y||_1     for every y,

minus a rounding guard, so the box contains the set even if the simplex stopped early, and is
the exact hull at its optimum (tests: equal to scipy's HiGHS to 1e-7 of the row scale).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["GUARD", "hull"]

_EPS = np.finfo(float).eps
#: Relative outward-rounding guard of the constrained-zonotope code.  Each filter step is a
#: few hundred floating-point operations on magnitudes below ``|c| + |G| 1`` (elimination
#: pivots are at least 1/100 of their row's largest entry, so intermediate terms grow at most
#: 100-fold); 1024 eps of those magnitudes covers the accumulated round-off and is ~1e-13 of
#: the noise bounds of this task.
GUARD = 1024.0 * _EPS
_PIVOT_TOL = 1e-9  # smallest pivot-row entry (rows of A are scaled to unit max)
_PRIMAL_TOL = 1e-9  # basic-variable bound violation accepted (xi units)
_DUAL_TOL = 1e-12  # Harris ratio-test tolerance (cost scaled to unit max)
_PERTURB = 1e-10  # cost perturbation against dual degeneracy (cost scaled to unit max)
# Outcomes of one LP.
_LP_OPTIMAL, _LP_CAP, _LP_EMPTY = 0, 1, 2


@njit(cache=True)
def _basic_values(A, b, Binv, basis, isbasic, xs):  # pragma: no cover - compiled
    p, m = A.shape
    rhs = b.copy()
    for j in range(m):
        if not isbasic[j] and xs[j] != 0.0:
            for i in range(p):
                rhs[i] -= A[i, j] * xs[j]
    xB = np.zeros(p)
    for k in range(p):
        s = 0.0
        for i in range(p):
            s += Binv[k, i] * rhs[i]
        xB[k] = s
    return xB


@njit(cache=True)
def _dual_vector(cost, Binv, basis, m):  # pragma: no cover - compiled
    p = Binv.shape[0]
    y = np.zeros(p)
    for k in range(p):
        j = basis[k]
        if j < m and cost[j] != 0.0:
            for i in range(p):
                y[i] += cost[j] * Binv[k, i]
    return y


@njit(cache=True)
def _dual_bound(A, b, cost, y):  # pragma: no cover - compiled
    """Weak duality: ``min {cost.xi : A xi = b, |xi| <= 1} >= b.y - ||cost - A^T y||_1`` for
    every ``y``, minus a rounding guard."""
    p, m = A.shape
    s = 0.0
    mag = 0.0
    for i in range(p):
        s += b[i] * y[i]
        mag += abs(b[i] * y[i])
    for j in range(m):
        d = cost[j]
        dm = abs(cost[j])
        for i in range(p):
            d -= A[i, j] * y[i]
            dm += abs(A[i, j] * y[i])
        s -= abs(d)
        mag += dm
    return s - GUARD * mag


@njit(cache=True, inline="always")
def _eligible(x, a, below):  # pragma: no cover - compiled
    """Whether a non-basic variable at its bound ``x`` (sign) may enter with pivot ``a``."""
    if below:
        return (x < 0.0 and a < -_PIVOT_TOL) or (x > 0.0 and a > _PIVOT_TOL)
    return (x < 0.0 and a > _PIVOT_TOL) or (x > 0.0 and a < -_PIVOT_TOL)


@njit(cache=True)
def _dual_simplex(A, b, cost, basis, isbasic, Binv, xs, maxit):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``min cost.xi`` s.t. ``A xi = b``, ``-1 <= xi <= 1`` by the bounded dual simplex.

    Columns ``m .. m+p-1`` are artificial unit columns fixed at 0 (the start basis; they make
    any ``A`` full row rank).  Boxed variables make every basis dual feasible (non-basic
    variables sit at the bound their reduced cost prefers), so the method warm-starts from
    any ``basis``/``Binv`` (updated in place) without a phase one.  Returns ``(status,
    bound)``: the bound is :func:`_dual_bound` of the final dual vector (a valid lower bound
    whatever the status), ``status`` ``_LP_OPTIMAL``, ``_LP_CAP`` (iteration cap or a tiny
    pivot) or ``_LP_EMPTY`` (a Farkas ray proves the constraints infeasible)."""
    p, m = A.shape
    # Deterministic cost perturbation against dual degeneracy (many zero reduced costs:
    # generators absent from the objective row), which makes the ratio test stall.  The
    # returned bound is evaluated with the unperturbed cost, so it stays valid.
    true_cost = cost
    cost = cost.copy()
    for j in range(m):
        delta = _PERTURB * (0.5 + ((j * 0.6180339887498949) % 1.0))
        cost[j] += delta if cost[j] >= 0.0 else -delta
    y = _dual_vector(cost, Binv, basis, m)
    d = np.zeros(m)
    for j in range(m):
        if isbasic[j]:
            continue
        s = cost[j]
        for i in range(p):
            s -= A[i, j] * y[i]
        d[j] = s
        if s > 0.0:
            xs[j] = -1.0
        elif s < 0.0:
            xs[j] = 1.0
        elif xs[j] == 0.0:
            xs[j] = -1.0
    xB = _basic_values(A, b, Binv, basis, isbasic, xs)
    alpha = np.zeros(m)
    col = np.zeros(p)
    status = _LP_CAP
    for _ in range(maxit):
        r = -1
        worst = _PRIMAL_TOL
        below = False
        for k in range(p):
            lim = 1.0 if basis[k] < m else 0.0
            v = xB[k]
            if -lim - v > worst:
                worst = -lim - v
                r = k
                below = True
            elif v - lim > worst:
                worst = v - lim
                r = k
                below = False
        if r < 0:
            status = _LP_OPTIMAL
            break
        for j in range(m):
            if isbasic[j]:
                alpha[j] = 0.0
                continue
            s = 0.0
            for i in range(p):
                s += Binv[r, i] * A[i, j]
            alpha[j] = s
        # Harris two-pass ratio test over the non-basic structural variables.
        theta_max = np.inf
        for j in range(m):
            if isbasic[j]:
                continue
            a = alpha[j]
            ok = _eligible(xs[j], a, below)
            if ok:
                theta_max = min(theta_max, (abs(d[j]) + _DUAL_TOL) / abs(a))
        if theta_max == np.inf:
            status = _LP_EMPTY
            break
        q = -1
        best = 0.0
        for j in range(m):
            if isbasic[j]:
                continue
            a = alpha[j]
            ok = _eligible(xs[j], a, below)
            if ok and abs(d[j]) / abs(a) <= theta_max and abs(a) > best:
                best = abs(a)
                q = j
        theta = d[q] / alpha[q]
        for j in range(m):
            if not isbasic[j]:
                d[j] -= theta * alpha[j]
        d[q] = 0.0
        leaving = basis[r]
        target = 0.0
        if leaving < m:
            d[leaving] = -theta
            target = -1.0 if below else 1.0
        flipped = False
        for j in range(m):  # bound flips keep the (Harris-perturbed) reduced costs feasible
            if isbasic[j] or j == q:
                continue
            if d[j] > 0.0 and xs[j] > 0.0:
                xs[j] = -1.0
                flipped = True
            elif d[j] < 0.0 and xs[j] < 0.0:
                xs[j] = 1.0
                flipped = True
        for k in range(p):
            s = 0.0
            for i in range(p):
                s += Binv[k, i] * A[i, q]
            col[k] = s
        piv = col[r]
        if abs(piv) < 1e-12:
            status = _LP_CAP
            break
        # Primal step: x_q moves until the leaving variable reaches its bound.
        step = (xB[r] - target) / piv
        xq = xs[q] + step
        for k in range(p):
            xB[k] -= step * col[k]
        xB[r] = xq
        for i in range(p):
            Binv[r, i] /= piv
        for k in range(p):
            if k != r and col[k] != 0.0:
                f = col[k]
                for i in range(p):
                    Binv[k, i] -= f * Binv[r, i]
        if leaving < m:
            isbasic[leaving] = False
            xs[leaving] = target
        isbasic[q] = True
        xs[q] = 0.0
        basis[r] = q
        if flipped:
            xB = _basic_values(A, b, Binv, basis, isbasic, xs)
    if status == _LP_EMPTY:
        # Farkas: with v = row r of B^-1, v.A xi = v.b for every solution; no xi in the box
        # if |v.b| > ||A^T v||_1.  Certified, or reported as cap (the caller decides).
        vb = 0.0
        mag = 0.0
        for i in range(p):
            vb += Binv[r, i] * b[i]
            mag += abs(Binv[r, i] * b[i])
        s = 0.0
        for j in range(m):
            t = 0.0
            for i in range(p):
                t += Binv[r, i] * A[i, j]
                mag += abs(Binv[r, i] * A[i, j])
            s += abs(t)
        if abs(vb) - s <= 1e-9 * (mag + 1e-300):
            status = _LP_CAP
        return status, -np.inf
    y = _dual_vector(cost, Binv, basis, m)
    return status, _dual_bound(A, b, true_cost, y)


@njit(cache=True)
def _crash(A, basis, isbasic, Binv):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Start basis of structural columns: Gaussian elimination with complete pivoting picks
    ``p`` well-conditioned columns of ``A``; ``B^-1`` by Gauss-Jordan.  Leaves the artificial
    basis in place if ``A`` is numerically rank deficient."""
    p, m = A.shape
    W = A.copy()
    cols = np.empty(p, dtype=np.int64)
    used = np.zeros(m, dtype=np.bool_)
    done = np.zeros(p, dtype=np.bool_)
    for t in range(p):
        best = 0.0
        bi = -1
        bj = -1
        for i in range(p):
            if done[i]:
                continue
            for j in range(m):
                if not used[j] and abs(W[i, j]) > best:
                    best = abs(W[i, j])
                    bi = i
                    bj = j
        if best < 1e-6:
            return
        done[bi] = True
        used[bj] = True
        cols[t] = bj
        for i in range(p):
            if not done[i] and W[i, bj] != 0.0:
                f = W[i, bj] / W[bi, bj]
                for j in range(m):
                    W[i, j] -= f * W[bi, j]
    # Gauss-Jordan inverse of B = A[:, cols] (basis position t holds column cols[t]).
    B = np.empty((p, p))
    for i in range(p):
        for t in range(p):
            B[i, t] = A[i, cols[t]]
    Inv = np.eye(p)
    for t in range(p):
        piv = t
        for i in range(t + 1, p):
            if abs(B[i, t]) > abs(B[piv, t]):
                piv = i
        if abs(B[piv, t]) < 1e-12:
            return
        if piv != t:
            for j in range(p):
                B[t, j], B[piv, j] = B[piv, j], B[t, j]
                Inv[t, j], Inv[piv, j] = Inv[piv, j], Inv[t, j]
        f = B[t, t]
        for j in range(p):
            B[t, j] /= f
            Inv[t, j] /= f
        for i in range(p):
            if i != t and B[i, t] != 0.0:
                g = B[i, t]
                for j in range(p):
                    B[i, j] -= g * B[t, j]
                    Inv[i, j] -= g * Inv[t, j]
    for k in range(isbasic.shape[0]):
        isbasic[k] = False
    for t in range(p):
        basis[t] = cols[t]
        isbasic[cols[t]] = True
        for j in range(p):
            Binv[t, j] = Inv[t, j]


@njit(cache=True)
def hull(c, G, A, b, crash=True):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``(empty, lower, upper)``: the interval hull by 2 nx LPs (warm-started dual simplex);
    every face is a weak-duality bound, so the box contains the set."""
    n, m = G.shape
    p = A.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    if p == 0:
        for k in range(n):
            s = 0.0
            for j in range(m):
                s += abs(G[k, j])
            g = GUARD * (abs(c[k]) + s)
            lo[k] = c[k] - s - g
            hi[k] = c[k] + s + g
        return False, lo, hi
    basis = np.arange(m, m + p)
    isbasic = np.zeros(m + p, dtype=np.bool_)
    isbasic[m:] = True
    Binv = np.eye(p)
    if crash:
        _crash(A, basis, isbasic, Binv)
    xs = np.zeros(m + p)
    cost = np.zeros(m)
    maxit = 4 * (m + p)
    for k in range(n):
        scale = 0.0
        for j in range(m):
            scale = max(scale, abs(G[k, j]))
        if scale == 0.0:
            g = GUARD * abs(c[k])
            lo[k] = c[k] - g
            hi[k] = c[k] + g
            continue
        for sgn in (1.0, -1.0):
            for j in range(m):
                cost[j] = sgn * G[k, j] / scale
            status, bound = _dual_simplex(A, b, cost, basis, isbasic, Binv, xs[:m], maxit)
            if status == _LP_EMPTY:
                return True, lo, hi
            if not math.isfinite(bound):  # unproven emptiness: interval arithmetic
                bound = -np.sum(np.abs(cost))  # interval arithmetic: |xi| <= 1
            bound *= scale
            if sgn > 0.0:
                lo[k] = c[k] + bound - GUARD * abs(c[k])
            else:
                hi[k] = c[k] - bound + GUARD * abs(c[k])
    for k in range(n):
        if lo[k] > hi[k]:
            width = 0.0
            for j in range(m):
                width += abs(G[k, j])
            if lo[k] - hi[k] > 1e-9 * width:
                return True, lo, hi
            t = lo[k]
            lo[k] = hi[k]
            hi[k] = t
    return False, lo, hi
