"""Tests of the learners' observation (``pkm_env.wrappers``) and its registered ids."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import pkm_env  # noqa: F401  (registers the environments)
from pkm_env.robot import RobotParams
from pkm_env.wrappers import (
    FrameStackVector,
    TrackingErrorFeatures,
    TrackingErrorObservation,
    TrackingErrorObservationVector,
)

ERROR_IDS = ("PKMTrackError-v1", "PKMTrackRandomError-v1")


@pytest.mark.parametrize("env_id", ERROR_IDS)
def test_registered_ids_pass_gymnasiums_checker(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*different from the unwrapped.*")
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (4 * 37,)
    assert env.action_space == gym.make("PKMTrack-v1").action_space
    assert gym.make(env_id, frame_stack=1).observation_space.shape == (37,)
    assert gym.make(env_id, frame_stack=8).observation_space.shape == (8 * 37,)
    with pytest.raises(ValueError, match="frame_stack"):
        gym.make(env_id, frame_stack=0)


def test_features_are_the_scaled_tracking_error():
    """Same seed: the wrapped observation is the raw one in error coordinates."""
    raw = gym.make("PKMTrack-v1", error_scale=(2e-3, 4e-3, 1e-2))
    wrapped = gym.make("PKMTrackError-v1", frame_stack=1, error_scale=(2e-3, 4e-3, 1e-2))
    scale = np.array([2e-3, 4e-3, 1e-2])
    box = np.array([0.15, 0.15, 0.5])
    o, _ = raw.reset(seed=3)
    w, _ = wrapped.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        y, preview, prev = o[:3].astype(float), o[3:33].astype(float).reshape(10, 3), o[33:]
        np.testing.assert_allclose(w[:30].reshape(10, 3), (preview - y) / scale, rtol=1e-6,
                                   atol=1e-6)
        np.testing.assert_allclose(w[30:33], y / box, rtol=1e-6)
        np.testing.assert_array_equal(w[33:], prev)
        a = rng.uniform(-0.05, 0.05, 4).astype(np.float32)
        o, r1, *_ = raw.step(a)
        w, r2, *_ = wrapped.step(a)
        assert r1 == r2  # the task is unchanged


def test_frame_stack_is_oldest_first_and_pads_with_the_reset_frame():
    single = gym.make("PKMTrackError-v1", frame_stack=1)
    stacked = gym.make("PKMTrackError-v1", frame_stack=3)
    frames = [single.reset(seed=1)[0]]
    s, _ = stacked.reset(seed=1)
    np.testing.assert_array_equal(s, np.concatenate([frames[0]] * 3))
    for _ in range(4):
        a = np.full(4, 0.01, np.float32)
        frames.append(single.step(a)[0])
        s = stacked.step(a)[0]
    np.testing.assert_array_equal(s, np.concatenate(frames[-3:]))


def test_wrapper_needs_a_pkmtrack_env():
    with pytest.raises(ValueError, match="PKMTrack"):
        TrackingErrorObservation(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="length"):
        TrackingErrorFeatures.from_env(gym.make("PKMTrack-v1"))(np.zeros(5))


def _observations(env):
    """Raw observations anywhere in the env's observation_space, bounds included."""
    high = env.observation_space.high
    n = high.shape[0]
    unit = arrays(np.float64, n, elements=st.floats(-1.0, 1.0))
    return unit.map(lambda u: np.clip((u * high).astype(np.float32), -high, high))


@pytest.mark.parametrize("kwargs", [{}, {"r": 0.2, "rho": 0.05, "preview": 3,
                                        "error_scale": 1e-4}])
