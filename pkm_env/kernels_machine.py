"""The 4-RRR machine, compiled: parameter layout, kinematics, dynamics, RK4, workspace checks.

Everything the package computes about the machine itself -- inverse kinematics, the actuator
Jacobian, the mass matrix, the velocity-product term, ``f`` and ``g`` of paper eq. (1), RK4 and
the workspace checks -- is written here once, in plain scalar Python on ``math`` floats, and
compiled with ``numba.njit(cache=True)``.  :class:`pkm_env.robot.PKMRobot` is the validated
wrapper; the conventions shared by every kernel module are in ``docs/kernels.md``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "OK",
    "UNASSEMBLABLE",
    "N_CONSTANTS",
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
