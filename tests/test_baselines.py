"""Tests of the classical baselines (controllers.baselines) and of the MPC with a Kalman filter:
the common ``predict`` signature, full-episode tracking on the ``paper`` reference, the floors
(zero and random), and the minimum-norm distribution of the platform wrench over the four
redundant drives (``J_theta^T u = F``)."""

from __future__ import annotations

import inspect

import gymnasium as gym
import numpy as np
import pytest
from scipy.linalg import null_space

import pkm_env  # noqa: F401  (registers the environments)
from controllers.baselines import ComputedTorquePolicy, RandomPolicy, ZeroPolicy
from controllers.policies import MPCPolicy
from experiments.evaluation import episode_metrics, run_episode
from pkm_env.robot import PKMRobot

FACTORIES = {
    "computed-torque": lambda env: ComputedTorquePolicy.from_env(env),
    "mpc-kalman": lambda env: MPCPolicy.from_env(env, filter="kalman"),
    "zero": lambda env: ZeroPolicy.from_env(env),
    "random": lambda env: RandomPolicy.from_env(env, seed=3),
}


def make_env(**kwargs):
    return gym.make("PKMTrack-v0", **kwargs)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_predict_signature_and_output(name):
    env = make_env()
    policy = FACTORIES[name](env)
    params = list(inspect.signature(policy.predict).parameters)
    assert params == ["observation", "state", "episode_start", "deterministic"]
    obs, _ = env.reset(seed=0)
    for k in range(5):
        action, state = policy.predict(obs, state=None, episode_start=np.array([k == 0]),
                                       deterministic=True)
        assert state is None
        assert action.shape == (4,) and action.dtype == np.float32
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        obs, *_ = env.step(action)
    batch, _ = policy.predict(np.stack([obs, obs]), episode_start=np.array([True, True]))
    assert batch.shape == (2, 4) and batch.dtype == np.float32
    with pytest.raises(ValueError):
        policy.predict(obs[:-1])


@pytest.mark.parametrize("name", ["computed-torque", "mpc-kalman"])
@pytest.mark.parametrize("seed", [0, 1])
def test_model_based_baselines_track_the_paper_reference(name, seed):
    env = make_env()
    rec = run_episode(env, FACTORIES[name](env), seed=seed)
    m = episode_metrics(rec)
    assert m["termination"] == "" and not m["failed"]
    assert m["length"] == 700
    assert np.all(np.array(m["rmse_true"]) < 1e-3), m["rmse_true"]
    assert m["saturation"] == 0.0
    assert m["return"] > 650  # sub-millimetre errors earn ~0.96+ per step


def test_zero_policy_is_a_floor():
    env = make_env()
    m = episode_metrics(run_episode(env, ZeroPolicy.from_env(env), seed=0))
    assert m["failed"] and m["termination"] == "tracking_error"
    assert m["length"] < 700
    assert m["max_abs_u"] == 0.0 and m["tv_u"] == 0.0


def test_random_policy_is_reproducible_and_seeded():
    env = make_env()
    obs, _ = env.reset(seed=0)

    def actions(policy, n=20, start=True):
        out = []
        for k in range(n):
            out.append(policy.predict(obs, episode_start=start and k == 0)[0])
        return np.array(out)

    a = actions(RandomPolicy.from_env(env, seed=5))
    b = actions(RandomPolicy.from_env(env, seed=5))
    c = actions(RandomPolicy.from_env(env, seed=6))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.all(np.abs(a) <= 1.0) and a.std() > 0.3  # uniform on [-1, 1]: std 0.577
    # A new episode restarts the generator.
    policy = RandomPolicy.from_env(env, seed=5)
    first = actions(policy)
    np.testing.assert_array_equal(actions(policy), first)
    assert not np.array_equal(actions(policy, start=False), first)


def test_random_policy_terminates_early():
    env = make_env()
    m = episode_metrics(run_episode(env, RandomPolicy.from_env(env, seed=0), seed=0))
    assert m["failed"] and m["length"] < 700


def test_computed_torque_uses_the_minimum_norm_torque():
    """The drive torque has no component in the null space of J_theta^T at the estimated pose
    (so it equals the pseudo-inverse solution of J_theta^T u = J_theta^T u)."""
    env = make_env()
    policy = ComputedTorquePolicy.from_env(env)
    robot = PKMRobot(policy.model.robot_params)
    limit = policy.model.torque_limit
    obs, _ = env.reset(seed=2)
    checked = 0
    for k in range(60):
        action, _ = policy.predict(obs, episode_start=k == 0)
        pose = policy._rows[0]["kf"].center[:3]  # the estimate the torque was computed at
        jac = robot.actuator_jacobian(pose)  # (4, 3): J_theta, J_theta^T u = F
        assert jac.shape == (4, 3)
        torque = np.asarray(action, dtype=float) * limit
        if np.all(np.abs(action) < 1.0):
            kernel = null_space(jac.T)  # (4, 1): torques that produce no platform wrench
            assert kernel.shape == (4, 1)
            norm = np.linalg.norm(torque)
            assert abs(kernel[:, 0] @ torque) <= 1e-6 * norm + 1e-12
            minimum_norm = np.linalg.pinv(jac.T) @ (jac.T @ torque)
            np.testing.assert_allclose(torque, minimum_norm, rtol=0, atol=1e-6 * norm + 1e-12)
            checked += 1
        obs, *_ = env.step(action)
    assert checked >= 50


def test_computed_torque_rejects_bad_gains():
    env = make_env()
    for kwargs in ({"natural_frequency": 0.0}, {"damping": -1.0},
                   {"natural_frequency": float("nan")}):
        with pytest.raises(ValueError):
            ComputedTorquePolicy.from_env(env, **kwargs)


def test_computed_torque_keeps_the_nominal_model_under_mismatch():
    env = make_env(mass_mismatch=1.2)
    policy = ComputedTorquePolicy.from_env(env)
    m = episode_metrics(run_episode(env, policy, seed=0))
    assert policy.robot.params == env.unwrapped.nominal_model.robot_params
    assert not m["failed"]
