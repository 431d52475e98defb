"""Tests of the model-error bound (controllers.model_error), of the sound mode of the set
filter (``UniformSetFilter(model_error=...)``, ``MPCPolicy(filter="sound")``) and of the
containment measurement (experiments.containment)."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from _systems import C0, NU, NX, NY, double_integrator
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

import pkm_env  # noqa: F401  (registers the environments)
from controllers.model_error import (
    ModelErrorEnvelope,
    SoundSetFilter,
    model_error_bound,
    one_step_error,
    sample_envelope,
)
from controllers.policies import MPCPolicy
from controllers.set_filter import UniformSetFilter
from experiments.containment import summarize_containment
from experiments.episodes import EpisodeJob, make_record
from experiments.evaluation import containment_episode
from pkm_env.lsu import continuous_matrices
from pkm_env.robot import PKMRobot


@pytest.fixture(scope="module")
def model():
    return gym.make("PKMTrack-v1").unwrapped.nominal_model


@pytest.fixture(scope="module")
def bound(model):
    return model_error_bound(model)


# ----------------------------------------------------------------------------- the bound
def test_bound_shape_cache_and_read_only(model, bound):
    assert bound.shape == (6,) and np.all(np.isfinite(bound)) and np.all(bound > 0)
    assert model_error_bound(model) is bound  # cached per (params, Ts, envelope)
    with pytest.raises(ValueError, match="read-only"):
        bound[0] = 1.0
    # A shorter period has a smaller one-step error (second order in Ts).
    shorter = model_error_bound(replace(model, Ts=model.Ts / 2))
    assert np.all(shorter < bound)
    # The paper's rho is far below the linearisation error of one period.
    assert np.all(bound > 10 * model.rho)


def test_one_step_error_against_an_independent_solver(model, bound):
    """RK4 + expm against solve_ivp (DOP853) + scipy.signal.cont2discrete at a few states."""
    robot = PKMRobot(model.robot_params)
    rng = np.random.default_rng(7)
    states, torques = sample_envelope(robot, replace(ModelErrorEnvelope(), samples=5), rng)
    states, torques = states[:5], torques[:5]
    ours = one_step_error(robot, states, torques, model.Ts)
    for x, u, e in zip(states, torques, ours, strict=True):
        sol = solve_ivp(
            lambda _t, s, u=u: np.concatenate([s[3:], robot.acceleration(s[:3], s[3:], u)]),
            (0.0, model.Ts), x, method="DOP853", rtol=1e-12, atol=1e-14,
        )
        a_c, b_c = continuous_matrices(robot, x)
        A, B, *_ = cont2discrete((a_c, b_c, np.eye(6), np.zeros((6, 4))), model.Ts)
        expected = sol.y[:, -1] - (A @ x + B @ u)
        # RK4's own error over one 10 ms step is far below the linearisation error bound.
        assert np.all(np.abs(e - expected) <= 1e-2 * np.abs(expected) + 1e-4 * bound), (
            e, expected)


def test_bound_covers_fresh_samples_of_the_envelope(model, bound):
    """Uniform samples drawn here (not by sample_envelope) never exceed the sampled maximum."""
    robot = PKMRobot(model.robot_params)
    env = ModelErrorEnvelope()
    rng = np.random.default_rng(12345)
    n = 20000
    poses = rng.uniform(-1, 1, (n, 3)) * env.pose_extent
    poses = poses[robot.in_workspace(poses)]
    vel = rng.uniform(-1, 1, (len(poses), 3)) * env.max_speed
    torque = rng.uniform(-1, 1, (len(poses), 4)) * model.torque_limit
    err = np.abs(one_step_error(robot, np.hstack([poses, vel]), torque, model.Ts))
    assert np.all(err.max(axis=0) <= bound / env.safety_factor)
    # ...and the bound is not vacuous: the samples reach a good part of it.
    assert np.all(err.max(axis=0) >= 0.05 * bound)


def test_bound_covers_the_closed_loop_residual_of_the_filter_model(model, bound):
    """What the filter actually needs: on the machine in closed loop, the true next state
    minus the filter's LSU prediction (linearised at the filter centre, with the applied
    torque) stays inside rho + bound."""
    env = gym.make("PKMTrackRandom-v1")
    policy = MPCPolicy.from_env(env, filter="sound")
    obs, _ = env.reset(seed=3)
    x = None
    worst = np.zeros(6)
    for k in range(300):
        action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
        A, B = policy._rows[0].model  # the (A, B) the filter's next time update uses
        obs, _, terminated, truncated, info = env.step(action)
        x_next = np.concatenate([info["true_pose"], info["true_velocity"]])
        if x is not None:
            worst = np.maximum(worst, np.abs(x_next - A @ x - B @ info["torque"]))
        x = x_next
        assert not (terminated or truncated)
    assert np.all(worst <= model.rho + bound), worst / (model.rho + bound)


def test_envelope_and_model_are_validated(model):
    for kwargs in ({"pose_extent": (0.1, 0.1)}, {"max_speed": (0.1, -0.1, 0.1)},
                   {"samples": 0}, {"safety_factor": 0.5}, {"vertex_fraction": 1.5},
                   {"torque_fraction": float("nan")}, {"refine_starts": -1}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            ModelErrorEnvelope(**kwargs)
    with pytest.raises(ValueError, match="NominalModel"):
        model_error_bound("paper")
    with pytest.raises(ValueError, match="envelope"):
        model_error_bound(model, envelope={"samples": 10})


# ----------------------------------------------------------------------------- the filter
def test_model_error_is_validated():
    lo, hi = -np.ones(NX), np.ones(NX)
    rho, r = np.full(NX, 1e-6), np.full(NY, 1e-3)
    for bad in (np.ones(NX - 1), -np.ones(NX), np.full(NX, np.nan), [[1.0] * NX]):
        with pytest.raises(ValueError, match="model_error"):
            UniformSetFilter(rho, r, lo, hi, model_error=bad)


def test_model_error_is_added_to_rho():
    rng = np.random.default_rng(0)
    A, B = double_integrator(rng)
    rho, r = np.full(NX, 1e-6), np.full(NY, 1e-3)
    extra = rng.uniform(0, 1e-3, NX)
    lo, hi = -0.01 * np.ones(NX), 0.01 * np.ones(NX)
    a = UniformSetFilter(rho, r, lo, hi, model_error=extra)
    b = UniformSetFilter(rho + extra, r, lo, hi)
    for _ in range(20):
        u = rng.uniform(-1, 1, NU)
        y = rng.uniform(-1e-3, 1e-3, NY)
        for f in (a, b):
            f.time_update(A, B, u)
            f.data_update(y)
        np.testing.assert_array_equal(a.lower, b.lower)
        np.testing.assert_array_equal(a.upper, b.upper)


def test_model_error_makes_the_box_sound_under_a_bounded_model_error():
    """A plant whose step differs from the filter's model by a bounded (non-random, worst-case
    signed) term: the filter told the bound keeps the state; the one told rho only loses it."""
    rng = np.random.default_rng(1)
    A, B = double_integrator(rng)
    rho, r = np.full(NX, 1e-7), np.full(NY, 1e-3)
    error = np.array([2e-5, 2e-5, 2e-5, 5e-4, 5e-4, 5e-4])
    x = np.zeros(NX)
    sound = UniformSetFilter(rho, r, x - 1e-3, x + 1e-3, model_error=error)
    plain = UniformSetFilter(rho, r, x - 1e-3, x + 1e-3)
    lost = 0
    for k in range(2000):
        u = rng.uniform(-1, 1, NU)
        # The model error: a slowly switching sign pattern at the full bound.
        x = A @ x + B @ u + error * np.sign(np.sin(0.01 * k + np.arange(NX))) + rng.uniform(
            -rho, rho)
        y = C0 @ x + rng.uniform(-r, r)
        for f in (sound, plain):
            f.time_update(A, B, u)
            f.data_update(y)
        assert sound.contains(x), k
        lost += not plain.contains(x)
    assert sound.inconsistencies == 0
    assert lost > 100


def test_sound_set_filter_reports_the_sound_box_and_a_point_inside_it():
    rng = np.random.default_rng(2)
    A, B = double_integrator(rng)
    rho, r = np.full(NX, 1e-7), np.full(NY, 1e-3)
    error = np.array([2e-5, 2e-5, 2e-5, 5e-4, 5e-4, 5e-4])
    lo, hi = -1e-3 * np.ones(NX), 1e-3 * np.ones(NX)
    both = SoundSetFilter(rho, r, lo, hi, error, velocity_recovery=100.0)
    sound = UniformSetFilter(rho, r, lo, hi, model_error=error, velocity_recovery=100.0)
    nominal = UniformSetFilter(rho, r, lo, hi, velocity_recovery=100.0)
    x = np.zeros(NX)
    clipped = 0
    for k in range(500):
        u = rng.uniform(-1, 1, NU)
        x = A @ x + B @ u + error * np.sign(np.sin(0.01 * k + np.arange(NX)))
        y = C0 @ x + rng.uniform(-r, r)
        for f in (both, sound, nominal):
            f.time_update(A, B, u)
            f.data_update(y)
        np.testing.assert_array_equal(both.lower, sound.lower)
        np.testing.assert_array_equal(both.upper, sound.upper)
        c = both.center
        assert np.all((c >= both.lower) & (c <= both.upper))
        inside = np.all((nominal.center >= sound.lower) & (nominal.center <= sound.upper))
        if inside:
            np.testing.assert_array_equal(c, nominal.center)
        clipped += not inside
        assert both.contains(x)
    assert both.inconsistencies == sound.inconsistencies == 0
    assert both.nominal_inconsistencies == nominal.inconsistencies > 0


# ----------------------------------------------------------------------------- the policy
def _direct_containment(policy, env, seed, steps):
    """Containment per axis computed here, independently of experiments.containment."""
    obs, _ = env.reset(seed=seed)
    inside = []
    x = None
    for k in range(steps):
        action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
        if x is not None:
            d = policy.diagnostics(0)
            inside.append([d.lower[i] <= x[i] <= d.upper[i] for i in range(6)])
        obs, _, terminated, truncated, info = env.step(action)
        x = np.concatenate([info["true_pose"], info["true_velocity"]])
        assert not terminated
        if truncated:
            break
    return np.array(inside, dtype=float).mean(axis=0)


def test_sound_filter_contains_the_true_state_where_the_paper_rho_does_not():
    env = gym.make("PKMTrackRandom-v1")
    # Seed 40001 of the containment study: the paper's rho loses phi_dot in > 10 % of steps.
    paper = _direct_containment(MPCPolicy.from_env(env, filter="set"), env, 40001, 700)
    sound = _direct_containment(MPCPolicy.from_env(env, filter="sound"), env, 40001, 700)
    assert paper.min() < 0.999
    assert np.all(sound >= 0.999), sound


def test_containment_episode_matches_a_direct_count():
    env = gym.make("PKMTrackRandom-v1")
    policy = MPCPolicy.from_env(env, filter="set")
    ep = containment_episode(env, policy, seed=40001)
    direct = _direct_containment(MPCPolicy.from_env(env, filter="set"), env, 40001, 700)
    # Both compare the boxes of steps 1 ... 699 with the true states.
    assert ep["inside"].shape == (699, 6)
    np.testing.assert_allclose(ep["inside"].mean(axis=0), direct, rtol=0, atol=1e-12)
    assert ep["record"].true_error.shape == (700, 3)
    record = make_record(EpisodeJob("mpc-positional-set", "", "PKMTrackRandom-v1", {}, 40001),
                         ep["record"], ep)
    summary = summarize_containment([record])
    assert summary["steps"] == 699
    np.testing.assert_allclose(summary["state_per_axis"], ep["inside"].mean(axis=0))
    assert summary["state"] <= min(summary["state_per_axis"]) <= 1.0
    assert summary["pose"] == pytest.approx(ep["inside"][:, :3].all(axis=1).mean())
    outside = ~ep["inside"]
    assert np.all(ep["excess"][outside] > 0) and np.all(ep["excess"][~outside] == 0)


def test_sound_policy_acts_like_the_paper_filter_with_a_guaranteed_box():
    """With the point estimate, filter="sound" linearises at and controls from the paper
    filter's centre whenever it lies in the sound box (always, on this run): same actions."""
    env = gym.make("PKMTrack-v1")
    paper = MPCPolicy.from_env(env, algorithm="positional")
    sound = MPCPolicy.from_env(env, algorithm="positional", filter="sound")
    obs, _ = env.reset(seed=5)
    for k in range(200):
        a, _ = paper.predict(obs, episode_start=k == 0)
        b, _ = sound.predict(obs, episode_start=k == 0)
        np.testing.assert_array_equal(a, b)
        d_paper, d_sound = paper.diagnostics(), sound.diagnostics()
        assert np.all(d_sound.lower <= d_paper.lower) and np.all(d_sound.upper >= d_paper.upper)
        obs, *_ = env.step(a)


def test_sound_policy_name_and_validation():
    env = gym.make("PKMTrack-v1")
    assert MPCPolicy.from_env(env, filter="sound").name == "mpc-incremental-sound-point"
    assert MPCPolicy.from_env(env).name == "mpc-incremental-set-point"  # the reference policy
    with pytest.raises(ValueError, match="sound"):
        MPCPolicy.from_env(env, filter="sound", estimate="set")
    with pytest.raises(ValueError, match="filter"):
        MPCPolicy.from_env(env, filter="Sound")
    with pytest.raises(ValueError, match="estimate"):
        MPCPolicy.from_env(env, filter="kalman-tuned", estimate="set")
