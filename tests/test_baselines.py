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
from controllers import registry
from controllers.baselines import (
    TUNED_CT_PROCESS_SCALE,
    ComputedTorquePolicy,
    RandomPolicy,
    TaskSpacePDPolicy,
    ZeroPolicy,
)
from controllers.kalman import TUNED_PROCESS_SCALE, KalmanFilter
from controllers.policies import MPCPolicy
from experiments.evaluation import episode_metrics, run_episode
from pkm_env.robot import PKMRobot

#: The entries tested here, by their names in controllers.registry: the classical baselines,
#: the floors and the MPC with a Kalman filter.
NAMES = ("computed-torque", "mpc-positional-kalman-point", "mpc-positional-kalman-tuned-point",
         "computed-torque-tuned", "task-space-pd", "zero", "random")
#: True RMSE x, y [mm], φ [mrad] on the paper reference, per axis the worse of seeds 0 and 1,
#: as measured when the bounds were set; a full episode may be at most 1.5x of it, so that a
#: regression of a filter or a controller fails the test.
MEASURED_RMSE = {
    "computed-torque": (0.214, 0.226, 0.663),
    "mpc-positional-kalman-point": (0.262, 0.227, 0.368),
    "mpc-positional-kalman-tuned-point": (0.269, 0.221, 0.282),
    "computed-torque-tuned": (0.231, 0.229, 0.603),
    "task-space-pd": (0.361, 0.353, 1.085),
}
TOLERANCE = 1.5


def build(name: str, env):
    return registry.make(name, env, seed=3)


def make_env(**kwargs):
    return gym.make("PKMTrack-v1", **kwargs)


@pytest.mark.parametrize("name", NAMES)
def test_predict_signature_and_output(name):
    env = make_env()
    policy = build(name, env)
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
    with pytest.raises(ValueError, match="observation"):
        policy.predict(obs[:-1])


@pytest.mark.parametrize("name", ["computed-torque", "mpc-positional-kalman-point",
                                  "mpc-positional-kalman-tuned-point", "computed-torque-tuned"])
@pytest.mark.parametrize("seed", [0, 1])
def test_model_based_baselines_track_the_paper_reference(name, seed):
    env = make_env()
    rec = run_episode(env, build(name, env), seed=seed)
    m = episode_metrics(rec)
    assert m["termination"] == "" and not m["failed"]
    assert m["length"] == 700
    bound = TOLERANCE * 1e-3 * np.array(MEASURED_RMSE[name])  # [m, m, rad]
    assert np.all(np.array(m["rmse_true"]) < bound), (m["rmse_true"], bound)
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
        with pytest.raises(ValueError, match="natural_frequency|damping"):
            ComputedTorquePolicy.from_env(env, **kwargs)


def test_computed_torque_keeps_the_nominal_model_under_mismatch():
    env = make_env(mass_mismatch=1.2)
    policy = ComputedTorquePolicy.from_env(env)
    m = episode_metrics(run_episode(env, policy, seed=0))
    assert policy.robot.params == env.unwrapped.nominal_model.robot_params
    assert not m["failed"]


# ----------------------------------------------------------------------------- Kalman tuning
def _lti(rng):
    from _systems import double_integrator

    return double_integrator(rng)


@pytest.mark.parametrize("scale", [(1.0, 1.0), (1e2, 1e6), (1e4, 1e0)])
def test_inflated_kalman_filter_converges_to_the_riccati_solution(scale):
    """The filter's predicted covariance after many steps solves the discrete algebraic
    Riccati equation with Q = diag(rho^2/3) * (s_pose on the pose block, s_vel on the
    velocity block) — scipy.linalg.solve_discrete_are as the independent oracle."""
    from scipy.linalg import solve_discrete_are

    rng = np.random.default_rng(0)
    A, B = _lti(rng)
    rho, r = np.full(6, 1e-4), np.full(3, 1e-3)
    kf = KalmanFilter.from_box(rho, r, -np.ones(6) * 1e-2, np.ones(6) * 1e-2,
                               process_scale=scale)
    for _ in range(3000):
        kf.time_update(A, B, np.zeros(4))
        predicted = kf.cov.copy()
        kf.data_update(np.zeros(3))
    q = np.diag(rho**2 / 3 * np.repeat(scale, 3))
    C = np.hstack([np.eye(3), np.zeros((3, 3))])
    expected = solve_discrete_are(A.T, C.T, q, np.diag(r**2 / 3))
    np.testing.assert_allclose(predicted, expected, rtol=1e-6, atol=1e-12 * np.abs(expected).max())
    assert kf.process_scale == scale


