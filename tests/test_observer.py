"""The set filter as an observer (controllers.observer, PKMTrack*Filtered-v1)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401
from controllers.model_error import model_error_bound
from controllers.observer import (
    FEATURE_LIMIT,
    FILTERED_IDS,
    VELOCITY_SCALE,
    FilterObserver,
    ObserverLayout,
)
from controllers.policies import MPCPolicy, prior_box
from controllers.set_filter import UniformSetFilter


def _mpc_rollout(env_id, seed, steps, policy_kwargs=None, **env_kwargs):
    """Raw observations and the MPC's own filter boxes along one MPC episode."""
    env = gym.make(env_id, **env_kwargs)
    policy = MPCPolicy.from_env(env, **(policy_kwargs or {}))
    obs, _ = env.reset(seed=seed)
    observations, boxes = [], []
    for _ in range(steps):
        action, _ = policy.predict(obs)
        d = policy.diagnostics()
        observations.append(obs)
        boxes.append((d.lower, d.upper, d.point))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return env, np.array(observations), boxes


def test_observer_box_is_the_mpc_filter_box_bit_for_bit():
    """Fed the observations of an MPC episode, the observer's box and point are exactly those
    of the MPC's own filter (same filter kernel, same model update at the centre)."""
    env, observations, boxes = _mpc_rollout("PKMTrack-v1", 3, 200)
    observer = FilterObserver(env.unwrapped.nominal_model, ObserverLayout.from_env(env))
    for t, obs in enumerate(observations):
        observer(obs[None], np.array([t == 0]))
        lower, upper, _ = boxes[t]
        np.testing.assert_array_equal(observer.lower[0], lower)
        np.testing.assert_array_equal(observer.upper[0], upper)


def test_sound_observer_matches_the_sound_filter_policy():
    """filter="sound": the box is the sound box and the point the paper filter's centre
    clipped into it, as MPCPolicy(filter="sound") computes them (its numpy path: equal to
    rounding)."""
    env, observations, boxes = _mpc_rollout("PKMTrack-v1", 4, 150, {"filter": "sound"},
                                            mass_mismatch=1.2)
    layout = ObserverLayout.from_env(env)
    observer = FilterObserver(env.unwrapped.nominal_model, layout, "sound")
    for t, obs in enumerate(observations):
        features = observer(obs[None], np.array([t == 0]))[0]
        lower, upper, point = boxes[t]
        np.testing.assert_allclose(observer.lower[0], lower, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(observer.upper[0], upper, rtol=1e-10, atol=1e-12)
        s = layout.slices
        np.testing.assert_allclose(features[s["pose"]], point[:3] / layout.workspace_box,
                                   rtol=1e-6, atol=1e-7)


def test_features_follow_their_definitions():
    """Each feature recomputed from the filter box with numpy: preview error about the
    point, velocity, half-widths, innovation against the predicted pose, previous action."""
    env = gym.make("PKMTrackRandom-v1")
    model = env.unwrapped.nominal_model
    layout = ObserverLayout.from_env(env)
    observer = FilterObserver(model, layout)
    reference = UniformSetFilter(model.rho, model.r, *prior_box(np.zeros(3), model.r,
                                                                np.full(3, 1e-3)),
                                 velocity_recovery=1.0 / model.Ts)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=11)
    s = layout.slices
    A = B = None
    for t in range(60):
        y, preview, prev = model.split(obs)
        if t == 0:
            reference.reset(*prior_box(y, model.r, np.full(3, 1e-3)))
            predicted = y
        else:
            predicted = (A @ reference.center + B @ (prev * model.torque_limit))[:3]
            reference.update(A, B, prev * model.torque_limit, y)
        point = reference.center
        A, B = model.discretize(point)
        got = observer(obs[None], np.array([t == 0]))[0].astype(np.float64)
        half = 0.5 * (reference.upper - reference.lower)
        expect = {
            "preview_error": ((preview - point[:3]) / layout.error_scale).ravel(),
            "pose": point[:3] / layout.workspace_box,
            "velocity": point[3:] / np.array(VELOCITY_SCALE),
            "pose_half_width": half[:3] / model.r,
            "velocity_half_width": half[3:] / np.array(VELOCITY_SCALE),
            "innovation": (y - predicted) / layout.error_scale,
            "previous_action": prev,
        }
        for name, value in expect.items():
            np.testing.assert_allclose(got[s[name]], value, rtol=2e-6, atol=2e-6,
                                       err_msg=f"{name} at t={t}")
        obs, *_ = env.step(rng.uniform(-0.3, 0.3, 4).astype(np.float32))


@pytest.mark.parametrize("env_id", sorted(FILTERED_IDS))
def test_vector_is_bit_identical_to_single_wrapped_envs(env_id):
    """make_vec rows equal single wrapped envs seeded seed + i over 800 steps, through
    terminations (large random torques end episodes early) and NEXT_STEP autoresets."""
    n, seed = 3, 5
    venv = gym.make_vec(env_id, num_envs=n)
    singles = [gym.make(env_id) for _ in range(n)]
    vobs, _ = venv.reset(seed=seed)
    sobs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    rng = np.random.default_rng(1)
    pending = np.zeros(n, dtype=bool)
    ended = 0
    for _ in range(800):
        np.testing.assert_array_equal(vobs, np.array(sobs))
        actions = rng.uniform(-1, 1, (n, 4)).astype(np.float32) * 0.6
        vobs, vrew, vterm, vtrunc, _ = venv.step(actions)
        for i, e in enumerate(singles):
            if pending[i]:
                sobs[i] = e.reset()[0]
            else:
                sobs[i], r, term, trunc, _ = e.step(actions[i])
                assert (r, term, trunc) == (vrew[i], vterm[i], vtrunc[i])
        pending = vterm | vtrunc
        ended += int(pending.sum())
    assert ended > 0  # the autoreset path was exercised


