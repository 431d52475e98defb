"""The LSU model: linear-like decomposition and exact discretisation (paper eq. 3–8).

The nonlinear machine ``y_dd = f(y_dot, y) + g(y) u`` (eq. 1) is written at a state estimate
in the linear-like form ``f = a1(y_dot, y) y_dot`` (eq. 3–4; ``a0 = 0`` because
``f(0, y) = 0``), giving the linear time-varying model

    x_dot = A_c x + B_c u,  A_c = [[0, I], [0, a1]],  B_c = [[0], [g]],  y = C x = [I 0] x

(eq. 5–6), which is discretised with a zero-order hold over one period ``Ts`` and completed by
the bounded uniform noises of eq. (7–8): ``x_t = A_t x_{t-1} + B_t u_{t-1} + v_t``,
``y_t = C x_t + n_t`` with ``v_t ~ U(-rho, rho)``, ``n_t ~ U(-r, r)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from pkm_env.robot import N_DRIVES, POSE_DIM, STATE_DIM, PKMRobot, _as_array

__all__ = ["linear_like_decomposition", "continuous_matrices", "discretize", "LSUModel"]

#: A velocity component below this magnitude [m/s or rad/s] is "tiny" in eq. (4): its
#: difference quotient is replaced by its limit, the partial derivative of f.
TINY_VELOCITY = 1e-9

#: Output matrix C = [I 0] of eq. (6): the pose is measured, the velocity is not.
OUTPUT_MATRIX = np.hstack([np.eye(POSE_DIM), np.zeros((POSE_DIM, POSE_DIM))])


def linear_like_decomposition(robot: PKMRobot, pose, vel) -> np.ndarray:
    """``a1(y_dot, y)`` of eq. (4), shape (..., 3, 3), with ``a1 @ y_dot == f(y_dot, y)``.

    Column ``j`` is the difference of ``f`` when the velocity components before and up to
    ``j`` are zeroed in the order x, y, phi, divided by ``y_dot_j``; the columns telescope to
    ``f(y_dot) - f(0) = f(y_dot)``.  Where ``|y_dot_j| < TINY_VELOCITY`` the quotient is
    replaced by its limit, the partial derivative of ``f`` along ``y_dot_j`` at the point
    with components ``0..j`` zeroed.  Because ``f`` is a quadratic form plus a linear
    friction term in ``y_dot`` (at fixed pose), that derivative is computed exactly by
    polarisation, ``df/dv_j (a) = f(a + e_j) - f(a) - q(e_j)`` with ``q`` the quadratic part,
    not by finite differences.
    """
    pose = _as_array(pose, "pose", POSE_DIM)
    vel = _as_array(vel, "vel", POSE_DIM)
    return _decomposition(robot, *np.broadcast_arrays(pose, vel))[0]


def _decomposition(robot: PKMRobot, pose, vel) -> tuple[np.ndarray, np.ndarray]:
    """(a1, g) at one geometry per pose for validated ``pose``, ``vel`` of equal shape."""
    # Velocities with components zeroed in the order x, y, phi: a_0 = v, a_1, a_2 (a_3 = 0).
    zeroed = vel[..., None, :] * _ZEROING
    f_zeroed, g = robot.drift_and_input(pose, zeroed)  # f(a_0), f(a_1), f(a_2); g(y)
    f_next = np.concatenate([f_zeroed[..., 1:, :], np.zeros_like(f_zeroed[..., :1, :])], axis=-2)
    vj = vel[..., :, None]  # one velocity per column
    tiny = np.abs(vj) < TINY_VELOCITY
    columns = (f_zeroed - f_next) / np.where(tiny, 1.0, vj)  # rows here are the columns of a1
    if np.any(tiny):
        # Limit of the quotient: df/dv_j at a_{j+1}.  f = q + l (quadratic + linear friction),
        # so df/dv_j(a) = f(a + e_j) - f(a) - q(e_j) exactly, with q(e_j) = f(e_j) - l(e_j).
        unit = np.broadcast_to(np.eye(POSE_DIM), zeroed.shape)
        shifted = np.concatenate([zeroed[..., 1:, :], np.zeros_like(zeroed[..., :1, :])], axis=-2)
        f_probe, _ = robot.drift_and_input(pose, np.concatenate([shifted + unit, unit], axis=-2))
        linear = -np.linalg.solve(robot.mass_matrix(pose), robot.friction_matrix(pose))
        quad_unit = f_probe[..., 3:, :] - np.swapaxes(linear, -1, -2)
        limit = f_probe[..., :3, :] - f_next - quad_unit
        columns = np.where(tiny, limit, columns)
    return np.swapaxes(columns, -1, -2), g


# Row k zeroes the velocity components before k (eq. 4: y_dot, y_dot_x, y_dot_y).
_ZEROING = np.array([[1.0, 1.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])


def continuous_matrices(robot: PKMRobot, state) -> tuple[np.ndarray, np.ndarray]:
    """``A_c`` (..., 6, 6) and ``B_c`` (..., 6, 4) of eq. (5) at ``state = [y, y_dot]``."""
    state = _as_array(state, "state", STATE_DIM)
    pose, vel = state[..., :POSE_DIM], state[..., POSE_DIM:]
    a1, g = _decomposition(robot, pose, vel)  # validated above, as one array
    batch = state.shape[:-1]
    a_c = np.zeros(batch + (STATE_DIM, STATE_DIM))
    a_c[..., :POSE_DIM, POSE_DIM:] = np.eye(POSE_DIM)
    a_c[..., POSE_DIM:, POSE_DIM:] = a1
    b_c = np.zeros(batch + (STATE_DIM, N_DRIVES))
    b_c[..., POSE_DIM:, :] = g
    return a_c, b_c


def discretize(robot: PKMRobot, state, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold ``A_t = e^{A_c Ts}``, ``B_t = int_0^Ts e^{A_c tau} dtau B_c``.

    Both come from one block matrix exponential ``expm([[A_c, B_c], [0, 0]] Ts)`` (eq. 7).
    Shapes (..., 6, 6) and (..., 6, 4).
    """
    if not np.isfinite(Ts) or Ts <= 0:
        raise ValueError(f"Ts must be a positive finite number, got {Ts}")
    a_c, b_c = continuous_matrices(robot, state)
    n, m = STATE_DIM, N_DRIVES
    block = np.zeros(a_c.shape[:-2] + (n + m, n + m))
    block[..., :n, :n] = a_c * Ts
    block[..., :n, n:] = b_c * Ts
    phi = expm(block)
    return phi[..., :n, :n], phi[..., :n, n:]


