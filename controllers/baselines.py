"""Classical baselines with the common ``predict`` signature.

* :class:`ComputedTorquePolicy` — the classic for parallel machines: inverse-dynamics
  feed-forward along the reference plus PD feedback on a Kalman-filtered pose and velocity,
  the platform wrench distributed over the four redundant drives by the minimum-norm
  solution of ``J_theta^T u = F``.
* :class:`ZeroPolicy` and :class:`RandomPolicy` — floors.

The MPC with a Kalman filter instead of the set filter is ``MPCPolicy(filter="kalman")``.
"""

from __future__ import annotations

import numpy as np

from controllers.kalman import KalmanFilter
from controllers.policies import BasePolicy, prior_box
from pkm_env.env import NominalModel
from pkm_env.lsu import discretize
from pkm_env.robot import N_DRIVES, PKMRobot

__all__ = ["ComputedTorquePolicy", "ZeroPolicy", "RandomPolicy"]


class ComputedTorquePolicy(BasePolicy):
    """Computed-torque control with a Kalman filter on the LSU model.

    ``F = M(y)(a_ref + K_d (v_ref - v) + K_p (w - y)) + c(y, v) + D(y) v`` with the reference
    velocity and acceleration from finite differences of the preview, ``y, v`` the Kalman
    estimate, and ``u = J_theta (J_theta^T J_theta)^-1 F`` (minimum-norm drive torques).

    Parameters
    ----------
    model : the environment's nominal model.
    natural_frequency : closed-loop natural frequency ``omega`` of the error dynamics
        [rad/s]; ``K_p = omega^2``, ``K_d = 2 zeta omega``.  Default 25 rad/s: high enough to
        follow the 0.3 Hz reference with a sub-millimetre lag, low enough (``omega Ts = 0.25``)
        that the measurement noise the Kalman filter leaves is not amplified into torque
        chatter.
    damping : damping ratio ``zeta`` (default 1, critically damped).
    initial_velocity_bound : prior velocity half-width of the filter [m/s, m/s, rad/s].
    """

    def __init__(self, model: NominalModel, natural_frequency: float = 25.0,
                 damping: float = 1.0, initial_velocity_bound: float = 1e-3) -> None:
        super().__init__(model)
        if not natural_frequency > 0 or not damping > 0:
            raise ValueError("natural_frequency and damping must be positive")
        self.kp = natural_frequency**2
        self.kd = 2.0 * damping * natural_frequency
        self.robot = PKMRobot(model.robot_params)
        self.velocity_bound = np.full(3, float(initial_velocity_bound))

    name = "computed-torque"

    def _new_row(self, obs):
        y, preview, _ = self.model.split(obs)
        lower, upper = prior_box(y, self.model.r, self.velocity_bound)
        return {"kf": KalmanFilter.from_box(self.model.rho, self.model.r, lower, upper),
                "model": None, "w_now": preview[0]}

    def _act(self, row, obs):
        y, preview, prev_action = self.model.split(obs)
        Ts, limit = self.model.Ts, self.model.torque_limit
        kf = row["kf"]
        if row["model"] is not None:
            kf.time_update(*row["model"], prev_action * limit)
            kf.data_update(y)
        x = kf.center
        row["model"] = discretize(self.robot, x, Ts)
        # Reference at t+1 and its derivatives from the preview (w_t kept from the last step).
        w0, w1, w2 = row["w_now"], preview[0], preview[1]
        v_ref = (w2 - w0) / (2 * Ts)
        a_ref = (w2 - 2 * w1 + w0) / Ts**2
        row["w_now"] = w1
        pose, vel = x[:3], x[3:]
        # Aim half a period ahead: the torque acts over [t, t+1].
        pose_ahead = pose + 0.5 * Ts * vel
        accel = a_ref + self.kd * (v_ref - vel) + self.kp * (w1 - pose_ahead)
        mass = self.robot.mass_matrix(pose)
        drift = self.robot.f(pose, vel)  # -M^-1 (c + D v)
        force = mass @ (accel - drift)
        jac = self.robot.actuator_jacobian(pose)
        torque = jac @ np.linalg.solve(jac.T @ jac, force)
        return np.clip(torque / limit, -1.0, 1.0)


class ZeroPolicy(BasePolicy):
    """Always zero torque: the platform drifts and the reference runs away."""

    name = "zero"

    def _new_row(self, obs):
        return None

    def _act(self, row, obs):
        return np.zeros(N_DRIVES)


class RandomPolicy(BasePolicy):
    """Uniform random actions in [-1, 1]^4 from a seeded generator (restarted per episode)."""

    name = "random"

    def __init__(self, model: NominalModel, seed: int = 0) -> None:
        super().__init__(model)
        self.seed = seed

    def _new_row(self, obs):
        return np.random.default_rng(self.seed)

    def _act(self, rng, obs):
        return rng.uniform(-1.0, 1.0, N_DRIVES)
