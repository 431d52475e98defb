"""Gymnasium versioning: every id at -v1, the -v0 ids resolving with a warning that says what
changed, and both giving the same numbers."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import pkm_env
from pkm_env import ENV_NAMES, current_id
from pkm_env.legacy import WARNING

IDS = [f"{name}-v1" for name in ENV_NAMES]


def _episode(env_id: str, steps: int = 30, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=7)
    out, rng = [obs], np.random.default_rng(0)
    for _ in range(steps):
        obs, reward, *_ = env.step(rng.uniform(-0.3, 0.3, 4).astype(np.float32))
        out += [obs, np.float64(reward)]
    env.close()
    return out


@pytest.mark.parametrize("env_id", IDS)
def test_every_id_is_registered_at_v1_without_a_time_limit(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # a current id warns of nothing
        env = gym.make(env_id)
    assert env.spec.id == env_id and env.spec.max_episode_steps is None
    assert env.unwrapped.episode_steps == 700
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_v0_resolves_with_a_deprecation_warning_and_the_same_numbers(env_id):
    old = env_id.replace("-v1", "-v0")
    with pytest.warns(DeprecationWarning) as caught:
        env = gym.make(old)
    assert any(str(w.message) == WARNING for w in caught)
    assert "-v1" in WARNING and "max_episode_steps" in WARNING  # says what to use and why
    assert env.spec.max_episode_steps == 700  # v0 keeps the spec it had
    env.close()
    for a, b in zip(_episode(old), _episode(env_id), strict=True):
        np.testing.assert_array_equal(a, b)


def test_v0_vector_entry_point_warns_and_equals_v1():
    with pytest.warns(DeprecationWarning, match="deprecated"):
        old = gym.make_vec("PKMTrackError-v0", num_envs=2, vectorization_mode="vector_entry_point")
    new = gym.make_vec("PKMTrackError-v1", num_envs=2, vectorization_mode="vector_entry_point")
    np.testing.assert_array_equal(old.reset(seed=3)[0], new.reset(seed=3)[0])
    assert new.unwrapped.episode_steps == new.unwrapped.max_episode_steps == 700


def test_a_step_after_the_end_is_refused_by_v1():
    env = gym.make("PKMTrack-v1", speed=10.0, max_tracking_error=(1.0, 1.0, 1.0))
    env.reset(seed=0)
    for _ in range(env.unwrapped.episode_steps - 1):
        assert not env.step(np.zeros(4, np.float32))[3]
    assert env.step(np.zeros(4, np.float32))[3]  # truncated at the reference's end
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4, np.float32))


@pytest.mark.parametrize(("old", "new"), [("PKMTrackRandomError-v0", "PKMTrackRandomError-v1"),
                                          ("PKMTrack-v1", "PKMTrack-v1"),
                                          ("PKMTrackFiltered-v0", "PKMTrackFiltered-v1")])
def test_current_id_maps_a_deprecated_id_to_its_v1(old, new):
    assert current_id(old) == new


@pytest.mark.parametrize("bad", ["CartPole-v1", "PKMTrack-v2", "PKMTrack", 3, "PKMTrack-v01"])
def test_current_id_refuses_other_ids_by_name(bad):
    with pytest.raises(ValueError, match="env_id"):
        current_id(bad)


def test_version_constant_is_the_registered_one():
    assert all(f"{name}-v{pkm_env.VERSION}" in gym.registry for name in ENV_NAMES)