@dataclass(frozen=True)
class LSUModel:
    """One step of the LSU model (eq. 7–8): ``x' = A x + B u + v``, ``y = C x + n``.

    Attributes
    ----------
    A : (6, 6), B : (6, 4), C : (3, 6) model matrices.
    rho : (6,) process-noise bound [m, m, rad, m/s, m/s, rad/s], ``v ~ U(-rho, rho)``.
    r : (3,) measurement-noise bound [m, m, rad], ``n ~ U(-r, r)``.
    Ts : sample period [s].
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    rho: np.ndarray
    r: np.ndarray
    Ts: float

    def __post_init__(self) -> None:
        shapes = {"A": (6, 6), "B": (6, 4), "C": (3, 6), "rho": (6,), "r": (3,)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be finite")
            if name in ("rho", "r") and np.any(value < 0):
                raise ValueError(f"{name} must be non-negative, got {value}")
            object.__setattr__(self, name, value)
        if not np.isfinite(self.Ts) or self.Ts <= 0:
            raise ValueError(f"Ts must be a positive finite number, got {self.Ts}")

    @classmethod
    def from_state(cls, robot: PKMRobot, state, Ts: float, rho, r) -> LSUModel:
        """The model linearised (eq. 4) and discretised (eq. 7) at a state estimate (6,)."""
        state = _as_array(state, "state", STATE_DIM)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"state must have shape (6,), got {state.shape}")
        A, B = discretize(robot, state, Ts)
        return cls(A, B, OUTPUT_MATRIX, np.broadcast_to(rho, (6,)), np.broadcast_to(r, (3,)), Ts)

    def predict(self, x, u) -> np.ndarray:
        """Nominal next state ``A x + B u`` (eq. 7 without noise)."""
        return self.A @ np.asarray(x, dtype=float) + self.B @ np.asarray(u, dtype=float)
