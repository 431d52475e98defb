"""Torque limits inside the MPC: the planned torques of the whole horizon within the limit.

The paper's MPC is unconstrained (its section 6 leaves constraints to the trajectory design)
and the policy clips its output.  With ``MPCPolicy(constraints="torque")`` the step solves

    min_U  J(U)   s.t.   -limit <= u_{t+k} <= limit,   k = 0 .. N-1,

exactly, with ``J`` the square-root cost (26) or (27) at the chosen point estimate.  For the
positional algorithm the decision ``U`` is the torque plan itself: a box.  For the
incremental one the torques are ``u_{t-1} + cumsum(dU)``, not a box in ``dU``; the change of
variables to the absolute plan ``V`` (``dU = D V - s``, ``D`` the block first difference,
``s = [u_{t-1}; 0; ...]``) makes it one.  Either way the problem is the box-constrained
quadratic programme ``min 1/2 x' P x - q' x, lo <= x <= hi`` with ``P`` positive definite
(the input weight makes it so), solved by :func:`box_qp`, a primal active-set method with a
Cholesky factor of the free block (finite, exact: the KKT conditions hold at the answer).

:func:`constrained_plan` is the compiled step (it reuses the prediction blocks of
:func:`controllers.kernels.prediction_system`); :func:`constrained_plan_reference` is the
numpy/scipy reference (``scipy.optimize.lsq_linear`` on the stacked least squares of
:meth:`controllers.mpc.SquareRootMPC.stack`).  Derivation: ``docs/model.md``, section 11.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers import kernels as _kernels

__all__ = ["box_qp", "constrained_plan", "constrained_plan_reference", "CONSTRAINTS",
           "QP_OPTIMAL", "QP_ITERATIONS", "PLAN_INACTIVE", "PLAN_ACTIVE", "PLAN_FAILED"]

#: Constraint sets of ``MPCPolicy(constraints=...)``: none (the paper) or the torque limit
#: on every planned input of the horizon.
CONSTRAINTS = (None, "torque")
#: Status codes of :func:`box_qp`: the KKT conditions hold; the iteration cap was hit (the
#: point returned is feasible and no worse than the start).
QP_OPTIMAL, QP_ITERATIONS = 0, 1
#: Status codes of :func:`constrained_plan`: the unconstrained plan is within the limit (use
#: the unconstrained step unchanged); some bound is active at the constrained optimum; the
#: QP hit its iteration cap (the feasible plan returned is still within the limit).
PLAN_INACTIVE, PLAN_ACTIVE, PLAN_FAILED = 0, 1, 2


@njit(cache=True)
def _solve_free(P, rhs, free):  # pragma: no cover - compiled
    """``x_F = P_FF^-1 rhs_F`` by Cholesky; zeros elsewhere.  Returns ``(x, ok)``."""
    n = P.shape[0]
    idx = np.empty(n, dtype=np.int64)
    nf = 0
    for i in range(n):
        if free[i]:
            idx[nf] = i
            nf += 1
    L = np.zeros((nf, nf))
    for a in range(nf):
        for b in range(a + 1):
            s = P[idx[a], idx[b]]
            for k in range(b):
                s -= L[a, k] * L[b, k]
            if a == b:
                if not s > 0.0:
                    return np.zeros(n), False
                L[a, a] = math.sqrt(s)
            else:
                L[a, b] = s / L[b, b]
    z = _kernels.forward_substitution(L, rhs, idx, nf)
    out = np.zeros(n)
    for a in range(nf - 1, -1, -1):
        s = z[a]
        for k in range(a + 1, nf):
            s -= L[k, a] * out[idx[k]]
        out[idx[a]] = s / L[a, a]
    return out, True


@njit(cache=True)
def box_qp(P, q, lo, hi, x0):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``argmin 1/2 x' P x - q' x`` on ``lo <= x <= hi`` (``P`` symmetric positive definite).

    Primal active set from ``clip(x0, lo, hi)``: each iteration minimises over the free
    variables with the others at their bounds (one Cholesky of the free block), walks toward
    that minimiser until a bound blocks (which joins the active set), and at a free
    minimiser releases the bound whose multiplier has the wrong sign (the largest).  Strictly
    convex, so it ends at the unique minimiser in finitely many steps.  Returns ``(x, status)``
    with status ``QP_OPTIMAL`` or ``QP_ITERATIONS`` (cap ``10 n``; ``x`` feasible).
    """
    n = q.shape[0]
    x = np.empty(n)
    free = np.ones(n, dtype=np.bool_)
    scale = 0.0
    for i in range(n):
        x[i] = min(max(x0[i], lo[i]), hi[i])
        if x[i] == lo[i] or x[i] == hi[i]:
            free[i] = False
        scale = max(scale, abs(q[i]))
        for j in range(n):
            scale = max(scale, abs(P[i, j]) * max(abs(lo[j]), abs(hi[j])))
    tol = 1e-12 * max(scale, 1e-300)
    rhs = np.empty(n)
    for _ in range(10 * n):
        # Free minimiser: P_FF x_F = q_F - P_FA x_A.
        for i in range(n):
            s = q[i]
            for j in range(n):
                if not free[j]:
                    s -= P[i, j] * x[j]
            rhs[i] = s
        target, ok = _solve_free(P, rhs, free)
        if not ok:
            return x, QP_ITERATIONS
        alpha = 1.0
        block = -1
        for i in range(n):
            if free[i]:
                d = target[i] - x[i]
                if target[i] < lo[i] and d < 0.0:
                    a = (lo[i] - x[i]) / d
                    if a < alpha:
                        alpha, block = a, i
                elif target[i] > hi[i] and d > 0.0:
                    a = (hi[i] - x[i]) / d
                    if a < alpha:
                        alpha, block = a, i
        for i in range(n):
            if free[i]:
                x[i] += alpha * (target[i] - x[i])
        if block >= 0:  # a bound blocks the walk: it becomes active
            x[block] = lo[block] if target[block] < lo[block] else hi[block]
            free[block] = False
            continue
        # At the free minimiser: multipliers of the active bounds, g = P x - q.
        worst = -1
        worst_v = tol
        for i in range(n):
            if not free[i]:
                g = -q[i]
                for j in range(n):
                    g += P[i, j] * x[j]
                # At a lower bound the gradient must be >= 0, at an upper one <= 0.
                v = -g if x[i] == lo[i] else g
                if v > worst_v:
                    worst, worst_v = i, v
        if worst < 0:
            return x, QP_OPTIMAL
        free[worst] = True
    return x, QP_ITERATIONS