def test_observation_space_contains_every_observation(kwargs):
    env = gym.make("PKMTrack-v1", **kwargs)
    features = TrackingErrorFeatures.from_env(env)
    space = TrackingErrorObservation(env.unwrapped).observation_space

    @settings(max_examples=200, deadline=None)
    @given(_observations(env), st.sampled_from([-1.0, 1.0, None]))
    def check(obs, extreme):
        if extreme is not None:  # every entry at a corner of the raw space
            obs = (extreme * np.sign(obs + 0.5) * env.observation_space.high).astype(np.float32)
        out = features(obs)
        assert out.dtype == np.float32 and out.shape == space.shape
        assert out in space

    check()
    # The bound is tight to the raw space's corners, not arbitrary.
    corner = features(np.concatenate([-env.observation_space.high[:3],
                                      env.observation_space.high[3:]]))
    assert np.all(np.abs(corner) >= 0.999 * space.high)


def test_rollout_stays_inside_the_space_even_when_it_fails():
    env = gym.make("PKMTrackRandomError-v1", robot_params=RobotParams(torque_limit=5.0))
    rng = np.random.default_rng(2)
    ended = 0
    obs, _ = env.reset(seed=0)
    for _ in range(600):
        assert obs in env.observation_space
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        if terminated or truncated:
            ended += 1
            assert obs in env.observation_space
            obs, _ = env.reset()
    assert ended >= 3


def test_vector_version_equals_single_envs_across_autoreset():
    kwargs = {"robot_params": RobotParams(torque_limit=5.0), "frame_stack": 3}
    n = 3
    vec = gym.make_vec("PKMTrackRandomError-v1", num_envs=n, **kwargs)
    assert isinstance(vec, FrameStackVector)
    assert isinstance(vec.env, TrackingErrorObservationVector)
    singles = [gym.make("PKMTrackRandomError-v1", **kwargs) for _ in range(n)]
    assert vec.single_observation_space == singles[0].observation_space
    obs, _ = vec.reset(seed=5)
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(obs[i], env.reset(seed=5 + i)[0])
    rng = np.random.default_rng(3)
    pending = np.zeros(n, bool)
    autoresets = 0
    for _ in range(250):
        a = (rng.uniform(-1, 1, (n, 4)) * 0.4).astype(np.float32)
        obs, rew, term, trunc, _ = vec.step(a)
        for i, env in enumerate(singles):
            if pending[i]:  # NEXT_STEP: this step reset copy i
                np.testing.assert_array_equal(obs[i], env.reset()[0])
                autoresets += 1
            else:
                s_obs, s_rew, s_term, s_trunc, _ = env.step(a[i])
                np.testing.assert_array_equal(obs[i], s_obs)
                assert (rew[i], term[i], trunc[i]) == (s_rew, s_term, s_trunc)
        pending = term | trunc
    assert autoresets >= 3


def test_reset_mask_resets_only_the_chosen_copies():
    vec = gym.make_vec("PKMTrackError-v1", num_envs=3, frame_stack=2)
    obs, _ = vec.reset(seed=0)
    for _ in range(3):
        obs, *_ = vec.step(np.full((3, 4), 0.02, np.float32))
    mask = np.array([False, True, False])
    again, info = vec.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(again[~mask], obs[~mask])
    single = gym.make("PKMTrackError-v1", frame_stack=2)
    single.reset(seed=1)
    for _ in range(3):
        single.step(np.full(4, 0.02, np.float32))
    np.testing.assert_array_equal(again[1], single.reset()[0])  # its generator continues
    np.testing.assert_array_equal(info["_step"], mask)
    for bad in (np.array([True, False]), np.zeros(3, bool), [True, True, True]):
        with pytest.raises(ValueError, match="reset_mask"):
            vec.reset(options={"reset_mask": bad})
    fresh = gym.make_vec("PKMTrack-v1", num_envs=2)
    with pytest.raises(ValueError, match="first reset"):
        fresh.reset(options={"reset_mask": np.array([True, False])})


def test_model_based_policies_keep_the_raw_observation():
    assert gym.make("PKMTrack-v1").observation_space.shape == (37,)
    env = gym.make("PKMTrackError-v1")
    assert env.unwrapped.observation_space.shape == (37,)
    assert env.unwrapped.nominal_model.preview == 10
