"""Independent oracle: the machine's dynamics in numpy matrix form (tests only).

This is the batched numpy derivation that ``pkm_env`` used before its compiled kernels
(``pkm_env.kernels_machine``, ``kernels_lsu``): body Jacobians stacked as a mass-weighted
matrix ``S`` so that ``M = S^T S``, the velocity-product term as ``S^T (dS/dt) v``,
``numpy.linalg.solve`` (LU) instead of the kernels' Cholesky, the linear-like decomposition by
whole-array quotients and the zero-order hold by ``scipy.linalg.expm`` of the block matrix.
The kernels are tested against it; it is never imported by the package.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.linalg import expm

from pkm_env.params import RobotParams


class Geometry(NamedTuple):
    """Kinematic quantities of one or many poses; arrays of shape ``(..., 4)`` per arm."""

    theta: np.ndarray
    ux: np.ndarray
    uy: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    rx: np.ndarray
    ry: np.ndarray
    cross: np.ndarray
    jac: np.ndarray  # (..., 4, 3)


class OracleRobot:
    """Numpy matrix-form model of the machine described by ``params``."""

    def __init__(self, params: RobotParams | None = None) -> None:
        self.params = p = RobotParams() if params is None else params
        corner = np.pi / 4 + np.arange(4) * np.pi / 2
        diag = np.sqrt(2.0)
        self._ax = diag * p.frame_half_size * np.cos(corner)
        self._ay = diag * p.frame_half_size * np.sin(corner)
        self._cx = diag * p.platform_half_size * np.cos(corner)
        self._cy = diag * p.platform_half_size * np.sin(corner)
        self._branch = np.asarray(p.elbow_branch, dtype=float)
        self._platform = np.diag([p.platform_mass, p.platform_mass, p.platform_inertia])

    def geometry(self, pose) -> Geometry:
        p = self.params
        pose = np.asarray(pose, dtype=float)
        l1, l2 = p.proximal_length, p.distal_length
        c, s = np.cos(pose[..., 2:3]), np.sin(pose[..., 2:3])
        rx = c * self._cx - s * self._cy
        ry = s * self._cx + c * self._cy
        px = pose[..., 0:1] + rx - self._ax
        py = pose[..., 1:2] + ry - self._ay
        dist2 = px * px + py * py
        dist = np.sqrt(dist2)
        cos_beta = (l1 * l1 + dist2 - l2 * l2) / (2 * l1 * dist)
        if not np.all(np.abs(cos_beta) < 1.0):
            raise ValueError("unassemblable")
        theta = np.arctan2(py, px) + self._branch * np.arccos(cos_beta)
        ux, uy = l1 * np.cos(theta), l1 * np.sin(theta)
        dx, dy = px - ux, py - uy
        cross = ux * dy - uy * dx
        jac = np.stack([dx, dy, rx * dy - ry * dx], axis=-1) / cross[..., None]
        return Geometry(theta, ux, uy, dx, dy, rx, ry, cross, jac)

    def body_jacobians(self, geo: Geometry) -> np.ndarray:
        """Mass-weighted body Jacobians ``S`` (..., 16, 3): drive, distal x, y, rotation."""
        p = self.params
        jac = geo.jac
        ux, uy, dx, dy, rx, ry = (a[..., None] for a in geo[1:7])
        one, zero = np.ones_like(rx), np.zeros_like(rx)
        jcx = np.concatenate([one, zero, -ry], axis=-1)
        jcy = np.concatenate([zero, one, rx], axis=-1)
        jbx, jby = -uy * jac, ux * jac
        jgx, jgy = 0.5 * (jbx + jcx), 0.5 * (jby + jcy)
        jw = (dx * (jcy - jby) - dy * (jcx - jbx)) / p.distal_length**2
        return np.concatenate(
            [np.sqrt(p.drive_inertia) * jac, np.sqrt(p.distal_mass) * jgx,
             np.sqrt(p.distal_mass) * jgy, np.sqrt(p.distal_inertia) * jw],
            axis=-2,
        )

    def bias_accelerations(self, geo: Geometry, vel) -> np.ndarray:
        """``sqrt(m_k) (dJ_k/dt) v`` (..., 16): body accelerations at zero platform acceleration."""
        p = self.params
        vel = np.asarray(vel, dtype=float)
        theta_d = (geo.jac @ vel[..., None])[..., 0]
        phi_d = vel[..., 2:3]
        acx, acy = -phi_d * phi_d * geo.rx, -phi_d * phi_d * geo.ry
        ddx = vel[..., 0:1] - phi_d * geo.ry + theta_d * geo.uy
        ddy = vel[..., 1:2] + phi_d * geo.rx - theta_d * geo.ux
        theta_dd = (
            geo.dx * acx + geo.dy * acy + theta_d * theta_d * (geo.dx * geo.ux + geo.dy * geo.uy)
            + ddx * ddx + ddy * ddy
        ) / geo.cross
        abx = -theta_dd * geo.uy - theta_d * theta_d * geo.ux
        aby = theta_dd * geo.ux - theta_d * theta_d * geo.uy
        agx, agy = 0.5 * (abx + acx), 0.5 * (aby + acy)
        alpha = (geo.dx * (acy - aby) - geo.dy * (acx - abx)) / p.distal_length**2
        return np.concatenate(
            [np.sqrt(p.drive_inertia) * theta_dd, np.sqrt(p.distal_mass) * agx,
             np.sqrt(p.distal_mass) * agy, np.sqrt(p.distal_inertia) * alpha],
            axis=-1,
        )

    # ------------------------------------------------------------------ public quantities
    def mass_matrix(self, pose) -> np.ndarray:
        s = self.body_jacobians(self.geometry(pose))
        return np.swapaxes(s, -1, -2) @ s + self._platform

    def velocity_product(self, pose, vel) -> np.ndarray:
        geo = self.geometry(pose)
        s = self.body_jacobians(geo)
        return np.einsum("...ki,...k->...i", s, self.bias_accelerations(geo, vel))

    def friction_force(self, pose, vel) -> np.ndarray:
        jac = self.geometry(pose).jac
        theta_d = (jac @ np.asarray(vel, dtype=float)[..., None])[..., 0]
        return self.params.drive_friction * (np.swapaxes(jac, -1, -2) @ theta_d[..., None])[..., 0]

    def f(self, pose, vel) -> np.ndarray:
        bias = self.velocity_product(pose, vel) + self.friction_force(pose, vel)
        return -np.linalg.solve(self.mass_matrix(pose), bias[..., None])[..., 0]

    def g(self, pose) -> np.ndarray:
        jac = self.geometry(pose).jac
        return np.linalg.solve(self.mass_matrix(pose), np.swapaxes(jac, -1, -2))

    def acceleration(self, pose, vel, torque) -> np.ndarray:
        return self.f(pose, vel) + (self.g(pose) @ np.asarray(torque, float)[..., None])[..., 0]

    def step(self, state, torque, dt: float, substeps: int = 1) -> np.ndarray:
        """Classical RK4 on whole arrays."""
        state = np.asarray(state, dtype=float)

        def deriv(x):
            return np.concatenate([x[..., 3:], self.acceleration(x[..., :3], x[..., 3:], torque)],
                                  axis=-1)

        h = dt / substeps
        for _ in range(substeps):
            k1 = deriv(state)
            k2 = deriv(state + 0.5 * h * k1)
            k3 = deriv(state + 0.5 * h * k2)
            k4 = deriv(state + h * k3)
            state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return state

    # ------------------------------------------------------------------ LSU model
    def decomposition(self, pose, vel, tiny: float = 1e-9) -> np.ndarray:
        """``a1`` of eq. (4) (3, 3) for one pose (3,) and velocity (3,).

        Columns by quotients; a tiny component by the exact derivative of the quadratic-plus-
        linear ``f``: ``df/dv_j (a) = (f(a + h e_j) - f(a - h e_j)) / (2 h)`` (exact for a
        quadratic at any ``h``; ``h = 1`` here).
        """
        vel = np.asarray(vel, dtype=float)
        zeroed = [vel * (np.arange(3) >= j) for j in range(4)]  # a_0 .. a_3 = 0
        cols = []
        for j in range(3):
            if abs(vel[j]) < tiny:
                e = np.eye(3)[j]
                cols.append((self.f(pose, zeroed[j + 1] + e) - self.f(pose, zeroed[j + 1] - e))
                            / 2.0)
            else:
                cols.append((self.f(pose, zeroed[j]) - self.f(pose, zeroed[j + 1])) / vel[j])
        return np.stack(cols, axis=-1)

    def discretize(self, state, Ts: float) -> tuple[np.ndarray, np.ndarray]:
        """ZOH of eq. (7) by ``expm`` of the 10 x 10 block matrix."""
        state = np.asarray(state, dtype=float)
        a1 = self.decomposition(state[:3], state[3:])
        block = np.zeros((10, 10))
        block[:3, 3:6] = np.eye(3) * Ts
        block[3:6, 3:6] = a1 * Ts
        block[3:6, 6:] = self.g(state[:3]) * Ts
        phi = expm(block)
        return phi[:6, :6], phi[:6, 6:]
