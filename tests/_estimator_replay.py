"""Seeded episodes of every registered policy, recorded to check that the estimator protocol
(:mod:`controllers.estimators`) changed no episode.

``tests/data/estimator_replay.npz`` was written by this module on ``main`` at 4438405, before
``MPCPolicy`` took an estimator object::

    OPENBLAS_NUM_THREADS=1 python -m tests._estimator_replay tests/data/estimator_replay.npz

For every name of ``controllers.registry.names()`` and every case of :data:`CASES` it keeps the
first :data:`STEPS` actions (float64 of the float32 the policy returned), true tracking errors
and MPC costs, the episode's length, per-axis true RMSE, the filter's inconsistency count and a
SHA-256 of the whole episode's actions; plus the features of the estimator-fed observation
(``PKMTrackFiltered-v1``, both observer filters) under fixed actions.
"""

from __future__ import annotations

import hashlib
import sys

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401  (registers the environments)

#: (case, env kwargs, seed): the nominal machine and every mass +20 % (the ``mismatch`` track).
CASES = (
    ("nominal", {}, 20000),
    ("mismatch", {"mass_mismatch": 1.2}, 30000),
)
#: Steps of each episode kept in full.
STEPS = 200
#: Observer episodes: (filter, seed, steps) under uniform actions of half-width OBSERVER_NOISE.
OBSERVER = (("set", 40000, 150), ("sound", 40001, 150))
OBSERVER_NOISE = 0.1


def digest(actions: np.ndarray) -> np.ndarray:
    """SHA-256 of an episode's actions (float64 bytes), as 32 uint8."""
    data = np.ascontiguousarray(actions, dtype=np.float64).tobytes()
    return np.frombuffer(hashlib.sha256(data).digest(), dtype=np.uint8).copy()


def episode(name: str, kwargs: dict, seed: int) -> dict[str, np.ndarray]:
    """The fields recorded of one episode of the registered policy ``name``."""
    from controllers import registry
    from experiments.evaluation import run_episode

    env = gym.make("PKMTrack-v1", **kwargs)
    policy = registry.make(name, env, seed=seed)
    rec = run_episode(env, policy, seed, true_state=registry.is_oracle(name))
    env.close()
    return {
        "action": rec.action[:STEPS].astype(np.float64),
        "true_error": rec.true_error[:STEPS].astype(np.float64),
        "cost": rec.cost[:STEPS].astype(np.float64),
        "length": np.array(len(rec.action)),
        "rmse_true": np.sqrt(np.mean(rec.true_error**2, axis=0)),
        "inconsistencies": np.array(rec.inconsistencies),
        "digest": digest(rec.action),
    }


def observer_features(filter: str, seed: int, steps: int) -> np.ndarray:  # noqa: A002
    """Features (steps + 1, dim) of ``PKMTrackFiltered-v1`` with ``filter`` under seeded
    uniform actions."""
    env = gym.make("PKMTrackFiltered-v1", filter=filter)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        action = rng.uniform(-OBSERVER_NOISE, OBSERVER_NOISE, 4).astype(np.float32)
        obs, _, terminated, truncated, _ = env.step(action)
        out.append(obs)
        if terminated or truncated:
            break
    env.close()
    return np.array(out)


def record(names=None) -> dict[str, np.ndarray]:
    """Every episode, flattened to ``name/case/field``, and ``observer/<filter>``."""
    from controllers import registry

    data = {}
    for name in registry.names() if names is None else names:
        for case, kwargs, seed in CASES:
            for key, value in episode(name, kwargs, seed).items():
                data[f"{name}/{case}/{key}"] = value
            print(name, case, file=sys.stderr, flush=True)
    for filter, seed, steps in OBSERVER:
        data[f"observer/{filter}"] = observer_features(filter, seed, steps)
    return data


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **record())
