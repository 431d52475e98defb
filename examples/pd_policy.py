"""A task-space PD policy for PKMTrack, written as a user's own: the predict contract of
``controllers.policies.Policy`` in a few lines (examples/README.md puts it on the board).

    python -m experiments.leaderboard --policy examples/pd_policy.py:make_policy --tracks paper
"""

from __future__ import annotations

import numpy as np

from pkm_env.robot import PKMRobot


class PDPolicy:
    """``a = Kp (w - y) + Kd (v_ref - v)`` towards the next reference point ``w``, turned into
    the minimum-norm drive torques of ``g(y) u = a`` (the machine's ``y'' = f + g u``).

    The velocity ``v`` is a low-pass filtered difference of the measured poses ``y``: the
    memory of this policy, cleared when ``episode_start`` says an episode begins.
    """

    def __init__(self, model, kp: float = 100.0, kd: float = 20.0, smoothing: float = 0.25):
        self.model = model  # the env's nominal model: its Ts, torque limit, geometry
        self.robot = PKMRobot(model.robot_params)
        self.kp, self.kd, self.smoothing = kp, kd, smoothing
        self.previous = None  # (n_envs, 3) the last measured poses; None: nothing seen yet
        self.velocity = None  # (n_envs, 3) their filtered velocity

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=float)
        rows = obs.reshape(-1, obs.shape[-1])  # one env (obs_dim,) or a vector env's rows
        y, preview, _ = self.model.split(rows)  # measured poses, next reference points
        start = np.zeros(len(rows), bool) if episode_start is None else \
            np.asarray(episode_start, bool).reshape(len(rows))
        if self.previous is None or len(self.previous) != len(rows):
            start[:] = True  # nothing to remember yet
            self.previous, self.velocity = y.copy(), np.zeros_like(y)
        self.previous[start], self.velocity[start] = y[start], 0.0  # a new episode: forget
        Ts = self.model.Ts
        self.velocity += self.smoothing * ((y - self.previous) / Ts - self.velocity)
        self.previous = y.copy()
        v_ref = (preview[:, 1] - preview[:, 0]) / Ts
        accel = self.kp * (preview[:, 0] - y) + self.kd * (v_ref - self.velocity)
        torque = []
        for pose, a in zip(y, accel, strict=True):
            g = self.robot.g(pose)  # (3, 4): y'' = f + g u
            torque.append(g.T @ np.linalg.solve(g @ g.T, a))  # the least-norm u
        action = np.clip(np.array(torque) / self.model.torque_limit, -1.0, 1.0)
        return action.astype(np.float32).reshape(obs.shape[:-1] + (4,)), None  # state: None


def make_policy(env, **kwargs) -> PDPolicy:
    """The factory the leaderboard calls: ``make_policy(env, **--policy-kwargs)``."""
    return PDPolicy(env.unwrapped.nominal_model, **kwargs)
