"""Compiled (numba) control step: set-filter update, prediction matrices, stacked least squares
and point selection of the paper's MPC (eq. 15-17, 20-25, 33-39), in scalar loops.

The numpy/scipy code of :mod:`controllers.set_filter`, :mod:`controllers.mpc` and
:mod:`controllers.selection` is the reference and the fallback; these kernels cover the paper's
configuration (``C = [I 0]``, diagonal weights, selection ``center``/``vertices``/``optimal``)
and return status codes (``STATUS_*`` of :func:`mpc_step`, ``FILTER_*`` of
:func:`filter_update`) instead of raising.  Why the least squares go through the dual by QR,
and how the BVLS works: ``docs/kernels.md``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from controllers.kernels_bvls import bvls_box, residual

__all__ = ["filter_update", "mpc_step", "prediction_system", "decision", "bvls_box", "warmup",
           "MPCStepResult",
           "POSITIONAL", "MODEL", "PRINTED", "CENTER", "VERTICES", "OPTIMAL", "STATUS_OK",
           "STATUS_BVLS_FALLBACK", "STATUS_NOT_FINITE", "FILTER_OK", "FILTER_INCONSISTENT",
           "FILTER_BAD_MODEL", "FILTER_BAD_MEASUREMENT", "forward_substitution"]

#: Algorithm codes of :func:`mpc_step`.
POSITIONAL, MODEL, PRINTED = 0, 1, 2
#: Selection codes of :func:`mpc_step`.
CENTER, VERTICES, OPTIMAL = 0, 1, 2

#: Status codes of :func:`mpc_step`: every output is valid; the exact selection (BVLS) hit a
#: rank-deficient sub-problem or its iteration cap, so the point is the box centre and the
#: caller must select with :func:`controllers.bvls.bvls` (the other outputs are valid); the
#: cost or the torque is not finite (the numpy path reports the cause).
STATUS_OK, STATUS_BVLS_FALLBACK, STATUS_NOT_FINITE = 0, 1, 2
#: Status codes of :func:`filter_update`: the measurement is consistent with the predicted
#: box; the intersection was empty (resolved as the numpy filter does, the box updated);
#: ``A``, ``B`` or ``u`` is not finite or the time update overflowed (nothing changed);
#: ``y`` is not finite (nothing changed).  The constrained-zonotope update
#: (:mod:`controllers.zonotope`) returns the same codes.
FILTER_OK, FILTER_INCONSISTENT, FILTER_BAD_MODEL, FILTER_BAD_MEASUREMENT = 0, 1, 2, 3


class MPCStepResult(NamedTuple):
    """What :func:`mpc_step` returns, by name (build it with ``MPCStepResult._make``)."""

    status: int  #: a ``STATUS_*`` code
    cost: float  #: ``J = ||c_z(point)||^2``
    point: np.ndarray  #: (nx,) the selected state
    torque: np.ndarray  #: (nu,) the control of eq. (38)/(39)
    z0: np.ndarray  #: (N ny,) loss vector ``c_z(x) = z0 - Z x``
    Z: np.ndarray  #: (N ny, nx)
    KT: np.ndarray  #: Householder factor (transposed), for :func:`decision`
    beta: np.ndarray  #: its reflector scales
    top: np.ndarray  #: its row bounds
    plan: np.ndarray  #: (N, nu) the planned torques u_t ... u_{t+N-1} at the point



# ---------------------------------------------------------------------------- filter
@njit(cache=True)
def filter_update(lo, hi, A, B, u, y, r, rho_g, guard, vrec):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Time update (eq. 15-16) and closed-form data update (eq. 17, ``C = [I 0]``) in place.

    Same arithmetic as ``UniformSetFilter.time_update`` / ``data_update`` (centre/radius form
    with the outward-rounding ``guard``; ``rho_g = rho (1 + guard)``); ``vrec < 0`` means no
    velocity recovery.  Returns ``FILTER_OK`` (consistent), ``FILTER_INCONSISTENT`` (empty
    intersection, resolved as the numpy filter does), ``FILTER_BAD_MODEL`` (non-finite ``A``,
    ``B``, ``u`` or overflow: nothing is changed) or ``FILTER_BAD_MEASUREMENT`` (non-finite
    ``y``: nothing is changed).
    """
    nx = lo.shape[0]
    nu = u.shape[0]
    ny = y.shape[0]
    for i in range(ny):
        if not math.isfinite(y[i]):
            return FILTER_BAD_MEASUREMENT
    cn = np.empty(nx)
    radn = np.empty(nx)
    total = 0.0
    for i in range(nx):
        c = 0.0
        rad = 0.0
        for j in range(nx):
            v = lo[j] + hi[j]
            c += A[i, j] * v
            rad += abs(A[i, j]) * (abs(v) * guard + (hi[j] - lo[j]))
        for j in range(nu):
            v = u[j] + u[j]
            c += B[i, j] * v
            rad += abs(B[i, j]) * (abs(v) * guard)
        cn[i] = 0.5 * c
        radn[i] = rad * (0.5 * (1.0 + guard)) + rho_g[i]
        total += radn[i]
    if not math.isfinite(total):
        return FILTER_BAD_MODEL
    for i in range(nx):
        lo[i] = cn[i] - radn[i]
        hi[i] = cn[i] + radn[i]
    status = FILTER_OK
    half = nx // 2
    for i in range(ny):
        ylo = y[i] - r[i]
        yhi = y[i] + r[i]
        nlo = max(lo[i], ylo)
        nhi = min(hi[i], yhi)
        if nlo > nhi:
            status = FILTER_INCONSISTENT
            if vrec >= 0.0:
                if ylo > hi[i]:
                    hi[half + i] += (ylo - hi[i]) * vrec
                else:
                    lo[half + i] -= (lo[i] - yhi) * vrec
            nlo = ylo
            nhi = yhi
        lo[i] = nlo
        hi[i] = nhi
    return status


