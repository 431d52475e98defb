"""Cost per step of the estimator-fed observation (``controllers.observer``) beside the raw env.

Times ``PKMTrack-v1`` and ``PKMTrackFiltered-v1`` (the paper's set filter, and
``filter="sound"``) under the same seeded random actions, single (``gymnasium.make``) and as
the native vector environment of PPO's 8 copies (``gymnasium.make_vec``), and prints the
median over repeats of the CPU time per environment-step and the observer's share (filtered
minus raw)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_observer.py --steps 20000

Target (issue 20): the observer adds <= 15 µs per step on a quiet machine, beside the ~15 µs
of the raw single step.  The compiled kernels are loaded before any timing.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

# This checkout's packages, not an installed one (see bench_env.py).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym

import pkm_env  # noqa: F401  (registers the environments)
from experiments import cli
from pkm_env.kernels_warmup import warmup

TARGET_US = 15.0
#: (label, env id, keyword arguments)
CASES = [("raw", "PKMTrack-v1", {}), ("set filter", "PKMTrackFiltered-v1", {}),
         ("sound filter", "PKMTrackFiltered-v1", {"filter": "sound"})]


def single_us(env_id: str, kwargs: dict, steps: int, seed: int = 0) -> float:
    """CPU µs per step of one environment under random actions (resets included)."""
    env = gym.make(env_id, **kwargs)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    cpu = time.process_time()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    cpu = time.process_time() - cpu
    env.close()
    return 1e6 * cpu / steps


def vector_us(env_id: str, kwargs: dict, num_envs: int, steps: int, seed: int = 0) -> float:
    """CPU µs per environment-step of the native vector environment (autoresets included)."""
    env = gym.make_vec(env_id, num_envs=num_envs, **kwargs)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    calls = max(20, steps // num_envs)
    actions = [env.action_space.sample() for _ in range(calls)]
    env.step(actions[0])
    cpu = time.process_time()
    for action in actions:
        env.step(action)
    cpu = time.process_time() - cpu
    env.close()
    return 1e6 * cpu / (calls * num_envs)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=cli.int_at_least("--steps", 100), default=20000,
                        help="steps per measurement (at least 100)")
    parser.add_argument("--repeats", type=cli.int_at_least("--repeats"), default=5)
    parser.add_argument("--num-envs", type=cli.int_at_least("--num-envs"), default=8,
                        help="copies of the vector env")
    args = parser.parse_args(argv)
    warmup()
    for _, env_id, kwargs in CASES:  # compile and load everything once, untimed
        single_us(env_id, kwargs, 200)
        vector_us(env_id, kwargs, args.num_envs, 200)
    rows = {}
    for label, env_id, kwargs in CASES:
        single = [single_us(env_id, kwargs, args.steps, seed=k) for k in range(args.repeats)]
        vector = [vector_us(env_id, kwargs, args.num_envs, args.steps, seed=k)
                  for k in range(args.repeats)]
        rows[label] = (statistics.median(single), statistics.median(vector))
    raw_single, raw_vector = rows["raw"]
    print(f"CPU µs per environment-step, median of {args.repeats} x {args.steps} steps "
          f"(vector: {args.num_envs} copies)")
    print(f"{'':14s} {'single':>8s} {'observer':>9s} {'vector':>8s} {'observer':>9s}")
    for label, (single, vector) in rows.items():
        extra, extra_v = ("", "") if label == "raw" else (f"{single - raw_single:.1f}",
                                                          f"{vector - raw_vector:.1f}")
        print(f"{label:14s} {single:8.1f} {extra:>9s} {vector:8.1f} {extra_v:>9s}")
    worst = max(rows[k][0] - raw_single for k in rows if k != "raw")
    verdict = "met" if worst <= TARGET_US else "missed"
    print(f"observer cost (single, worst filter): {worst:.1f} µs, target <= {TARGET_US:g}: "
          f"{verdict}")


if __name__ == "__main__":
    main()
