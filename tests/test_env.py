"""Tests of the single Gymnasium environment ``PKMTrack-v1`` (``pkm_env.env``).

Each test checks a documented property of the task -- API conformance, seeding, what the
observation may contain, the noise bounds of paper eqs. (7)-(8), input validation, clipping,
every way an episode ends, the reward's ordering, reset options, the nominal model and
rendering -- with a constructed case that would break if the property did not hold.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import pkm_env  # noqa: F401  (registers the environments)
from pkm_env.env import TERMINATIONS, PKMTrackEnv
from pkm_env.robot import PKMRobot, RobotParams
from pkm_env.trajectories import paper_reference

ROBOT = PKMRobot()
P = ROBOT.params
H = 10
ZERO = np.zeros(4)
ZERO3 = np.zeros(3)


def hold(pose=(0.0, 0.0, 0.0), n: int = 400) -> np.ndarray:
    """A reference that stays at ``pose`` for ``n`` samples."""
    return np.tile(np.asarray(pose, dtype=float), (n, 1))


def make(**kwargs) -> PKMTrackEnv:
    return PKMTrackEnv(**kwargs)


def push_direction(env: PKMTrackEnv, direction, scale: float) -> np.ndarray:
    """Action that pushes the platform along ``direction`` (x, y, phi) at the true pose.

    Drive torques ``u = J_theta d`` do power ``u . theta_dot = (J_theta^T u) . y_dot``, so the
    generalised force ``J_theta^T J_theta d`` has a positive component along ``d``.
    """
    pose = env._task.state[0, :3]
    u = ROBOT.actuator_jacobian(pose) @ np.asarray(direction, dtype=float)
    return scale * u / np.max(np.abs(u))


def run_until_end(env, policy, max_steps: int = 2000):
    """Step ``policy(env)`` until the episode ends; returns (steps, rewards, last info, term,
    trunc)."""
    rewards = []
    for k in range(1, max_steps + 1):
        _, reward, terminated, truncated, info = env.step(policy(env))
        rewards.append(reward)
        if terminated or truncated:
            return k, np.array(rewards), info, terminated, truncated
    raise AssertionError("episode did not end")


# ----------------------------------------------------------------------------- API checks


@pytest.mark.parametrize("env_id", ["PKMTrack-v1", "PKMTrackRandom-v1"])
def test_env_checkers_pass(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(env_id)
        gym_check_env(env.unwrapped)
        sb3_check_env(gym.make(env_id), warn=True)
        gym_check_env(gym.make(env_id, render_mode="rgb_array").unwrapped)
    assert env.spec.max_episode_steps is None and env.unwrapped.episode_steps == 700
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    assert env.observation_space.shape == (37,) and env.observation_space.dtype == np.float32


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        make().step(ZERO)


def test_reset_and_step_return_types():
    env = gym.make("PKMTrack-v1")
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs in env.observation_space
    assert set(info) == {"step", "true_pose", "true_velocity"} and info["step"] == 0
    # The initial state (privileged, for evaluation): at rest, the pose off the reference's
    # first pose by at most the initial offset.
    assert np.all(info["true_velocity"] == 0)
    assert np.all(np.abs(info["true_pose"] - paper_reference(0.01)[0]) <= [2e-3, 2e-3, 5e-3])
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert obs in env.observation_space
    expected = {"true_pose", "true_velocity", "tracking_error", "reference", "torque",
                "clipped", "clip_count", "step"}
    assert expected <= set(info)
    assert info["step"] == 1
    assert type(info["clipped"]) is bool and type(info["clip_count"]) is int
    for key, shape in [("true_pose", (3,)), ("true_velocity", (3,)), ("tracking_error", (3,)),
                       ("reference", (3,)), ("torque", (4,))]:
        assert np.shape(info[key]) == shape, key
    np.testing.assert_allclose(info["tracking_error"], info["true_pose"] - info["reference"])
    np.testing.assert_array_equal(info["reference"], paper_reference(0.01)[1])


# ----------------------------------------------------------------------------- seeding


def _rollout(env, seed: int, actions: np.ndarray):
    obs, _ = env.reset(seed=seed)
    trace = [(obs, None, None, None, {})]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        trace.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            obs, _ = env.reset()
            trace.append((obs, None, None, None, {}))
    return trace


def _traces_equal(t1, t2) -> bool:
    if len(t1) != len(t2):
        return False
    for (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) in zip(t1, t2, strict=True):
        if not np.array_equal(o1, o2) or (r1, te1, tr1) != (r2, te2, tr2):
            return False
        if set(i1) != set(i2) or any(not np.array_equal(i1[k], i2[k]) for k in i1):
            return False
    return True


@pytest.mark.parametrize("env_id", ["PKMTrack-v1", "PKMTrackRandom-v1"])
def test_same_seed_same_episode_different_seed_differs(env_id):
    actions = np.random.default_rng(123).uniform(-0.3, 0.3, (100, 4)).astype(np.float32)
    a = _rollout(gym.make(env_id), 7, actions)
    b = _rollout(gym.make(env_id), 7, actions)
    assert _traces_equal(a, b)
    assert sum(step[1] is None for step in a) >= 2  # the sequence crossed a reset
    c = _rollout(gym.make(env_id), 8, actions)
    assert not np.array_equal(a[0][0], c[0][0])
    assert not _traces_equal(a, c)


def test_random_reference_depends_on_seed_only():
    env = gym.make("PKMTrackRandom-v1")
    slc = env.unwrapped.nominal_model.slices["reference_preview"]
    p1 = env.reset(seed=1)[0][slc]
    p2 = env.reset(seed=2)[0][slc]
    p1b = env.reset(seed=1)[0][slc]
    np.testing.assert_array_equal(p1, p1b)
    assert np.max(np.abs(p1 - p2)) > 1e-3
    # A new reference at every reset without a seed as well.
    p3 = env.reset()[0][slc]
    assert np.max(np.abs(p3 - p1)) > 1e-3


# ----------------------------------------------------------------------------- observation


@pytest.mark.parametrize("preview", [1, 3, 10])
def test_observation_layout(preview):
    ref = paper_reference(0.01)
    env = make(preview=preview, r=0.0)
    nominal = env.nominal_model
    assert nominal.obs_dim == 3 * (1 + preview) + 4
    assert env.observation_space.shape == (nominal.obs_dim,)
    s = nominal.slices
    covered = np.zeros(nominal.obs_dim, dtype=int)
    for sl in s.values():
        covered[sl] += 1
    assert np.all(covered == 1)  # the named slices tile the observation exactly
    obs, _ = env.reset(seed=0)
    action = np.array([0.1, -0.2, 0.3, -0.4])
    for t in range(1, 60):
        obs, _, _, _, info = env.step(action if t == 59 else ZERO)
    measured, prev_ref, prev_action = nominal.split(obs)
    np.testing.assert_allclose(measured, info["true_pose"], atol=1e-7)  # r = 0
    np.testing.assert_allclose(prev_ref, ref[60:60 + preview], atol=1e-7)
    np.testing.assert_allclose(prev_action, action, atol=1e-7)
    np.testing.assert_array_equal(obs[s["measured_pose"]], measured.astype(np.float32))


def test_preview_past_the_end_repeats_last_pose():
    ref = np.linspace([0.0, 0.0, 0.0], [0.01, -0.01, 0.02], 15)
    env = make(reference=ref)
    obs, _ = env.reset(seed=0)
    for _ in range(9):
        obs, *_ = env.step(ZERO)
    _, preview, _ = env.nominal_model.split(obs)
    # t = 9: preview shows w_10 ... w_19, of which w_15 ... w_19 do not exist.
    np.testing.assert_allclose(preview[:5], ref[10:15], atol=1e-7)
    np.testing.assert_allclose(preview[5:], np.tile(ref[-1], (5, 1)), atol=1e-7)


def test_observation_excludes_velocity():
    env = make()
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.full(4, 0.05))
    before = env._observation().copy()
    task = env._task
    assert np.any(task.state[0, 3:] != 0)
    task.state[0, 3:] = (0.5, -0.3, 2.0)  # the true velocity: not observable
    np.testing.assert_array_equal(env._observation(), before)
    task.state[0, 3:] = 0.0
    np.testing.assert_array_equal(env._observation(), before)
    # Positive control: the true pose is (noisily) observed.
    task.state[0, :3] += (1e-2, -2e-2, 3e-2)
    after = env._observation()
    np.testing.assert_allclose(after[:3] - before[:3], (1e-2, -2e-2, 3e-2), atol=1e-6)
    np.testing.assert_array_equal(after[3:], before[3:])


def test_initial_velocity_is_invisible_until_it_moves_the_machine():
    a, b = make(), make()
    obs_a, _ = a.reset(seed=5)
    obs_b, _ = b.reset(seed=5)
    b._task.state[0, 3:] = (0.05, 0.0, 0.0)
    np.testing.assert_array_equal(a._observation(), b._observation())
    # One period later the velocity has moved the platform by about v * Ts.
    obs_a, *_ = a.step(ZERO)
    obs_b, *_ = b.step(ZERO)
    assert 2e-4 < obs_b[0] - obs_a[0] < 8e-4


# ----------------------------------------------------------------------------- noise


def test_measurement_noise_bounded_uniform():
    r = np.array([1e-3, 2e-3, 5e-3])
    n = 3000
    env = make(reference=hold(n=n + 1), r=r, max_tracking_error=(1.0, 1.0, 1.0))
    obs, _ = env.reset(seed=11, options={"initial_offset": ZERO3})
    errs = np.empty((n, 3))
    for k in range(n):
        obs, _, terminated, truncated, info = env.step(ZERO)
        assert not terminated
        errs[k] = obs[:3].astype(float) - info["true_pose"]
    assert truncated
    assert np.all(np.abs(errs) <= r * (1 + 1e-6) + 1e-7)  # float32 rounding of obs
    # U(-r, r): mean 0 (std of the mean r / sqrt(3 n)), variance r^2 / 3, reaches near +-r.
    assert np.all(np.abs(errs.mean(axis=0)) < 4 * r / np.sqrt(3 * n))
    np.testing.assert_allclose(errs.var(axis=0), r**2 / 3, rtol=0.1)
    assert np.all(errs.max(axis=0) > 0.98 * r) and np.all(errs.min(axis=0) < -0.98 * r)
    # Flat histogram: each of 5 bins holds about a fifth of the samples.
    for i in range(3):
        counts, _ = np.histogram(errs[:, i], bins=5, range=(-r[i], r[i]))
        assert np.all(np.abs(counts / n - 0.2) < 0.04), counts
    # White: successive samples are uncorrelated.
    for i in range(3):
        assert abs(np.corrcoef(errs[1:, i], errs[:-1, i])[0, 1]) < 0.08


def test_measurement_noise_at_reset_bounded():
    r = 2e-3
    env = make(r=r, reference=hold(), initial_offset=0.0)
    for seed in range(50):
        obs, _ = env.reset(seed=seed)
        assert np.all(np.abs(obs[:3]) <= r + 1e-7)
        assert np.all(env._task.state[0, :3] == 0.0)


def test_process_noise_bounded_uniform():
    rho = np.array([1e-5, 2e-5, 3e-5, 1e-4, 2e-4, 3e-4])
    noisy = make(rho=rho)
    clean = make(rho=0.0)
    action = np.array([0.2, -0.1, 0.05, 0.3])
    scaled = []
    for seed in range(300):
        noisy.reset(seed=seed)
        clean.reset(seed=seed)
        np.testing.assert_array_equal(noisy._task.state, clean._task.state)
        _, _, _, _, i_n = noisy.step(action)
        _, _, _, _, i_c = clean.step(action)
        diff = np.concatenate([i_n["true_pose"] - i_c["true_pose"],
                               i_n["true_velocity"] - i_c["true_velocity"]])
        # Same generator stream: the states differ by exactly the process noise v_t.
        assert np.all(np.abs(diff) <= rho * (1 + 1e-9)), diff / rho
        scaled.append(diff / rho)
    scaled = np.array(scaled)
    assert np.all(scaled.max(axis=0) > 0.95) and np.all(scaled.min(axis=0) < -0.95)
    assert np.all(np.abs(scaled.mean(axis=0)) < 4 / np.sqrt(3 * len(scaled)))
    np.testing.assert_allclose(scaled.var(axis=0), 1 / 3, rtol=0.2)


def test_noise_free_machine_at_rest_stays_put():
    env = make(rho=0.0, r=0.0, reference=hold((0.02, -0.01, 0.05)))
    env.reset(seed=0, options={"initial_offset": ZERO3})
    for _ in range(30):
        obs, reward, *_, info = env.step(ZERO)
    np.testing.assert_array_equal(info["true_pose"], (0.02, -0.01, 0.05))
    np.testing.assert_array_equal(info["true_velocity"], ZERO3)
    assert reward == 1.0  # perfect tracking without effort earns the full reward


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "bad",
    [
        np.array([np.nan, 0, 0, 0]),
        np.array([0, np.inf, 0, 0]),
        np.array([0, 0, -np.inf, 0]),
        np.zeros(5),
        np.zeros(3),
        np.zeros((1, 4)),
        np.zeros((4, 1)),
        0.0,
    ],
    ids=["nan", "inf", "-inf", "len5", "len3", "1x4", "4x1", "scalar"],
)
def test_bad_action_rejected_and_state_untouched(bad):
    env, twin = make(), make()
    env.reset(seed=3)
    twin.reset(seed=3)
    action = np.array([0.1, 0.2, -0.1, 0.0])
    env.step(action)
    twin.step(action)
    state = env._task.state.copy()
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    np.testing.assert_array_equal(env._task.state, state)
    for k in range(2, 7):  # the generator was not advanced, nor the clock
        o1, r1, te1, tr1, i1 = env.step(action)
        o2, r2, te2, tr2, i2 = twin.step(action)
        np.testing.assert_array_equal(o1, o2)
        assert (r1, te1, tr1) == (r2, te2, tr2)
        assert i1["step"] == i2["step"] == k
        np.testing.assert_array_equal(i1["true_pose"], i2["true_pose"])


def test_bad_action_rejected_through_wrappers():
    env = gym.make("PKMTrack-v1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.full(4, np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(5, dtype=np.float32))
    _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert info["step"] == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rho": -1e-6}, "rho"),
        ({"rho": np.full(6, np.nan)}, "rho"),
        ({"rho": np.ones(5)}, "rho"),
        ({"r": -1e-3}, "r"),
        ({"r": (1e-3, 1e-3, -1e-3)}, "r"),
        ({"r": np.ones(4)}, "r"),
        ({"Ts": 0.0}, "Ts"),
        ({"Ts": -0.01}, "Ts"),
        ({"Ts": np.nan}, "Ts"),
        ({"preview": 0}, "preview"),
        ({"preview": -3}, "preview"),
        ({"preview": 2.5}, "preview"),
        ({"substeps": 0}, "substeps"),
        ({"reference": "circle"}, "reference"),
        ({"reference": np.zeros((50, 2))}, "shape"),
        ({"reference": np.full((50, 3), np.nan)}, "finite"),
        ({"reference": np.zeros((5, 3))}, "preview"),
        ({"reference": hold((0.3, 0.0, 0.0))}, "workspace"),
        ({"reference": hold((0.0, 0.0, 0.8))}, "workspace"),
        ({"mass_mismatch": 0.0}, "mass_mismatch"),
        ({"mass_mismatch": -1.2}, "mass_mismatch"),
        ({"mass_mismatch": np.inf}, "mass_mismatch"),
        ({"max_tracking_error": 0.0}, "max_tracking_error"),
        ({"error_scale": (1e-3, 0.0, 1e-3)}, "error_scale"),
        ({"initial_offset": -1e-3}, "initial_offset"),
        ({"action_cost": -0.1}, "action_cost"),
        ({"robot_params": {"platform_mass": 3.0}}, "robot_params"),
        ({"render_mode": "human"}, "render_mode"),
        ({"render_mode": "rgb"}, "render_mode"),
    ],
)
def test_invalid_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PKMTrackEnv(**kwargs)


def test_unknown_constructor_keyword_is_an_error():
    with pytest.raises(TypeError):
        PKMTrackEnv(horizon=3)


# ----------------------------------------------------------------------------- clipping


def test_out_of_range_actions_clipped_and_counted():
    env, twin = make(), make()
    env.reset(seed=2)
    twin.reset(seed=2)
    big = np.array([2.0, -3.0, 0.5, 0.0])
    inside = np.array([1.0, -1.0, 0.5, 0.0])
    obs, _, _, _, info = env.step(big)
    obs_t, _, _, _, info_t = twin.step(inside)
    assert info["clipped"] is True and info["clip_count"] == 1
    assert info_t["clipped"] is False and info_t["clip_count"] == 0
    np.testing.assert_array_equal(info["torque"], inside * P.torque_limit)
    # The clipped action is what acts and what the observation reports.
    np.testing.assert_array_equal(info["true_pose"], info_t["true_pose"])
    np.testing.assert_array_equal(obs, obs_t)
    np.testing.assert_array_equal(obs[-4:], inside.astype(np.float32))
    # Counting: in-range actions do not count, every clipped one does, reset restarts it.
    _, _, _, _, info = env.step(np.array([0.0, 0.0, 0.0, 1.0]))  # boundary: not clipped
    assert info["clipped"] is False and info["clip_count"] == 1
    _, _, _, _, info = env.step(np.array([0.0, 0.0, 0.0, -1.0001]))
    assert info["clipped"] is True and info["clip_count"] == 2
    env.reset(seed=2)
    _, _, _, _, info = env.step(ZERO)
    assert info["clip_count"] == 0


def test_torque_scales_with_torque_limit():
    env = make(robot_params=RobotParams(torque_limit=5.0))
    assert env.nominal_model.torque_limit == 5.0
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, -1.0, 0.25, 0.0]))
    np.testing.assert_allclose(info["torque"], [2.5, -5.0, 1.25, 0.0])


# ----------------------------------------------------------------------------- episode end


def _assert_terminated(steps, rewards, info, terminated, truncated, reason):
    assert terminated and not truncated
    assert info["termination"] == reason
    assert reason in TERMINATIONS
    assert rewards[-1] == 0.0
    # Before the end every reward is positive: 1 / (1 + cost) never reaches 0.
    assert np.all(rewards[:-1] > 0.0)
    assert steps > 1 or reason == "tracking_error"


def test_termination_tracking_error_with_zero_action():
    env = make()  # paper reference: the reference moves away from the idle machine
    env.reset(seed=0)
    out = run_until_end(env, lambda e: ZERO)
    _assert_terminated(*out, "tracking_error")
    steps, _, info, _, _ = out
    assert 50 < steps < 700
    assert np.any(np.abs(info["tracking_error"]) > (0.03, 0.03, 0.15))
    assert np.all(np.abs(info["true_pose"]) <= 0.15)


def test_termination_tracking_error_from_initial_offset():
    env = make(reference=hold())
    env.reset(seed=0, options={"initial_offset": (0.0, 0.0, 0.16)})
    _, reward, terminated, truncated, info = env.step(ZERO)
    assert terminated and not truncated and reward == 0.0
    assert info["termination"] == "tracking_error"
    # Just inside the bound does not end the episode.
    env.reset(seed=0, options={"initial_offset": (0.029, -0.029, 0.14)})
    _, reward, terminated, _, info = env.step(ZERO)
    assert not terminated and reward > 0.0 and "termination" not in info


def test_termination_workspace():
    env = make(reference=hold(), max_tracking_error=(1.0, 1.0, 1.0))
    env.reset(seed=0, options={"initial_offset": ZERO3})
    out = run_until_end(env, lambda e: push_direction(e, (1.0, 0.0, 0.0), 0.1))
    _assert_terminated(*out, "workspace")
    pose = out[2]["true_pose"]
    assert pose[0] > P.workspace_half_width
    # The platform is still away from singularity there: the box, not an arm, ended it.
    assert np.min(ROBOT.singularity_measure(pose)) > P.singularity_threshold

    env.reset(seed=0, options={"initial_offset": ZERO3})
    out = run_until_end(env, lambda e: push_direction(e, (0.0, 0.0, -1.0), 0.1))
    _assert_terminated(*out, "workspace")
    assert out[2]["true_pose"][2] < -P.workspace_max_rotation


def _singular_target() -> np.ndarray:
    """The assemblable pose nearest the centre (on a grid over the workspace box) where some
    elbow sine is below the singularity threshold."""
    g = np.linspace(-P.workspace_half_width, P.workspace_half_width, 31)
    ph = np.linspace(-P.workspace_max_rotation, P.workspace_max_rotation, 11)
    grid = np.stack(np.meshgrid(g, g, ph, indexing="ij"), axis=-1).reshape(-1, 3)
    best, best_norm = None, np.inf
    for pose in grid:
        try:
            sine = ROBOT.singularity_measure(pose)
        except ValueError:  # cannot be assembled
            continue
        if np.min(sine) < P.singularity_threshold and np.linalg.norm(pose) < best_norm:
            best, best_norm = pose, np.linalg.norm(pose)
    assert best is not None, "no near-singular pose inside the workspace box"
    return best


def test_termination_singularity():
    target = _singular_target()
    assert np.all(np.abs(target[:2]) < P.workspace_half_width)
    env = make(reference=hold(), max_tracking_error=(1.0, 1.0, 1.0))
    env.reset(seed=0, options={"initial_offset": ZERO3})
    out = run_until_end(env, lambda e: push_direction(e, target / np.linalg.norm(target), 0.05))
    _assert_terminated(*out, "singularity")
    pose = out[2]["true_pose"]
    assert np.all(np.abs(pose[:2]) <= P.workspace_half_width)
    assert abs(pose[2]) <= P.workspace_max_rotation
    assert not ROBOT.in_workspace(pose)


def test_termination_singularity_with_raised_threshold():
    # With a threshold just below the home pose's elbow sine, a small push is singular.
    home = np.min(ROBOT.singularity_measure(np.zeros(3)))
    params = RobotParams(singularity_threshold=home - 0.01)
    env = make(robot_params=params, reference=hold(), max_tracking_error=(1.0, 1.0, 1.0))
    env.reset(seed=0, options={"initial_offset": ZERO3})
    out = run_until_end(env, lambda e: push_direction(e, (1.0, 1.0, 0.0), 0.05))
    _assert_terminated(*out, "singularity")
    assert np.linalg.norm(out[2]["true_pose"][:2]) < 0.05


def test_truncated_at_end_of_custom_reference():
    env = gym.make("PKMTrack-v1", reference=hold(n=30))
    env.reset(seed=0)
    for k in range(1, 30):
        _, reward, terminated, truncated, info = env.step(ZERO)
        assert not terminated and reward > 0.0
        assert truncated == (k == 29), k
    assert info["step"] == 29


def _computed_torque(env, obs, prev_measured, kp=900.0, kd=60.0):
    """Computed-torque PD on the nominal model from measured poses only (test helper).

    The velocity is the finite difference of two measured poses; the reference velocity and
    acceleration come from finite differences of the preview.
    """
    nominal = env.unwrapped.nominal_model
    robot = nominal.robot()
    ts = nominal.Ts
    measured, preview, _ = nominal.split(obs)
    vel = np.zeros(3) if prev_measured is None else (measured - prev_measured) / ts
    w1, w2, w3 = preview[0], preview[1], preview[2]
    acc = (w3 - 2 * w2 + w1) / ts**2 + kp * (w1 - measured) + kd * ((w2 - w1) / ts - vel)
    u = np.linalg.pinv(robot.g(measured)) @ (acc - robot.f(measured, vel))
    return np.clip(u / nominal.torque_limit, -1.0, 1.0), measured


def test_full_paper_episode_truncated_after_700_steps():
    env = gym.make("PKMTrack-v1", r=0.0)
    obs, _ = env.reset(seed=0)
    prev = None
    rewards, errors = [], []
    for k in range(1, 701):
        action, prev = _computed_torque(env, obs, prev)
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        errors.append(info["tracking_error"])
        assert not terminated, (k, info)
        assert truncated == (k == 700), k
    assert info["step"] == 700
    # A good tracker earns nearly one per step (the return is at most 700).
    assert np.max(np.abs(errors)) < 1e-2
    assert 0.85 * 700 < sum(rewards) <= 700


# ----------------------------------------------------------------------------- reward


def test_reward_bounded_and_ordered_by_true_error():
    env = make(reference=hold(), rho=0.0, r=0.0)
    rewards = []
    for offset in [0.0, 1e-3, 3e-3, 1e-2, 2e-2]:
        env.reset(seed=0, options={"initial_offset": (offset, -offset, 0.0)})
        _, reward, terminated, _, _ = env.step(ZERO)
        assert not terminated
        rewards.append(reward)
    rewards = np.array(rewards)
    assert rewards[0] == 1.0
    assert np.all((rewards > 0.0) & (rewards <= 1.0))
    assert np.all(np.diff(rewards) < 0)  # strictly worse as the true error grows


def test_reward_uses_true_not_measured_error():
    # Measurement noise changes what the policy sees, never the reward.
    quiet = make(reference=hold(), r=0.0, rho=0.0)
    noisy = make(reference=hold(), r=5e-3, rho=0.0)
    quiet.reset(seed=4, options={"initial_offset": (2e-3, 0.0, 0.0)})
    noisy.reset(seed=4, options={"initial_offset": (2e-3, 0.0, 0.0)})
    for _ in range(5):
        o_q, r_q, *_ = quiet.step(ZERO)
        o_n, r_n, *_ = noisy.step(ZERO)
        assert r_q == r_n
        assert not np.array_equal(o_q[:3], o_n[:3])


def test_reward_penalises_effort():
    env = make(reference=hold(), rho=0.0, r=0.0, action_cost=1.0)
    env.reset(seed=0, options={"initial_offset": ZERO3})
    _, r_zero, *_ = env.step(ZERO)
    env.reset(seed=0, options={"initial_offset": ZERO3})
    _, r_push, *_ = env.step(np.full(4, 0.5))  # effort, and whatever motion it causes
    assert 0.0 < r_push < r_zero == 1.0


def test_random_actions_rewards_in_range():
    env = gym.make("PKMTrackRandom-v1")
    env.reset(seed=0)
    env.action_space.seed(0)
    ends = 0
    for _ in range(300):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert 0.0 <= reward <= 1.0
        assert (reward == 0.0) == terminated
        if terminated or truncated:
            ends += 1
            assert info["termination"] in TERMINATIONS
            env.reset()
    assert ends > 0


# ----------------------------------------------------------------------------- reset options


def test_reset_option_reference_for_one_episode():
    env = make()  # configured with the paper reference
    slc = env.nominal_model.slices["reference_preview"]
    paper = paper_reference(0.01)
    custom = np.linspace([0.0, 0.0, 0.0], [0.02, 0.01, -0.05], 40)

    obs, _ = env.reset(seed=0, options={"reference": custom})
    np.testing.assert_allclose(obs[slc].reshape(H, 3), custom[1:1 + H], atol=1e-7)
    obs, _ = env.reset(seed=0, options={"reference": "random"})
    assert np.max(np.abs(obs[slc].reshape(H, 3) - paper[1:1 + H])) > 1e-3
    obs, _ = env.reset(seed=0, options={"reference": "paper"})
    np.testing.assert_allclose(obs[slc].reshape(H, 3), paper[1:1 + H], atol=1e-7)
    # Without options the configured reference is back.
    env.reset(seed=0, options={"reference": custom})
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs[slc].reshape(H, 3), paper[1:1 + H], atol=1e-7)
    # The option's reference also sets the episode length.
    env.reset(seed=0, options={"reference": custom})
    steps = run_until_end(env, lambda e: ZERO)
    assert steps[0] == 39 and steps[4]


def test_reset_option_initial_offset_exact():
    offset = np.array([3e-3, -1e-3, 7e-3])
    env = make(rho=0.0, r=0.0)  # paper reference starts at rest at the origin
    env.reset(seed=0, options={"initial_offset": offset})
    np.testing.assert_array_equal(env._observation()[:3], offset.astype(np.float32))
    _, _, _, _, info = env.step(ZERO)
    # At rest with no torque and no noise the machine does not move.
    np.testing.assert_array_equal(info["true_pose"], offset)
    np.testing.assert_array_equal(info["true_velocity"], ZERO3)
    # Without the option the offset is random within +-initial_offset.
    seen = []
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        seen.append(obs[:3])
    seen = np.array(seen)
    assert np.all(np.abs(seen) <= np.array([2e-3, 2e-3, 5e-3]) + 1e-7)
    assert np.all(np.ptp(seen, axis=0) > 0.5 * np.array([2e-3, 2e-3, 5e-3]))


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"seed": 3}, "unknown reset options"),
        ({"reference": "paper", "offset": ZERO3}, "unknown reset options"),
        ({"reference": "figure8"}, "reference"),
        ({"reference": np.zeros((30, 2))}, "shape"),
        ({"reference": hold((0.0, 0.4, 0.0))}, "workspace"),
        ({"initial_offset": (1e-3, 1e-3)}, "initial_offset"),
        ({"initial_offset": (np.nan, 0.0, 0.0)}, "initial_offset"),
        ({"initial_offset": (0.0, 0.0, 0.7)}, "workspace"),
    ],
    ids=["seed", "offset-key", "ref-name", "ref-shape", "ref-outside", "offset-shape",
         "offset-nan", "offset-outside"],
)
def test_reset_bad_options(options, match):
    env = make()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)
    # The failed reset did not break the environment.
    env.reset(seed=0)
    env.step(ZERO)


# ----------------------------------------------------------------------------- nominal model


def test_nominal_model_contents():
    rho = np.arange(1, 7) * 1e-6
    env = make(rho=rho, r=2e-3, Ts=0.005, preview=4)
    nm = env.nominal_model
    assert nm is env.unwrapped.nominal_model
    assert nm.robot_params == RobotParams()
    assert nm.Ts == 0.005
    np.testing.assert_array_equal(nm.rho, rho)
    np.testing.assert_array_equal(nm.r, [2e-3] * 3)
    assert nm.preview == 4 and nm.obs_dim == 3 * 5 + 4
    assert nm.torque_limit == P.torque_limit
    assert isinstance(nm.robot(), PKMRobot)
    # No state anywhere in it.
    assert not any(isinstance(v, np.ndarray) and v.shape == (1, 6) for v in vars(nm).values())
    assert env.metadata["render_fps"] == 200


def test_nominal_model_discretizes_and_checks_the_workspace():
    from pkm_env.lsu import discretize

    nm = make(Ts=0.005).nominal_model
    state = np.array([0.02, -0.01, 0.1, 0.05, -0.02, 0.3])
    a_t, b_t = nm.discretize(state)
    a_ref, b_ref = discretize(PKMRobot(nm.robot_params), state, 0.005)
    np.testing.assert_array_equal(a_t, a_ref)  # the same kernel, the fast path
    np.testing.assert_array_equal(b_t, b_ref)
    np.testing.assert_array_equal(nm.discretize(list(state))[0], a_ref)
    for bad in (np.zeros(5), np.full(6, np.nan), "state"):
        with pytest.raises(ValueError, match="state"):
            nm.discretize(bad)
    with pytest.raises(ValueError, match="assembled"):
        nm.discretize(np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert nm.in_workspace(np.zeros(3)) and not nm.in_workspace(np.array([0.2, 0.0, 0.0]))
    np.testing.assert_array_equal(nm.workspace_box, [0.15, 0.15, 0.5])
    assert nm.robot() is nm.robot()
    assert not nm.rho.flags.writeable and not nm.r.flags.writeable


def test_mass_mismatch_changes_dynamics_not_nominal_model():
    nominal, heavy = make(), make(mass_mismatch=1.2)
    assert heavy.nominal_model.robot_params == nominal.nominal_model.robot_params
    assert heavy.nominal_model.robot_params.platform_mass == P.platform_mass
    assert heavy._task.plant.params.platform_mass == pytest.approx(1.2 * P.platform_mass)
    actions = np.random.default_rng(0).uniform(-0.2, 0.2, (15, 4))
    poses = {}
    for name, env in [("nominal", nominal), ("heavy", heavy), ("twin", make())]:
        env.reset(seed=9)
        poses[name] = np.array([env.step(a)[4]["true_pose"] for a in actions])
    np.testing.assert_array_equal(poses["nominal"], poses["twin"])
    # Same seed and actions, heavier machine: it moves less.
    moved_n = np.abs(poses["nominal"][-1] - poses["nominal"][0])
    moved_h = np.abs(poses["heavy"][-1] - poses["heavy"][0])
    assert np.max(np.abs(poses["nominal"] - poses["heavy"])) > 1e-4
    assert np.linalg.norm(moved_h) < np.linalg.norm(moved_n)


# ----------------------------------------------------------------------------- rendering


def test_render_rgb_array():
    env = gym.make("PKMTrack-v1", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert isinstance(img, np.ndarray)
    assert img.dtype == np.uint8 and img.shape == (400, 800, 3)  # the machine, the zoom
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) >= 5

    def tcp_pixel(image):  # centre of the red tool-centre-point disc of the machine view
        rows, cols = np.nonzero(np.all(image[:, :400] == (220, 30, 30), axis=-1))
        return np.array([cols.mean(), rows.mean()])

    def expected_pixel(pose):  # the view spans the frame with a 10 % margin, y up
        half = 1.1 * P.frame_half_size
        return np.array([(pose[0] + half), (half - pose[1])]) * 400 / (2 * half)

    # The picture follows the machine.
    for _ in range(15):
        env.step(np.array([0.3, 0.3, -0.3, -0.3]))
    moved = env.render()
    assert np.mean(np.any(moved != img, axis=-1)) > 1e-3
    pose = env.unwrapped._task.state[0, :3]
    assert np.linalg.norm(pose[:2]) > 5e-3
    np.testing.assert_allclose(tcp_pixel(moved), expected_pixel(pose), atol=1.0)


def test_render_none():
    env = make()
    env.reset(seed=0)
    assert env.render() is None
    env.step(ZERO)
    assert env.render() is None


def test_step_after_reference_end_raises_before_touching_state():
    env = PKMTrackEnv(reference=np.zeros((12, 3)))
    env.reset(seed=0)
    for _ in range(11):
        _, _, terminated, truncated, _ = env.step(np.zeros(4, np.float32))
    assert truncated and not terminated
    state = env._task.state.copy()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4, np.float32))
    np.testing.assert_array_equal(env._task.state, state)


def test_render_before_reset_is_a_clear_error():
    env = PKMTrackEnv(render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="reset"):
        env.render()