@njit(cache=True)
def _quadratic(blk, rhs, qy, lam, point, mode, u_prev):  # pragma: no cover - compiled  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``(P, q)`` of the step's cost in the decision (``U``, or ``dU`` for the incremental
    modes): ``P = G~' G~ + Lam^2``, ``q = G~' b(point)`` with ``G~ = Q_YW G``."""
    N, ny, nu = blk.shape
    nrow, nx1 = rhs.shape
    nU = N * nu
    b = np.empty(nrow)
    for r in range(nrow):
        s = rhs[r, 0]
        for c in range(nx1 - 1):
            s -= rhs[r, 1 + c] * point[c]
        b[r] = s
    G = np.zeros((nrow, nU))
    for j in range(N):
        for a in range(ny):
            for k in range(j + 1):
                for c in range(nu):
                    G[j * ny + a, k * nu + c] = qy[a] * blk[j - k, a, c]
    P = np.zeros((nU, nU))
    q = np.zeros(nU)
    for i in range(nU):
        first = (i // nu) * ny  # block column k is zero above block row k
        for r in range(first, nrow):
            q[i] += G[r, i] * b[r]
        for j in range(i, nU):
            s = 0.0
            for r in range(max(first, (j // nu) * ny), nrow):
                s += G[r, i] * G[r, j]
            P[i, j] = s
            P[j, i] = s
        P[i, i] += lam[i % nu] * lam[i % nu]
    return P, q


@njit(cache=True)
def constrained_plan(A, B, C, W, y, x_prev, u_prev, mode, qy, lam, point,  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
                     limit):  # pragma: no cover - compiled
    """The torque plan (N, nu) of the constrained step at ``point``; ``(status, plan)``.

    Arguments as :func:`controllers.kernels.mpc_step`'s (``point`` the chosen estimate,
    ``limit`` the torque limit [N m]).  ``PLAN_INACTIVE``: the unconstrained plan is within
    the limit and is returned (the caller keeps its unconstrained step, bit for bit).
    """
    N = W.shape[0]
    nu = B.shape[1]
    nU = N * nu
    blk, rhs = _kernels.prediction_system(A, B, C, W, y, x_prev, u_prev, mode, qy)
    P, q = _quadratic(blk, rhs, qy, lam, point, mode, u_prev)
    incremental = mode != _kernels.POSITIONAL
    if incremental:
        # dU = D V - s: P_V = D' P D, q_V = D' (P s + q), s = [u_prev; 0 ...].
        Ps = np.zeros(nU)
        for i in range(nU):
            for c in range(nu):
                Ps[i] += P[i, c] * u_prev[c]
        PD = np.empty((nU, nU))  # P D: column j minus column j + nu
        for i in range(nU):
            for j in range(nU):
                PD[i, j] = P[i, j] - (P[i, j + nu] if j + nu < nU else 0.0)
        PV = np.empty((nU, nU))
        qV = np.empty(nU)
        for i in range(nU):
            nxt = i + nu < nU
            for j in range(nU):
                PV[i, j] = PD[i, j] - (PD[i + nu, j] if nxt else 0.0)
            qV[i] = (Ps[i] + q[i]) - ((Ps[i + nu] + q[i + nu]) if nxt else 0.0)
        P, q = PV, qV
    lo = np.full(nU, -limit)
    hi = np.full(nU, limit)
    free = np.ones(nU, dtype=np.bool_)
    x, ok = _solve_free(P, q, free)  # the unconstrained plan (in V for incremental)
    inside = ok
    for i in range(nU):
        if not (lo[i] <= x[i] <= hi[i]):
            inside = False
    if inside:
        return PLAN_INACTIVE, x.reshape((N, nu))
    if not ok:  # pragma: no cover - P >= Lam^2 > 0 in exact arithmetic
        x = np.zeros(nU)
    x, status = box_qp(P, q, lo, hi, x)
    return (PLAN_ACTIVE if status == QP_OPTIMAL else PLAN_FAILED), x.reshape((N, nu))


def constrained_plan_reference(mpc, A, B, C, W, point, limit, *, y=None, x_prev=None,
                               u_prev=None) -> np.ndarray:
    """The constrained torque plan (N, nu) by ``scipy.optimize.lsq_linear`` (BVLS) on the
    stacked least squares of ``mpc.stack`` (the numpy reference of :func:`constrained_plan`).

    ``mpc`` is a :class:`controllers.mpc.SquareRootMPC`; ``point`` (nx,) the chosen estimate.
    """
    from scipy.optimize import lsq_linear

    stacked, rhs, _, u_prev = mpc.stack(A, B, C, W, y=y, x_prev=x_prev, u_prev=u_prev)
    point = np.asarray(point, dtype=np.float64)
    b = rhs[:, 0] - rhs[:, 1:] @ point
    N, nu = mpc.N, stacked.shape[1] // mpc.N
    M = np.asarray(stacked)
    if mpc.algorithm == "incremental":
        # dU = D V - s: the residual M dU - b = (M D) V - (b + M s).
        D = np.eye(N * nu) - np.eye(N * nu, k=-nu)
        s = np.zeros(N * nu)
        s[:nu] = u_prev
        b = b + M @ s
        M = M @ D
    res = lsq_linear(M, b, bounds=(-limit, limit), method="bvls", tol=1e-14, lsmr_tol=None)
    return res.x.reshape(N, nu)
