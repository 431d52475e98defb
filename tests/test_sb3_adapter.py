"""The SB3 ``VecEnv`` over the native vector environment (``pkm_env.sb3``) equals SB3's own
``DummyVecEnv`` of single environments: same seeds, same observations, rewards, dones and
infos (``terminal_observation`` and ``TimeLimit.truncated`` included) across autoresets."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

import pkm_env  # noqa: F401  (registers the environments)
from pkm_env.robot import RobotParams
from pkm_env.sb3 import NativeVecEnv, make_sb3_vec_env


def short_reference(n: int = 25) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)[:, None]
    return s * np.array([0.01, -0.008, 0.03])


def _assert_info_equal(a: dict, b: dict, where: str) -> None:
    assert set(a) == set(b), where
    for key in a:
        if isinstance(b[key], np.ndarray):
            assert isinstance(a[key], np.ndarray) and a[key].dtype == b[key].dtype, (where, key)
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{where} {key}")
        else:
            assert type(a[key]) is type(b[key]) and a[key] == b[key], (where, key)


def _lockstep(env_id, kwargs, n, seed, steps, rng):
    native = NativeVecEnv(gym.make_vec(env_id, num_envs=n, **kwargs))
    dummy = DummyVecEnv([lambda: gym.make(env_id, **kwargs) for _ in range(n)])
    assert native.observation_space == dummy.observation_space
    assert native.action_space == dummy.action_space
    native.seed(seed)
    dummy.seed(seed)
    np.testing.assert_array_equal(native.reset(), dummy.reset())
    for i in range(n):
        _assert_info_equal(native.reset_infos[i], dummy.reset_infos[i], f"reset {i}")
    counts = {"terminated": 0, "truncated": 0}
    for k in range(steps):
        actions = (rng.uniform(-1.2, 1.2, (n, 4)) * rng.uniform(0.0, 0.5, (n, 1))).astype(
            np.float32)
        n_obs, n_rew, n_done, n_infos = native.step(actions)
        d_obs, d_rew, d_done, d_infos = dummy.step(actions)
        np.testing.assert_array_equal(n_obs, d_obs, err_msg=f"step {k}")
        assert n_obs.dtype == d_obs.dtype and n_rew.dtype == d_rew.dtype
        np.testing.assert_array_equal(n_rew, d_rew)
        np.testing.assert_array_equal(n_done, d_done)
        for i in range(n):
            _assert_info_equal(n_infos[i], d_infos[i], f"step {k} env {i}")
            if d_done[i]:
                _assert_info_equal(native.reset_infos[i], dummy.reset_infos[i], f"reset {i}")
                if d_infos[i]["TimeLimit.truncated"]:
                    counts["truncated"] += 1
                else:
                    counts["terminated"] += 1
    native.close()
    dummy.close()
    return counts


@pytest.mark.parametrize("env_id", ["PKMTrack-v1", "PKMTrackError-v1"])
def test_native_vec_env_equals_dummy_vec_env(env_id):
    # Strong drives end some episodes early (terminated); the short reference truncates.
    kwargs = {"robot_params": RobotParams(torque_limit=5.0), "reference": short_reference()}
    counts = _lockstep(env_id, kwargs, 4, 10, 150, np.random.default_rng(0))
    assert counts["terminated"] >= 2 and counts["truncated"] >= 2, counts


def test_native_vec_env_equals_dummy_vec_env_random_reference():
    kwargs = {"robot_params": RobotParams(torque_limit=4.0), "frame_stack": 3}
    counts = _lockstep("PKMTrackRandomError-v1", kwargs, 3, 3, 200, np.random.default_rng(1))
    assert counts["terminated"] >= 2, counts


def test_make_sb3_vec_env_monitors_and_seeds():
    venv = make_sb3_vec_env("PKMTrackError-v1", n_envs=2, seed=4,
                            env_kwargs={"reference": short_reference(13)})
    assert isinstance(venv, VecMonitor) and isinstance(venv.venv, NativeVecEnv)
    first = venv.reset()
    again = make_sb3_vec_env("PKMTrackError-v1", n_envs=2, seed=4,
                             env_kwargs={"reference": short_reference(13)})
    np.testing.assert_array_equal(first, again.reset())
    episodes = []
    for _ in range(14):
        _, _, dones, infos = venv.step(np.zeros((2, 4), np.float32))
        episodes += [info["episode"] for info, d in zip(infos, dones, strict=True) if d]
    assert len(episodes) == 2 and all(e["l"] == 12 for e in episodes)  # 13 samples, 12 steps
    assert venv.get_attr("render_mode") == [None, None]
    with pytest.raises(NotImplementedError):
        venv.set_attr("render_mode", "rgb_array")


def test_reset_options_must_agree():
    venv = NativeVecEnv(gym.make_vec("PKMTrack-v1", num_envs=2))
    venv.set_options([{"initial_offset": [0, 0, 0]}, {}])
    with pytest.raises(ValueError, match="same for every copy"):
        venv.reset()
    dummy = DummyVecEnv([lambda: gym.make("PKMTrack-v1") for _ in range(2)])
    for env in (venv, dummy):
        env.seed(7)
        env.set_options({"initial_offset": [0.0, 0.0, 0.0]})
    np.testing.assert_array_equal(venv.reset(), dummy.reset())


def test_import_pkm_env_does_not_import_stable_baselines3():
    code = "import sys, pkm_env, gymnasium; gymnasium.make('PKMTrackError-v1'); " \
           "print('stable_baselines3' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
