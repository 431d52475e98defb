"""The machine's dynamics, once: scalar-style kernels compiled with numba.

Everything the package computes about the 4-RRR machine — inverse kinematics, the actuator
Jacobian, the mass matrix, the velocity-product term, ``f`` and ``g`` of paper eq. (1), the
linear-like decomposition ``a1`` of eq. (4), the exact zero-order hold of eq. (7), RK4 and the
workspace checks — is written here once, in plain scalar Python on ``math`` floats, and
compiled with ``numba.njit(cache=True)``.  :class:`pkm_env.robot.PKMRobot` and
:mod:`pkm_env.lsu` are validated wrappers over these functions; the numpy matrix-form
derivation lives on in ``tests/oracle.py`` as the independent check.

Conventions
-----------
* ``consts`` is the float64 parameter vector of :func:`constants` (also
  ``PKMRobot.kernel_constants``); its layout is given by the index names below.
* Functions ending in ``_into`` write into caller-provided arrays and return a status code
  (:data:`OK` or :data:`UNASSEMBLABLE`), so that compiled callers need no exceptions.
  Batched entry points (``*_batch``) loop over the leading axis inside the kernel.
* Arguments must be C-contiguous float64 arrays: each new dtype or layout would compile a
  new specialisation (seconds), so the Python wrappers convert at the boundary.
* With ``NUMBA_DISABLE_JIT=1`` the same source runs as ordinary Python (slowly), for
  debugging and coverage.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "OK",
    "UNASSEMBLABLE",
    "N_CONSTANTS",
    "TINY_VELOCITY",
    "constants",
    "rk4_into",
    "rk4_batch",
    "acceleration_batch",
    "drift_and_input_batch",
    "terms_batch",
    "kinematics_batch",
    "min_singularity",
    "in_workspace_one",
    "in_workspace_batch",
    "decomposition_into",
    "decomposition_batch",
    "zoh_into",
    "discretize_into",
    "discretize_one",
    "discretize_batch",
    "task_step",
    "task_step_drawn",
    "task_reset",
    "task_observe",
    "warmup",
]

# ---------------------------------------------------------------- parameter vector layout
L1 = 0  # proximal length [m]
L2 = 1  # distal length [m]
DRIVE_INERTIA = 2  # reflected rotor + proximal link about the drive axis [kg m^2]
DISTAL_MASS = 3  # [kg]
DISTAL_INERTIA = 4  # about the distal centre of mass [kg m^2]
FRICTION = 5  # viscous drive friction [N m s/rad]
PLATFORM_MASS = 6  # [kg]
PLATFORM_INERTIA = 7  # [kg m^2]
HALF_WIDTH = 8  # workspace |x|, |y| limit [m]
MAX_ROTATION = 9  # workspace |phi| limit [rad]
SINGULARITY = 10  # smallest admissible elbow sine [-]
TORQUE_LIMIT = 11  # drive torque of a unit action [N m]
CX = 12  # platform joint offsets in the platform frame, x (4) [m]
CY = 16  # ... y (4) [m]
AX = 20  # drive axes in the frame, x (4) [m]
AY = 24  # ... y (4) [m]
BRANCH = 28  # elbow assembly mode, +1 or -1 (4)
N_CONSTANTS = 32

#: Status codes of the ``_into`` kernels.
OK = 0
UNASSEMBLABLE = 1

#: A velocity component below this magnitude [m/s or rad/s] is "tiny" in eq. (4): its
#: difference quotient is replaced by its limit, the partial derivative of f.
TINY_VELOCITY = 1e-9

#: Taylor order and the largest scaled norm of the fixed-order ZOH (see :func:`_phi_functions`):
#: the truncation error is below theta^(K+1) / (K+1)! ~ 2e-17 relative.
_ZOH_ORDER = 14
_ZOH_THETA = 0.5


def constants(params) -> np.ndarray:
    """The read-only float64 parameter vector of a :class:`~pkm_env.params.RobotParams`."""
    out = np.zeros(N_CONSTANTS)
    out[L1] = params.proximal_length
    out[L2] = params.distal_length
    out[DRIVE_INERTIA] = params.drive_inertia
    out[DISTAL_MASS] = params.distal_mass
    out[DISTAL_INERTIA] = params.distal_inertia
    out[FRICTION] = params.drive_friction
    out[PLATFORM_MASS] = params.platform_mass
    out[PLATFORM_INERTIA] = params.platform_inertia
    out[HALF_WIDTH] = params.workspace_half_width
    out[MAX_ROTATION] = params.workspace_max_rotation
    out[SINGULARITY] = params.singularity_threshold
    out[TORQUE_LIMIT] = params.torque_limit
    # Drives and platform joints at the corners, counter-clockwise from (+, +).
    corner = np.pi / 4 + np.arange(4) * np.pi / 2
    diag = np.sqrt(2.0)
    out[CX : CX + 4] = diag * params.platform_half_size * np.cos(corner)
    out[CY : CY + 4] = diag * params.platform_half_size * np.sin(corner)
    out[AX : AX + 4] = diag * params.frame_half_size * np.cos(corner)
    out[AY : AY + 4] = diag * params.frame_half_size * np.sin(corner)
    out[BRANCH : BRANCH + 4] = params.elbow_branch
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------- kinematics


@njit(cache=True)
def _platform_offset(consts, k, c, s):
    """Vector TCP -> platform joint ``k`` in the frame for a platform at angle (cos, sin)."""
    cx = consts[CX + k]
    cy = consts[CY + k]
    return c * cx - s * cy, s * cx + c * cy


@njit(cache=True)
def _arm(consts, k, x, y, c, s):
    """Inverse kinematics of arm ``k``: (ok, cos of the shoulder angle, qx, qy, rx, ry, ux,
    uy, dx, dy, cross) with q = drive axis -> platform joint, r = TCP -> joint, u =
    proximal, d = distal vector and cross = u x d = l1 l2 sin(elbow angle).  ``ok`` is False
    when the joint is out of reach.

    The proximal vector is ``q`` turned by the shoulder angle ``branch * beta`` and scaled to
    ``l1``: ``u = l1 / |q| (q cos(beta) + branch sin(beta) E q)`` with ``E`` the quarter turn,
    ``cos(beta)`` from the law of cosines: no trigonometric function per arm.
    """
    l1 = consts[L1]
    l2 = consts[L2]
    rx, ry = _platform_offset(consts, k, c, s)
    qx = x + rx - consts[AX + k]
    qy = y + ry - consts[AY + k]
    dist2 = qx * qx + qy * qy
    # A joint on its drive axis (dist2 == 0) cannot be assembled either.
    if dist2 > 0.0:
        dist = math.sqrt(dist2)
        cos_beta = (l1 * l1 + dist2 - l2 * l2) / (2.0 * l1 * dist)
    else:
        dist = 0.0
        cos_beta = math.inf
    if not abs(cos_beta) < 1.0:
        return False, cos_beta, qx, qy, rx, ry, 0.0, 0.0, 0.0, 0.0, 0.0
    sin_beta = consts[BRANCH + k] * math.sqrt(1.0 - cos_beta * cos_beta)
    scale = l1 / dist
    ux = scale * (qx * cos_beta - qy * sin_beta)
    uy = scale * (qy * cos_beta + qx * sin_beta)
    dx = qx - ux
    dy = qy - uy
    cross = ux * dy - uy * dx
    return True, cos_beta, qx, qy, rx, ry, ux, uy, dx, dy, cross


@njit(cache=True)
def kinematics_batch(consts, poses, theta, elbows, joints, jac, sine, reach):
    """Inverse kinematics of ``poses`` (n, 3): drive angles (n, 4), elbows (n, 4, 2), platform
    joints (n, 4, 2), actuator Jacobian (n, 4, 3), elbow sines (n, 4) and the largest
    |cos| of a shoulder angle (n,).  Returns the index of the first unassemblable pose or -1;
    the joints are filled for every pose."""
    first = -1
    for n in range(poses.shape[0]):
        x = poses[n, 0]
        y = poses[n, 1]
        c = math.cos(poses[n, 2])
        s = math.sin(poses[n, 2])
        worst = 0.0
        for k in range(4):
            ok, cb, qx, qy, rx, ry, ux, uy, dx, dy, cross = _arm(consts, k, x, y, c, s)
            joints[n, k, 0] = x + rx
            joints[n, k, 1] = y + ry
            worst = max(worst, abs(cb))
            if not ok:
                if first < 0:
                    first = n
                continue
            theta[n, k] = math.atan2(qy, qx) + consts[BRANCH + k] * math.acos(cb)
            elbows[n, k, 0] = consts[AX + k] + ux
            elbows[n, k, 1] = consts[AY + k] + uy
            jac[n, k, 0] = dx / cross
            jac[n, k, 1] = dy / cross
            jac[n, k, 2] = (rx * dy - ry * dx) / cross
            sine[n, k] = -consts[BRANCH + k] * cross / (consts[L1] * consts[L2])
        reach[n] = worst
    return first


@njit(cache=True)
def min_singularity(consts, x, y, phi):
    """Smallest elbow sine of one pose; -inf if it cannot be assembled."""
    c = math.cos(phi)
    s = math.sin(phi)
    smallest = math.inf
    for k in range(4):
        ok, _, _, _, _, _, _, _, _, _, cross = _arm(consts, k, x, y, c, s)
        if not ok:
            return -math.inf
        smallest = min(smallest, -consts[BRANCH + k] * cross / (consts[L1] * consts[L2]))
    return smallest


@njit(cache=True)
def in_workspace_one(consts, x, y, phi):
    """True if the pose lies in the usable workspace (box, rotation, elbow sines)."""
    if not (
        abs(x) <= consts[HALF_WIDTH]
        and abs(y) <= consts[HALF_WIDTH]
        and abs(phi) <= consts[MAX_ROTATION]
    ):
        return False
    return min_singularity(consts, x, y, phi) >= consts[SINGULARITY]


@njit(cache=True)
def in_workspace_batch(consts, poses, out):
    for n in range(poses.shape[0]):
        out[n] = in_workspace_one(consts, poses[n, 0], poses[n, 1], poses[n, 2])


# ---------------------------------------------------------------- dynamics (paper eq. 1)


@njit(cache=True)
def _dynamics(consts, x, y, phi, vels, torque, friction, mass, jac, forces):
    """Mass matrix, actuator Jacobian and generalised forces of one pose.

    Writes ``mass`` (6,) = (m00, m11, m22, m01, m02, m12) of ``M(y)``, ``jac`` (4, 3) =
    ``J_theta`` and, for every velocity ``v`` of ``vels`` (k, 3), ``forces[k]`` =
    ``J^T u - (c(y, v) + friction J^T J v)`` with ``u = torque`` (4,).  Returns a status.

    ``M = sum_k J_k^T m_k J_k`` over the drive (rotor and proximal link), the distal link's
    centre of mass and rotation, plus the platform; ``c = sum_k J_k^T m_k (dJ_k/dt) v`` from
    the body accelerations at zero platform acceleration (differentiating the closure
    ``|C_i - B_i|^2 = l2^2`` twice).  See ``docs/model.md``.
    """
    l2 = consts[L2]
    i_d = consts[DRIVE_INERTIA]
    m2 = consts[DISTAL_MASS]
    i2 = consts[DISTAL_INERTIA]
    inv_l2sq = 1.0 / (l2 * l2)
    c = math.cos(phi)
    s = math.sin(phi)
    m00 = consts[PLATFORM_MASS]
    m11 = consts[PLATFORM_MASS]
    m22 = consts[PLATFORM_INERTIA]
    m01 = 0.0
    m02 = 0.0
    m12 = 0.0
    nv = vels.shape[0]
    for v in range(nv):
        forces[v, 0] = 0.0
        forces[v, 1] = 0.0
        forces[v, 2] = 0.0
    for k in range(4):
        ok, _, _, _, rx, ry, ux, uy, dx, dy, cross = _arm(consts, k, x, y, c, s)
        if not ok:
            return UNASSEMBLABLE
        j0 = dx / cross
        j1 = dy / cross
        j2 = (rx * dy - ry * dx) / cross
        jac[k, 0] = j0
        jac[k, 1] = j1
        jac[k, 2] = j2
        # Distal centre of mass and rotation: velocity Jacobian rows.
        gx0 = 0.5 * (1.0 - uy * j0)
        gx1 = 0.5 * (-uy * j1)
        gx2 = 0.5 * (-ry - uy * j2)
        gy0 = 0.5 * (ux * j0)
        gy1 = 0.5 * (1.0 + ux * j1)
        gy2 = 0.5 * (rx + ux * j2)
        jw0 = (dx * (-ux * j0) - dy * (1.0 + uy * j0)) * inv_l2sq
        jw1 = (dx * (1.0 - ux * j1) - dy * (uy * j1)) * inv_l2sq
        jw2 = (dx * (rx - ux * j2) - dy * (-ry + uy * j2)) * inv_l2sq
        m00 += i_d * j0 * j0 + m2 * (gx0 * gx0 + gy0 * gy0) + i2 * jw0 * jw0
        m11 += i_d * j1 * j1 + m2 * (gx1 * gx1 + gy1 * gy1) + i2 * jw1 * jw1
        m22 += i_d * j2 * j2 + m2 * (gx2 * gx2 + gy2 * gy2) + i2 * jw2 * jw2
        m01 += i_d * j0 * j1 + m2 * (gx0 * gx1 + gy0 * gy1) + i2 * jw0 * jw1
        m02 += i_d * j0 * j2 + m2 * (gx0 * gx2 + gy0 * gy2) + i2 * jw0 * jw2
        m12 += i_d * j1 * j2 + m2 * (gx1 * gx2 + gy1 * gy2) + i2 * jw1 * jw2
        ui = torque[k]
        for v in range(nv):
            vx = vels[v, 0]
            vy = vels[v, 1]
            w = vels[v, 2]
            thd = j0 * vx + j1 * vy + j2 * w
            # Accelerations at zero platform acceleration: platform joint (centripetal only),
            # relative velocity of the distal link ends, drive, elbow, distal link.
            acx = -w * w * rx
            acy = -w * w * ry
            ddx = vx - w * ry + thd * uy
            ddy = vy + w * rx - thd * ux
            thdd = (
                dx * acx + dy * acy + thd * thd * (dx * ux + dy * uy) + ddx * ddx + ddy * ddy
            ) / cross
            abx = -thdd * uy - thd * thd * ux
            aby = thdd * ux - thd * thd * uy
            agx = 0.5 * (abx + acx)
            agy = 0.5 * (aby + acy)
            alpha = (dx * (acy - aby) - dy * (acx - abx)) * inv_l2sq
            drive = ui - i_d * thdd - friction * thd
            forces[v, 0] += j0 * drive - m2 * (gx0 * agx + gy0 * agy) - i2 * jw0 * alpha
            forces[v, 1] += j1 * drive - m2 * (gx1 * agx + gy1 * agy) - i2 * jw1 * alpha
            forces[v, 2] += j2 * drive - m2 * (gx2 * agx + gy2 * agy) - i2 * jw2 * alpha
    mass[0] = m00
    mass[1] = m11
    mass[2] = m22
    mass[3] = m01
    mass[4] = m02
    mass[5] = m12
    return OK


@njit(cache=True)
def _cholesky3(m):
    """Cholesky factor of the SPD 3x3 (m00, m11, m22, m01, m02, m12)."""
    l00 = math.sqrt(m[0])
    l10 = m[3] / l00
    l20 = m[4] / l00
    l11 = math.sqrt(m[1] - l10 * l10)
    l21 = (m[5] - l20 * l10) / l11
    l22 = math.sqrt(m[2] - l20 * l20 - l21 * l21)
    return l00, l10, l20, l11, l21, l22


@njit(cache=True)
def _solve3(chol, f0, f1, f2):
    """Solve ``L L^T a = f`` for the factor of :func:`_cholesky3`."""
    l00, l10, l20, l11, l21, l22 = chol
    z0 = f0 / l00
    z1 = (f1 - l10 * z0) / l11
    z2 = (f2 - l20 * z0 - l21 * z1) / l22
    a2 = z2 / l22
    a1 = (z1 - l21 * a2) / l11
    return (z0 - l10 * a1 - l20 * a2) / l00, a1, a2


@njit(cache=True)
def terms_batch(consts, poses, vels, friction, mass, jac, forces):
    """``_dynamics`` over a batch: poses (n, 3), vels (n, k, 3) at zero torque; mass (n, 6),
    jac (n, 4, 3), forces (n, k, 3).  Returns the first unassemblable index or -1."""
    zero = np.zeros(4)
    for n in range(poses.shape[0]):
        status = _dynamics(
            consts, poses[n, 0], poses[n, 1], poses[n, 2], vels[n], zero, friction, mass[n],
            jac[n], forces[n],
        )
        if status != OK:
            return n
    return -1


@njit(cache=True)
def drift_and_input_batch(consts, poses, vels, drift, g):
    """``f(v_k, y)`` (n, k, 3) for vels (n, k, 3) and ``g(y) = M^-1 J^T`` (n, 3, 4) at poses
    (n, 3), one geometry and one factorisation per pose.  Returns the first unassemblable
    index or -1."""
    mass = np.empty(6)
    jac = np.empty((4, 3))
    zero = np.zeros(4)
    friction = consts[FRICTION]
    for n in range(poses.shape[0]):
        status = _dynamics(
            consts, poses[n, 0], poses[n, 1], poses[n, 2], vels[n], zero, friction, mass, jac,
            drift[n],
        )
        if status != OK:
            return n
        chol = _cholesky3(mass)
        for v in range(vels.shape[1]):
            a0, a1, a2 = _solve3(chol, drift[n, v, 0], drift[n, v, 1], drift[n, v, 2])
            drift[n, v, 0] = a0
            drift[n, v, 1] = a1
            drift[n, v, 2] = a2
        for k in range(4):  # columns of M^-1 J^T
            a0, a1, a2 = _solve3(chol, jac[k, 0], jac[k, 1], jac[k, 2])
            g[n, 0, k] = a0
            g[n, 1, k] = a1
            g[n, 2, k] = a2
    return -1


@njit(cache=True)
def _acceleration(consts, state, torque, out, vel, force, mass, jac):
    """Platform acceleration ``f + g u`` of one state (6,) into ``out`` (3,); a status."""
    vel[0, 0] = state[3]
    vel[0, 1] = state[4]
    vel[0, 2] = state[5]
    status = _dynamics(
        consts, state[0], state[1], state[2], vel, torque, consts[FRICTION], mass, jac, force
    )
    if status != OK:
        return status
    a0, a1, a2 = _solve3(_cholesky3(mass), force[0, 0], force[0, 1], force[0, 2])
    out[0] = a0
    out[1] = a1
    out[2] = a2
    return OK


@njit(cache=True)
def acceleration_batch(consts, states, torques, out):
    """Accelerations (n, 3) of states (n, 6) under torques (n, 4); first bad index or -1."""
    vel = np.empty((1, 3))
    force = np.empty((1, 3))
    mass = np.empty(6)
    jac = np.empty((4, 3))
    for n in range(states.shape[0]):
        if _acceleration(consts, states[n], torques[n], out[n], vel, force, mass, jac) != OK:
            return n
    return -1


# ---------------------------------------------------------------- integration


@njit(cache=True)
def _rk4(consts, state, torque, dt, substeps, work, jac):
    """RK4 core: integrates ``state`` (6,) into ``work[0]`` (scratch ``work`` (11, 6), ``jac``
    (4, 3)); returns ``UNASSEMBLABLE`` if a stage pose cannot be assembled."""
    x = work[0]
    x2 = work[1]
    x3 = work[2]
    x4 = work[3]
    a1 = work[4, :3]
    a2 = work[5, :3]
    a3 = work[6, :3]
    a4 = work[7, :3]
    vel = work[8:9, :3]
    force = work[9:10, :3]
    mass = work[10]
    for i in range(6):
        x[i] = state[i]
    h = dt / substeps
    for _ in range(substeps):
        if _acceleration(consts, x, torque, a1, vel, force, mass, jac) != OK:
            return UNASSEMBLABLE
        for i in range(3):
            x2[i] = x[i] + 0.5 * h * x[i + 3]
            x2[i + 3] = x[i + 3] + 0.5 * h * a1[i]
        if _acceleration(consts, x2, torque, a2, vel, force, mass, jac) != OK:
            return UNASSEMBLABLE
        for i in range(3):
            x3[i] = x[i] + 0.5 * h * x2[i + 3]
            x3[i + 3] = x[i + 3] + 0.5 * h * a2[i]
        if _acceleration(consts, x3, torque, a3, vel, force, mass, jac) != OK:
            return UNASSEMBLABLE
        for i in range(3):
            x4[i] = x[i] + h * x3[i + 3]
            x4[i + 3] = x[i + 3] + h * a3[i]
        if _acceleration(consts, x4, torque, a4, vel, force, mass, jac) != OK:
            return UNASSEMBLABLE
        for i in range(3):
            pos = x[i] + h / 6.0 * (x[i + 3] + 2.0 * x2[i + 3] + 2.0 * x3[i + 3] + x4[i + 3])
            x[i + 3] = x[i + 3] + h / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])
            x[i] = pos
    return OK


@njit(cache=True)
def rk4_into(consts, state, torque, dt, substeps, out):
    """Classical RK4, ``substeps`` steps over ``dt`` with ``torque`` (4,) held, from ``state``
    (6,) into ``out`` (6,) (may be the same array).  Returns a status, ``UNASSEMBLABLE`` if a
    stage or the final pose cannot be assembled; on failure ``out`` is left unchanged."""
    work = np.empty((11, 6))
    jac = np.empty((4, 3))
    if _rk4(consts, state, torque, dt, substeps, work, jac) != OK:
        return UNASSEMBLABLE
    x = work[0]
    # The end of the period must be a pose of the machine too (a fast motion can jump out
    # of the assemblable set between the stages).
    if min_singularity(consts, x[0], x[1], x[2]) == -math.inf:
        return UNASSEMBLABLE
    for i in range(6):
        out[i] = x[i]
    return OK


@njit(cache=True)
def rk4_batch(consts, states, torques, dt, substeps, out, status):
    """:func:`rk4_into` for states (n, 6), torques (n, 4) into out (n, 6), status (n,)."""
    for n in range(states.shape[0]):
        status[n] = rk4_into(consts, states[n], torques[n], dt, substeps, out[n])


# ---------------------------------------------------------------- LSU model (eq. 4-7)


@njit(cache=True)
def decomposition_into(consts, pose, vel, a1, g):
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
    status = _dynamics(
        consts, pose[0], pose[1], pose[2], vels, np.zeros(4), consts[FRICTION], mass, jac,
        forces,
    )
    if status != OK:
        return status
    chol = _cholesky3(mass)
    f = np.empty((nv + 1, 3))
    for v in range(nv):
        f[v, 0], f[v, 1], f[v, 2] = _solve3(chol, forces[v, 0], forces[v, 1], forces[v, 2])
    for k in range(4):
        g[0, k], g[1, k], g[2, k] = _solve3(chol, jac[k, 0], jac[k, 1], jac[k, 2])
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
            l0, l1, l2 = _solve3(chol, d0, d1, d2)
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
def _phi_functions(a1, Ts, e, psi1, psi2):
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


# ---------------------------------------------------------------- the tracking task

#: Termination codes of :func:`task_step` (index into ``pkm_env.task.TERMINATIONS`` + 1).
RUNNING = 0
LEFT_WORKSPACE = 1
SINGULAR = 2
TRACKING_ERROR = 3

#: Return values of :func:`task_step` that refuse the step (nothing is changed).
STEP_DONE = 0
EPISODE_ENDED = 1
REFERENCE_OVER = 2

# Layout of the packed task arrays (see pkm_env.task.TrackingTask).
F_STATE = 0  # fstate[:, 0:6]: true state [y, y_dot]
F_NOISE = 6  # fstate[:, 6:9]: measurement noise of the current observation
F_ACTION = 9  # fstate[:, 9:13]: previous (clipped) action
F_COLUMNS = 13
I_T = 0  # istate[:, 0]: step index t
I_LENGTH = 1  # reference length
I_CLIPS = 2  # clipped steps this episode
I_ENDED = 3  # 1 once terminated or the reference is over, until reset
I_COLUMNS = 4
P_TS = 0  # params[0]: sample period [s]
P_ACTION_COST = 1
P_RHO = 2  # params[2:8]
P_R = 8  # params[8:11]
P_MAX_ERROR = 11  # params[11:14]
P_ERROR_SCALE = 14  # params[14:17]
P_COLUMNS = 17
O_REWARD = 0  # out[:, 0]
O_CODE = 1
O_CLIPPED = 2
O_TRUNCATED = 3
O_TORQUE = 4  # out[:, 4:8]
O_ERROR = 8  # out[:, 8:11]
O_COLUMNS = 11


@njit(cache=True)
def task_observe(idx, fstate, istate, refs, preview, obs):
    """Observations (k, 3 (1 + H) + 4) float32 of the copies ``idx``: measured pose
    ``y + n``, the reference preview ``refs[n, t+1 .. t+H]`` and the previous action."""
    for j in range(idx.shape[0]):
        n = idx[j]
        t = istate[n, I_T]
        for i in range(3):
            obs[j, i] = fstate[n, F_STATE + i] + fstate[n, F_NOISE + i]
        for h in range(preview):
            for i in range(3):
                obs[j, 3 + 3 * h + i] = refs[n, t + 1 + h, i]
        base = 3 + 3 * preview
        for i in range(4):
            obs[j, base + i] = fstate[n, F_ACTION + i]


@njit(cache=True)
def task_reset(consts, params, offset_bound, idx, rngs, start, fstate, istate):
    """Reset the copies ``idx`` to rest at ``start`` (3,) plus a random offset.

    Per copy ``n = idx[j]``, drawing from ``rngs[n]`` in the order of
    ``pkm_env.task.TrackingTask.reset``: the offset ``U(-1, 1)^3 * offset_bound``, then the
    measurement noise ``U(-1, 1)^3 * r``.  Returns -1, or the index ``j`` of the first copy
    whose initial pose lies outside the usable workspace (that copy and the following ones
    are left as they were, the generator of ``idx[j]`` advanced by its offset draw).
    """
    for j in range(idx.shape[0]):
        n = idx[j]
        rng = rngs[n]
        o0 = rng.uniform(-1.0, 1.0) * offset_bound[0]
        o1 = rng.uniform(-1.0, 1.0) * offset_bound[1]
        o2 = rng.uniform(-1.0, 1.0) * offset_bound[2]
        x = start[0] + o0
        y = start[1] + o1
        phi = start[2] + o2
        if not in_workspace_one(consts, x, y, phi):
            return j
        fstate[n, F_STATE] = x
        fstate[n, F_STATE + 1] = y
        fstate[n, F_STATE + 2] = phi
        for i in range(3):
            fstate[n, F_STATE + 3 + i] = 0.0
        for i in range(3):
            fstate[n, F_NOISE + i] = rng.uniform(-1.0, 1.0) * params[P_R + i]
        for i in range(4):
            fstate[n, F_ACTION + i] = 0.0
        istate[n, I_T] = 0
        istate[n, I_CLIPS] = 0
        istate[n, I_ENDED] = 0
    return -1


@njit(cache=True)
def _refusal(idx, istate):
    """``EPISODE_ENDED`` / ``REFERENCE_OVER`` if a copy of ``idx`` cannot step, else
    ``STEP_DONE``."""
    for j in range(idx.shape[0]):
        n = idx[j]
        if istate[n, I_ENDED] != 0:
            return EPISODE_ENDED
        if istate[n, I_T] >= istate[n, I_LENGTH] - 1:
            return REFERENCE_OVER
    return STEP_DONE


@njit(cache=True)
def task_step(consts, params, substeps, idx, rngs, actions, fstate, istate, refs, out, obs):
    """:func:`task_step_drawn` with the noise drawn from the copies' generators ``rngs`` (a
    ``numba.typed.List``): 9 uniforms in [-1, 1) from ``rngs[idx[j]]`` per copy, the draw
    order of ``rng.uniform(-1, 1, 9)``.  Refuses (returns ``EPISODE_ENDED`` or
    ``REFERENCE_OVER``, drawing and changing nothing) if a copy's episode has ended."""
    status = _refusal(idx, istate)
    if status != STEP_DONE:
        return status
    noise = np.empty((idx.shape[0], 9))
    for j in range(idx.shape[0]):
        rng = rngs[idx[j]]
        for i in range(9):
            noise[j, i] = rng.uniform(-1.0, 1.0)
    return task_step_drawn(consts, params, substeps, idx, noise, actions, fstate, istate, refs,
                           out, obs)


