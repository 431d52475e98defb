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

The equations are implemented once, in the compiled kernels of :mod:`pkm_env.kernels_machine`;
``PKMRobot`` validates arguments and converts shapes.  Every function accepts leading batch
dimensions: poses ``(..., 3)``, velocities ``(..., 3)``,
torques ``(..., 4)``, states ``(..., 6)``.  Units are SI throughout (m, rad, s, kg, N·m).
See ``docs/model.md`` for the derivation and the choice of every default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pkm_env import kernels_machine as machine
from pkm_env.params import N_DRIVES, POSE_DIM, STATE_DIM, RobotParams
from pkm_env.validation import array as _as_array
from pkm_env.validation import period, positive_int

__all__ = ["RobotParams", "PKMRobot", "UnassemblableError"]


class UnassemblableError(ValueError):
    """A pose (or drive-angle set) that the mechanism cannot take."""


def _unassemblable(reach: float) -> UnassemblableError:
    return UnassemblableError(
        "pose cannot be assembled: a platform joint is out of reach of its arm "
        f"(|cos| of the shoulder angle {reach:.4g} >= 1)"
    )


def _flat(arr: np.ndarray, batch: tuple[int, ...], tail: tuple[int, ...]) -> np.ndarray:
    """``arr`` broadcast to ``batch + tail`` as a C-contiguous float64 (n, *tail) array."""
    n = int(np.prod(batch, dtype=np.int64))
    return np.ascontiguousarray(np.broadcast_to(arr, batch + tail).reshape((n,) + tail))


def _is_vector(value, size: int) -> bool:
    """True for a C-contiguous float64 numpy vector of length ``size``."""
    return (
        type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,)
        and value.flags.c_contiguous
    )


def _mass3(mass: np.ndarray) -> np.ndarray:
    """(n, 6) packed (m00, m11, m22, m01, m02, m12) -> (n, 3, 3)."""
    out = np.empty(mass.shape[:-1] + (3, 3))
    for (i, j), k in {(0, 0): 0, (1, 1): 1, (2, 2): 2, (0, 1): 3, (0, 2): 4, (1, 2): 5}.items():
        out[..., i, j] = out[..., j, i] = mass[..., k]
    return out


