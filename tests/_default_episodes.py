"""Seeded episodes of the default environments, recorded to check that they never change.

``tests/data/default_episodes.npz`` was written by this module at commit 75dccb9 (branch
``main`` before the robustness knobs existed), from an export of that commit::

    git archive 75dccb9 | tar -x -C /tmp/base && cp tests/_default_episodes.py /tmp/base/tests/
    cd /tmp/base && python -m tests._default_episodes tests/data/default_episodes.npz

The actions are stored with the episodes, so that replaying them (:func:`replay`) tests the
environment alone: the task-space PD controller that helped generate them (to keep two
episodes alive to the end of their reference, where they truncate) may change later without
touching the fixture.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401  (registers the environments)

#: Single-environment episodes: (name, env id, seed, action noise, use the PD controller).
#: The noisy ones end early (terminated); the controlled ones truncate at step 700.
SINGLE = (
    ("paper_pd", "PKMTrack-v1", 0, 0.02, True),
    ("paper_random", "PKMTrack-v1", 1, 1.0, False),
    ("random_pd", "PKMTrackRandom-v1", 2, 0.02, True),
    ("random_small", "PKMTrackRandom-v1", 3, 0.05, False),
)
#: Vector episodes: (name, env id, seed, steps, per-copy action noise); the large noise of
#: copy 0 ends its episodes quickly, so the run covers autoresets.
VECTOR = (
    ("vector_paper", "PKMTrack-v1", 10, 400, (1.0, 0.05, 0.2)),
    ("vector_random", "PKMTrackRandom-v1", 20, 250, (0.05, 1.0, 0.2)),
)
#: Info fields of a single environment's step, in the order recorded.
INFO_ARRAYS = ("true_pose", "true_velocity", "tracking_error", "reference", "torque")
INFO_SCALARS = ("clipped", "clip_count", "step")
TERMINATIONS = ("", "workspace", "singularity", "tracking_error")


def _pd_actions(env, name: str, seed: int, noise: float) -> np.ndarray:
    """Actions of the task-space PD controller plus uniform noise, for one episode."""
    from controllers.baselines import TaskSpacePDPolicy

    rng = np.random.default_rng(1000 + seed)
    policy = TaskSpacePDPolicy.from_env(env) if name.endswith("_pd") else None
    obs, _ = env.reset(seed=seed)
    actions = []
    for _ in range(2000):
        action = rng.uniform(-noise, noise, 4)
        if policy is not None:
            action = action + policy.predict(obs)[0]
        action = action.astype(np.float32)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return np.array(actions)


def _empty_record(obs, info_keys: tuple[str, ...]) -> dict[str, list]:
    """An episode's record before its first step: the reset observation, empty columns."""
    out = {"obs": [obs], "reward": [], "terminated": [], "truncated": [], "termination": []}
    return {**out, **{key: [] for key in info_keys}}


def _step_into(out: dict, env, action):
    """Step ``env`` and append the observation, reward and flags to ``out``; the info."""
    obs, reward, terminated, truncated, info = env.step(action)
    out["obs"].append(obs)
    out["reward"].append(reward)
    out["terminated"].append(terminated)
    out["truncated"].append(truncated)
    return info


def replay_single(env_id: str, seed: int, actions: np.ndarray, **kwargs) -> dict:
    """Observations, rewards, flags and infos of one episode of ``gym.make(env_id, **kwargs)``
    under ``actions`` (one row per step)."""
    env = gym.make(env_id, **kwargs)
    obs, info = env.reset(seed=seed)
    assert info["step"] == 0, info
    out = _empty_record(obs, INFO_ARRAYS + INFO_SCALARS)
    for action in actions:
        info = _step_into(out, env, action)
        out["termination"].append(TERMINATIONS.index(info.get("termination", "")))
        for key in INFO_ARRAYS + INFO_SCALARS:
            out[key].append(info[key])
        extra = set(info) - set(INFO_ARRAYS + INFO_SCALARS + ("termination",))
        assert not extra, f"unexpected info keys {extra}"
    return {key: np.array(value) for key, value in out.items()}


def replay_vector(env_id: str, seed: int, actions: np.ndarray, **kwargs) -> dict:
    """The same for ``gym.make_vec(env_id, num_envs=len(actions[0]), **kwargs)``, infos with
    their masks."""
    env = gym.make_vec(env_id, num_envs=actions.shape[1], **kwargs)
    obs, info = env.reset(seed=seed)
    keys = INFO_ARRAYS + INFO_SCALARS
    out = _empty_record(obs, keys + tuple("_" + key for key in keys))
    for action in actions:
        info = _step_into(out, env, action)
        out["termination"].append([TERMINATIONS.index(t or "") for t in info["termination"]])
        for key in keys:
            out[key].append(info[key])
            out["_" + key].append(info["_" + key])
        extra = set(info) - set(keys) - {"_" + k for k in keys} - {"termination",
                                                                   "_termination"}
        assert not extra, f"unexpected info keys {extra}"
    env.close()
    return {key: np.array(value) for key, value in out.items()}


def record() -> dict[str, np.ndarray]:
    """Every episode of :data:`SINGLE` and :data:`VECTOR`, flattened to ``name/field``."""
    data = {}
    for name, env_id, seed, noise, _ in SINGLE:
        actions = _pd_actions(gym.make(env_id), name, seed, noise)
        data[f"{name}/actions"] = actions
        for key, value in replay_single(env_id, seed, actions).items():
            data[f"{name}/{key}"] = value
    for name, env_id, seed, steps, noise in VECTOR:
        rng = np.random.default_rng(2000 + seed)
        scale = np.array(noise)[None, :, None]
        actions = (rng.uniform(-1.0, 1.0, (steps, len(noise), 4)) * scale).astype(np.float32)
        data[f"{name}/actions"] = actions
        for key, value in replay_vector(env_id, seed, actions).items():
            data[f"{name}/{key}"] = value
    return data


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **record())
