"""Throughput of ``PKMTrack-v1`` next to Gymnasium's ``Pendulum-v1`` in the same run.

Measures steps per second of the single environment (``gymnasium.make``, with its default
wrappers) under random actions from a seeded action space, and environment-steps per second
of the native batched vector environment (``gymnasium.make_vec``) at several sizes, and
prints each as a ratio to ``Pendulum-v1`` (the best of the repeats, and their spread)::

    python benchmarks/bench_env.py --steps 20000
    python benchmarks/bench_env.py --sizes 256,1024 --threads 1,2   # also num_threads=2

Targets: single >= 0.3x Pendulum (aim 0.6x); vector at 256 copies >= 4x (aim 10x).
The compiled kernels are loaded (``pkm_env.kernels_warmup.warmup()``) before any timing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# This checkout's pkm_env, not an installed one (a script's own directory comes first on
# sys.path, so an editable install of another checkout would win).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym
import numpy as np

import pkm_env  # registers the environments
from experiments import cli
from pkm_env.kernels_machine import LANES
from pkm_env.kernels_warmup import warmup

TARGETS = {"single": (0.3, 0.6), "vector-256": (4.0, 10.0)}


def single_rate(env_id: str, steps: int, seed: int = 0) -> tuple[float, float]:
    """Steps per second of one environment under random actions (resets included), by the
    wall clock and by this process's CPU time."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    start, cpu = time.perf_counter(), time.process_time()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    return steps / elapsed, steps / cpu


def vector_rate(env_id: str, num_envs: int, steps: int, seed: int = 0,
                threads: int = 1) -> tuple[float, float]:
    """Environment-steps per second of the native vector environment (autoresets included)
    with ``num_threads=threads``, by the wall clock and by CPU time (of all threads).

    ``steps`` is the total number of environment-steps; at least 20 batched calls are made,
    after one untimed call (which starts the threads).
    """
    env = gym.make_vec(env_id, num_envs=num_envs, num_threads=threads)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    calls = max(20, steps // num_envs)
    actions = [env.action_space.sample() for _ in range(calls + 1)]
    env.step(actions.pop())
    start, cpu = time.perf_counter(), time.process_time()
    for action in actions:
        env.step(action)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    return calls * num_envs / elapsed, calls * num_envs / cpu


def _positive_int(flag: str):
    """A comma list's item: a positive integer (``ValueError`` naming ``flag``)."""

    def convert(text: str) -> int:
        if not text.isdigit() or int(text) < 1:
            raise ValueError(f"{flag}: {text!r} is not a positive integer")
        return int(text)

    return convert


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=cli.int_at_least("--steps"), default=20000,
                        help="environment-steps per measurement (default 20000)")
    cli.add_list(parser, "--sizes", ["1", "16", "256", "1024"],
                 convert=_positive_int("--sizes"), metavar="N,N",
                 help="vector environment sizes, comma-separated")
    cli.add_list(parser, "--threads", ["1"], convert=_positive_int("--threads"), metavar="N,N",
                 help="num_threads of the vector environment, comma-separated; more than "
                      "one only for sizes above one block of lanes")
    parser.add_argument("--repeats", type=cli.int_at_least("--repeats"), default=3,
                        help="repetitions per measurement; the best is reported (default 3)")
    parser.add_argument("--env-id", default="PKMTrack-v1")
    args = parser.parse_args(argv)
    sizes, thread_counts = [int(n) for n in args.sizes], [int(n) for n in args.threads]

    warmup()

    def best(fn, *a) -> tuple[float, float, float]:
        """Best wall and CPU rates of the repeats, and the spread of the wall rates."""
        runs = [fn(*a) for _ in range(args.repeats)]
        wall = [r[0] for r in runs]
        return max(wall), max(r[1] for r in runs), 1.0 - min(wall) / max(wall)

    pendulum = best(single_rate, "Pendulum-v1", args.steps)
    rows = [("Pendulum-v1 (make)", pendulum, None)]
    single = best(single_rate, args.env_id, args.steps)
    rows.append((f"{args.env_id} (make)", single, TARGETS["single"]))
    for n in sizes:
        for threads in thread_counts:
            if threads > 1 and n <= LANES:
                continue
            rate = best(vector_rate, args.env_id, n, args.steps, 0, threads)
            name = f"{args.env_id} (make_vec, {n}" + (f", {threads} thr.)" if threads > 1 else ")")
            rows.append((name, rate, TARGETS.get(f"vector-{n}") if threads == 1 else None))

    print(f"steps per measurement: {args.steps}, best of {args.repeats}, numpy {np.__version__}, "
          f"pkm_env from {pkm_env.__file__}")
    print("wall: by the clock; cpu: by the CPU time of this process (steadier on a shared "
          "machine);\nspread: 1 - slowest / fastest repeat (wall)")
    print(f"{'environment':<36} {'env-steps/s':>12} {'x Pendulum':>11} {'cpu x Pend.':>12} "
          f"{'spread':>7}  target (min / aim)")
    for name, (rate, cpu_rate, spread), target in rows:
        ratio = rate / pendulum[0]
        cpu_ratio = cpu_rate / pendulum[1]
        goal = ""
        if target is not None:
            verdict = "ok" if ratio >= target[0] else "BELOW MIN"
            verdict += ", aim met" if ratio >= target[1] else ""
            goal = f"{target[0]:g}x / {target[1]:g}x  ({verdict})"
        print(f"{name:<36} {rate:>12,.0f} {ratio:>10.2f}x {cpu_ratio:>11.2f}x {spread:>6.0%}  "
              f"{goal}")

if __name__ == "__main__":
    main()
