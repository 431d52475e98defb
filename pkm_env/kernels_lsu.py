"""The LSU model, compiled: the linear-like decomposition ``a1`` of paper eq. (4) and the
exact zero-order hold of eq. (7).

:mod:`pkm_env.lsu` and :meth:`pkm_env.nominal.NominalModel.discretize` are the validated
wrappers; the machine's dynamics come from :mod:`pkm_env.kernels_machine`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pkm_env.kernels_machine import FRICTION, OK, cholesky3, dynamics, solve3

__all__ = [
    "TINY_VELOCITY",
    "decomposition_into",
    "decomposition_batch",
    "zoh_into",
    "discretize_into",
    "discretize_one",
    "discretize_batch",
]

#: A velocity component below this magnitude [m/s or rad/s] is "tiny" in eq. (4): its
#: difference quotient is replaced by its limit, the partial derivative of f.
TINY_VELOCITY = 1e-9

#: Taylor order and the largest scaled norm of the fixed-order ZOH (see :func:`_phi_functions`):
#: the truncation error is below theta^(K+1) / (K+1)! ~ 2e-17 relative.
_ZOH_ORDER = 14
_ZOH_THETA = 0.5


@njit(cache=True)
def decomposition_into(consts, pose, vel, a1, g):  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``a1(v, y)`` (3, 3) of eq. (4) and ``g(y)`` (3, 4) of one pose (3,), velocity (3,).

    Column ``j`` of ``a1`` is ``(f(a_j) - f(a_{j+1})) / v_j`` where ``a_j`` is ``v`` with the
    components before ``j`` zeroed (``a_3 = 0``), so ``a1 v = f(v) - f(0) = f(v)``.  Where
    ``|v_j| < TINY_VELOCITY`` the quotient is replaced by its limit ``df/dv_j (a_{j+1})``,
    exactly by polarisation: ``f = q + l`` (quadratic plus linear friction) at fixed pose,
    so ``df/dv_j (a) = f(a + e_j) - f(a) - q(e_j)`` with ``q(e_j) = f(e_j) - l(e_j)`` and
    ``l = -M^-1 D``, ``D = b J^T J``.  Returns a status.
    """
    tiny = False
    for j in range(3):
        if abs(vel[j]) < TINY_VELOCITY:
            tiny = True
    nv = 9 if tiny else 3
    vels = np.zeros((nv, 3))
    for j in range(3):  # rows 0..2: a_0 = v, a_1, a_2
        for i in range(j, 3):
            vels[j, i] = vel[i]
    if tiny:
        for j in range(3):  # rows 3..5: a_{j+1} + e_j; rows 6..8: e_j
            for i in range(j + 1, 3):
                vels[3 + j, i] = vel[i]
            vels[3 + j, j] = 1.0
            vels[6 + j, j] = 1.0
    forces = np.empty((nv, 3))
    mass = np.empty(6)
    jac = np.empty((4, 3))
    status = dynamics(
        consts, pose[0], pose[1], pose[2], vels, np.zeros(4), consts[FRICTION], mass, jac,
        forces,
    )
    if status != OK:
        return status
    chol = cholesky3(mass)
    f = np.empty((nv + 1, 3))
    for v in range(nv):
        f[v, 0], f[v, 1], f[v, 2] = solve3(chol, forces[v, 0], forces[v, 1], forces[v, 2])
    for k in range(4):
        g[0, k], g[1, k], g[2, k] = solve3(chol, jac[k, 0], jac[k, 1], jac[k, 2])
    # f(a_{j+1}) for j = 0, 1, 2 are rows 1, 2 and f(0) = 0 (row 3 of the zero velocity).
    f_next = np.zeros((3, 3))
    for i in range(3):
        f_next[0, i] = f[1, i]
        f_next[1, i] = f[2, i]
    b = consts[FRICTION]
    for j in range(3):
        if abs(vel[j]) < TINY_VELOCITY:
            # l(e_j) = -M^-1 D e_j
            d0 = 0.0
            d1 = 0.0
            d2 = 0.0
            for k in range(4):
                d0 += b * jac[k, 0] * jac[k, j]
                d1 += b * jac[k, 1] * jac[k, j]
                d2 += b * jac[k, 2] * jac[k, j]
            l0, l1, l2 = solve3(chol, d0, d1, d2)
            lin = (-l0, -l1, -l2)
            for i in range(3):
                quad_unit = f[6 + j, i] - lin[i]
                a1[i, j] = f[3 + j, i] - f_next[j, i] - quad_unit
        else:
            for i in range(3):
                a1[i, j] = (f[j, i] - f_next[j, i]) / vel[j]
    return OK


@njit(cache=True)
def decomposition_batch(consts, poses, vels, a1, g):
    """:func:`decomposition_into` over poses, vels (n, 3); first bad index or -1."""
    for n in range(poses.shape[0]):
        if decomposition_into(consts, poses[n], vels[n], a1[n], g[n]) != OK:
            return n
    return -1


