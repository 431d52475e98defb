"""The machine: a redundantly actuated planar 4-RRR parallel kinematic machine.

Four rotary drives sit at the corners ``A_i`` of a square frame.  Drive ``i`` turns a
proximal link of length ``l1`` to the elbow ``B_i``; a distal link of length ``l2`` joins
the elbow to the corner ``C_i`` of a square platform through passive revolute joints.  The
platform moves in the horizontal plane (gravity is normal to the plane and does no work);
its pose ``y = (x, y, phi)`` is the tool-centre point (the platform centre, which is also
its centre of mass) and the platform rotation.

Generalised coordinates are the platform pose ``y``; the drive angles follow from the
closed-form inverse kinematics, so the closure constraints are eliminated and the equations
of motion come from the principle of virtual power (Jourdain)::

    M(y) y_dd + c(y, y_d) + D(y) y_d = J_theta(y)^T u                      (paper eq. 1)

    f(y_d, y) = -M^-1 (c + D y_d),   g(y) = M^-1 J_theta^T

with ``M = sum_k J_k^T m_k J_k`` over every body velocity ``v_k = J_k(y) y_d``, the
velocity-product term ``c = sum_k J_k^T m_k (dJ_k/dt) y_d`` written out analytically (no
finite differences), and viscous drive friction ``D = J_theta^T diag(b) J_theta``.

Every function accepts leading batch dimensions: poses ``(..., 3)``, velocities ``(..., 3)``,
torques ``(..., 4)``, states ``(..., 6)``.  Units are SI throughout (m, rad, s, kg, N·m).
See ``docs/model.md`` for the derivation and the choice of every default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np

__all__ = ["RobotParams", "PKMRobot", "UnassemblableError"]

N_DRIVES = 4
POSE_DIM = 3
STATE_DIM = 6


class UnassemblableError(ValueError):
    """A pose (or drive-angle set) that the mechanism cannot take."""


@dataclass(frozen=True)
class RobotParams:
    """Geometry, inertia, friction and limits of the 4-RRR machine (SI units).

    The defaults describe a laboratory machine with a 1 m square frame; ``docs/model.md``
    gives the reason for every number.  Links are modelled as bars with their centre of mass
    at mid-length; each drive is a motor behind a gearbox, so the rotor inertia reaches the
    drive shaft multiplied by ``gear_ratio**2``.
    """

    frame_half_size: float = 0.5
    """Half the side of the square frame; drives at ``(±a, ±a)`` [m]."""
    platform_half_size: float = 0.1
    """Half the side of the square platform; joints at ``(±b, ±b)`` in the platform frame [m]."""
    proximal_length: float = 0.35
    """Drive-to-elbow length ``l1`` [m]."""
    distal_length: float = 0.35
    """Elbow-to-platform length ``l2`` [m]."""
    proximal_mass: float = 0.36
    """Mass of one proximal link [kg]."""
    proximal_inertia: float = 0.00368
    """Inertia of one proximal link about its centre of mass [kg·m²]."""
    distal_mass: float = 0.24
    """Mass of one distal link [kg]."""
    distal_inertia: float = 0.00245
    """Inertia of one distal link about its centre of mass [kg·m²]."""
    platform_mass: float = 0.9
    """Mass of the platform with its tool [kg]."""
    platform_inertia: float = 0.01
    """Inertia of the platform about its centre (the TCP) [kg·m²]."""
    rotor_inertia: float = 3.0e-5
    """Inertia of one motor rotor on the motor side of the gearbox [kg·m²]."""
    gear_ratio: float = 10.0
    """Motor-to-drive speed ratio (rotor inertia is reflected by its square) [-]."""
    drive_friction: float = 0.05
    """Viscous friction at each drive shaft [N·m·s/rad]."""
    torque_limit: float = 1.0
    """Largest torque each drive can apply at its shaft [N·m]."""
    elbow_branch: tuple[int, int, int, int] = (1, 1, 1, 1)
    """Assembly mode: +1 puts the elbow counter-clockwise of the drive-to-platform line."""
    workspace_half_width: float = 0.15
    """Usable workspace: ``|x|, |y|`` of the TCP at most this [m]."""
    workspace_max_rotation: float = 0.5
    """Usable workspace: ``|phi|`` at most this [rad]."""
    singularity_threshold: float = 0.2
    """Usable workspace: sine of every elbow angle at least this [-]."""

    def __post_init__(self) -> None:
        positive = (
            "frame_half_size", "platform_half_size", "proximal_length", "distal_length",
            "proximal_mass", "distal_mass", "platform_mass", "platform_inertia", "gear_ratio",
            "torque_limit", "workspace_half_width", "workspace_max_rotation",
        )
        non_negative = (
            "proximal_inertia", "distal_inertia", "rotor_inertia", "drive_friction",
            "singularity_threshold",
        )
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "elbow_branch":
                if len(value) != N_DRIVES or any(v not in (-1, 1) for v in value):
                    raise ValueError(f"elbow_branch must be four values of +1 or -1, got {value}")
                continue
            if not isinstance(value, (int, float, np.floating, np.integer)) or not np.isfinite(
                value
            ):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
            if f.name in positive and value <= 0:
                raise ValueError(f"{f.name} must be positive, got {value}")
            if f.name in non_negative and value < 0:
                raise ValueError(f"{f.name} must be non-negative, got {value}")
        if self.platform_half_size >= self.frame_half_size:
            raise ValueError(
                f"platform_half_size ({self.platform_half_size}) must be smaller than "
                f"frame_half_size ({self.frame_half_size})"
            )
        if self.singularity_threshold >= 1:
            raise ValueError(
                f"singularity_threshold must be below 1, got {self.singularity_threshold}"
            )
        # The home pose (centre, no rotation) must be assemblable and away from singularity.
        reach = np.sqrt(2.0) * (self.frame_half_size - self.platform_half_size)
        l1, l2 = self.proximal_length, self.distal_length
        cos_elbow = (l1**2 + l2**2 - reach**2) / (2 * l1 * l2)
        if not abs(l1 - l2) < reach < l1 + l2 or np.sqrt(1 - cos_elbow**2) < max(
            self.singularity_threshold, 1e-3
        ):
            raise ValueError(
                "proximal_length and distal_length cannot assemble the home pose: the "
                f"drive-to-platform distance {reach:.4g} m must lie strictly between "
                f"|l1 - l2| = {abs(l1 - l2):.4g} m and l1 + l2 = {l1 + l2:.4g} m with the elbow "
                f"away from singularity"
            )

    @property
    def drive_inertia(self) -> float:
        """Inertia about a drive axis: reflected rotor plus proximal link [kg·m²]."""
        return (
            self.rotor_inertia * self.gear_ratio**2
            + self.proximal_inertia
            + self.proximal_mass * (self.proximal_length / 2) ** 2
        )

    def scaled_masses(self, factor: float) -> RobotParams:
        """The same machine with every mass and inertia multiplied by ``factor``."""
        if not np.isfinite(factor) or factor <= 0:
            raise ValueError(f"mass factor must be a positive finite number, got {factor}")
        names = (
            "proximal_mass", "proximal_inertia", "distal_mass", "distal_inertia",
            "platform_mass", "platform_inertia", "rotor_inertia",
        )
        return self.replace(**{n: getattr(self, n) * factor for n in names})

    def replace(self, **changes) -> RobotParams:
        """A copy with some fields changed (validated like the constructor)."""
        from dataclasses import replace

        return replace(self, **changes)


class Geometry(NamedTuple):
    """Kinematic quantities of one or many poses; arrays of shape ``(..., 4)`` per arm."""

    theta: np.ndarray  # drive angles [rad]
    ux: np.ndarray  # proximal vector A->B, x [m]
    uy: np.ndarray
    dx: np.ndarray  # distal vector B->C, x [m]
    dy: np.ndarray
    rx: np.ndarray  # platform vector TCP->C, x [m]
    ry: np.ndarray
    cross: np.ndarray  # u x d = l1 l2 sin(elbow angle) [m²]
    jac: np.ndarray  # actuator Jacobian (..., 4, 3)


def _as_array(value, name: str, last: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


@dataclass(frozen=True)
class PKMRobot:
    """Kinematics and dynamics of the 4-RRR machine described by ``params``."""

    params: RobotParams = field(default_factory=RobotParams)

    def __post_init__(self) -> None:
        p = self.params
        corner = np.pi / 4 + np.arange(N_DRIVES) * np.pi / 2  # counter-clockwise from (+,+)
        diag = np.sqrt(2.0)
        object.__setattr__(self, "_ax", diag * p.frame_half_size * np.cos(corner))
        object.__setattr__(self, "_ay", diag * p.frame_half_size * np.sin(corner))
        object.__setattr__(self, "_cx", diag * p.platform_half_size * np.cos(corner))
        object.__setattr__(self, "_cy", diag * p.platform_half_size * np.sin(corner))
        object.__setattr__(self, "_branch", np.asarray(p.elbow_branch, dtype=float))
        object.__setattr__(self, "_drive_inertia", p.drive_inertia)
        object.__setattr__(self, "_platform_mass_matrix",
                           np.diag([p.platform_mass, p.platform_mass, p.platform_inertia]))
        # The same constants as Python floats for the one-machine path (numpy scalars are slow).
        arms = zip(self._cx, self._cy, self._ax, self._ay, self._branch, strict=True)
        object.__setattr__(self, "_arms", tuple(tuple(float(v) for v in arm) for arm in arms))

    # ------------------------------------------------------------------ kinematics
    @property
    def base_points(self) -> np.ndarray:
        """Drive axes ``A_i`` in the frame, shape (4, 2) [m]."""
        return np.stack([self._ax, self._ay], axis=-1)

    def platform_points(self, pose) -> np.ndarray:
        """Platform joints ``C_i`` in the frame, shape (..., 4, 2) [m]."""
        pose = _as_array(pose, "pose", POSE_DIM)
        c, s = np.cos(pose[..., 2:3]), np.sin(pose[..., 2:3])
        cx = pose[..., 0:1] + c * self._cx - s * self._cy
        cy = pose[..., 1:2] + s * self._cx + c * self._cy
        return np.stack([cx, cy], axis=-1)

    def _geometry(self, pose: np.ndarray) -> Geometry:
        """Inverse kinematics and actuator Jacobian, unchecked input; raises if unassemblable."""
        p = self.params
        l1, l2 = p.proximal_length, p.distal_length
        c, s = np.cos(pose[..., 2:3]), np.sin(pose[..., 2:3])
        rx = c * self._cx - s * self._cy
        ry = s * self._cx + c * self._cy
        px = pose[..., 0:1] + rx - self._ax  # drive axis -> platform joint
        py = pose[..., 1:2] + ry - self._ay
        dist2 = px * px + py * py
        dist = np.sqrt(dist2)
        with np.errstate(divide="ignore", invalid="ignore"):  # dist == 0: unreachable
            cos_beta = (l1 * l1 + dist2 - l2 * l2) / (2 * l1 * dist)
        if not np.all(np.abs(cos_beta) < 1.0):
            raise UnassemblableError(
                "pose cannot be assembled: a platform joint is out of reach of its arm "
                f"(|cos| of the shoulder angle {np.max(np.abs(cos_beta)):.4g} >= 1)"
            )
        theta = np.arctan2(py, px) + self._branch * np.arccos(cos_beta)
        ux = l1 * np.cos(theta)
        uy = l1 * np.sin(theta)
        dx = px - ux
        dy = py - uy
        cross = ux * dy - uy * dx
        jac = np.stack([dx, dy, rx * dy - ry * dx], axis=-1) / cross[..., None]
        return Geometry(theta, ux, uy, dx, dy, rx, ry, cross, jac)

    def inverse_kinematics(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """Drive angles (..., 4) [rad] and elbow points ``B_i`` (..., 4, 2) [m] of ``pose``.

        Raises
        ------
        UnassemblableError (a ``ValueError``) if a platform joint is out of reach.
        """
        geo = self._geometry(_as_array(pose, "pose", POSE_DIM))
        elbows = np.stack([self._ax + geo.ux, self._ay + geo.uy], axis=-1)
        return geo.theta, elbows

    def actuator_jacobian(self, pose) -> np.ndarray:
        """``J_theta`` with ``theta_dot = J_theta y_dot``, shape (..., 4, 3)."""
        return self._geometry(_as_array(pose, "pose", POSE_DIM)).jac

    def singularity_measure(self, pose) -> np.ndarray:
        """Sine of each elbow angle (angle from proximal to distal link), shape (..., 4).

        Zero at a serial singularity of that arm (links aligned); the chosen assembly mode
        keeps it positive in every arm's assembly mode (``elbow_branch``).
        """
        geo = self._geometry(_as_array(pose, "pose", POSE_DIM))
        return -self._branch * geo.cross / (self.params.proximal_length * self.params.distal_length)

    def in_workspace(self, pose) -> np.ndarray:
        """True where ``pose`` lies in the usable workspace, shape (...).

        Usable means: assemblable, ``|x|, |y| <= workspace_half_width``,
        ``|phi| <= workspace_max_rotation`` and every elbow sine at least
        ``singularity_threshold``.  Never raises for finite poses.
        """
        pose = _as_array(pose, "pose", POSE_DIM)
        p = self.params
        inside = (
            (np.abs(pose[..., 0]) <= p.workspace_half_width)
            & (np.abs(pose[..., 1]) <= p.workspace_half_width)
            & (np.abs(pose[..., 2]) <= p.workspace_max_rotation)
        )
        if pose.ndim == 1:
            sine = self._scalar_min_singularity(*pose.tolist())
            return inside & (sine >= p.singularity_threshold)
        l1, l2 = p.proximal_length, p.distal_length
        pts = self.platform_points(pose)
        px, py = pts[..., 0] - self._ax, pts[..., 1] - self._ay
        dist = np.hypot(px, py)
        with np.errstate(divide="ignore", invalid="ignore"):  # dist == 0: unreachable
            cos_beta = (l1 * l1 + dist * dist - l2 * l2) / (2 * l1 * dist)
        reachable = np.all(np.abs(cos_beta) < 1.0, axis=-1)
        safe_pose = np.where(reachable[..., None], pose, 0.0)
        sing = np.min(self.singularity_measure(safe_pose), axis=-1)
        return inside & reachable & (sing >= p.singularity_threshold)

    def _scalar_min_singularity(self, x: float, y: float, phi: float) -> float:
        """Smallest elbow sine of one pose with Python floats; -inf if it cannot be assembled."""
        p = self.params
        l1, l2 = p.proximal_length, p.distal_length
        c, s = math.cos(phi), math.sin(phi)
        smallest = math.inf
        for cx, cy, ax, ay, branch in self._arms:
            qx = x + c * cx - s * cy - ax
            qy = y + s * cx + c * cy - ay
            dist2 = qx * qx + qy * qy
            if not dist2 > 0.0:
                return -math.inf
            cos_beta = (l1 * l1 + dist2 - l2 * l2) / (2.0 * l1 * math.sqrt(dist2))
            if not abs(cos_beta) < 1.0:
                return -math.inf
            theta = math.atan2(qy, qx) + branch * math.acos(cos_beta)
            ux, uy = l1 * math.cos(theta), l1 * math.sin(theta)
            sine = -branch * (ux * (qy - uy) - uy * (qx - ux)) / (l1 * l2)
            smallest = min(smallest, sine)
        return smallest

    def forward_kinematics(
        self, theta, guess=None, *, tol: float = 1e-12, max_iter: int = 50
    ) -> np.ndarray:
        """Pose (..., 3) from drive angles (..., 4) by Gauss-Newton from ``guess``.

        The four closure equations ``|C_i(y) - B_i(theta_i)|^2 = l2^2`` are solved in the
        least-squares sense (they are consistent for angles that come from a pose).  The guess
        defaults to the home pose and selects the assembly mode of the platform.

        Raises
        ------
        ValueError if Newton does not converge to a pose that closes every arm.
        """
        theta = _as_array(theta, "theta", N_DRIVES)
        p = self.params
        pose = np.zeros(theta.shape[:-1] + (POSE_DIM,)) if guess is None else np.array(
            np.broadcast_to(_as_array(guess, "guess", POSE_DIM), theta.shape[:-1] + (3,)),
            dtype=float,
        )
        bx = self._ax + p.proximal_length * np.cos(theta)
        by = self._ay + p.proximal_length * np.sin(theta)
        for _ in range(max_iter):
            c, s = np.cos(pose[..., 2:3]), np.sin(pose[..., 2:3])
            rx = c * self._cx - s * self._cy
            ry = s * self._cx + c * self._cy
            dx = pose[..., 0:1] + rx - bx
            dy = pose[..., 1:2] + ry - by
            residual = dx * dx + dy * dy - p.distal_length**2  # (..., 4)
            jac = 2 * np.stack([dx, dy, rx * dy - ry * dx], axis=-1)  # (..., 4, 3)
            jac_t = np.swapaxes(jac, -1, -2)
            step = -np.linalg.solve(jac_t @ jac, (jac_t @ residual[..., None]))[..., 0]
            pose = pose + step
            if np.max(np.abs(residual)) < tol * p.distal_length**2 and np.max(
                np.abs(step)
            ) < 1e-13:
                break
        else:
            raise ValueError("forward kinematics did not converge; try a closer guess")
        # Reject a solution in the other assembly mode of an arm.
        geo = self._geometry(pose)
        if not np.allclose(np.angle(np.exp(1j * (geo.theta - theta))), 0.0, atol=1e-8):
            raise ValueError("forward kinematics converged to another assembly mode")
        return pose

    # ------------------------------------------------------------------ dynamics
    def _body_jacobians(self, geo: Geometry) -> np.ndarray:
        """Mass-weighted velocity Jacobians of the arm bodies, shape (..., 16, 3).

        Rows per arm: drive (rotor + proximal link) rotation, distal centre-of-mass x and y,
        distal rotation, each scaled by the square root of its mass or inertia, so that
        ``sum_k J_k^T m_k J_k = S^T S``.
        """
        p = self.params
        jac = geo.jac
        ux, uy, dx, dy, rx, ry = (a[..., None] for a in geo[1:7])
        one = np.ones_like(rx)
        zero = np.zeros_like(rx)
        jcx = np.concatenate([one, zero, -ry], axis=-1)  # platform joint velocity, x
        jcy = np.concatenate([zero, one, rx], axis=-1)
        jbx = -uy * jac  # elbow velocity = theta_dot * E u
        jby = ux * jac
        jgx = 0.5 * (jbx + jcx)
        jgy = 0.5 * (jby + jcy)
        jw = (dx * (jcy - jby) - dy * (jcx - jbx)) / p.distal_length**2
        return np.concatenate(
            [
                np.sqrt(p.drive_inertia) * jac,
                np.sqrt(p.distal_mass) * jgx,
                np.sqrt(p.distal_mass) * jgy,
                np.sqrt(p.distal_inertia) * jw,
            ],
            axis=-2,
        )

    def _mass_matrix(self, geo: Geometry, weighted: np.ndarray) -> np.ndarray:
        return np.swapaxes(weighted, -1, -2) @ weighted + self._platform_mass_matrix

    def _bias_accelerations(self, geo: Geometry, vel: np.ndarray) -> np.ndarray:
        """Mass-weighted body accelerations at zero platform acceleration, shape (..., 16).

        These are ``sqrt(m_k) (dJ_k/dt) y_dot``: what each body accelerates by when the platform
        acceleration is zero, from differentiating the closure ``|C_i - B_i|^2 = l2^2`` twice.
        """
        p = self.params
        theta_d = (geo.jac @ vel[..., None])[..., 0]
        phi_d = vel[..., 2:3]
        # Platform joints: centripetal part only.
        acx = -phi_d * phi_d * geo.rx
        acy = -phi_d * phi_d * geo.ry
        # Relative velocity of the distal link ends.
        ddx = vel[..., 0:1] - phi_d * geo.ry + theta_d * geo.uy
        ddy = vel[..., 1:2] + phi_d * geo.rx - theta_d * geo.ux
        theta_dd = (
            geo.dx * acx + geo.dy * acy
            + theta_d * theta_d * (geo.dx * geo.ux + geo.dy * geo.uy)
            + ddx * ddx + ddy * ddy
        ) / geo.cross
        abx = -theta_dd * geo.uy - theta_d * theta_d * geo.ux
        aby = theta_dd * geo.ux - theta_d * theta_d * geo.uy
        agx = 0.5 * (abx + acx)
        agy = 0.5 * (aby + acy)
        alpha = (geo.dx * (acy - aby) - geo.dy * (acx - abx)) / p.distal_length**2
        return np.concatenate(
            [
                np.sqrt(p.drive_inertia) * theta_dd,
                np.sqrt(p.distal_mass) * agx,
                np.sqrt(p.distal_mass) * agy,
                np.sqrt(p.distal_inertia) * alpha,
            ],
            axis=-1,
        )

    def _terms(self, pose: np.ndarray, vel: np.ndarray):
        """(geometry, M, c + D y_dot) for unchecked input."""
        geo = self._geometry(pose)
        weighted = self._body_jacobians(geo)
        return geo, self._mass_matrix(geo, weighted), self._generalised_bias(geo, weighted, vel)

    def _generalised_bias(self, geo: Geometry, weighted: np.ndarray, vel: np.ndarray):
        """``c + D y_dot`` (..., 3): velocity-product and friction forces."""
        accel = self._bias_accelerations(geo, vel)
        theta_d = (geo.jac @ vel[..., None])[..., 0]
        bias = (np.swapaxes(weighted, -1, -2) @ accel[..., None])[..., 0]
        friction = (np.swapaxes(geo.jac, -1, -2) @ theta_d[..., None])[..., 0]
        return bias + self.params.drive_friction * friction

    def drift_and_input(self, pose, vels) -> tuple[np.ndarray, np.ndarray]:
        """``f(v_k, y)`` (..., k, 3) for velocities (..., k, 3) at one pose, and ``g(y)``.

        The geometry and mass matrix are computed once per pose: the linear-like
        decomposition needs ``f`` at several velocities of the same pose, and ``g`` with it.
        """
        pose = _as_array(pose, "pose", POSE_DIM)
        vels = _as_array(vels, "vels", POSE_DIM)
        if pose.ndim == 1 and vels.ndim == 2:
            mass, jac, forces = self._scalar_dynamics(*pose.tolist(), vels.tolist())
            chol = _cholesky3(mass)
            drift = [_solve_spd3(chol, f) for f in forces]
            g = [_solve_spd3(chol, row) for row in jac]  # columns of M^-1 J^T
            return np.array(drift), np.array(g).T
        geo = self._geometry(pose)
        weighted = self._body_jacobians(geo)
        mass = self._mass_matrix(geo, weighted)
        wide = Geometry(*(a[..., None, :] for a in geo[:-1]), geo.jac[..., None, :, :])
        bias = self._generalised_bias(wide, weighted[..., None, :, :], vels)  # (..., k, 3)
        k = vels.shape[-2]
        rhs = np.concatenate([-np.swapaxes(bias, -1, -2), np.swapaxes(geo.jac, -1, -2)], axis=-1)
        sol = np.linalg.solve(mass, rhs)
        return np.swapaxes(sol[..., :k], -1, -2), sol[..., k:]

    def mass_matrix(self, pose) -> np.ndarray:
        """Platform-space inertia ``M(y)``, symmetric positive definite, shape (..., 3, 3)."""
        geo = self._geometry(_as_array(pose, "pose", POSE_DIM))
        return self._mass_matrix(geo, self._body_jacobians(geo))

    def velocity_product(self, pose, vel) -> np.ndarray:
        """Centrifugal and Coriolis term ``c(y, y_dot)`` [N, N, N·m], shape (..., 3)."""
        pose = _as_array(pose, "pose", POSE_DIM)
        vel = _as_array(vel, "vel", POSE_DIM)
        geo = self._geometry(pose)
        weighted = self._body_jacobians(geo)
        return np.einsum("...ki,...k->...i", weighted, self._bias_accelerations(geo, vel))

    def friction_matrix(self, pose) -> np.ndarray:
        """``D(y) = J_theta^T diag(b) J_theta`` [N·s/m ...], shape (..., 3, 3)."""
        jac = self.actuator_jacobian(pose)
        return self.params.drive_friction * np.swapaxes(jac, -1, -2) @ jac

    def kinetic_energy(self, pose, vel) -> np.ndarray:
        """Kinetic energy of all bodies [J], shape (...)."""
        vel = _as_array(vel, "vel", POSE_DIM)
        mass = self.mass_matrix(pose)
        return 0.5 * np.einsum("...i,...ij,...j->...", vel, mass, vel)

    def f(self, pose, vel) -> np.ndarray:
        """Drift ``f(y_dot, y) = -M^-1 (c + D y_dot)`` of paper eq. (1) [m/s², rad/s²], (..., 3)."""
        pose = _as_array(pose, "pose", POSE_DIM)
        vel = _as_array(vel, "vel", POSE_DIM)
        _, mass, bias = self._terms(pose, vel)
        return -np.linalg.solve(mass, bias[..., None])[..., 0]

    def g(self, pose) -> np.ndarray:
        """Input matrix ``g(y) = M^-1 J_theta^T`` of paper eq. (1), shape (..., 3, 4)."""
        geo = self._geometry(_as_array(pose, "pose", POSE_DIM))
        mass = self._mass_matrix(geo, self._body_jacobians(geo))
        return np.linalg.solve(mass, np.swapaxes(geo.jac, -1, -2))

    def acceleration(self, pose, vel, torque) -> np.ndarray:
        """Platform acceleration ``f + g u`` under drive torques ``torque`` (..., 4) [N·m]."""
        return self._acceleration(
            _as_array(pose, "pose", POSE_DIM),
            _as_array(vel, "vel", POSE_DIM),
            _as_array(torque, "torque", N_DRIVES),
        )

    def _acceleration(self, pose, vel, torque) -> np.ndarray:
        geo, mass, bias = self._terms(pose, vel)
        force = (np.swapaxes(geo.jac, -1, -2) @ torque[..., None])[..., 0] - bias
        return np.linalg.solve(mass, force[..., None])[..., 0]

    def _derivative(self, state, torque) -> np.ndarray:
        return np.concatenate(
            [state[..., 3:], self._acceleration(state[..., :3], state[..., 3:], torque)], axis=-1
        )

    def step(self, state, torque, dt: float, substeps: int = 1) -> np.ndarray:
        """State ``[y, y_dot]`` (..., 6) after ``dt`` seconds with ``torque`` held (ZOH).

        Classical fixed-step RK4 with ``substeps`` steps over ``dt``.  Raises
        ``UnassemblableError`` if an intermediate pose cannot be assembled.
        """
        state = _as_array(state, "state", STATE_DIM)
        torque = _as_array(torque, "torque", N_DRIVES)
        if not dt > 0 or not np.isfinite(dt):
            raise ValueError(f"dt must be a positive finite number, got {dt}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps}")
        return self._rk4(state, torque, dt, int(substeps))

    def _rk4(self, state, torque, dt, substeps) -> np.ndarray:
        if state.ndim == 1 or state.shape[0] == 1 and state.ndim == 2:
            # One machine: plain floats beat numpy's per-call overhead on (4,)-arrays ~8x.
            out = self._rk4_scalar(state.reshape(-1).tolist(), torque.reshape(-1).tolist(), dt,
                                   substeps)
            return np.array(out).reshape(state.shape)
        h = dt / substeps
        for _ in range(substeps):
            k1 = self._derivative(state, torque)
            k2 = self._derivative(state + 0.5 * h * k1, torque)
            k3 = self._derivative(state + 0.5 * h * k2, torque)
            k4 = self._derivative(state + h * k3, torque)
            state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return state

    def _rk4_scalar(self, x: list, u: list, dt: float, substeps: int) -> list:
        h = dt / substeps
        acc = self._scalar_acceleration
        for _ in range(substeps):
            a1 = acc(x, u)
            x2 = [x[i] + 0.5 * h * x[i + 3] for i in range(3)] + [
                x[i + 3] + 0.5 * h * a1[i] for i in range(3)]
            a2 = acc(x2, u)
            x3 = [x[i] + 0.5 * h * x2[i + 3] for i in range(3)] + [
                x[i + 3] + 0.5 * h * a2[i] for i in range(3)]
            a3 = acc(x3, u)
            x4 = [x[i] + h * x3[i + 3] for i in range(3)] + [x[i + 3] + h * a3[i] for i in range(3)]
            a4 = acc(x4, u)
            x = [x[i] + h / 6.0 * (x[i + 3] + 2.0 * x2[i + 3] + 2.0 * x3[i + 3] + x4[i + 3])
                 for i in range(3)] + [
                x[i + 3] + h / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i]) for i in range(3)]
        return x

    def _scalar_acceleration(self, x: list, u: list) -> list:
        """Platform acceleration of one machine with Python floats."""
        mass, _, (force,) = self._scalar_dynamics(x[0], x[1], x[2], (x[3:],), u)
        return _solve_spd3(_cholesky3(mass), force)

    def _scalar_dynamics(self, x: float, y: float, phi: float, vels, torque=(0.0,) * 4):
        """One pose with Python floats: the mass matrix (m00, m11, m22, m01, m02, m12), the
        actuator Jacobian rows (4 x 3), and ``J^T u - (c + D v)`` for each velocity of
        ``vels`` (``u = torque``, zero by default).

        The same equations as the batched ``_terms`` (the test suite checks the two agree to
        rounding); numpy's per-call overhead on (4,)-arrays makes this ~8x faster for one
        machine, which is what the single environment and the controllers evaluate.
        """
        p = self.params
        l1, l2 = p.proximal_length, p.distal_length
        i_d, m2, i2, b = self._drive_inertia, p.distal_mass, p.distal_inertia, p.drive_friction
        inv_l2sq = 1.0 / (l2 * l2)
        c, s = math.cos(phi), math.sin(phi)
        m00 = m11 = p.platform_mass
        m22 = p.platform_inertia
        m01 = m02 = m12 = 0.0
        forces = [[0.0, 0.0, 0.0] for _ in vels]
        jac = []
        for (cx, cy, ax, ay, branch), ui in zip(self._arms, torque, strict=True):
            rx = c * cx - s * cy
            ry = s * cx + c * cy
            qx = x + rx - ax
            qy = y + ry - ay
            dist2 = qx * qx + qy * qy
            # A joint on its drive axis (dist2 == 0) cannot be assembled either.
            cos_beta = (l1 * l1 + dist2 - l2 * l2) / (2.0 * l1 * math.sqrt(dist2)) if (
                dist2 > 0.0) else math.inf
            if not abs(cos_beta) < 1.0:
                raise UnassemblableError(
                    "pose cannot be assembled: a platform joint is out of reach of its arm "
                    f"(|cos| of the shoulder angle {abs(cos_beta):.4g} >= 1)"
                )
            theta = math.atan2(qy, qx) + branch * math.acos(cos_beta)
            ux, uy = l1 * math.cos(theta), l1 * math.sin(theta)
            dx, dy = qx - ux, qy - uy
            cross = ux * dy - uy * dx
            j0, j1, j2 = dx / cross, dy / cross, (rx * dy - ry * dx) / cross
            jac.append((j0, j1, j2))
            # Distal centre of mass and rotation: velocity Jacobian rows.
            gx0, gx1, gx2 = 0.5 * (1.0 - uy * j0), 0.5 * (-uy * j1), 0.5 * (-ry - uy * j2)
            gy0, gy1, gy2 = 0.5 * (ux * j0), 0.5 * (1.0 + ux * j1), 0.5 * (rx + ux * j2)
            jw0 = (dx * (-ux * j0) - dy * (1.0 + uy * j0)) * inv_l2sq
            jw1 = (dx * (1.0 - ux * j1) - dy * (uy * j1)) * inv_l2sq
            jw2 = (dx * (rx - ux * j2) - dy * (-ry + uy * j2)) * inv_l2sq
            m00 += i_d * j0 * j0 + m2 * (gx0 * gx0 + gy0 * gy0) + i2 * jw0 * jw0
            m11 += i_d * j1 * j1 + m2 * (gx1 * gx1 + gy1 * gy1) + i2 * jw1 * jw1
            m22 += i_d * j2 * j2 + m2 * (gx2 * gx2 + gy2 * gy2) + i2 * jw2 * jw2
            m01 += i_d * j0 * j1 + m2 * (gx0 * gx1 + gy0 * gy1) + i2 * jw0 * jw1
            m02 += i_d * j0 * j2 + m2 * (gx0 * gx2 + gy0 * gy2) + i2 * jw0 * jw2
            m12 += i_d * j1 * j2 + m2 * (gx1 * gx2 + gy1 * gy2) + i2 * jw1 * jw2
            for (vx, vy, w), force in zip(vels, forces, strict=True):
                thd = j0 * vx + j1 * vy + j2 * w
                # Accelerations at zero platform acceleration (see _bias_accelerations).
                acx, acy = -w * w * rx, -w * w * ry
                ddx = vx - w * ry + thd * uy
                ddy = vy + w * rx - thd * ux
                thdd = (dx * acx + dy * acy + thd * thd * (dx * ux + dy * uy)
                        + ddx * ddx + ddy * ddy) / cross
                abx = -thdd * uy - thd * thd * ux
                aby = thdd * ux - thd * thd * uy
                agx, agy = 0.5 * (abx + acx), 0.5 * (aby + acy)
                alpha = (dx * (acy - aby) - dy * (acx - abx)) * inv_l2sq
                drive = ui - i_d * thdd - b * thd
                force[0] += j0 * drive - m2 * (gx0 * agx + gy0 * agy) - i2 * jw0 * alpha
                force[1] += j1 * drive - m2 * (gx1 * agx + gy1 * agy) - i2 * jw1 * alpha
                force[2] += j2 * drive - m2 * (gx2 * agx + gy2 * agy) - i2 * jw2 * alpha
        return (m00, m11, m22, m01, m02, m12), jac, forces


def _cholesky3(m) -> tuple:
    """Cholesky factor of the symmetric positive-definite 3x3 (m00, m11, m22, m01, m02, m12)."""
    m00, m11, m22, m01, m02, m12 = m
    l00 = math.sqrt(m00)
    l10 = m01 / l00
    l20 = m02 / l00
    l11 = math.sqrt(m11 - l10 * l10)
    l21 = (m12 - l20 * l10) / l11
    l22 = math.sqrt(m22 - l20 * l20 - l21 * l21)
    return l00, l10, l20, l11, l21, l22


def _solve_spd3(chol, f) -> list:
    """Solve ``L L^T a = f`` for the factor of :func:`_cholesky3`."""
    l00, l10, l20, l11, l21, l22 = chol
    z0 = f[0] / l00
    z1 = (f[1] - l10 * z0) / l11
    z2 = (f[2] - l20 * z0 - l21 * z1) / l22
    a2 = z2 / l22
    a1 = (z1 - l21 * a2) / l11
    return [(z0 - l10 * a1 - l20 * a2) / l00, a1, a2]
