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
    "LANES",
    "ACC_ROWS",
    "RK4_ROWS",
    "LOAD_ROWS",
    "INPUT_ROWS",
    "LOAD",
    "nominal_load",
    "rk4_lanes",
    "min_singularity_lanes",
    # the one-pose dynamics and its 3x3 solve, which the LSU kernels build on
    "dynamics",
    "cholesky3",
    "solve3",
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
#
# The per-arm formulas are scalar functions of scalars, written once and used both by the
# one-machine kernels and by the lane kernels below (one machine per lane, loops over lanes
# that LLVM vectorises).  They are branch-free and compiled with ``error_model="numpy"``
# (no zero-division check, whose branch to an exception would stop vectorisation); no
# division in them can meet a zero for an assemblable arm.


@njit(cache=True, error_model="numpy")
def _arm_at(l1, l2, cx, cy, ax, ay, branch, x, y, c, s):
    """Inverse kinematics of one arm, its constants given as scalars (a loop over lanes then
    reads no array but the lanes'): (ok, cos of the shoulder angle, qx, qy, rx, ry, ux, uy,
    dx, dy, cross) with q = drive axis -> platform joint, r = TCP -> joint, u = proximal,
    d = distal vector and cross = u x d = l1 l2 sin(elbow angle).  ``ok`` is False when the
    joint is out of reach; the vectors after ``ry`` are then those of a stand-in elbow
    (``cos(beta) = 0``, ``cross = 1``): finite, to be ignored.

    The proximal vector is ``q`` turned by the shoulder angle ``branch * beta`` and scaled to
    ``l1``: ``u = l1 / |q| (q cos(beta) + branch sin(beta) E q)`` with ``E`` the quarter turn,
    ``cos(beta)`` from the law of cosines: no trigonometric function per arm.
    """
    rx = c * cx - s * cy
    ry = s * cx + c * cy
    qx = x + rx - ax
    qy = y + ry - ay
    dist2 = qx * qx + qy * qy
    # A joint on its drive axis (dist2 == 0) cannot be assembled either.  Everything is
    # computed, then selected: a select vectorises, a branch around a square root does not.
    reach = dist2 > 0.0
    dist = math.sqrt(dist2)
    dist = dist if reach else 1.0
    cos_beta = (l1 * l1 + dist2 - l2 * l2) / (2.0 * l1 * dist)
    cos_beta = cos_beta if reach else math.inf
    ok = abs(cos_beta) < 1.0
    cb = cos_beta if ok else 0.0
    sin_beta = branch * math.sqrt(1.0 - cb * cb)
    scale = l1 / dist
    ux = scale * (qx * cb - qy * sin_beta)
    uy = scale * (qy * cb + qx * sin_beta)
    dx = qx - ux
    dy = qy - uy
    cross = ux * dy - uy * dx
    cross = cross if ok else 1.0
    return ok, cos_beta, qx, qy, rx, ry, ux, uy, dx, dy, cross


@njit(cache=True)
def _arm(consts, k, x, y, c, s):
    """:func:`_arm_at` of arm ``k`` of the machine ``consts``."""
    return _arm_at(consts[L1], consts[L2], consts[CX + k], consts[CY + k], consts[AX + k],
                   consts[AY + k], consts[BRANCH + k], x, y, c, s)


@njit(cache=True, error_model="numpy")
def _elbow_sine(l1, l2, branch, cross):
    """Signed sine of the elbow angle (positive in the assembly mode) from ``cross``."""
    return -branch * cross / (l1 * l2)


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
            sine[n, k] = _elbow_sine(consts[L1], consts[L2], consts[BRANCH + k], cross)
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
        smallest = min(smallest, _elbow_sine(consts[L1], consts[L2], consts[BRANCH + k], cross))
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
def _inertia(consts):
    """(drive inertia, distal mass, distal inertia, 1 / l2^2): the constants of the arm terms."""
    l2 = consts[L2]
    return consts[DRIVE_INERTIA], consts[DISTAL_MASS], consts[DISTAL_INERTIA], 1.0 / (l2 * l2)