@njit(cache=True, inline="always")
def forward_substitution(L, rhs, idx, n):  # pragma: no cover - compiled
    """``z`` (n,) with ``L[:n, :n] z = rhs[idx[:n]]``, ``L`` lower triangular (a transposed
    upper factor works too): the forward solve of the compiled QP and LP kernels."""
    z = np.empty(n)
    for a in range(n):
        s = rhs[idx[a]]
        for k in range(a):
            s -= L[a, k] * z[k]
        z[a] = s / L[a, a]
    return z


# ---------------------------------------------------------------------------- MPC
# Reflector c of the factor of K = [H^T; I] in mpc_step is nonzero only in rows [c, top(c)) and
# [nU, nU + c] of a column: dot products and updates run over those two ranges only.
@njit(cache=True, inline="always")
def _dot(v, x, c, t, nU):  # pragma: no cover - compiled
    """``v . x`` over the rows of reflector ``c``."""
    s = 0.0
    for i in range(c, t):
        s += v[i] * x[i]
    for i in range(nU, nU + c + 1):
        s += v[i] * x[i]
    return s


@njit(cache=True, inline="always")
def _reflect(v, beta, x, c, t, nU):  # pragma: no cover - compiled
    """``x <- (I - beta v v^T) x`` in place, for reflector ``c`` stored in ``v``."""
    s = _dot(v, x, c, t, nU) * beta
    for i in range(c, t):
        x[i] -= s * v[i]
    for i in range(nU, nU + c + 1):
        x[i] -= s * v[i]


@njit(cache=True)
def _apply_q(KT, beta, top, nU, Y):  # pragma: no cover - compiled
    """First ``nU`` rows of ``Q [Y; 0]`` for the Householder factor of :func:`mpc_step`."""
    nrow, nK = KT.shape
    ncol = Y.shape[1]
    XT = np.zeros((ncol, nK))  # transposed: a column of Q [Y; 0] is contiguous
    for i in range(nrow):
        for c in range(ncol):
            XT[c, i] = Y[i, c]
    for c in range(nrow - 1, -1, -1):  # Q = H_0 ... H_{n-1}: the last reflector acts first
        for c2 in range(ncol):
            _reflect(KT[c], beta[c], XT[c2], c, top[c], nU)
    return XT[:, :nU].T