def test_vector_reset_mask_restarts_only_the_masked_rows():
    venv = gym.make_vec("PKMTrackFiltered-v1", num_envs=3)
    venv.reset(seed=0)
    for _ in range(5):
        obs, *_ = venv.step(np.zeros((3, 4), dtype=np.float32))
    before = venv.observer.lower.copy()
    obs2, _ = venv.reset(options={"reset_mask": np.array([False, True, False])})
    after = venv.observer.lower
    np.testing.assert_array_equal(after[[0, 2]], before[[0, 2]])
    np.testing.assert_array_equal(obs2[[0, 2]], obs[[0, 2]])
    assert not np.array_equal(after[1], before[1])


@pytest.mark.parametrize("kwargs", [{}, {"mass_mismatch": 1.3}, {"filter": "sound"}])
def test_every_observation_lies_in_the_space_and_clips_are_counted(kwargs):
    env = gym.make("PKMTrackRandomFiltered-v1", **kwargs)
    space = env.observation_space
    rng = np.random.default_rng(2)
    for seed in range(2):
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            assert space.contains(obs), obs
            obs, _, term, trunc, info = env.step(rng.uniform(-0.2, 0.2, 4).astype(np.float32))
            done = term or trunc
        assert {"observer_inconsistencies", "observer_clip_count"} <= set(info)
    # A measurement far from the model's prediction: the innovation is clipped and counted.
    layout = ObserverLayout.from_env(env)
    observer = FilterObserver(env.unwrapped.nominal_model, layout)
    env.reset(seed=0)
    raw = env.unwrapped._observation()
    observer(raw[None], np.array([True]))
    jumped = raw.copy()
    jumped[0] += 0.9  # 0.9 m: 180 error scales away
    features = observer(jumped[None], np.array([False]))[0]
    assert observer.clip_count[0] > 0 and observer.inconsistencies[0] == 1
    assert features[layout.slices["innovation"]][0] == pytest.approx(FEATURE_LIMIT, rel=1e-6)


def test_outliers_far_beyond_the_noise_bound_leave_every_feature_finite():
    # A 10 r outlier in 3 % of the steps: every one resets the box and widens its velocity
    # interval; without the velocity limit, the linearisation at the widened box's centre
    # blew the intervals up to overflow at step 452 of this episode (NaN features into the
    # committed agent's network, found by the robustness study).
    from controllers.agents import load_agent
    from experiments.cli import REPO_ROOT

    env = gym.make("PKMTrack-v1", outlier_probability=0.03, outlier_size=10.0)
    policy = load_agent(REPO_ROOT / "results/agents/ppo-filtered-sound/"
                        "PKMTrackRandomFiltered-v0_1", env)
    observer = policy.features
    obs, _ = env.reset(seed=40001)
    done, t = False, 0
    while not done:
        action, _ = policy.predict(obs, episode_start=np.array([t == 0]), deterministic=True)
        assert np.isfinite(action).all()
        obs, _, term, trunc, _ = env.step(action)
        done, t = term or trunc, t + 1
    assert t > 452 and observer.inconsistencies[0] >= 10
    limit = FEATURE_LIMIT * np.asarray(observer.layout.velocity_scale)
    for box in (observer._hi, observer._shi):  # the boxes under test (internal state)
        assert np.all(np.abs(box[0, 3:]) <= limit)


def test_sound_observer_holds_the_true_state_on_the_heavier_machine():
    """The sound box contains the true state (privileged check) on the +20 % machine."""
    env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
    model = env.unwrapped.nominal_model
    assert np.all(model_error_bound(model) > 0)
    policy = MPCPolicy.from_env(env, filter="sound")
    observer = FilterObserver(model, ObserverLayout.from_env(env), "sound")
    obs, info = env.reset(seed=0)
    inside = []
    for t in range(300):
        observer(obs[None], np.array([t == 0]))
        if t > 0:  # the state the observation was measured in
            state = np.concatenate([info["true_pose"], info["true_velocity"]])
            inside.append(bool(np.all((state >= observer.lower[0])
                                      & (state <= observer.upper[0]))))
        action, _ = policy.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    assert len(inside) > 250 and all(inside)


def test_bad_arguments_name_themselves():
    env = gym.make("PKMTrack-v1")
    layout = ObserverLayout.from_env(env)
    model = env.unwrapped.nominal_model
    with pytest.raises(ValueError, match="filter"):
        FilterObserver(model, layout, "kalman")
    with pytest.raises(ValueError, match="initial_velocity_bound"):
        FilterObserver(model, layout, initial_velocity_bound=np.inf)
    with pytest.raises(ValueError, match="model"):
        FilterObserver(object(), layout)
    observer = FilterObserver(model, layout)
    with pytest.raises(ValueError, match="starts"):
        observer(np.zeros((2, model.obs_dim)), np.array([1, 0]))
    with pytest.raises(ValueError, match="observation"):
        observer(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="filter"):
        gym.make("PKMTrackFiltered-v1", filter="box")


def test_same_seed_same_numbers():
    def run():
        env = gym.make("PKMTrackRandomFiltered-v1")
        obs, _ = env.reset(seed=8)
        out = [obs]
        for _ in range(50):
            out.append(env.step(np.zeros(4, dtype=np.float32))[0])
        return np.array(out)

    np.testing.assert_array_equal(run(), run())