@njit(cache=True, error_model="numpy")
def _arm_rows(inv_l2sq, geometry):
    """Velocity Jacobian rows of an arm of ``geometry`` (rx, ry, ux, uy, dx, dy, cross):
    (j0, j1, j2) of the drive angle (a row of ``J_theta``), (gx*, gy*) of the distal centre of
    mass and (jw*) of the distal link's rotation."""
    rx, ry, ux, uy, dx, dy, cross = geometry
    j0 = dx / cross
    j1 = dy / cross
    j2 = (rx * dy - ry * dx) / cross
    gx0 = 0.5 * (1.0 - uy * j0)
    gx1 = 0.5 * (-uy * j1)
    gx2 = 0.5 * (-ry - uy * j2)
    gy0 = 0.5 * (ux * j0)
    gy1 = 0.5 * (1.0 + ux * j1)
    gy2 = 0.5 * (rx + ux * j2)
    jw0 = (dx * (-ux * j0) - dy * (1.0 + uy * j0)) * inv_l2sq
    jw1 = (dx * (1.0 - ux * j1) - dy * (uy * j1)) * inv_l2sq
    jw2 = (dx * (rx - ux * j2) - dy * (-ry + uy * j2)) * inv_l2sq
    return j0, j1, j2, gx0, gx1, gx2, gy0, gy1, gy2, jw0, jw1, jw2


@njit(cache=True)
def _arm_mass(inertia, rows):
    """The arm's share (m00, m11, m22, m01, m02, m12) of the mass matrix: drive, distal centre
    of mass and distal rotation."""
    i_d, m2, i2, _ = inertia
    j0, j1, j2, gx0, gx1, gx2, gy0, gy1, gy2, jw0, jw1, jw2 = rows
    return (
        i_d * j0 * j0 + m2 * (gx0 * gx0 + gy0 * gy0) + i2 * jw0 * jw0,
        i_d * j1 * j1 + m2 * (gx1 * gx1 + gy1 * gy1) + i2 * jw1 * jw1,
        i_d * j2 * j2 + m2 * (gx2 * gx2 + gy2 * gy2) + i2 * jw2 * jw2,
        i_d * j0 * j1 + m2 * (gx0 * gx1 + gy0 * gy1) + i2 * jw0 * jw1,
        i_d * j0 * j2 + m2 * (gx0 * gx2 + gy0 * gy2) + i2 * jw0 * jw2,
        i_d * j1 * j2 + m2 * (gx1 * gx2 + gy1 * gy2) + i2 * jw1 * jw2,
    )


@njit(cache=True, error_model="numpy")
def _arm_force(inertia, friction, geometry, rows, vx, vy, w, torque):
    """The arm's share of ``J^T u - (c(y, v) + friction J^T J v)`` at platform velocity
    (vx, vy, w) and drive torque ``torque``: the body accelerations at zero platform
    acceleration (differentiating the closure ``|C_i - B_i|^2 = l2^2`` twice)."""
    i_d, m2, i2, inv_l2sq = inertia
    rx, ry, ux, uy, dx, dy, cross = geometry
    j0, j1, j2, gx0, gx1, gx2, gy0, gy1, gy2, jw0, jw1, jw2 = rows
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
    drive = torque - i_d * thdd - friction * thd
    return (
        j0 * drive - m2 * (gx0 * agx + gy0 * agy) - i2 * jw0 * alpha,
        j1 * drive - m2 * (gx1 * agx + gy1 * agy) - i2 * jw1 * alpha,
        j2 * drive - m2 * (gx2 * agx + gy2 * agy) - i2 * jw2 * alpha,
    )