@njit(cache=True)
def _matmul3(a, b, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(cache=True)
def _phi_functions(a1, Ts, e, psi1, psi2):  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``e^{F Ts}``, ``Psi1 = int_0^Ts e^{F s} ds`` and ``Psi2 = int_0^Ts int_0^s e^{F r} dr ds``.

    Fixed-order Taylor with scaling and squaring: ``t0 = Ts / 2^s`` with ``|F| t0 <= 1/2``
    (infinity norm), ``phi2 = sum_k (F t0)^k / (k + 2)!`` by Horner to order ``_ZOH_ORDER``,
    ``phi1 = I + X phi2``, ``phi0 = I + X phi1``; then ``s`` doublings of
    ``E(t) = exp(t [[F, I, 0], [0, 0, I], [0, 0, 0]])`` = ``[[e, Psi1, Psi2], [0, I, tI],
    [0, 0, I]]``: ``e <- e^2``, ``Psi2 <- (e + I) Psi2 + t Psi1``, ``Psi1 <- (e + I) Psi1``.
    """
    norm = 0.0
    for i in range(3):
        norm = max(norm, abs(a1[i, 0]) + abs(a1[i, 1]) + abs(a1[i, 2]))
    squarings = 0
    t = Ts
    while norm * t > _ZOH_THETA:
        t *= 0.5
        squarings += 1
    x = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            x[i, j] = a1[i, j] * t
    # Horner: phi2 = c2 I + X (c3 I + X (... c_{K+2} I)), c_j = 1/j!
    coef = np.empty(_ZOH_ORDER + 3)
    coef[0] = 1.0
    for j in range(1, _ZOH_ORDER + 3):
        coef[j] = coef[j - 1] / j
    p = np.zeros((3, 3))
    tmp = np.empty((3, 3))
    for i in range(3):
        p[i, i] = coef[_ZOH_ORDER + 2]
    for k in range(_ZOH_ORDER - 1, -1, -1):
        _matmul3(x, p, tmp)
        for i in range(3):
            for j in range(3):
                p[i, j] = tmp[i, j]
            p[i, i] += coef[k + 2]
    # phi1 = I + X phi2, phi0 = I + X phi1
    phi1 = np.empty((3, 3))
    _matmul3(x, p, phi1)
    for i in range(3):
        phi1[i, i] += 1.0
    _matmul3(x, phi1, e)
    for i in range(3):
        e[i, i] += 1.0
        for j in range(3):
            psi1[i, j] = t * phi1[i, j]
            psi2[i, j] = t * t * p[i, j]
    ep = np.empty((3, 3))
    for _ in range(squarings):
        for i in range(3):
            for j in range(3):
                ep[i, j] = e[i, j]
            ep[i, i] += 1.0
        _matmul3(ep, psi2, tmp)
        for i in range(3):
            for j in range(3):
                psi2[i, j] = tmp[i, j] + t * psi1[i, j]
        _matmul3(ep, psi1, tmp)
        for i in range(3):
            for j in range(3):
                psi1[i, j] = tmp[i, j]
        _matmul3(e, e, tmp)
        for i in range(3):
            for j in range(3):
                e[i, j] = tmp[i, j]
        t *= 2.0


@njit(cache=True)
def zoh_into(a1, g, Ts, A, B):
    """Exact ZOH (eq. 7) of ``A_c = [[0, I], [0, a1]]``, ``B_c = [[0], [g]]`` over ``Ts``:
    ``A = [[I, Psi1], [0, e^{a1 Ts}]]``, ``B = [[Psi2 g], [Psi1 g]]`` (see
    :func:`_phi_functions`) into A (6, 6), B (6, 4)."""
    e = np.empty((3, 3))
    psi1 = np.empty((3, 3))
    psi2 = np.empty((3, 3))
    _phi_functions(a1, Ts, e, psi1, psi2)
    for i in range(6):
        for j in range(6):
            A[i, j] = 0.0
    for i in range(3):
        A[i, i] = 1.0
        for j in range(3):
            A[i, 3 + j] = psi1[i, j]
            A[3 + i, 3 + j] = e[i, j]
        for k in range(4):
            B[i, k] = psi2[i, 0] * g[0, k] + psi2[i, 1] * g[1, k] + psi2[i, 2] * g[2, k]
            B[3 + i, k] = psi1[i, 0] * g[0, k] + psi1[i, 1] * g[1, k] + psi1[i, 2] * g[2, k]


@njit(cache=True)
def discretize_into(consts, state, Ts, A, B):
    """``(A_t, B_t)`` of eq. (7) at ``state`` (6,) into A (6, 6), B (6, 4); a status."""
    a1 = np.empty((3, 3))
    g = np.empty((3, 4))
    status = decomposition_into(consts, state[:3], state[3:], a1, g)
    if status != OK:
        return status
    zoh_into(a1, g, Ts, A, B)
    return OK


@njit(cache=True)
def discretize_one(consts, state, Ts):
    """``(A_t (6, 6), B_t (6, 4))`` of eq. (4)-(7) at one ``state`` (6,) = [y, y_dot].

    Callable from other compiled code; raises ``ValueError`` if the pose cannot be assembled.
    """
    A = np.empty((6, 6))
    B = np.empty((6, 4))
    if discretize_into(consts, state, Ts, A, B) != OK:
        raise ValueError("state cannot be assembled: a platform joint is out of reach")
    return A, B


@njit(cache=True)
def discretize_batch(consts, states, Ts, A, B):
    """:func:`discretize_into` over states (n, 6); first bad index or -1."""
    for n in range(states.shape[0]):
        if discretize_into(consts, states[n], Ts, A[n], B[n]) != OK:
            return n
    return -1
