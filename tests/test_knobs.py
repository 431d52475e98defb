"""Tests of the robustness knobs (``pkm_env.knobs``): each changes what it should and
nothing else.

The knobs change the *simulated* machine and measurement only, never the nominal model.
Physics is checked against independent computations: the numpy oracle of the dynamics
(``tests/oracle.py``, its own mass matrix and RK4) and the work-energy balance.  That the
defaults reproduce the recorded episodes is ``tests/test_knob_defaults.py``; that the vector
environment computes what single environments compute, for every knob, is
``tests/test_vector_env.py`` (``KNOB_CASES``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from pkm_env import kernels_task as kt
from pkm_env.env import PKMTrackEnv
from pkm_env.params import RobotParams
from pkm_env.trajectories import paper_reference, quintic
from pkm_env.vector_env import PKMTrackVectorEnv
from tests.oracle import OracleRobot

P = RobotParams()
R = np.full(3, 1e-3)  # the default measurement-noise bound [m, m, rad]
ZERO = np.zeros(4, dtype=np.float32)
#: A quiet machine: no noise, starting exactly at the reference's first pose.
QUIET = {"rho": 0.0, "r": 0.0, "initial_offset": 0.0}
#: Tracking-error limits no open-loop run reaches: the episode ends by truncation.
LOOSE = {"max_tracking_error": (0.5, 0.5, 0.5)}


def actions(n: int, seed: int = 0, scale: float = 0.15) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, (n, 4)).astype(np.float32)


def run(env, acts, seed: int = 0, options=None):
    """Reset with ``seed`` and step ``acts``: observations (k + 1, 37), rewards, infos."""
    obs, info = env.reset(seed=seed, options=options)
    observations, rewards, infos = [obs], [], [info]
    for a in acts:
        obs, reward, terminated, truncated, info = env.step(a)
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            break
    return np.array(observations), np.array(rewards), infos


def poses(infos) -> np.ndarray:
    return np.array([i["true_pose"] for i in infos[1:]])


def oracle_step(oracle: OracleRobot, state, torque, wrench, dt: float) -> np.ndarray:
    """One RK4 step of the numpy oracle with a generalised force ``wrench`` on (x, y, phi):
    ``M(y) y_dd = J^T u - c - D y_dot + w``."""
    def deriv(x):
        acc = oracle.acceleration(x[:3], x[3:], torque)
        acc = acc + np.linalg.solve(oracle.mass_matrix(x[:3]), wrench)
        return np.concatenate([x[3:], acc])

    k1 = deriv(state)
    k2 = deriv(state + 0.5 * dt * k1)
    k3 = deriv(state + 0.5 * dt * k2)
    k4 = deriv(state + dt * k3)
    return state + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ----------------------------------------------------------------------------- validation

BAD = [
    ("friction_mismatch", -0.1), ("friction_mismatch", np.nan), ("friction_mismatch", np.inf),
    ("friction_mismatch", "1"), ("friction_mismatch", True), ("friction_mismatch", None),
    ("payload_mass", np.nan), ("payload_mass", np.inf), ("payload_mass", -0.9),
    ("payload_mass", -5.0), ("payload_mass", "heavy"), ("payload_mass", [0.1]),
    ("payload_inertia", -0.01), ("payload_inertia", np.nan), ("payload_inertia", -np.inf),
    ("payload_time", -1.0), ("payload_time", np.nan), ("payload_time", np.inf),
    ("payload_time", "3"),
    ("wrench", np.nan), ("wrench", (0.1, np.inf, 0.0)), ("wrench", (1.0, 2.0)),
    ("wrench", [[1.0, 2.0, 3.0]]), ("wrench", "strong"), ("wrench", None),
    ("wrench_profile", "sine"), ("wrench_profile", 3), ("wrench_profile", None),
    ("wrench_profile", "Step"),
    ("wrench_time", -1.0), ("wrench_time", np.nan), ("wrench_time", np.inf),
    ("wrench_bandwidth", 0.0), ("wrench_bandwidth", -2.0), ("wrench_bandwidth", np.nan),
    ("wrench_bandwidth", np.inf),
    ("noise_scale", -1.0), ("noise_scale", np.nan), ("noise_scale", np.inf),
    ("noise_scale", "2"),
    ("outlier_probability", -0.1), ("outlier_probability", 1.1),
    ("outlier_probability", np.nan), ("outlier_probability", np.inf),
    ("outlier_probability", "0.5"),
    ("outlier_size", 0.0), ("outlier_size", -1.0), ("outlier_size", np.nan),
    ("outlier_size", np.inf),
    ("speed", 0.0), ("speed", -1.0), ("speed", np.nan), ("speed", np.inf), ("speed", 10.5),
    ("speed", "fast"),
    ("delay", -1), ("delay", 1.5), ("delay", 2.0), ("delay", "1"), ("delay", True),
    ("delay", 101), ("delay", np.nan), ("delay", None),
]


@pytest.mark.parametrize(("name", "value"), BAD, ids=[f"{n}={v!r}" for n, v in BAD])
def test_bad_knob_raises_value_error_naming_it(name, value):
    with pytest.raises(ValueError, match=name):
        PKMTrackEnv(**{name: value})
    with pytest.raises(ValueError, match=name):
        PKMTrackVectorEnv(num_envs=2, **{name: value})


def test_combined_knob_constraints():
    # A negative wrench is a pushing direction for a step, not an amplitude.
    PKMTrackEnv(wrench=(-0.1, 0.2, -0.01))
    with pytest.raises(ValueError, match="wrench"):
        PKMTrackEnv(wrench=(-0.1, 0.2, 0.01), wrench_profile="random")
    # A payload may be dropped, but the platform keeps a positive mass: with the mass mismatch.
    PKMTrackEnv(payload_mass=-0.8, payload_inertia=-0.009)
    with pytest.raises(ValueError, match="payload_mass"):
        PKMTrackEnv(payload_mass=-0.8, mass_mismatch=0.5)
    with pytest.raises(ValueError, match="payload_inertia"):
        PKMTrackEnv(payload_inertia=-0.01)
    # An array reference is not resampled.
    ref = paper_reference(0.01)
    PKMTrackEnv(reference=ref, speed=1.0)
    with pytest.raises(ValueError, match="speed"):
        PKMTrackEnv(reference=ref, speed=2.0)
    # A sped-up reference must still fill the preview.
    with pytest.raises(ValueError, match="preview"):
        PKMTrackEnv(Ts=0.1, speed=10.0)
    PKMTrackEnv(delay=np.int64(100), speed=np.float32(0.5), outlier_probability=1)


def test_array_reference_at_reset_refused_with_speed_state_untouched():
    env = PKMTrackEnv(speed=2.0)
    obs, _ = env.reset(seed=1)
    env.step(ZERO)
    state = env._task._fstate.copy()
    rng_state = env.np_random.bit_generator.state
    with pytest.raises(ValueError, match="speed"):
        env.reset(options={"reference": paper_reference(0.01)})
    np.testing.assert_array_equal(env._task._fstate, state)
    assert env.np_random.bit_generator.state == rng_state
    env.step(ZERO)  # the episode goes on


@pytest.mark.parametrize("env_id", ["PKMTrack-v1", "PKMTrackRandom-v1", "PKMTrackError-v1",
                                    "PKMTrackRandomError-v1", "PKMTrackFiltered-v1",
                                    "PKMTrackRandomFiltered-v1"])
def test_every_registered_id_forwards_the_knobs(env_id):
    knobs = {"friction_mismatch": 0.5, "payload_mass": 0.2, "wrench": 0.05,
             "noise_scale": 1.5, "outlier_probability": 0.5, "speed": 2.0, "delay": 2}
    env = gym.make(env_id, **knobs)
    vec = gym.make_vec(env_id, num_envs=2, **knobs)
    for e in (env, vec):
        config = e.unwrapped._task.config
        for name, value in knobs.items():
            assert np.all(getattr(config, name) == value), (env_id, name)
    obs, info = env.reset(seed=0)
    assert "outlier" in info
    for _ in range(3):
        obs, _, _, _, info = env.step(env.action_space.sample())
        assert obs in env.observation_space and isinstance(info["outlier"], bool)
    vec.reset(seed=0)
    out = vec.step(vec.action_space.sample())
    assert out[4]["outlier"].shape == (2,)
    assert env.unwrapped.episode_steps == 350 and vec.unwrapped.max_episode_steps == 350
    with pytest.raises(ValueError, match="delay"):
        gym.make(env_id, delay=-1)


# ----------------------------------------------------------------------------- nominal model


def test_knobs_leave_the_nominal_model_alone():
    nominal = PKMTrackEnv().nominal_model
    knobs = PKMTrackEnv(friction_mismatch=0.0, payload_mass=0.5, payload_inertia=0.01,
                        wrench=0.1, noise_scale=3.0, outlier_probability=0.5, speed=2.0,
                        delay=4).nominal_model
    assert knobs.robot_params == nominal.robot_params == P
    np.testing.assert_array_equal(knobs.rho, nominal.rho)
    np.testing.assert_array_equal(knobs.r, nominal.r)
    assert knobs.Ts == nominal.Ts and knobs.preview == nominal.preview


# ----------------------------------------------------------------------------- friction


def test_friction_mismatch_scales_the_simulated_friction_only():
    for factor in (0.0, 0.5, 2.0):
        env = PKMTrackEnv(friction_mismatch=factor, mass_mismatch=1.3)
        plant = env._task.plant.params
        assert plant.drive_friction == P.drive_friction * factor
        assert plant.platform_mass == pytest.approx(1.3 * P.platform_mass)
        assert env.nominal_model.robot_params.drive_friction == P.drive_friction
    acts = actions(40)
    free = poses(run(PKMTrackEnv(friction_mismatch=0.0), acts)[2])
    normal = poses(run(PKMTrackEnv(friction_mismatch=1.0), acts)[2])
    twin = poses(run(PKMTrackEnv(), acts)[2])
    np.testing.assert_array_equal(normal, twin)
    assert np.max(np.abs(free - normal)) > 1e-5


# ----------------------------------------------------------------------------- wrench


@pytest.mark.parametrize("friction", [0.0, 1.0])
def test_step_force_accelerates_the_platform_by_the_inverse_mass_matrix(friction):
    # Drives unpowered, no noise, at rest at a pose where M couples the axes: the first
    # period's mean acceleration is M^-1 w (the oracle's mass matrix, numpy), up to the
    # friction and motion of one short period.
    ts = 1e-3
    wrench = np.array([0.05, 0.0, 0.0])
    env = PKMTrackEnv(Ts=ts, **QUIET, friction_mismatch=friction, wrench=wrench,
                      wrench_time=0.0)
    start = np.array([0.03, -0.02, 0.1])
    env.reset(seed=0, options={"initial_offset": start})
    info = env.step(ZERO)[4]
    expected = np.linalg.solve(OracleRobot(P).mass_matrix(start), wrench)
    acceleration = info["true_velocity"] / ts
    assert acceleration[0] > 0  # +x force: +x acceleration
    np.testing.assert_allclose(acceleration, expected, rtol=0, atol=1e-3 * np.abs(expected[0]))
    assert np.abs(expected[1:]).max() > 1e-3 * np.abs(expected[0])  # a coupled case
    np.testing.assert_allclose(info["true_pose"] - start, 0.5 * expected * ts**2,
                               rtol=0, atol=2e-3 * abs(expected[0]) * ts**2)


def test_wrench_step_matches_the_oracle_integration():
    # One period from a moving state, torques and wrench on: the kernel's RK4 against the
    # oracle's, where the wrench enters as M y_dd = J^T u - c - D y_dot + w.
    wrench = np.array([0.4, -0.3, 0.02])
    env = PKMTrackEnv(**QUIET, wrench=wrench, wrench_time=0.0, **LOOSE)
    env.reset(seed=0, options={"initial_offset": (0.02, 0.01, -0.05)})
    action = np.array([0.3, -0.2, 0.1, 0.05], dtype=np.float32)
    oracle = OracleRobot(P)
    for _ in range(5):
        before = env._task.state[0].copy()
        info = env.step(action)[4]
        after = np.concatenate([info["true_pose"], info["true_velocity"]])
        want = oracle_step(oracle, before, action.astype(float) * P.torque_limit, wrench, 0.01)
        np.testing.assert_allclose(after, want, rtol=1e-9, atol=1e-12)


def test_work_of_the_wrench_is_the_kinetic_energy_without_friction():
    # Frictionless, drives unpowered, no noise: the kinetic energy (oracle mass matrix) gained
    # equals the work w . (y - y0) of the constant generalised force; with friction less.
    wrench = np.array([0.04, -0.03, 0.002])
    oracle = OracleRobot(P)
    gained = {}
    for friction in (0.0, 1.0):
        env = PKMTrackEnv(**QUIET, **LOOSE, friction_mismatch=friction, wrench=wrench,
                          wrench_time=0.0)
        _, _, infos = run(env, np.zeros((150, 4), np.float32))
        pose = np.array([i["true_pose"] for i in infos[1:]])
        vel = np.array([i["true_velocity"] for i in infos[1:]])
        energy = 0.5 * np.einsum("ki,kij,kj->k", vel, oracle.mass_matrix(pose), vel)
        work = (pose - np.zeros(3)) @ wrench
        gained[friction] = (energy, work)
    energy, work = gained[0.0]
    assert work[-1] > 1e-5
    np.testing.assert_allclose(energy, work, rtol=1e-7)
    energy, work = gained[1.0]
    assert np.all(energy[10:] < work[10:])


def test_step_wrench_starts_at_wrench_time():
    # Identical to the undisturbed machine before wrench_time, different from the first
    # period that starts at or after it (zero-order hold at the period's start).
    acts = actions(60, seed=3, scale=0.05)
    base = poses(run(PKMTrackEnv(), acts, seed=2)[2])
    pushed = poses(run(PKMTrackEnv(wrench=(0.5, 0.0, 0.0), wrench_time=0.25), acts, seed=2)[2])
    first = next(t for t in range(100) if t * 0.01 >= 0.25)  # the period from t Ts
    np.testing.assert_array_equal(pushed[:first], base[:first])
    assert pushed[first, 0] > base[first, 0]
    assert pushed[-1, 0] > base[-1, 0]


def test_random_wrench_is_bounded_band_limited_and_seeded():
    amplitude = np.array([0.3, 0.2, 0.01])
    bandwidth = 3.0
    env = PKMTrackEnv(wrench=amplitude, wrench_profile="random", wrench_bandwidth=bandwidth)
    task = env._task
    env.reset(seed=4)
    k = kt.WRENCH_SINES
    freq = task._fstate[0, kt.F_WRENCH_FREQUENCY : kt.F_WRENCH_FREQUENCY + 3 * k].reshape(3, k)
    phase = task._fstate[0, kt.F_WRENCH_PHASE : kt.F_WRENCH_PHASE + 3 * k].reshape(3, k)
    assert np.all((freq >= 0) & (freq < bandwidth)) and len(np.unique(freq)) == 3 * k
    assert np.all((phase >= 0) & (phase < 2 * np.pi))
    # The kernel's wrench is the documented mean of sinusoids, within the amplitude.
    times = np.arange(0.0, 7.0, 0.01)
    got = np.empty((len(times), 3))
    for j, time in enumerate(times):
        kt._wrench(task._packed, task._fstate, 0, time, got[j])
    want = amplitude * np.mean(np.sin(2 * np.pi * freq * times[:, None, None] + phase), axis=-1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    assert np.all(np.abs(got) <= amplitude) and np.all(np.abs(got).max(axis=0) > 0.3 * amplitude)
    # The same seed draws the same wrench; another seed another.
    again = PKMTrackEnv(wrench=amplitude, wrench_profile="random", wrench_bandwidth=bandwidth)
    again.reset(seed=4)
    np.testing.assert_array_equal(again._task._fstate, task._fstate)
    again.reset(seed=5)
    assert not np.array_equal(again._task._fstate[0, kt.F_WRENCH_FREQUENCY:],
                              task._fstate[0, kt.F_WRENCH_FREQUENCY:])
    # And it moves the machine.
    acts = actions(50)
    calm = poses(run(PKMTrackEnv(), acts, seed=4)[2])
    shaken = poses(run(PKMTrackEnv(wrench=amplitude, wrench_profile="random"), acts, seed=4)[2])
    assert np.max(np.abs(calm - shaken)) > 1e-5


def test_zero_wrench_is_inactive_whatever_the_profile():
    acts = actions(30)
    base = run(PKMTrackEnv(), acts, seed=6)
    for profile in ("step", "random"):
        other = run(PKMTrackEnv(wrench=0.0, wrench_profile=profile), acts, seed=6)
        np.testing.assert_array_equal(other[0], base[0])
        np.testing.assert_array_equal(other[1], base[1])


# ----------------------------------------------------------------------------- payload


def test_payload_changes_the_dynamics_only_from_payload_time():
    acts = actions(60, seed=1, scale=0.3)
    base_obs, base_rewards, base_infos = run(PKMTrackEnv(), acts, seed=3)
    obs, rewards, infos = run(PKMTrackEnv(payload_mass=0.6, payload_inertia=0.01,
                                          payload_time=0.3), acts, seed=3)
    first = next(t for t in range(100) if t * 0.01 >= 0.3)
    np.testing.assert_array_equal(poses(infos)[:first], poses(base_infos)[:first])
    np.testing.assert_array_equal(obs[: first + 1], base_obs[: first + 1])
    np.testing.assert_array_equal(rewards[:first], base_rewards[:first])
    assert np.any(poses(infos)[first] != poses(base_infos)[first])
    # Heavier from then on: it moves less under the same torques.
    moved = np.abs(poses(infos)[-1] - poses(infos)[first])
    moved_base = np.abs(poses(base_infos)[-1] - poses(base_infos)[first])
    assert np.linalg.norm(moved) < np.linalg.norm(moved_base)


@pytest.mark.parametrize(("mass", "inertia", "mismatch"), [(0.5, 0.005, 1.0),
                                                          (-0.4, -0.004, 1.0),
                                                          (0.3, 0.0, 1.2)])
def test_payload_adds_to_the_platform_in_the_mass_matrix(mass, inertia, mismatch):
    # After payload_time the machine is the oracle's with the loaded platform.
    wrench = np.array([0.2, 0.1, 0.01])
    env = PKMTrackEnv(**QUIET, **LOOSE, wrench=wrench, wrench_time=0.0, payload_mass=mass,
                      payload_inertia=inertia, payload_time=0.0, mass_mismatch=mismatch)
    env.reset(seed=0, options={"initial_offset": (0.01, 0.02, 0.05)})
    sim = P.scaled_masses(mismatch)
    loaded = OracleRobot(sim.replace(platform_mass=sim.platform_mass + mass,
                                     platform_inertia=sim.platform_inertia + inertia))
    action = np.array([0.1, 0.2, -0.1, 0.0], dtype=np.float32)
    for _ in range(3):
        before = env._task.state[0].copy()
        info = env.step(action)[4]
        want = oracle_step(loaded, before, action.astype(float), wrench, 0.01)
        np.testing.assert_allclose(np.concatenate([info["true_pose"], info["true_velocity"]]),
                                   want, rtol=1e-9, atol=1e-12)


# ----------------------------------------------------------------------------- noise scale


def test_noise_scale_scales_the_simulated_noise_not_the_reward():
    # Without process noise the true trajectory does not depend on the measurement noise:
    # the same true states and rewards, measurement noise exactly twice as large.
    acts = actions(200, scale=0.05)
    runs = {}
    for scale in (1.0, 2.0, 0.0):
        env = PKMTrackEnv(rho=0.0, noise_scale=scale, **LOOSE)
        obs, rewards, infos = run(env, acts, seed=5)
        noise = obs[1:, :3].astype(float) - poses(infos)
        runs[scale] = (poses(infos), rewards, noise, env)
        assert env.nominal_model.r.tolist() == R.tolist()
    np.testing.assert_array_equal(runs[2.0][0], runs[1.0][0])
    np.testing.assert_array_equal(runs[2.0][1], runs[1.0][1])
    ulp = 1e-8  # float32 rounding of a pose of ~0.1
    for scale in (1.0, 2.0):
        noise = runs[scale][2]
        assert np.all(np.abs(noise) <= scale * R + ulp)
        assert np.all(np.abs(noise).max(axis=0) > 0.9 * scale * R)
    np.testing.assert_allclose(runs[2.0][2], 2 * runs[1.0][2], rtol=0, atol=3 * ulp)
    assert np.all(np.abs(runs[0.0][2]) <= ulp)  # noise_scale = 0: exact measurements
    np.testing.assert_array_equal(runs[2.0][3]._task.meas_noise,
                                  2 * runs[1.0][3]._task.meas_noise)


def test_noise_scale_scales_the_process_noise():
    # One period from the same state: the deviation from the noise-free step is within
    # noise_scale rho and fills it.
    one_env = PKMTrackEnv(rho=1e-4, r=0.0, initial_offset=0.0)
    three_env = PKMTrackEnv(rho=1e-4, r=0.0, initial_offset=0.0, noise_scale=3.0)
    exact = PKMTrackEnv(rho=0.0, r=0.0, initial_offset=0.0)
    steps = {}
    for name, env in (("one", one_env), ("three", three_env), ("exact", exact)):
        env.reset(seed=1)
        steps[name] = env.step(ZERO)[4]
    for name, scale in (("one", 1.0), ("three", 3.0)):
        dev = np.concatenate([steps[name]["true_pose"] - steps["exact"]["true_pose"],
                              steps[name]["true_velocity"] - steps["exact"]["true_velocity"]])
        assert np.all(np.abs(dev) <= scale * 1e-4 * (1 + 1e-9))
        assert np.abs(dev).max() > 0.3 * scale * 1e-4


def test_large_noise_observations_stay_in_the_observation_space():
    env = PKMTrackEnv(noise_scale=200.0, outlier_probability=0.5, outlier_size=100.0)
    space = env.observation_space
    assert np.all(space.high[:2] > 0.34 + 200 * (1e-6 + 1e-3) + 100 * 1e-3)
    obs, _, _ = run(env, actions(50))
    assert all(o in space for o in obs)
    assert PKMTrackEnv(noise_scale=1.0).observation_space == PKMTrackEnv().observation_space


# ----------------------------------------------------------------------------- outliers


def test_every_measurement_is_an_outlier_with_probability_one():
    env = PKMTrackEnv(outlier_probability=1.0, **LOOSE)
    obs, _, infos = run(env, actions(100, scale=0.05), seed=7)
    errors = obs[1:, :3].astype(float) - poses(infos)
    assert np.all(np.abs(errors) > R)  # outside the nominal bound, on every axis
    assert np.all(np.abs(errors) >= 9 * R - 1e-8) and np.all(np.abs(errors) <= 11 * R + 1e-8)
    assert all(info["outlier"] is True for info in infos)
    # The reset measurement too, offset by exactly +-10 r from the one without outliers
    # (the same draws before the outlier's).
    clean, _ = PKMTrackEnv().reset(seed=7)
    offset = obs[0, :3].astype(float) - clean[:3]
    np.testing.assert_allclose(np.abs(offset), 10 * R, rtol=1e-4)


def test_outliers_occur_with_their_probability_and_are_reported():
    env = PKMTrackEnv(outlier_probability=0.3, outlier_size=4.0, rho=0.0, **LOOSE)
    obs, _, infos = run(env, actions(700, scale=0.02), seed=8)
    flags = np.array([info["outlier"] for info in infos[1:]])
    errors = np.abs(obs[1:, :3].astype(float) - poses(infos))
    assert abs(flags.mean() - 0.3) < 0.06
    outside = np.any(errors > R + 1e-8, axis=1)
    np.testing.assert_array_equal(outside, flags)  # 4 r offset: always beyond r
    assert np.all(errors[flags] >= 3 * R - 1e-8) and np.all(errors[~flags] <= R + 1e-8)
    signs = np.sign(obs[1:, :3].astype(float) - poses(infos))[flags]
    assert np.all(np.abs(signs.mean(axis=0)) < 0.25)  # both signs on every axis
    # Without outliers: no info key, no draws (the defaults' numbers, see test_knob_defaults).
    assert "outlier" not in run(PKMTrackEnv(), actions(3))[2][-1]
    assert "outlier" not in PKMTrackEnv().reset(seed=0)[1]


# ----------------------------------------------------------------------------- speed


@pytest.mark.parametrize(("speed", "steps"), [(1.0, 700), (2.0, 350), (3.0, 233), (0.5, 1400),
                                              (10.0, 70)])
def test_speed_sets_the_episode_length_and_the_time_limit(speed, steps):
    env = gym.make("PKMTrack-v1", speed=speed, **LOOSE)
    assert env.unwrapped.episode_steps == steps and env.spec.max_episode_steps is None
    _, rewards, infos = run(env, np.zeros((5000, 4), np.float32))
    assert len(rewards) == steps and infos[-1]["step"] == steps
    assert "termination" not in infos[-1]
    vec = gym.make_vec("PKMTrack-v1", num_envs=2, speed=speed, **LOOSE)
    assert vec.unwrapped.max_episode_steps == steps
    vec.reset(seed=0)
    for k in range(1, steps + 1):
        _, _, terminated, truncated, _ = vec.step(np.zeros((2, 4), np.float32))
        assert not terminated.any() and truncated.all() == (k == steps), k
    # An explicit time limit still cuts the episode.
    assert len(run(gym.make("PKMTrack-v1", speed=speed, max_episode_steps=20, **LOOSE),
                   np.zeros((50, 4), np.float32))[1]) == 20


def test_speed_samples_the_same_path_faster():
    # The paper reference at speed s, sample k, is the continuous path at time k Ts s.
    env = PKMTrackEnv(speed=2.0, **QUIET, **LOOSE)
    obs, _, infos = run(env, np.zeros((400, 4), np.float32))
    refs = np.array([i["reference"] for i in infos[1:]])
    time = np.arange(1, len(refs) + 1) * 0.02
    s, _, _ = quintic((time - 0.5) / 6.0)
    angle = 2 * np.pi * s
    want = np.stack([0.05 * np.sin(angle), 0.03 * (1 - np.cos(angle)), 0.1 * np.sin(angle)], -1)
    np.testing.assert_allclose(refs, want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(refs, paper_reference(0.01)[2:702:2], rtol=0, atol=1e-15)
    # The preview is the next samples of the sped-up reference.
    np.testing.assert_allclose(obs[1, 3:6], want[1], atol=1e-7)
    # The random reference at speed 2: the same path (same seed) at every other sample.
    slow = PKMTrackEnv(reference="random")
    fast = PKMTrackEnv(reference="random", speed=2.0)
    slow.reset(seed=11)
    fast.reset(seed=11)
    np.testing.assert_allclose(fast._task.refs[0, :351], slow._task.refs[0, :701:2],
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fast._task.state, slow._task.state)  # same draws


# ----------------------------------------------------------------------------- delay


@pytest.mark.parametrize("delay", [1, 2, 7])
def test_delay_shows_the_measurement_of_delay_periods_earlier(delay):
    acts = actions(120, scale=0.05)
    base_obs, base_rewards, base_infos = run(PKMTrackEnv(**LOOSE), acts, seed=9)
    env = PKMTrackEnv(delay=delay, **LOOSE)
    obs, rewards, infos = run(env, acts, seed=9)
    # Reward, termination and the true trajectory are those of the undelayed run.
    np.testing.assert_array_equal(rewards, base_rewards)
    np.testing.assert_array_equal(poses(infos), poses(base_infos))
    # The pose is y_{t-d} + n_{t-d} (the first measurement until then); preview and previous
    # action are not delayed.
    for t in range(len(obs)):
        np.testing.assert_array_equal(obs[t, :3], base_obs[max(t - delay, 0), :3])
        np.testing.assert_array_equal(obs[t, 3:], base_obs[t, 3:])
    np.testing.assert_array_equal(env._observation(), obs[-1])


def test_delay_reports_the_outlier_of_the_shown_measurement():
    acts = actions(60, scale=0.05)
    _, _, base = run(PKMTrackEnv(outlier_probability=0.5), acts, seed=10)
    _, _, delayed = run(PKMTrackEnv(outlier_probability=0.5, delay=3), acts, seed=10)
    flags = [i["outlier"] for i in base]
    assert [i["outlier"] for i in delayed] == [flags[max(t - 3, 0)] for t in range(len(flags))]


def test_delay_after_a_reset_starts_from_the_new_episode():
    env = PKMTrackEnv(delay=5)
    run(env, actions(20))
    obs, _ = env.reset(seed=3)
    first = obs[:3].copy()
    for _ in range(5):
        obs = env.step(ZERO)[0]
        np.testing.assert_array_equal(obs[:3], first)
    assert not np.array_equal(env.step(ZERO)[0][:3], first)