def test_velocity_inflation_makes_the_filter_trust_measurements_more():
    rng = np.random.default_rng(1)
    A, B = _lti(rng)
    gains = []
    for s_vel in (1.0, 1e4, 1e8):
        kf = KalmanFilter.from_box(np.full(6, 1e-6), np.full(3, 1e-3), -np.ones(6) * 1e-3,
                                   np.ones(6) * 1e-3, process_scale=(1.0, s_vel))
        for _ in range(500):
            kf.time_update(A, B, np.zeros(4))
            kf.data_update(np.zeros(3))
        gains.append(np.trace(kf.cov[3:, 3:]))
    assert gains[0] < gains[1] < gains[2]


@pytest.mark.parametrize("bad", [0.0, -1.0, (1.0,), (1.0, 2.0, 3.0), (1.0, np.nan), "big",
                                 (1.0, float("inf")), None])
def test_process_scale_is_validated(bad):
    with pytest.raises(ValueError, match="process_scale"):
        KalmanFilter.from_box(np.ones(6), np.ones(3), -np.ones(6), np.ones(6), process_scale=bad)
    env = make_env()
    with pytest.raises(ValueError, match="process_scale"):
        ComputedTorquePolicy.from_env(env, process_scale=bad)


def test_tuned_filters_use_the_tuned_constants():
    env = make_env()
    obs, _ = env.reset(seed=0)
    mpc = MPCPolicy.from_env(env, algorithm="positional", filter="kalman-tuned")
    mpc.predict(obs)
    assert mpc._rows[0].estimator.process_scale == tuple(map(float, TUNED_PROCESS_SCALE))
    assert mpc.name == "mpc-positional-kalman-tuned-point"
    ct = ComputedTorquePolicy.from_env(env, process_scale="tuned")
    ct.predict(obs)
    assert ct._rows[0]["kf"].process_scale == tuple(map(float, TUNED_CT_PROCESS_SCALE))
    assert ComputedTorquePolicy.from_env(env).name == "computed-torque"


# ----------------------------------------------------------------------------- task-space PD
def test_task_space_pd_velocity_filter_follows_a_ramp():
    """Noise-free measurements of a pose moving at constant velocity v: the filtered
    difference approaches v as v (1 - (1 - k)^n) with k = Ts / (tau + Ts)."""
    env = make_env()
    model = env.unwrapped.nominal_model
    policy = TaskSpacePDPolicy(model, velocity_time_constant=0.05)
    obs, _ = env.reset(seed=0)
    sl = model.slices["measured_pose"]
    v = np.array([0.02, -0.01, 0.05])
    start = obs[sl].astype(float)
    k = model.Ts / (0.05 + model.Ts)
    for n in range(40):
        o = obs.copy()
        o[sl] = start + n * model.Ts * v
        policy.predict(o, episode_start=n == 0)
        expected = v * (1 - (1 - k) ** n)
        np.testing.assert_allclose(policy._rows[0]["velocity"], expected, rtol=1e-4,
                                   atol=1e-6)