@njit(cache=True)
def task_step_drawn(consts, params, substeps, idx, noise, actions, fstate, istate, refs, out,
                    obs):
    """One period of the noisy machine (paper eq. 7-8) for the copies ``idx`` (k,).

    Refuses (returns ``EPISODE_ENDED`` or ``REFERENCE_OVER``, changing nothing) if a copy's
    episode has ended.  Otherwise, per copy ``n = idx[j]``: clip ``actions[j]`` (4,) to
    [-1, 1], hold the torque over ``Ts`` (RK4 with ``substeps``), add the process noise
    ``noise[j, :6] * rho`` (``noise`` (k, 9): uniforms in [-1, 1)), set the measurement
    noise ``noise[j, 6:] * r``, advance ``t``, score the true pose against ``refs[n, t]``,
    write the per-step outputs ``out[j]`` and the observation ``obs[j]``.  A period whose
    motion reaches an unassemblable pose (at a stage of RK4 or at its end, noise included)
    keeps the state before the step and ends the episode as ``LEFT_WORKSPACE``.  Returns
    ``STEP_DONE``.
    """
    status = _refusal(idx, istate)
    if status != STEP_DONE:
        return status
    limit = consts[TORQUE_LIMIT]
    work = np.empty((11, 6))
    jac = np.empty((4, 3))
    new = work[0]
    u = np.empty(4)
    noisy = np.empty(6)
    cost_per_drive = params[P_ACTION_COST] / 4
    for j in range(idx.shape[0]):
        n = idx[j]
        state = fstate[n, F_STATE : F_STATE + 6]
        was_clipped = False
        effort = 0.0
        for i in range(4):
            a = actions[j, i]
            ca = min(max(a, -1.0), 1.0)
            if ca != a:
                was_clipped = True
            fstate[n, F_ACTION + i] = ca
            effort += ca * ca
            u[i] = ca * limit
            out[j, O_TORQUE + i] = u[i]
        failed = _rk4(consts, state, u, params[P_TS], substeps, work, jac) != OK
        for i in range(6):
            noisy[i] = new[i] + noise[j, i] * params[P_RHO + i]
        for i in range(3):
            fstate[n, F_NOISE + i] = noise[j, 6 + i] * params[P_R + i]
        # The new pose must be one the machine can take; if not, the state stays put.
        sine = -math.inf if failed else min_singularity(consts, noisy[0], noisy[1], noisy[2])
        if sine == -math.inf:
            failed = True
        else:
            for i in range(6):
                state[i] = noisy[i]
        t = istate[n, I_T] + 1
        istate[n, I_T] = t
        out[j, O_CLIPPED] = 1.0 if was_clipped else 0.0
        if was_clipped:
            istate[n, I_CLIPS] += 1
        far = False
        score = 0.0
        for i in range(3):
            e = state[i] - refs[n, t, i]
            out[j, O_ERROR + i] = e
            if abs(e) > params[P_MAX_ERROR + i]:
                far = True
            q = e / params[P_ERROR_SCALE + i]
            score += q * q
        x = state[0]
        y = state[1]
        phi = state[2]
        outside = (
            abs(x) > consts[HALF_WIDTH]
            or abs(y) > consts[HALF_WIDTH]
            or abs(phi) > consts[MAX_ROTATION]
        )
        c = RUNNING
        if failed or outside:
            c = LEFT_WORKSPACE
        elif sine < consts[SINGULARITY]:
            c = SINGULAR
        elif far:
            c = TRACKING_ERROR
        out[j, O_CODE] = c
        over = c == RUNNING and t >= istate[n, I_LENGTH] - 1
        out[j, O_TRUNCATED] = 1.0 if over else 0.0
        if c != RUNNING or over:
            istate[n, I_ENDED] = 1
        if c == RUNNING:
            out[j, O_REWARD] = 1.0 / (1.0 + (score + cost_per_drive * effort))
        else:
            out[j, O_REWARD] = 0.0
    task_observe(idx, fstate, istate, refs, obs.shape[1] // 3 - 2, obs)
    return STEP_DONE


# ---------------------------------------------------------------- JIT hygiene


def warmup(with_vector: bool = True) -> None:
    """Compile (or load from the on-disk cache) every kernel with the package's signatures.

    Call once in a parent process before forking workers, so that they do not each compile
    or load.  ``with_vector=False`` skips what only the vector environment uses (its
    ``numba.typed.List`` of generators compiles numba's list code, ~1.4 s, uncached).
    """
    from pkm_env.params import RobotParams

    consts = constants(RobotParams())
    state = np.zeros((1, 6))
    torque = np.zeros((1, 4))
    rk4_batch(consts, state, torque, 0.01, 1, np.empty((1, 6)), np.empty(1, np.int64))
    discretize_batch(consts, state, 0.01, np.empty((1, 6, 6)), np.empty((1, 6, 4)))
    discretize_one(consts, state[0], 0.01)
    decomposition_batch(consts, state[:, :3], state[:, 3:], np.empty((1, 3, 3)),
                        np.empty((1, 3, 4)))
    in_workspace_batch(consts, state[:, :3], np.empty(1, np.bool_))
    kinematics_batch(consts, state[:, :3], np.empty((1, 4)), np.empty((1, 4, 2)),
                     np.empty((1, 4, 2)), np.empty((1, 4, 3)), np.empty((1, 4)), np.empty(1))
    drift_and_input_batch(consts, state[:, :3], np.zeros((1, 1, 3)), np.empty((1, 1, 3)),
                          np.empty((1, 3, 4)))
    terms_batch(consts, state[:, :3], np.zeros((1, 1, 3)), 0.0, np.empty((1, 6)),
                np.empty((1, 4, 3)), np.empty((1, 1, 3)))
    acceleration_batch(consts, state, torque, np.empty((1, 3)))
    from pkm_env.task import TaskConfig, TrackingTask

    task = TrackingTask(TaskConfig(), 1)
    rng = np.random.default_rng(0)
    task.reset(0, rng, None)
    task.step(np.zeros((1, 4)), [rng], np.zeros(1, dtype=np.int64))
    if with_vector:
        from numba import typed

        rngs = typed.List([rng])
        task.step(np.zeros((1, 4)), rngs, np.zeros(1, dtype=np.int64))
        task.autoreset(np.zeros(1, dtype=np.int64), [rng], rngs)
    task.observe()
