"""Scaling of the campaign layer: leaderboard episodes per second on each backend.

Runs the leaderboard's built-in entries on the ``paper`` track (``--episodes`` noise seeds
each) through :func:`experiments.campaign.run` with the ``local`` backend and the ``ray``
backend (a local instance) at 1 and 2 workers, then measures the per-task overhead of each
backend with no-op jobs, and prints the chunk size the campaign layer chooses::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_campaign.py --episodes 2

Throughput includes starting the workers (spawned processes for ``local``; Ray reuses its
worker processes, started during a warm-up) but not ``ray.init``, a once-per-cluster cost
printed separately.  Target: ray at 2 workers >= 90 % of local at 2 workers.
"""

from __future__ import annotations

from experiments.threads import one_thread_default

one_thread_default()  # before numpy

import argparse  # noqa: E402
import functools  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from experiments import campaign, cli, leaderboard  # noqa: E402

TARGET = 0.9


def _noop(job) -> str:
    return job.key


def episode_jobs(episodes: int, entries=tuple(leaderboard.BUILTIN)) -> list[leaderboard.EpisodeJob]:
    seed0 = leaderboard.TRACKS["paper"][2]
    return [leaderboard.board_job(e, "", "paper", seed0 + k) for e in entries
            for k in range(episodes)]


def episode_costs(agent_dir: Path) -> dict[str, float]:
    """CPU seconds of one episode of every built-in entry and committed agent (first seed),
    in this process: the per-job cost behind docs/campaigns.md's estimates.  CPU time, not
    wall time, so that other load on the machine does not inflate it."""
    seed = leaderboard.TRACKS["paper"][2]
    agents = leaderboard.discover_agents(agent_dir)
    jobs = [leaderboard.board_job(e, "", "paper", seed) for e in leaderboard.BUILTIN]
    jobs += [leaderboard.board_job(algo, runs[0].name, "paper", seed)
             for algo, runs in agents.items()]
    if agents:
        import stable_baselines3  # noqa: F401  (imported once per worker, not per episode)
    costs = {}
    for job in jobs:
        tic = time.process_time()
        leaderboard.run_job(job, str(agent_dir))
        costs[job.entry] = time.process_time() - tic
    return costs


def timed(jobs, fn, **options) -> float:
    """Seconds to run every job (failures raise)."""
    tic = time.perf_counter()
    for _, result in campaign.run(jobs, fn, **options):
        if isinstance(result, campaign.JobError):
            raise RuntimeError(str(result))
    return time.perf_counter() - tic


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=cli.int_at_least("--episodes"), default=2,
                        help="noise seeds per entry")
    parser.add_argument("--noop-tasks", type=cli.int_at_least("--noop-tasks"), default=400)
    parser.add_argument("--repeat", type=cli.int_at_least("--repeat"), default=2,
                        help="runs of each configuration")
    parser.add_argument("--no-ray", action="store_true")
    parser.add_argument("--agents", type=Path, default=Path("results/agents"),
                        help="committed agents to time one episode of (read only)")
    args = parser.parse_args(argv)
    if min(args.episodes, args.noop_tasks, args.repeat) < 1:
        parser.error("--episodes, --noop-tasks and --repeat must be >= 1")

    jobs = episode_jobs(args.episodes)
    fn = functools.partial(leaderboard.run_job, agent_dir="")
    noop = [leaderboard.board_job("noop", "", "paper", k) for k in range(args.noop_tasks)]
    warm = episode_jobs(1, ("zero", "random", "mpc-positional-set-point"))
    timed(warm, fn, backend="local", workers=1)  # imports of the in-process run
    configs = [("local", 1), ("local", 2)]
    init_s = None
    if not args.no_ray:
        import ray

        tic = time.perf_counter()
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        init_s = time.perf_counter() - tic
        timed(warm, fn, backend="ray", workers=2, chunk_size=1)  # start both Ray workers
        configs += [("ray", 1), ("ray", 2)]
    best: dict[tuple[str, int], float] = {}
    try:
        for _ in range(args.repeat):  # interleaved, best of each: the machine is shared
            for backend, workers in configs:
                wall = timed(jobs, fn, backend=backend, workers=workers)
                best[backend, workers] = min(best.get((backend, workers), wall), wall)
        local_noop = timed(noop, _noop, backend="local", workers=2, chunk_size=1)
        ray_noop = None
        if not args.no_ray:
            ray_noop = timed(noop, _noop, backend="ray", workers=2, chunk_size=1)
    finally:
        if not args.no_ray:
            ray.shutdown()
    rows = [(b, w, best[b, w], campaign.chunk_size_for(len(jobs), w)) for b, w in configs]
    ray_rows = [r for r in rows if r[0] == "ray"]

    print(f"{len(jobs)} episodes: {len(leaderboard.BUILTIN)} built-in entries x "
          f"{args.episodes} seeds, track paper\n")
    print(f"best of {args.repeat} interleaved runs\n")
    print("| backend | workers | wall [s] | episodes/s | chunk | vs local at same workers |")
    print("|---|---|---|---|---|---|")
    local = {w: wall for b, w, wall, _ in rows if b == "local"}
    for backend, workers, wall, chunk in rows:
        print(f"| {backend} | {workers} | {wall:.2f} | {len(jobs) / wall:.2f} | {chunk} | "
              f"{local[workers] / wall:.0%} |")
    print(f"\nper-task overhead, {args.noop_tasks} no-op tasks at 2 workers: local "
          f"{1e3 * local_noop / args.noop_tasks:.2f} ms (pool start included)", end="")
    if ray_noop is not None:
        print(f", ray {1e3 * ray_noop / args.noop_tasks:.2f} ms; ray.init {init_s:.1f} s")
    else:
        print()
    full = sum(1 for _ in leaderboard.BUILTIN) * 3 * leaderboard.EPISODES
    print(f"chunk size chosen for a full built-in leaderboard ({full} episodes) at 2 workers: "
          f"{campaign.chunk_size_for(full, 2)}; at 64 workers: {campaign.chunk_size_for(full, 64)}")
    costs = episode_costs(args.agents)
    print("\nCPU seconds per episode (one each, in-process): "
          + ", ".join(f"{e} {t:.2f}" for e, t in costs.items()))
    builtin = sum(t for e, t in costs.items() if e in leaderboard.BUILTIN)
    learned = sum(t for e, t in costs.items() if e not in leaderboard.BUILTIN)
    seeds = {e: len(r) for e, r in leaderboard.discover_agents(args.agents).items()}
    total = len(leaderboard.TRACKS) * leaderboard.EPISODES * (
        builtin + sum(costs[e] * seeds[e] for e in seeds))
    print(f"full leaderboard ({len(leaderboard.TRACKS)} tracks x {leaderboard.EPISODES} seeds; "
          f"built-ins {builtin:.2f} CPU s per seed, agents {learned:.2f} per seed and training "
          f"seed): {total:.0f} CPU s")
    if ray_rows:
        ratio = local[2] / dict((w, wall) for _, w, wall, _ in ray_rows)[2]
        print(f"ray at 2 workers: {ratio:.0%} of local at 2 workers (target >= {TARGET:.0%}): "
              f"{'PASS' if ratio >= TARGET else 'FAIL'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