@njit(cache=True)
def decision(KT, beta, top, z0, Z, lam):  # pragma: no cover - compiled
    """``(U0, KU)`` with ``U(x) = U0 - KU x`` (eq. 36) from the factor of :func:`mpc_step`.

    Not needed for the control (which uses the chosen point only): the policy calls it when
    diagnostics or a fallback ask for the whole plan.
    """
    nrow, nx = Z.shape
    nU = KT.shape[1] - nrow
    nu = lam.shape[0]
    Y = np.empty((nrow, 1 + nx))
    for i in range(nrow):
        Y[i, 0] = z0[i]
        for c in range(nx):
            Y[i, 1 + c] = Z[i, c]
    X = _apply_q(KT, beta, top, nU, Y)
    U0 = np.empty(nU)
    KU = np.empty((nU, nx))
    for k in range(nU):
        inv = 1.0 / lam[k % nu]
        U0[k] = X[k, 0] * inv
        for c in range(nx):
            KU[k, c] = X[k, 1 + c] * inv
    return U0, KU


@njit(cache=True)
def _sumsq(r):  # pragma: no cover - compiled
    J = 0.0
    for i in range(r.shape[0]):
        J += r[i] * r[i]
    return J


@njit(cache=True, inline="always")
def _product_into(X, Y, out):  # pragma: no cover - compiled
    """``out = X @ Y`` by the textbook loop (the sums in order of the inner index)."""
    for a in range(X.shape[0]):
        for b in range(Y.shape[1]):
            s = 0.0
            for c in range(X.shape[1]):
                s += X[a, c] * Y[c, b]
            out[a, b] = s