@dataclass(frozen=True)
class PKMRobot:
    """Kinematics and dynamics of the 4-RRR machine described by ``params``.

    Every method validates its arguments (``ValueError`` naming the argument), converts them
    to contiguous float64 and calls the compiled kernels of :mod:`pkm_env.kernels_machine`,
    which hold the one implementation of the equations.
    """

    params: RobotParams = field(default_factory=RobotParams)

    def __post_init__(self) -> None:
        if not isinstance(self.params, RobotParams):
            raise ValueError(f"params must be a RobotParams, got {type(self.params).__name__}")
        object.__setattr__(self, "_consts", machine.constants(self.params))

    @property
    def kernel_constants(self) -> np.ndarray:
        """Read-only float64 parameter vector (layout: :mod:`pkm_env.kernels_machine`)."""
        return self._consts

    # ------------------------------------------------------------------ kinematics
    @property
    def base_points(self) -> np.ndarray:
        """Drive axes ``A_i`` in the frame, shape (4, 2) [m]."""
        c = self._consts
        return np.stack([c[machine.AX : machine.AX + 4], c[machine.AY : machine.AY + 4]], -1)

    def _kinematics(self, pose, *, strict: bool = True):
        pose = _as_array(pose, "pose", POSE_DIM)
        batch = pose.shape[:-1]
        flat = _flat(pose, batch, (POSE_DIM,))
        n = flat.shape[0]
        theta, sine, reach = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros(n)
        elbows, joints = np.zeros((n, 4, 2)), np.zeros((n, 4, 2))
        jac = np.zeros((n, 4, 3))
        bad = machine.kinematics_batch(self._consts, flat, theta, elbows, joints, jac, sine,
                                       reach)
        if strict and bad >= 0:
            raise _unassemblable(float(np.max(reach)))
        return batch, theta, elbows, joints, jac, sine

    def platform_points(self, pose) -> np.ndarray:
        """Platform joints ``C_i`` in the frame, shape (..., 4, 2) [m]."""
        batch, _, _, joints, _, _ = self._kinematics(pose, strict=False)
        return joints.reshape(batch + (4, 2))

    def inverse_kinematics(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """Drive angles (..., 4) [rad] and elbow points ``B_i`` (..., 4, 2) [m] of ``pose``.

        Raises
        ------
        UnassemblableError (a ``ValueError``) if a platform joint is out of reach.
        """
        batch, theta, elbows, _, _, _ = self._kinematics(pose)
        return theta.reshape(batch + (4,)), elbows.reshape(batch + (4, 2))

    def actuator_jacobian(self, pose) -> np.ndarray:
        """``J_theta`` with ``theta_dot = J_theta y_dot``, shape (..., 4, 3)."""
        batch, _, _, _, jac, _ = self._kinematics(pose)
        return jac.reshape(batch + (4, 3))

    def singularity_measure(self, pose) -> np.ndarray:
        """Sine of each elbow angle (angle from proximal to distal link), shape (..., 4).

        Zero at a serial singularity of that arm (links aligned); the chosen assembly mode
        keeps it positive in every arm's assembly mode (``elbow_branch``).
        """
        batch, _, _, _, _, sine = self._kinematics(pose)
        return sine.reshape(batch + (4,))

    def in_workspace(self, pose) -> np.ndarray:
        """True where ``pose`` lies in the usable workspace, shape (...).

        Usable means: assemblable, ``|x|, |y| <= workspace_half_width``,
        ``|phi| <= workspace_max_rotation`` and every elbow sine at least
        ``singularity_threshold``.  Never raises for finite poses.
        """
        if _is_vector(pose, POSE_DIM):
            if not np.isfinite(pose).all():
                raise ValueError(f"pose must be finite, got {pose}")
            return np.bool_(machine.in_workspace_one(self._consts, pose[0], pose[1], pose[2]))
        pose = _as_array(pose, "pose", POSE_DIM)
        flat = _flat(pose, pose.shape[:-1], (POSE_DIM,))
        out = np.empty(flat.shape[0], dtype=bool)
        machine.in_workspace_batch(self._consts, flat, out)
        return out[0] if pose.ndim == 1 else out.reshape(pose.shape[:-1])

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
        base = self.base_points
        bx = base[:, 0] + p.proximal_length * np.cos(theta)
        by = base[:, 1] + p.proximal_length * np.sin(theta)
        for _ in range(max_iter):
            joints = self.platform_points(pose)
            rx = joints[..., 0] - pose[..., 0:1]  # TCP -> platform joint
            ry = joints[..., 1] - pose[..., 1:2]
            dx = joints[..., 0] - bx
            dy = joints[..., 1] - by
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
        got, _ = self.inverse_kinematics(pose)
        if not np.allclose(np.angle(np.exp(1j * (got - theta))), 0.0, atol=1e-8):
            raise ValueError("forward kinematics converged to another assembly mode")
        return pose

    # ------------------------------------------------------------------ dynamics
    def _terms(self, pose, vel, friction: float):
        """Packed mass (n, 6), Jacobian (n, 4, 3), forces (n, 1, 3) and the batch shape."""
        pose = _as_array(pose, "pose", POSE_DIM)
        if vel is None:
            batch = pose.shape[:-1]
            vels = np.zeros((int(np.prod(batch, dtype=int)), 0, POSE_DIM))
        else:
            vel = _as_array(vel, "vel", POSE_DIM)
            batch = np.broadcast_shapes(pose.shape[:-1], vel.shape[:-1])
            vels = _flat(vel, batch, (POSE_DIM,))[:, None, :]
        flat = _flat(pose, batch, (POSE_DIM,))
        n = flat.shape[0]
        mass, jac = np.empty((n, 6)), np.empty((n, 4, 3))
        forces = np.empty((n, vels.shape[1], 3))
        if machine.terms_batch(self._consts, flat, vels, friction, mass, jac, forces) >= 0:
            self._kinematics(pose)  # raises with the reach of the offending arm
        return batch, mass, jac, forces

    def drift_and_input(self, pose, vels) -> tuple[np.ndarray, np.ndarray]:
        """``f(v_k, y)`` (..., k, 3) for velocities (..., k, 3) at one pose, and ``g(y)``.

        The geometry and mass matrix are computed once per pose: the linear-like
        decomposition needs ``f`` at several velocities of the same pose, and ``g`` with it.
        """
        pose = _as_array(pose, "pose", POSE_DIM)
        vels = _as_array(vels, "vels", POSE_DIM)
        if vels.ndim < 2:
            raise ValueError(f"vels must have shape (..., k, 3), got {vels.shape}")
        k = vels.shape[-2]
        batch = np.broadcast_shapes(pose.shape[:-1], vels.shape[:-2])
        flat = _flat(pose, batch, (POSE_DIM,))
        flat_v = _flat(vels, batch, (k, POSE_DIM))
        n = flat.shape[0]
        drift, g = np.empty((n, k, POSE_DIM)), np.empty((n, POSE_DIM, N_DRIVES))
        if machine.drift_and_input_batch(self._consts, flat, flat_v, drift, g) >= 0:
            self._kinematics(pose)
        return drift.reshape(batch + (k, POSE_DIM)), g.reshape(batch + (POSE_DIM, N_DRIVES))

    def mass_matrix(self, pose) -> np.ndarray:
        """Platform-space inertia ``M(y)``, symmetric positive definite, shape (..., 3, 3)."""
        batch, mass, _, _ = self._terms(pose, None, 0.0)
        return _mass3(mass).reshape(batch + (3, 3))

    def velocity_product(self, pose, vel) -> np.ndarray:
        """Centrifugal and Coriolis term ``c(y, y_dot)`` [N, N, N·m], shape (..., 3)."""
        batch, _, _, forces = self._terms(pose, vel, 0.0)
        return -forces[:, 0].reshape(batch + (3,))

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
        vel = _as_array(vel, "vel", POSE_DIM)
        return self.drift_and_input(pose, vel[..., None, :])[0][..., 0, :]

    def g(self, pose) -> np.ndarray:
        """Input matrix ``g(y) = M^-1 J_theta^T`` of paper eq. (1), shape (..., 3, 4)."""
        pose = _as_array(pose, "pose", POSE_DIM)
        return self.drift_and_input(pose, np.zeros(pose.shape[:-1] + (0, POSE_DIM)))[1]

    def acceleration(self, pose, vel, torque) -> np.ndarray:
        """Platform acceleration ``f + g u`` under drive torques ``torque`` (..., 4) [N·m]."""
        pose = _as_array(pose, "pose", POSE_DIM)
        vel = _as_array(vel, "vel", POSE_DIM)
        torque = _as_array(torque, "torque", N_DRIVES)
        batch = np.broadcast_shapes(pose.shape[:-1], vel.shape[:-1], torque.shape[:-1])
        state = _flat(np.concatenate(np.broadcast_arrays(pose, vel), -1), batch, (STATE_DIM,))
        out = np.empty((state.shape[0], POSE_DIM))
        if machine.acceleration_batch(self._consts, state, _flat(torque, batch, (N_DRIVES,)),
                                      out) >= 0:
            self._kinematics(pose)
        return out.reshape(batch + (POSE_DIM,))

    def step(self, state, torque, dt: float, substeps: int = 1) -> np.ndarray:
        """State ``[y, y_dot]`` (..., 6) after ``dt`` seconds with ``torque`` held (ZOH).

        Classical fixed-step RK4 with ``substeps`` steps over ``dt``.  Raises
        ``UnassemblableError`` if an intermediate or the final pose cannot be assembled.
        """
        dt = period(dt, "dt")
        substeps = positive_int(substeps, "substeps", np.iinfo(np.int64).max)
        if _is_vector(state, STATE_DIM) and _is_vector(torque, N_DRIVES):
            # One machine, already float64: skip the batch machinery (~10x the kernel's cost).
            for name, value in (("state", state), ("torque", torque)):
                if not np.isfinite(value).all():
                    raise ValueError(f"{name} must be finite, got {value}")
            out = np.empty(STATE_DIM)
            if machine.rk4_into(self._consts, state, torque, dt, substeps, out) != machine.OK:
                raise UnassemblableError(
                    "the motion within the step reached a pose that cannot be assembled "
                    f"(state {state})"
                )
            return out
        state = _as_array(state, "state", STATE_DIM)
        torque = _as_array(torque, "torque", N_DRIVES)
        batch = np.broadcast_shapes(state.shape[:-1], torque.shape[:-1])
        flat = _flat(state, batch, (STATE_DIM,))
        out = np.empty_like(flat)
        status = np.empty(flat.shape[0], dtype=np.int64)
        machine.rk4_batch(self._consts, flat, _flat(torque, batch, (N_DRIVES,)), dt, substeps,
                          out, status)
        if np.any(status != machine.OK):
            raise UnassemblableError(
                "the motion within the step reached a pose that cannot be assembled "
                f"(state {flat[int(np.argmax(status != machine.OK))]})"
            )
        return out.reshape(batch + (STATE_DIM,))