@njit(cache=True)
def dynamics(consts, x, y, phi, vels, torque, friction, mass, jac, forces):
    """Mass matrix, actuator Jacobian and generalised forces of one pose.

    Writes ``mass`` (6,) = (m00, m11, m22, m01, m02, m12) of ``M(y)``, ``jac`` (4, 3) =
    ``J_theta`` and, for every velocity ``v`` of ``vels`` (k, 3), ``forces[k]`` =
    ``J^T u - (c(y, v) + friction J^T J v)`` with ``u = torque`` (4,).  Returns a status.

    ``M = sum_k J_k^T m_k J_k`` over the drive (rotor and proximal link), the distal link's
    centre of mass and rotation, plus the platform; ``c = sum_k J_k^T m_k (dJ_k/dt) v`` from
    the body accelerations at zero platform acceleration.  See ``docs/model.md``.
    """
    inertia = _inertia(consts)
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
        geometry = (rx, ry, ux, uy, dx, dy, cross)
        rows = _arm_rows(inertia[3], geometry)
        jac[k, 0] = rows[0]
        jac[k, 1] = rows[1]
        jac[k, 2] = rows[2]
        d00, d11, d22, d01, d02, d12 = _arm_mass(inertia, rows)
        m00 += d00
        m11 += d11
        m22 += d22
        m01 += d01
        m02 += d02
        m12 += d12
        for v in range(nv):
            f0, f1, f2 = _arm_force(inertia, friction, geometry, rows, vels[v, 0], vels[v, 1],
                                    vels[v, 2], torque[k])
            forces[v, 0] += f0
            forces[v, 1] += f1
            forces[v, 2] += f2
    mass[0] = m00
    mass[1] = m11
    mass[2] = m22
    mass[3] = m01
    mass[4] = m02
    mass[5] = m12
    return OK


@njit(cache=True, error_model="numpy")
def _cholesky_of(m00, m11, m22, m01, m02, m12):
    """Cholesky factor of the SPD 3x3 with these entries."""
    l00 = math.sqrt(m00)
    l10 = m01 / l00
    l20 = m02 / l00
    l11 = math.sqrt(m11 - l10 * l10)
    l21 = (m12 - l20 * l10) / l11
    l22 = math.sqrt(m22 - l20 * l20 - l21 * l21)
    return l00, l10, l20, l11, l21, l22


@njit(cache=True)
def cholesky3(m):
    """Cholesky factor of the SPD 3x3 (m00, m11, m22, m01, m02, m12)."""
    return _cholesky_of(m[0], m[1], m[2], m[3], m[4], m[5])


@njit(cache=True, error_model="numpy")
def solve3(chol, f0, f1, f2):
    """Solve ``L L^T a = f`` for the factor of :func:`cholesky3`."""
    l00, l10, l20, l11, l21, l22 = chol
    z0 = f0 / l00
    z1 = (f1 - l10 * z0) / l11
    z2 = (f2 - l20 * z0 - l21 * z1) / l22
    a2 = z2 / l22
    a1 = (z1 - l21 * a2) / l11
    return (z0 - l10 * a1 - l20 * a2) / l00, a1, a2


