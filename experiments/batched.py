"""Many episodes of one policy at once: the seeds of an entry as one batch through the native
vector environment and one batched ``predict`` per step.

The records are those of :func:`experiments.evaluation.run_episode` on single environments
seeded ``seeds[i]`` — bit for bit for policies whose rows are independent (every built-in
controller keeps one estimator per row; ``tests/test_batched.py`` compares both), since
:class:`~pkm_env.vector_env.PKMTrackVectorEnv` copy ``i`` is the single environment seeded
``seeds[i]`` — except ``compute``, the wall time of the batch's ``predict`` divided over its
active rows.  A learned agent's network evaluates a batch of rows in one forward pass: its
actions can differ from one-row passes in the last bits of float32, which the test bounds.

The leaderboard runs an entry's evaluation seeds so (:mod:`experiments.leaderboard.records`);
a user's ``--policy``, which need not take batches, and the privileged oracles run one
episode at a time.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

from experiments.evaluation import EpisodeRecord

__all__ = ["run_episodes"]


def _state(infos: dict, i: int) -> np.ndarray:
    return np.concatenate([infos["true_pose"][i], infos["true_velocity"][i]]).astype(float)


class _Rows:
    """The per-row series of a batch of episodes while they run."""

    def __init__(self, n: int, containment: bool) -> None:
        self.series = [{k: [] for k in ("meas", "true", "torque", "action", "reward",
                                        "compute", "cost")} for _ in range(n)]
        self.termination = [""] * n
        self.inconsistencies = [0] * n
        self.active = np.ones(n, dtype=bool)
        self.containment = containment
        self.inside: list[list] = [[] for _ in range(n)]
        self.in_set: list[list] = [[] for _ in range(n)]


def _diagnose(rows: _Rows, policy, active, states, step: int) -> None:
    """Each active row's MPC cost, inconsistencies and (from the second step) whether the
    box/set its filter reports holds the true state its observation measured."""
    diagnostics = getattr(policy, "diagnostics", None)
    for i in active:
        diag = diagnostics(int(i)) if callable(diagnostics) else None
        rows.series[i]["cost"].append(np.nan if diag is None else diag.cost)
        if diag is None:
            continue
        rows.inconsistencies[i] = int(getattr(diag, "inconsistencies", 0))
        if rows.containment and step > 0:
            x = states[i]
            rows.inside[i].append((x >= diag.lower) & (x <= diag.upper))
            contains = getattr(diag, "contains", None)
            if contains is not None:
                rows.in_set[i].append(bool(contains(x)))


def run_episodes(env_id: str, env_kwargs: dict, policy, seeds: list[int],
                 containment: bool = False) -> tuple[list[EpisodeRecord], list[dict | None]]:
    """Roll out ``policy`` on ``len(seeds)`` copies of ``gymnasium.make_vec(env_id,
    **env_kwargs)`` seeded ``seeds``; returns one :class:`~experiments.evaluation.
    EpisodeRecord` per seed and, with ``containment`` (an MPC policy's filter box against the
    true state, as :func:`experiments.containment.containment_episode`), per seed
    ``{"inside": (T-1, 6) bool, "in_set": (T-1,) bool or None}`` (else None).

    Every row starts its episode at the first step (``episode_start`` all true) and is left
    alone once it ends; the batch ends when every row has.
    """
    n = len(seeds)
    if n < 1:
        raise ValueError("seeds: at least one")
    vec = gym.make_vec(env_id, num_envs=n, **env_kwargs)
    try:
        return _roll_out(vec, policy, [int(s) for s in seeds], containment)
    finally:
        vec.close()


def _roll_out(vec, policy, seeds: list[int], containment: bool):
    n = len(seeds)
    obs, _ = vec.reset(seed=seeds)
    rows = _Rows(n, containment)
    starts = np.ones(n, dtype=bool)
    states = None
    step = 0
    while rows.active.any():
        active = np.flatnonzero(rows.active)
        tic = time.perf_counter()
        actions, _ = policy.predict(obs, state=None, episode_start=starts, deterministic=True)
        share = (time.perf_counter() - tic) / len(active)
        starts = np.zeros(n, dtype=bool)
        _diagnose(rows, policy, active, states, step)
        actions = np.asarray(actions, dtype=np.float32).reshape(n, -1)
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        states = [_state(infos, i) for i in range(n)]
        for i in active:
            s = rows.series[i]
            s["compute"].append(share)
            s["meas"].append(np.asarray(obs[i, :3], dtype=float) - infos["reference"][i])
            s["true"].append(infos["tracking_error"][i])
            s["torque"].append(infos["torque"][i])
            s["action"].append(np.clip(actions[i], -1, 1))
            s["reward"].append(float(rewards[i]))
            if terminated[i] or truncated[i]:
                rows.active[i] = False
                if terminated[i]:
                    rows.termination[i] = str(infos["termination"][i])
        step += 1
    return _records(vec, rows), _containment(rows) if containment else [None] * n


def _records(vec, rows: _Rows) -> list[EpisodeRecord]:
    base = vec.unwrapped if hasattr(vec, "unwrapped") else vec
    steps = int(getattr(base, "max_episode_steps", 0) or 0)
    constants = {"steps": steps,
                 "failure_error": np.array(base.max_tracking_error, dtype=float),
                 "error_scale": np.array(base.error_scale, dtype=float)}
    out = []
    for s, termination, inconsistencies in zip(rows.series, rows.termination,
                                               rows.inconsistencies, strict=True):
        out.append(EpisodeRecord(
            measured_error=np.array(s["meas"]), true_error=np.array(s["true"]),
            torque=np.array(s["torque"]), action=np.array(s["action"], dtype=float),
            reward=np.array(s["reward"]), compute=np.array(s["compute"]),
            cost=np.array(s["cost"], dtype=float), termination=termination,
            inconsistencies=inconsistencies, **constants))
    return out


def _containment(rows: _Rows) -> list[dict]:
    # As containment_episode: the box after the last predict is never compared (no step
    # follows it that measured a state for it).
    return [{"inside": np.array(inside, dtype=bool).reshape(-1, 6),
             "in_set": np.array(in_set, dtype=bool) if in_set else None}
            for inside, in_set in zip(rows.inside, rows.in_set, strict=True)]
