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

from pkm_env import kernels_lsu
from pkm_env.kernels_lsu import TINY_VELOCITY
from pkm_env.params import N_DRIVES, POSE_DIM, STATE_DIM
from pkm_env.robot import PKMRobot
from pkm_env.validation import array as _as_array
from pkm_env.validation import bound, fixed_array, period

__all__ = [
    "linear_like_decomposition", "continuous_matrices", "discretize", "LSUModel", "TINY_VELOCITY",
]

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
    not by finite differences (:func:`pkm_env.kernels_lsu.decomposition_into`).
    """
    pose = _as_array(pose, "pose", POSE_DIM)
    vel = _as_array(vel, "vel", POSE_DIM)
    return _decomposition(robot, *np.broadcast_arrays(pose, vel))[0]


def _decomposition(robot: PKMRobot, pose, vel) -> tuple[np.ndarray, np.ndarray]:
    """(a1, g) for validated ``pose``, ``vel`` of equal shape (..., 3)."""
    batch = pose.shape[:-1]
    flat_p = np.ascontiguousarray(pose.reshape(-1, POSE_DIM))
    flat_v = np.ascontiguousarray(vel.reshape(-1, POSE_DIM))
    n = flat_p.shape[0]
    a1, g = np.empty((n, POSE_DIM, POSE_DIM)), np.empty((n, POSE_DIM, N_DRIVES))
    if kernels_lsu.decomposition_batch(robot.kernel_constants, flat_p, flat_v, a1, g) >= 0:
        robot.inverse_kinematics(pose)  # raises, naming the arm's reach
    return a1.reshape(batch + (POSE_DIM, POSE_DIM)), g.reshape(batch + (POSE_DIM, N_DRIVES))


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

    Eq. (7), in closed form for ``A_c = [[0, I], [0, a1]]``: ``A_t = [[I, Psi1], [0,
    e^{a1 Ts}]]``, ``B_t = [[Psi2 g], [Psi1 g]]`` with ``Psi1``, ``Psi2`` the first and second
    integrals of ``e^{a1 t}`` (fixed-order Taylor with scaling and squaring, see
    :func:`pkm_env.kernels_lsu.zoh_into`; agrees with ``expm`` of the block matrix to rounding).
    Shapes (..., 6, 6) and (..., 6, 4).
    """
    Ts = period(Ts)
    state = _as_array(state, "state", STATE_DIM)
    batch = state.shape[:-1]
    flat = np.ascontiguousarray(state.reshape(-1, STATE_DIM))
    n = flat.shape[0]
    A, B = np.empty((n, STATE_DIM, STATE_DIM)), np.empty((n, STATE_DIM, N_DRIVES))
    if kernels_lsu.discretize_batch(robot.kernel_constants, flat, Ts, A, B) >= 0:
        robot.inverse_kinematics(state[..., :POSE_DIM])
    return A.reshape(batch + (STATE_DIM, STATE_DIM)), B.reshape(batch + (STATE_DIM, N_DRIVES))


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
            value = fixed_array(getattr(self, name), name, shape)
            if name in ("rho", "r") and np.any(value < 0):
                raise ValueError(f"{name} must be non-negative, got {value}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "Ts", period(self.Ts))

    @classmethod
    def from_state(cls, robot: PKMRobot, state, Ts: float, rho, r) -> LSUModel:
        """The model linearised (eq. 4) and discretised (eq. 7) at a state estimate (6,)."""
        state = fixed_array(state, "state", (STATE_DIM,))
        A, B = discretize(robot, state, Ts)
        return cls(A, B, OUTPUT_MATRIX, bound(rho, STATE_DIM, "rho"), bound(r, POSE_DIM, "r"), Ts)

    def predict(self, x, u) -> np.ndarray:
        """Nominal next state ``A x + B u`` (6,) (eq. 7 without noise); ``x`` (6,), ``u`` (4,)."""
        x = fixed_array(x, "x", (STATE_DIM,))
        u = fixed_array(u, "u", (N_DRIVES,))
        return self.A @ x + self.B @ u
