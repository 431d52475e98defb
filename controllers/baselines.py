"""Classical baselines with the common ``predict`` signature.

* :class:`ComputedTorquePolicy` — the classic for parallel machines: inverse-dynamics
  feed-forward along the reference plus PD feedback on a Kalman-filtered pose and velocity,
  the platform wrench distributed over the four redundant drives by the minimum-norm
  solution of ``J_theta^T u = F``.
* :class:`TaskSpacePDPolicy` — what a newcomer writes first: PD on the platform pose with
  the velocity from low-pass-filtered measurement differences and the commanded
  acceleration mapped to minimum-norm drive torques through ``g(y)``; no model of the
  dynamics beyond ``g``, no state estimator.
* :class:`ZeroPolicy` and :class:`RandomPolicy` — floors.

The MPC with a Kalman filter instead of the set filter is ``MPCPolicy(filter="kalman")``.
"""

from __future__ import annotations

import numpy as np

from controllers.delay import compensate
from controllers.estimators import (
    INITIAL_VELOCITY_BOUND,
    Estimator,
    KalmanEstimator,
    check_estimator,
    check_started,
)
from controllers.kalman import process_scale_pair
from controllers.policy_base import BasePolicy, workspace_state
from pkm_env.lsu import discretize
from pkm_env.nominal import NominalModel
from pkm_env.robot import N_DRIVES, PKMRobot, UnassemblableError
from pkm_env.validation import non_negative, positive

__all__ = ["ComputedTorquePolicy", "TaskSpacePDPolicy", "ZeroPolicy", "RandomPolicy",
           "TUNED_CT_PROCESS_SCALE"]

#: Inflation ``(pose block, velocity block)`` of the Kalman filter's ``Q = diag(rho^2 / 3)``
#: for ``ComputedTorquePolicy`` (the ``computed-torque-tuned`` entry): the best of the
#: log-grid search of ``experiments/kalman_tuning.py`` on the ``paper`` track, training seeds
#: 100-104 (``docs/tuning.md`` has the table).
TUNED_CT_PROCESS_SCALE = (10.0, 1000.0)
#: The textbook filter's ``(s_pose, s_vel)``: ``Q = diag(rho^2 / 3)`` as it is.
_TEXTBOOK_SCALE = (1.0, 1.0)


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
    process_scale : ``(s_pose, s_vel)`` inflation of the filter's ``Q = diag(rho^2 / 3)``
        (``KalmanFilter.from_box``); ``(1, 1)`` is the textbook filter, ``"tuned"`` means
        :data:`TUNED_CT_PROCESS_SCALE`.
    estimator : any :class:`~controllers.estimators.Estimator` instead of the Kalman filter
        (then without ``initial_velocity_bound``/``process_scale``, which build that filter);
        the feedback acts on its ``point``, the name is ``computed-torque-<its name>``.
    """

    def __init__(self, model: NominalModel, natural_frequency: float = 25.0,
                 damping: float = 1.0, initial_velocity_bound=INITIAL_VELOCITY_BOUND,
                 process_scale=_TEXTBOOK_SCALE, estimator: Estimator | None = None) -> None:
        super().__init__(model)
        natural_frequency = positive(natural_frequency, "natural_frequency")
        damping = positive(damping, "damping")
        if estimator is None:
            if isinstance(process_scale, str):
                if process_scale != "tuned":
                    raise ValueError(f"process_scale must be 'tuned' or a pair of positive "
                                     f"numbers, got {process_scale!r}")
                process_scale = TUNED_CT_PROCESS_SCALE
            # Checked here, not at the first predict: a bad argument fails where it is given.
            estimator = KalmanEstimator(model, process_scale, initial_velocity_bound)
            self.process_scale = estimator.process_scale
        else:
            if initial_velocity_bound is not INITIAL_VELOCITY_BOUND \
                    or process_scale is not _TEXTBOOK_SCALE:
                raise ValueError("initial_velocity_bound and process_scale build the Kalman "
                                 "filter; with estimator= give them to the estimator object")
            check_estimator(estimator)
            self.process_scale = None
        # A declared sensor latency: the feedback acts on the current state's estimate.
        self.estimator = compensate(estimator, model)
        self.kp = natural_frequency**2
        self.kd = 2.0 * damping * natural_frequency
        self.robot = PKMRobot(model.robot_params)

    @property
    def velocity_bound(self) -> np.ndarray | None:
        """The estimator's prior velocity half-width (3,), if it has one."""
        return getattr(self.estimator, "velocity_bound", None)

    @property
    def name(self) -> str:
        if self.process_scale is None:
            return f"computed-torque-{self.estimator.name}"
        if self.process_scale == (1.0, 1.0):
            return "computed-torque"
        if self.process_scale == process_scale_pair(TUNED_CT_PROCESS_SCALE):
            return "computed-torque-tuned"
        return "computed-torque-q{:g},{:g}".format(*self.process_scale)

    def _new_row(self, obs):
        y, preview, _ = self.model.split(obs)
        estimator = self.estimator.start(y)
        check_started(estimator)
        # "kf": the row's estimator (the Kalman filter unless another was given).
        return {"kf": estimator, "model": None, "w_now": preview[0]}

    def _act(self, row, obs):
        y, preview, prev_action = self.model.split(obs)
        Ts, limit = self.model.Ts, self.model.torque_limit
        est = row["kf"]
        if row["model"] is not None:
            est.update(*row["model"], prev_action * limit, y)
        x = est.point
        try:
            row["model"] = discretize(self.robot, x, Ts)
            usable = np.isfinite(row["model"][0]).all()
        except UnassemblableError:  # the estimate of a measurement far outside the bound
            usable = False
        if not usable:
            x = workspace_state(self.model, x)
            row["model"] = discretize(self.robot, x, Ts)
            self.projections += 1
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


