"""stable-baselines3 ``VecEnv`` over the native vector environment (the ``rl`` extra).

    from pkm_env.sb3 import make_sb3_vec_env
    venv = make_sb3_vec_env("PKMTrackRandomError-v1", n_envs=8, seed=0)
    model = stable_baselines3.PPO("MlpPolicy", venv)

``gymnasium.make_vec(id, num_envs=n)`` steps all ``n`` machines in one compiled call;
:class:`NativeVecEnv` gives it stable-baselines3's interface, with SB3's conventions: a copy
whose episode ended is reset in the same ``step`` (its ``info["terminal_observation"]`` holds
the last observation, ``info["TimeLimit.truncated"]`` says whether the episode was cut by
the time limit), rewards are float32, infos a list of dicts.  Same seeds give the same
observations, rewards, dones and infos as SB3's ``DummyVecEnv`` of single environments
(tested).  This module imports stable-baselines3; ``import pkm_env`` does not import it.

Measured with ``benchmarks/bench_sb3.py`` (8 copies of ``PKMTrackRandomError-v1``, one
thread): stepping 44 k steps/s against ``DummyVecEnv``'s 21 k; PPO ``learn`` 3.5 k against
3.2 k steps/s (its gradient updates dominate).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

__all__ = ["NativeVecEnv", "make_sb3_vec_env"]


class NativeVecEnv(VecEnv):
    """SB3 ``VecEnv`` over a Gymnasium vector environment of this package.

    ``env`` must support Gymnasium's ``reset(options={"reset_mask": mask})`` (the native
    ``PKMTrackVectorEnv`` and the wrappers of :mod:`pkm_env.wrappers` do): the copies that
    ended are reset right after the step, from their own generators, as ``DummyVecEnv``
    resets a single environment without a seed.
    """

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        self.env = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions: np.ndarray | None = None

    # ------------------------------------------------------------------ infos
    def _split(self, info: dict) -> list[dict]:
        """Gymnasium's dict of arrays (with ``_key`` masks) -> one dict per copy, with the
        types a single environment gives (0-d values as Python scalars)."""
        out: list[dict] = [{} for _ in range(self.num_envs)]
        for key, value in info.items():
            if key.startswith("_"):
                continue
            mask = info.get("_" + key, np.ones(self.num_envs, dtype=bool))
            for i in np.flatnonzero(mask):
                item = value[i]
                if isinstance(item, np.generic):
                    item = item.item()
                elif isinstance(item, np.ndarray):
                    item = item.copy()
                out[i][key] = item
        return out

    # ------------------------------------------------------------------ VecEnv
    def reset(self):
        options = [o for o in self._options if o]
        if options and (len(options) != self.num_envs
                        or any(o != options[0] for o in options)):
            raise ValueError("NativeVecEnv: reset options must be the same for every copy")
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        obs, info = self.env.reset(seed=seeds, options=options[0] if options else None)
        self.reset_infos = self._split(info)
        self._reset_seeds()
        self._reset_options()
        return np.array(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("call step_async() before step_wait()")
        obs, rewards, terminated, truncated, info = self.env.step(self._actions)
        self._actions = None
        obs = np.array(obs)
        dones = np.logical_or(terminated, truncated)
        infos = self._split(info)
        for i in range(self.num_envs):
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        if dones.any():
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = obs[i].copy()
            reset_obs, reset_info = self.env.reset(options={"reset_mask": dones.copy()})
            obs[dones] = reset_obs[dones]
            for i, entry in enumerate(self._split(reset_info)):
                if dones[i]:
                    self.reset_infos[i] = entry
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        images = self.env.render()
        return [None] * self.num_envs if images is None else list(images)

    def _attribute(self, name: str):
        env = self.env
        while True:
            if name in dir(env) or name in getattr(env, "__dict__", {}):
                return getattr(env, name)
            inner = getattr(env, "env", None)
            if inner is None or inner is env:
                raise AttributeError(f"the vector environment has no attribute {name!r}")
            env = inner

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of the (shared) vector environment, once per selected copy."""
        return [self._attribute(attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise NotImplementedError("NativeVecEnv: the copies share one batched simulation; "
                                  "set attributes on NativeVecEnv.env instead")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        raise NotImplementedError("NativeVecEnv: the copies share one batched simulation; "
                                  "call methods on NativeVecEnv.env instead")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def make_sb3_vec_env(env_id: str, n_envs: int = 1, seed: int | None = None,
                     env_kwargs: dict | None = None, monitor: bool = True) -> VecEnv:
    """``NativeVecEnv(gym.make_vec(env_id, n_envs, **env_kwargs))``, seeded ``seed + i``
    at its first reset (as SB3's ``make_vec_env``), inside SB3's ``VecMonitor`` (episode
    returns and lengths for the logger) unless ``monitor=False``."""
    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point",
                        **(env_kwargs or {}))
    out: VecEnv = NativeVecEnv(venv)
    if seed is not None:
        out.seed(seed)
    return VecMonitor(out) if monitor else out