@njit(cache=True)
def terms_batch(consts, poses, vels, friction, mass, jac, forces):
    """``dynamics`` over a batch: poses (n, 3), vels (n, k, 3) at zero torque; mass (n, 6),
    jac (n, 4, 3), forces (n, k, 3).  Returns the first unassemblable index or -1."""
    zero = np.zeros(4)
    for n in range(poses.shape[0]):
        status = dynamics(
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
        status = dynamics(
            consts, poses[n, 0], poses[n, 1], poses[n, 2], vels[n], zero, friction, mass, jac,
            drift[n],
        )
        if status != OK:
            return n
        chol = cholesky3(mass)
        for v in range(vels.shape[1]):
            a0, a1, a2 = solve3(chol, drift[n, v, 0], drift[n, v, 1], drift[n, v, 2])
            drift[n, v, 0] = a0
            drift[n, v, 1] = a1
            drift[n, v, 2] = a2
        for k in range(4):  # columns of M^-1 J^T
            a0, a1, a2 = solve3(chol, jac[k, 0], jac[k, 1], jac[k, 2])
            g[n, 0, k] = a0
            g[n, 1, k] = a1
            g[n, 2, k] = a2
    return -1


# ---------------------------------------------------------------- lanes
#
# The same machine for many copies at once: arrays (rows, L), one copy per column ("lane"),
# and every formula a loop over the lanes that calls the scalar functions above, so the
# lanes compute exactly what one machine computes, operation for operation (no fastmath,
# no reassociation), several lanes per SIMD instruction.  The loops neither return early
# nor read ``consts`` (its entries are hoisted: an array that might alias the outputs would
# need more run-time overlap checks than LLVM makes).  A lane that fails is flagged in
# ``bad`` and carried on with zero acceleration, its results meaningless.

#: Copies per pass of the lane kernels (their scratch, ~25 KB, then stays in L1).
LANES = 64
#: Rows of the scratch of :func:`_acceleration_lanes`: cos, sin, mass matrix (6), forces (3).
ACC_ROWS = 11
#: Rows of the scratch of :func:`rk4_lanes`: state, three stage states, four accelerations,
#: the acceleration's scratch.
RK4_ROWS = 36 + ACC_ROWS
#: Rows of the per-lane load of the lane kernels: platform mass [kg], platform inertia
#: [kg m^2] (a payload changes them per copy) and the external wrench on the platform
#: (force x, y [N], moment [N m]), a generalised force on the pose coordinates.
LOAD_ROWS = 5
#: Rows of the inputs of the lane kernels, held over a period: the four drive torques
#: [N m], then the load (LOAD_ROWS).  One array, so that the load costs no argument.
INPUT_ROWS = 4 + LOAD_ROWS
LOAD = 4  # first row of the load in the inputs


@njit(cache=True)
def nominal_load(consts, load):
    """The load (LOAD_ROWS, L) of the machine ``consts`` itself: its platform, no wrench."""
    for lane in range(load.shape[1]):
        load[0, lane] = consts[PLATFORM_MASS]
        load[1, lane] = consts[PLATFORM_INERTIA]
        for i in range(2, LOAD_ROWS):
            load[i, lane] = 0.0


@njit(cache=True, error_model="numpy")
def _angles_lanes(phi, scratch):
    """cos and sin of the angles ``phi`` (L,) into ``scratch[0]``, ``scratch[1]``."""
    for lane in range(phi.shape[0]):
        scratch[0, lane] = math.cos(phi[lane])
        scratch[1, lane] = math.sin(phi[lane])


@njit(cache=True, error_model="numpy")
def _acceleration_lanes(consts, xs, inputs, acc, bad, scratch):
    """Platform accelerations ``M^-1 (J^T u - c - D v + w)`` of the states ``xs`` (6, L)
    under ``inputs`` (INPUT_ROWS, L: torques ``u``, then the load: platform mass and inertia,
    wrench ``w``) into ``acc`` (3, L); ``bad[l]`` (L,) becomes nonzero where the pose cannot be
    assembled (``acc`` 0 there).  ``scratch`` (ACC_ROWS, L)."""
    lanes = xs.shape[1]
    inertia = _inertia(consts)
    friction = consts[FRICTION]
    l1 = consts[L1]
    l2 = consts[L2]
    _angles_lanes(xs[2], scratch)
    for lane in range(lanes):
        # The platform's own mass matrix, and the wrench as the forces' starting value: it
        # enters the equations of motion beside J^T u (docs/model.md, robustness knobs).
        scratch[2, lane] = inputs[LOAD, lane]
        scratch[3, lane] = inputs[LOAD, lane]
        scratch[4, lane] = inputs[LOAD + 1, lane]
        for i in range(5, 8):
            scratch[i, lane] = 0.0
        for i in range(3):
            scratch[8 + i, lane] = inputs[LOAD + 2 + i, lane]
    for k in range(4):
        cx = consts[CX + k]
        cy = consts[CY + k]
        ax = consts[AX + k]
        ay = consts[AY + k]
        branch = consts[BRANCH + k]
        for lane in range(lanes):
            ok, _, _, _, rx, ry, ux, uy, dx, dy, cross = _arm_at(
                l1, l2, cx, cy, ax, ay, branch, xs[0, lane], xs[1, lane], scratch[0, lane],
                scratch[1, lane])
            geometry = (rx, ry, ux, uy, dx, dy, cross)
            rows = _arm_rows(inertia[3], geometry)
            d00, d11, d22, d01, d02, d12 = _arm_mass(inertia, rows)
            scratch[2, lane] += d00
            scratch[3, lane] += d11
            scratch[4, lane] += d22
            scratch[5, lane] += d01
            scratch[6, lane] += d02
            scratch[7, lane] += d12
            f0, f1, f2 = _arm_force(inertia, friction, geometry, rows, xs[3, lane],
                                    xs[4, lane], xs[5, lane], inputs[k, lane])
            scratch[8, lane] += f0
            scratch[9, lane] += f1
            scratch[10, lane] += f2
            bad[lane] += 0.0 if ok else 1.0  # (a select of the loaded value would not vectorise)
    for lane in range(lanes):
        chol = _cholesky_of(scratch[2, lane], scratch[3, lane], scratch[4, lane],
                            scratch[5, lane], scratch[6, lane], scratch[7, lane])
        a0, a1, a2 = solve3(chol, scratch[8, lane], scratch[9, lane], scratch[10, lane])
        fine = bad[lane] == 0.0
        acc[0, lane] = a0 if fine else 0.0
        acc[1, lane] = a1 if fine else 0.0
        acc[2, lane] = a2 if fine else 0.0


@njit(cache=True, error_model="numpy")
def rk4_lanes(consts, inputs, dt, substeps, work, bad):
    """Classical RK4, ``substeps`` steps over ``dt`` with ``inputs`` (INPUT_ROWS, L: torques
    and load) held, of the states ``work[0:6]`` (6, L), in place; ``work`` (RK4_ROWS, L).
    ``bad[l]`` (L,) becomes nonzero where a stage pose cannot be assembled (that lane's state
    is then meaningless)."""
    lanes = work.shape[1]
    x = work[0:6]
    x2 = work[6:12]
    x3 = work[12:18]
    x4 = work[18:24]
    a1 = work[24:27]
    a2 = work[27:30]
    a3 = work[30:33]
    a4 = work[33:36]
    scratch = work[36:RK4_ROWS]
    h = dt / substeps
    # Lanes outermost: one loop (vectorised) per stage, the rows unrolled inside it.
    for _ in range(substeps):
        _acceleration_lanes(consts, x, inputs, a1, bad, scratch)
        for lane in range(lanes):
            for i in range(3):
                x2[i, lane] = x[i, lane] + 0.5 * h * x[i + 3, lane]
                x2[i + 3, lane] = x[i + 3, lane] + 0.5 * h * a1[i, lane]
        _acceleration_lanes(consts, x2, inputs, a2, bad, scratch)
        for lane in range(lanes):
            for i in range(3):
                x3[i, lane] = x[i, lane] + 0.5 * h * x2[i + 3, lane]
                x3[i + 3, lane] = x[i + 3, lane] + 0.5 * h * a2[i, lane]
        _acceleration_lanes(consts, x3, inputs, a3, bad, scratch)
        for lane in range(lanes):
            for i in range(3):
                x4[i, lane] = x[i, lane] + h * x3[i + 3, lane]
                x4[i + 3, lane] = x[i + 3, lane] + h * a3[i, lane]
        _acceleration_lanes(consts, x4, inputs, a4, bad, scratch)
        for lane in range(lanes):
            for i in range(3):
                pos = x[i, lane] + h / 6.0 * (x[i + 3, lane] + 2.0 * x2[i + 3, lane]
                                              + 2.0 * x3[i + 3, lane] + x4[i + 3, lane])
                x[i + 3, lane] = x[i + 3, lane] + h / 6.0 * (
                    a1[i, lane] + 2.0 * a2[i, lane] + 2.0 * a3[i, lane] + a4[i, lane])
                x[i, lane] = pos


@njit(cache=True, error_model="numpy")
def min_singularity_lanes(consts, poses, sine, scratch):
    """:func:`min_singularity` of the poses ``poses`` (3+, L) into ``sine`` (L,);
    ``scratch`` (2+, L)."""
    lanes = poses.shape[1]
    if lanes == 1:  # the same numbers; the lane loops' set-up would triple its cost
        sine[0] = min_singularity(consts, poses[0, 0], poses[1, 0], poses[2, 0])
        return
    l1 = consts[L1]
    l2 = consts[L2]
    _angles_lanes(poses[2], scratch)
    for lane in range(lanes):
        sine[lane] = math.inf
    for k in range(4):
        cx = consts[CX + k]
        cy = consts[CY + k]
        ax = consts[AX + k]
        ay = consts[AY + k]
        branch = consts[BRANCH + k]
        for lane in range(lanes):
            ok, _, _, _, _, _, _, _, _, _, cross = _arm_at(
                l1, l2, cx, cy, ax, ay, branch, poses[0, lane], poses[1, lane],
                scratch[0, lane], scratch[1, lane])
            arm = _elbow_sine(l1, l2, branch, cross) if ok else -math.inf
            sine[lane] = min(sine[lane], arm)


@njit(cache=True)
def acceleration_batch(consts, states, torques, out):
    """Accelerations (n, 3) of states (n, 6) under torques (n, 4); first bad index or -1."""
    for start in range(0, states.shape[0], LANES):
        stop = min(start + LANES, states.shape[0])
        lanes = stop - start
        xs = np.ascontiguousarray(states[start:stop].T)
        inputs = np.empty((INPUT_ROWS, lanes))
        inputs[:LOAD] = torques[start:stop].T
        nominal_load(consts, inputs[LOAD:])
        acc = np.empty((3, lanes))
        bad = np.zeros(lanes)
        _acceleration_lanes(consts, xs, inputs, acc, bad, np.empty((ACC_ROWS, lanes)))
        for lane in range(lanes):
            if bad[lane] != 0.0:
                return start + lane
            for i in range(3):
                out[start + lane, i] = acc[i, lane]
    return -1


# ---------------------------------------------------------------- integration


# Rows of the scratch of _rk4_checked after those of rk4_lanes (whose first six are the state).
_R_TORQUE = RK4_ROWS  # INPUT_ROWS rows: torques, the machine's own platform, no wrench
_R_BAD = _R_TORQUE + INPUT_ROWS  # nonzero where the period failed
_R_SINE = _R_BAD + 1
_R_ROWS = _R_SINE + 1


@njit(cache=True)
def _rk4_checked(consts, dt, substeps, work):
    """:func:`rk4_lanes` of the states and torques in ``work`` (_R_ROWS, L), then the check
    that the end of the period is a pose of the machine too (a fast motion can jump out of
    the assemblable set between the stages): ``work[_R_BAD]`` is nonzero where it failed."""
    bad = work[_R_BAD]
    bad[:] = 0.0
    inputs = work[_R_TORQUE : _R_TORQUE + INPUT_ROWS]
    nominal_load(consts, inputs[LOAD:])
    rk4_lanes(consts, inputs, dt, substeps, work[:RK4_ROWS], bad)
    sine = work[_R_SINE]
    min_singularity_lanes(consts, work[0:3], sine, work[RK4_ROWS - ACC_ROWS : RK4_ROWS])
    for lane in range(work.shape[1]):
        if sine[lane] == -math.inf:
            bad[lane] = 1.0


@njit(cache=True)
def rk4_into(consts, state, torque, dt, substeps, out):
    """Classical RK4, ``substeps`` steps over ``dt`` with ``torque`` (4,) held, from ``state``
    (6,) into ``out`` (6,) (may be the same array).  Returns a status, ``UNASSEMBLABLE`` if a
    stage or the final pose cannot be assembled; on failure ``out`` is left unchanged."""
    work = np.empty((_R_ROWS, 1))
    for i in range(6):
        work[i, 0] = state[i]
    for i in range(4):
        work[_R_TORQUE + i, 0] = torque[i]
    _rk4_checked(consts, dt, substeps, work)
    if work[_R_BAD, 0] != 0.0:
        return UNASSEMBLABLE
    for i in range(6):
        out[i] = work[i, 0]
    return OK


@njit(cache=True)
def rk4_batch(consts, states, torques, dt, substeps, out, status):
    """:func:`rk4_into` for states (n, 6), torques (n, 4) into out (n, 6), status (n,), a
    block of :data:`LANES` states at a time."""
    for start in range(0, states.shape[0], LANES):
        stop = min(start + LANES, states.shape[0])
        work = np.empty((_R_ROWS, stop - start))
        work[0:6] = states[start:stop].T
        work[_R_TORQUE : _R_TORQUE + 4] = torques[start:stop].T
        _rk4_checked(consts, dt, substeps, work)
        for lane in range(stop - start):
            n = start + lane
            if work[_R_BAD, lane] != 0.0:
                status[n] = UNASSEMBLABLE
                continue
            status[n] = OK
            for i in range(6):
                out[n, i] = work[i, lane]