class TaskSpacePDPolicy(BasePolicy):
    """Task-space PD with a filtered-difference velocity and minimum-norm torques.

    At step ``t`` with measured pose ``y_t`` and preview ``w_{t+1}, w_{t+2}, ...``::

        v_t = v_{t-1} + k ((y_t - y_{t-1}) / Ts - v_{t-1}),   k = Ts / (tau + Ts)
        a_t = K_p (w_{t+1} - y_t) + K_d ((w_{t+2} - w_{t+1}) / Ts - v_t)
        u_t = g(y_t)^T (g(y_t) g(y_t)^T)^-1 a_t

    ``v`` is a first-order low-pass filter (time constant ``tau``, backward Euler) of the
    measurement differences, started at rest (``v = 0``, ``y_{-1} = y_0``); ``u_t`` is the
    minimum-norm solution of ``g(y) u = a`` (paper eq. 1: ``y_dd = f + g u``), i.e. of
    ``J_theta^T u = M a``.  Drift ``f`` (Coriolis, friction) is not compensated.  With
    ``K_p = omega^2``, ``K_d = 2 zeta omega`` the error dynamics are those of a damped
    oscillator where ``f`` is small.

    Parameters
    ----------
    model : the environment's nominal model (for ``g``, ``Ts`` and the torque limit).
    natural_frequency : ``omega`` [rad/s].  Default 10 rad/s (``omega Ts = 0.1``): higher
        gains pass more measurement noise into the torques (at 30 rad/s the 1 N·m drives
        saturate in a third of the steps), lower ones lag the reference.
    damping : ``zeta`` (default 1, critically damped).
    velocity_time_constant : ``tau`` of the velocity filter [s].  Default 0.03 s: the raw
        difference of two measurements has a noise of ``sqrt(2/3) r / Ts`` = 0.08 m/s at
        ``r = 1 mm``; ``tau = 3 Ts`` divides it by ~3 for a 30 ms lag.
    The defaults were picked by hand from a 4 x 3 grid on the training seeds 100–104 of the
    ``paper`` track (``docs/tuning.md``).
    """

    name = "task-space-pd"

    def __init__(self, model: NominalModel, natural_frequency: float = 10.0,
                 damping: float = 1.0, velocity_time_constant: float = 0.03) -> None:
        super().__init__(model)
        natural_frequency = positive(natural_frequency, "natural_frequency")
        damping = positive(damping, "damping")
        velocity_time_constant = non_negative(velocity_time_constant,
                                              "velocity_time_constant")  # [s]
        self.kp = float(natural_frequency) ** 2
        self.kd = 2.0 * float(damping) * float(natural_frequency)
        self.filter_gain = model.Ts / (float(velocity_time_constant) + model.Ts)
        self.robot = PKMRobot(model.robot_params)

    def _new_row(self, obs):
        y, _, _ = self.model.split(obs)
        return {"y_prev": y.copy(), "velocity": np.zeros(3)}

    def _act(self, row, obs):
        y, preview, _ = self.model.split(obs)
        Ts = self.model.Ts
        difference = (y - row["y_prev"]) / Ts
        row["velocity"] = row["velocity"] + self.filter_gain * (difference - row["velocity"])
        row["y_prev"] = y.copy()
        v_ref = (preview[1] - preview[0]) / Ts if len(preview) > 1 else np.zeros(3)
        accel = self.kp * (preview[0] - y) + self.kd * (v_ref - row["velocity"])
        try:
            g = self.robot.g(y)
        except UnassemblableError:  # a measurement far outside the noise bound
            g = self.robot.g(workspace_state(self.model, np.concatenate([y, np.zeros(3)]))[:3])
            self.projections += 1
        torque = g.T @ np.linalg.solve(g @ g.T, accel)
        return np.clip(torque / self.model.torque_limit, -1.0, 1.0)


class ZeroPolicy(BasePolicy):
    """Always zero torque: the platform drifts and the reference runs away."""

    name = "zero"

    def _new_row(self, obs):
        return None

    def _act(self, row, obs):
        return np.zeros(N_DRIVES)


class RandomPolicy(BasePolicy):
    """Uniform random actions in [-1, 1]^4 from a seeded generator (restarted per episode).

    ``seed`` is a non-negative integer: ``None`` (fresh entropy) is refused, as every policy
    of the benchmark acts reproducibly."""

    name = "random"

    def __init__(self, model: NominalModel, seed: int = 0) -> None:
        super().__init__(model)
        if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) \
                or seed < 0:
            raise ValueError(f"seed must be a non-negative integer (None would make the "
                             f"actions unreproducible), got {seed!r:.80}")
        self.seed = int(seed)

    def _new_row(self, obs):
        return np.random.default_rng(self.seed)

    def _act(self, rng, obs):
        return rng.uniform(-1.0, 1.0, N_DRIVES)