def test_task_space_pd_torque_is_minimum_norm_and_realises_the_pd_acceleration():
    env = make_env()
    model = env.unwrapped.nominal_model
    policy = TaskSpacePDPolicy.from_env(env, natural_frequency=10.0, velocity_time_constant=0.0)
    robot = PKMRobot(model.robot_params)
    obs, _ = env.reset(seed=4)
    y_prev = None
    checked = 0
    for k in range(60):
        y, preview, _ = model.split(obs)
        action, _ = policy.predict(obs, episode_start=k == 0)
        torque = np.asarray(action, dtype=float) * model.torque_limit
        # tau = 0: the velocity is the raw difference (zero at the first step).
        vel = np.zeros(3) if y_prev is None else (y - y_prev) / model.Ts
        accel = 100.0 * (preview[0] - y) + 20.0 * ((preview[1] - preview[0]) / model.Ts - vel)
        g = robot.g(y)
        if np.all(np.abs(action) < 1.0):
            np.testing.assert_allclose(g @ torque, accel, rtol=1e-5, atol=1e-9)
            kernel = null_space(g)  # torques that do not move the platform
            assert abs(kernel[:, 0] @ torque) <= 1e-6 * np.linalg.norm(torque) + 1e-12
            checked += 1
        y_prev = y
        obs, *_ = env.step(action)
    assert checked >= 50


def test_task_space_pd_tracks_but_the_reference_mpc_beats_it_on_paper():
    env = make_env()
    pd = episode_metrics(run_episode(env, TaskSpacePDPolicy.from_env(env), seed=0))
    mpc = episode_metrics(run_episode(env, MPCPolicy.from_env(env), seed=0))
    assert not pd["failed"] and pd["length"] == 700 and pd["saturation"] == 0.0
    bound = TOLERANCE * 1e-3 * np.array(MEASURED_RMSE["task-space-pd"])  # [m, m, rad]
    assert np.all(np.array(pd["rmse_true"]) < bound), (pd["rmse_true"], bound)
    assert np.all(np.array(mpc["rmse_true"]) < np.array(pd["rmse_true"]))


def test_task_space_pd_rejects_bad_gains():
    env = make_env()
    for kwargs in ({"natural_frequency": 0.0}, {"damping": float("nan")},
                   {"velocity_time_constant": -0.01}, {"natural_frequency": "20"}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            TaskSpacePDPolicy.from_env(env, **kwargs)


def test_kalman_filter_rejects_bad_input_naming_the_argument():
    rho, r = np.full(6, 1e-6), np.full(3, 1e-3)
    lo, hi = -np.ones(6) * 1e-3, np.ones(6) * 1e-3
    bad_ctor = [({"rho": np.ones(5)}, "rho"), ({"rho": -np.ones(6)}, "rho"),
                ({"r": np.full(3, np.nan)}, "r"), ({"r": np.zeros(3)}, "r"),
                ({"lower": np.ones(6)}, "lower"), ({"upper": np.ones(5)}, "upper"),
                ({"C": np.ones(6)}, "C"), ({"lower": "abc"}, "lower")]
    for change, name in bad_ctor:
        kwargs = {"rho": rho, "r": r, "lower": lo, "upper": hi, **change}
        with pytest.raises(ValueError, match=name):
            KalmanFilter.from_box(**kwargs)
    with pytest.raises(ValueError, match="cov"):
        KalmanFilter(rho, r, np.zeros(6), -np.eye(6))
    kf = KalmanFilter.from_box(rho, r, lo, hi)
    before = (kf.mean.copy(), kf.cov.copy())
    A, B = np.eye(6), np.zeros((6, 4))
    for args, name in (((np.eye(5), B, np.zeros(4)), "A"),
                       ((A, np.zeros((5, 4)), np.zeros(4)), "B"),
                       ((A, B, np.zeros(3)), "u"), ((A, B, [np.inf, 0, 0, 0]), "u"),
                       ((np.full((6, 6), np.nan), B, np.zeros(4)), "A")):
        with pytest.raises(ValueError, match=name):
            kf.time_update(*args)
    for y in (np.zeros(2), [np.nan, 0, 0], "y"):
        with pytest.raises(ValueError, match="y"):
            kf.data_update(y)
    # A rejected call leaves the filter as it was.
    np.testing.assert_array_equal(kf.mean, before[0])
    np.testing.assert_array_equal(kf.cov, before[1])