@njit(cache=True)
def prediction_system(A, B, C, W, y, x_prev, u_prev, mode, qy):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Markov blocks and right-hand side of the step's least squares (eq. 20 / 25, 31 / 34).

    Returns ``(blk, rhs)``: ``blk`` (N, ny, nu) the blocks ``C A^j B`` (cumulated for the
    incremental modes: block ``(j, k)`` of ``G`` / ``G2`` is ``blk[j - k]``), and ``rhs``
    (N ny, 1 + nx) with ``b(x) = rhs[:, 0] - rhs[:, 1:] x = Q_YW (W' - F x)``.  Arguments as
    :func:`mpc_step`'s.
    """
    N, ny = W.shape
    nx = A.shape[0]
    nu = B.shape[1]
    nrow = N * ny
    # C A^j, j = 0..N
    Hp = np.empty((N + 1, ny, nx))
    for a in range(ny):
        for b in range(nx):
            Hp[0, a, b] = C[a, b]
    for j in range(N):
        _product_into(Hp[j], A, Hp[j + 1])
    # Markov blocks C A^j B (cumulated for the incremental algorithm)
    blk = np.empty((N, ny, nu))
    for j in range(N):
        _product_into(Hp[j], B, blk[j])
    if mode != POSITIONAL:
        for j in range(1, N):
            for a in range(ny):
                for b in range(nu):
                    blk[j, a, b] += blk[j - 1, a, b]
    # Right-hand side [b0 Bx] (nrow, 1 + nx): b(x) = Q_YW (W' - F x)
    rhs = np.empty((nrow, 1 + nx))
    acc = np.zeros((ny, nx))
    for j in range(N):
        for a in range(ny):
            row = j * ny + a
            q = qy[a]
            for b in range(nx):
                if mode == PRINTED:
                    acc[a, b] += Hp[j + 1, a, b]
                    rhs[row, 1 + b] = q * acc[a, b]
                else:
                    rhs[row, 1 + b] = q * Hp[j + 1, a, b]
            w = W[j, a]
            if mode == MODEL:
                for b in range(nu):
                    w -= blk[j, a, b] * u_prev[b]
            elif mode == PRINTED:
                w -= y[a]
                for b in range(nx):
                    w += acc[a, b] * x_prev[b]
            rhs[row, 0] = q * w
    return blk, rhs


@njit(cache=True)
def mpc_step(A, B, C, W, y, x_prev, u_prev, mode, qy, lam, lo, hi,  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
             strategy):  # pragma: no cover - compiled
    """One square-root MPC step with diagonal weights and its point selection.

    Parameters
    ----------
    A (nx, nx), B (nx, nu), C (ny, nx) : model of the step (eq. 7-8).
    W (N, ny) : references (eq. 29).
    y (ny,), x_prev (nx,) : used by ``mode == PRINTED`` only.
    u_prev (nu,) : used by the incremental modes.
    mode : POSITIONAL, MODEL or PRINTED (see ``SquareRootMPC``).
    qy (ny,), lam (nu,) : diagonals of ``Q_yw`` and ``Q_u`` / ``Q_du``.
    lo, hi (nx,) : set estimate (18).
    strategy : CENTER, VERTICES or OPTIMAL.

    Returns
    -------
    (status, cost, point (nx,), torque (nu,), z0 (N ny,), Z (N ny, nx), KT, beta, top,
    plan (N, nu)), the
    fields of :class:`MPCStepResult` (a plain tuple, so that compiled code can call it), with
    ``c_z = z0 - Z x`` and the torque of eq. (38)/(39); ``(KT, beta, top)`` is the Householder
    factor, from which :func:`decision` gives the whole plan ``U = U0 - KU x``.
    """
    N, ny = W.shape
    nx = A.shape[0]
    nu = B.shape[1]
    nrow = N * ny
    nU = N * nu
    blk, rhs = prediction_system(A, B, C, W, y, x_prev, u_prev, mode, qy)
    # T_l = Q_yw blk_l Lam^-1: H = G~ Lam^-1 is block lower Toeplitz in the T_l.
    T = np.empty((N, ny, nu))
    for j in range(N):
        for a in range(ny):
            for b in range(nu):
                T[j, a, b] = qy[a] * blk[j, a, b] / lam[b]
    # Householder QR of K = [H^T; I] (nU + nrow, nrow), stored transposed (KT[c] = column c)
    # so that a column is contiguous.  Column c is nonzero only in rows [c, top(c)) of H^T and
    # [nU, nU + c] of I (fill-in included), which the reflectors exploit.
    nK = nU + nrow
    KT = np.zeros((nrow, nK))
    for j in range(N):
        for a in range(ny):
            c = j * ny + a
            for k in range(j + 1):
                for b in range(nu):
                    KT[c, k * nu + b] = T[j - k, a, b]
            KT[c, nU + c] = 1.0
    top = np.empty(nrow, dtype=np.int64)
    beta = np.empty(nrow)
    rdiag = np.empty(nrow)
    for c in range(nrow):
        t = min(nU, (c // ny + 1) * nu)
        top[c] = max(t, c + 1)
    for c in range(nrow):
        t = top[c]
        v = KT[c]
        norm = math.sqrt(_dot(v, v, c, t, nU))  # >= 1: the identity block keeps M >= I
        alpha = -norm if v[c] >= 0.0 else norm
        v[c] -= alpha
        beta[c] = 2.0 / _dot(v, v, c, t, nU)
        rdiag[c] = alpha
        for c2 in range(c + 1, nrow):
            _reflect(v, beta[c], KT[c2], c, t, nU)
    # [z0 Z] = R^-T [b0 Bx] (R[k, i] = KT[i, k] for k < i): c_z(x) = z0 - Z x, J = ||c_z||^2
    ncol = 1 + nx
    Y = rhs
    for i in range(nrow):
        for c in range(ncol):
            s = Y[i, c]
            for k in range(i):
                s -= KT[i, k] * Y[k, c]
            Y[i, c] = s / rdiag[i]
    z0 = Y[:, 0].copy()
    Zs = Y[:, 1:].copy()
    # Point selection
    status = STATUS_OK
    point = 0.5 * (lo + hi)
    if strategy == OPTIMAL:
        x, ok = bvls_box(Zs, z0, lo, hi, False)
        if ok:
            point = x
        else:
            status = STATUS_BVLS_FALLBACK
    elif strategy == VERTICES:
        # The centre, then the 2^nx corners in Gray-code order: consecutive corners differ on
        # one axis, so each loss vector is the previous one plus one column (nrow flops, not
        # nrow nx).  Equal costs keep the lowest corner index, as the numpy selection does.
        best = _sumsq(residual(Zs, z0, point))
        best_i = -1
        e = residual(Zs, z0, lo)
        corner = 0
        for k in range(1 << nx):
            if k > 0:
                b = 0
                while not (k >> b) & 1:  # the bit that flips from Gray(k - 1) to Gray(k)
                    b += 1
                corner ^= 1 << b
                step = hi[b] - lo[b] if (corner >> b) & 1 else lo[b] - hi[b]
                for r in range(nrow):
                    e[r] -= Zs[r, b] * step
            J = _sumsq(e)
            if J < best or (J == best and 0 <= best_i and corner < best_i):
                best = J
                best_i = corner
        if best_i >= 0:
            for b in range(nx):
                point[b] = hi[b] if (best_i >> b) & 1 else lo[b]
    # The control needs Lam U at the chosen point only: one column through Q.
    cz = residual(Zs, z0, point)
    cost = _sumsq(cz)
    X = _apply_q(KT, beta, top, nU, cz.reshape((nrow, 1)))
    torque = np.empty(nu)
    for b in range(nu):
        torque[b] = X[b, 0] / lam[b] + (u_prev[b] if mode != POSITIONAL else 0.0)
    if not (math.isfinite(cost) and np.isfinite(torque).all()):
        status = STATUS_NOT_FINITE
    # The whole planned torque sequence at the point (eq. 38 / 39 for every step of the
    # horizon): what a torque constraint is checked against.
    plan = np.empty((N, nu))
    for j in range(N):
        for b in range(nu):
            v = X[j * nu + b, 0] / lam[b]
            if mode != POSITIONAL:
                v += plan[j - 1, b] if j > 0 else u_prev[b]
            plan[j, b] = v
    return status, cost, point, torque, z0, Zs, KT, beta, top, plan


def warmup() -> None:
    """Compile (or load from the cache) every kernel for the signatures the policies use.

    Call once in a parent process before forking workers, so that they share the compiled
    code instead of each compiling it (~25 s cold on the 2-core VM, ~0.4 s from the cache).
    """
    nx, nu, ny, N = 6, 4, 3, 10
    A = np.eye(nx)
    B = np.zeros((nx, nu))
    B[ny:] = np.eye(ny, nu)
    C = np.ascontiguousarray(np.eye(ny, nx))
    lo, hi = -np.ones(nx), np.ones(nx)
    for mode in (POSITIONAL, MODEL, PRINTED):
        for strategy in (CENTER, VERTICES, OPTIMAL):
            out = MPCStepResult._make(mpc_step(
                A, B, C, np.zeros((N, ny)), np.zeros(ny), np.zeros(nx), np.zeros(nu), mode,
                np.ones(ny), np.ones(nu), lo, hi, strategy))
    decision(out.KT, out.beta, out.top, out.z0, out.Z, np.ones(nu))
    filter_update(lo.copy(), hi.copy(), A, B, np.zeros(nu), np.zeros(ny), np.ones(ny),
                  np.zeros(nx), 1e-15, -1.0)
    bvls_box(np.eye(nx), np.ones(nx), lo, hi, False)
    bvls_box(np.eye(nx), np.ones(nx), lo, hi, True)
