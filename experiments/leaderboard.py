"""The PKMTrack leaderboard: ``python -m experiments.leaderboard``.

Ranks every policy — the MPC variants of Table 1, MPC with ``optimal`` selection, MPC with a
Kalman filter, computed-torque control, the zero and random floors, every committed agent
under ``results/agents`` (aggregated over its training seeds), and any ``--policy`` of the
user's — on three tracks with fixed evaluation seeds that no training run uses:

* ``paper``    — the paper reference, 20 noise seeds;
* ``heldout``  — 20 random references (``PKMTrackRandom-v0`` seeds);
* ``mismatch`` — the paper reference with every mass of the simulated machine +20 % while
  the model-based policies keep the nominal model.

Every episode is one record, written atomically under ``<out>/leaderboard_runs/``; a run that
is interrupted resumes from the records on disk.  The summary goes to
``<out>/leaderboard.json``, ``<out>/leaderboard.md`` (one table per track, sorted by the
mean true RMSE) and ``<out>/leaderboard.png``.  ``--check`` recomputes a subset and compares
it with the committed JSON, exiting 1 with a readable diff when they disagree.

    python -m experiments.leaderboard --workers 2
    python -m experiments.leaderboard --backend ray --address auto   # on a Ray cluster
    python -m experiments.leaderboard --policy mypkg.mymodule:make_policy
    python -m experiments.leaderboard --check
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import pkm_env
from experiments import campaign
from experiments.evaluation import (
    episode_metrics,
    run_episode,
    write_json_atomic,
)

#: Tracks: environment id, keyword arguments, first evaluation seed.  Training uses seeds
#: 0-2 (plus their sub-environment offsets) and evaluates at 900 000+: disjoint from these.
TRACKS = {
    "paper": ("PKMTrack-v0", {}, 20_000),
    "heldout": ("PKMTrackRandom-v0", {}, 10_000),
    "mismatch": ("PKMTrack-v0", {"mass_mismatch": 1.2}, 30_000),
}
EPISODES = 20
BOOTSTRAP_SAMPLES = 2000
#: Metrics that do not depend on timing; ``--check`` compares these.
DETERMINISTIC = ("rmse_true", "rmse_measured", "return", "max_abs_u", "tv_u", "saturation",
                 "length", "failed")


def _mpc(**kwargs) -> Callable:
    def factory(env, seed):
        from controllers.policies import MPCPolicy

        return MPCPolicy.from_env(env, seed=seed, **kwargs)

    return factory


def _baseline(name: str, **kwargs) -> Callable:
    def factory(env, seed):
        from controllers import baselines

        cls = getattr(baselines, name)
        return cls.from_env(env, **({"seed": seed} if name == "RandomPolicy" else kwargs))

    return factory


#: Built-in entries: name -> (description, factory(env, episode_seed)).
BUILTIN = {
    "mpc-positional-point": ("Exp. 1: positional MPC, point estimate", _mpc()),
    "mpc-positional-set": ("Exp. 2: positional MPC, set estimate (vertices)",
                           _mpc(estimate="set", selection="vertices")),
    "mpc-incremental-point": ("Exp. 3: incremental MPC, point estimate",
                              _mpc(algorithm="incremental")),
    "mpc-incremental-set": ("Exp. 4: incremental MPC, set estimate (vertices)",
                            _mpc(algorithm="incremental", estimate="set", selection="vertices")),
    "mpc-positional-optimal": ("positional MPC, set estimate, optimal (BVLS) selection",
                               _mpc(estimate="set", selection="optimal")),
    "mpc-incremental-optimal": ("incremental MPC, set estimate, optimal (BVLS) selection",
                                _mpc(algorithm="incremental", estimate="set",
                                     selection="optimal")),
    "mpc-kalman": ("positional MPC with a Kalman filter (Gaussian noise model)",
                   _mpc(filter="kalman")),
    "computed-torque": ("computed-torque control + Kalman filter",
                        _baseline("ComputedTorquePolicy")),
    "zero": ("zero torque (floor)", _baseline("ZeroPolicy")),
    "random": ("uniform random actions (floor)", _baseline("RandomPolicy")),
}
AGENT_NAMES = {"ppo": "PPO", "sac": "SAC", "td3": "TD3", "residual": "residual SAC on MPC"}


@dataclass(frozen=True)
class Job:
    """One episode: entry, variant (agent seed or user spec), track, evaluation seed."""

    entry: str
    variant: str
    track: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.entry}/{self.track}/{self.variant or 'run'}-{self.seed}"


def discover_agents(agent_dir: Path) -> dict[str, list[Path]]:
    """Committed agents: ``<agent_dir>/<algo>/seed<k>/`` run directories by algorithm."""
    found: dict[str, list[Path]] = {}
    for algo in AGENT_NAMES:
        runs = sorted(p for p in (agent_dir / algo).glob("seed*") if p.is_dir())
        if runs:
            found[algo] = runs
    return found


def _load_user_policy(spec: str, env):
    """``package.module:factory`` (called with the env) or a path to an SB3 model or run."""
    path = Path(spec)
    if path.exists():
        from controllers.agents import AgentPolicy, load_agent

        if path.is_dir():
            return load_agent(path, env)
        import stable_baselines3 as sb3

        for cls in (sb3.PPO, sb3.SAC, sb3.TD3, sb3.A2C, sb3.DDPG):
            try:
                return AgentPolicy(cls.load(path, device="cpu"), name=path.stem)
            except Exception:  # noqa: BLE001 - try the next algorithm class
                continue
        raise ValueError(f"{path} is not a stable-baselines3 model this leaderboard can load")
    module_name, sep, attr = spec.partition(":")
    if not sep:
        raise ValueError(f"--policy {spec!r}: expected package.module:factory or a model path")
    factory = getattr(importlib.import_module(module_name), attr)
    policy = factory(env)
    if not callable(getattr(policy, "predict", None)):
        raise ValueError(f"--policy {spec!r}: the factory returned an object without predict")
    return policy


def _make_policy(job: Job, env, agent_dir: Path):
    if job.entry in BUILTIN:
        return BUILTIN[job.entry][1](env, job.seed)
    if job.entry.startswith("user:"):
        return _load_user_policy(job.variant, env)
    from controllers.agents import load_agent

    return load_agent(agent_dir / job.entry / job.variant, env)


def run_job(job: Job, agent_dir: str) -> dict:
    """Run one episode (in a worker) and return its record; the driver validates and writes
    it (no filesystem is shared with the workers)."""
    env_id, kwargs, _ = TRACKS[job.track]
    env = gym.make(env_id, **kwargs)
    policy = _make_policy(job, env, Path(agent_dir))
    record = {"job": job.key, "seed": job.seed, "variant": job.variant,
              **episode_metrics(run_episode(env, policy, seed=job.seed))}
    env.close()
    return record


def _init_worker(paths: list[str]) -> None:
    """Set up a worker (called before each chunk of jobs, so idempotent): one BLAS and one
    torch thread (see experiments/__init__.py; a torch reduction split over other thread
    counts could change an agent's last digits) and the user's import path for --policy
    modules."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    sys.path[:0] = [p for p in paths if p not in sys.path]
    # torch reads OMP_NUM_THREADS when it is imported; one already imported is set here.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def validate_record(job: Job, record) -> dict:
    """Validate one episode record at the driver; returns it, or raises ``ValueError`` naming
    what is wrong.

    The minimal check of the execution layer (its own key and seed, the metrics ``--check``
    compares with their shapes, finite values); the record schema of issue 12 replaces it.
    """
    if not isinstance(record, dict):
        raise ValueError(f"record of {job.key} is a {type(record).__name__}, not an object")
    missing = [k for k in ("job", "seed", "variant", *DETERMINISTIC, "median_compute")
               if k not in record]
    if missing:
        raise ValueError(f"record of {job.key} lacks {', '.join(missing)}")
    if record["job"] != job.key or record["seed"] != job.seed:
        raise ValueError(f"record of {job.key} names job {record['job']!r} seed "
                         f"{record['seed']!r}")
    for key in ("rmse_true", "rmse_measured"):
        value = record[key]
        if not (isinstance(value, list) and len(value) == 3
                and all(isinstance(v, int | float) and np.isfinite(v) and v >= 0
                        for v in value)):
            raise ValueError(f"record of {job.key}: {key} must be 3 finite values >= 0, "
                             f"got {value!r}")
    for key in ("return", "max_abs_u", "tv_u", "saturation", "median_compute"):
        value = record[key]
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not np.isfinite(value):
            raise ValueError(f"record of {job.key}: {key} must be a finite number, "
                             f"got {value!r}")
    if isinstance(record["length"], bool) or not isinstance(record["length"], int) \
            or record["length"] < 1:
        raise ValueError(f"record of {job.key}: length must be a positive integer, "
                         f"got {record['length']!r}")
    if not isinstance(record["failed"], bool):
        raise ValueError(f"record of {job.key}: failed must be true or false")
    return record


def run_jobs(jobs: list[Job], runs_dir: Path, agent_dir: Path, workers: int | None = 1,
             progress: bool = True, *, validate: Callable | None = None,
             **options) -> dict[str, dict]:
    """Run the jobs without a valid record under ``runs_dir``; return every record by key.

    Records are validated at the driver (``validate(job, record)``, default
    :func:`validate_record`) and written atomically there; an invalid stored record is re-run.
    ``options`` go to :func:`experiments.campaign.run` (``backend``, ``address``,
    ``chunk_size``, ``num_cpus_per_job``, ...).  Raises
    :class:`experiments.campaign.CampaignFailed` naming the jobs that failed, after every
    other job was written.
    """
    result = campaign.run_campaign(
        jobs, functools.partial(run_job, agent_dir=str(agent_dir)),
        campaign.JsonStore(runs_dir), validate or validate_record, workers=workers,
        setup=functools.partial(_init_worker, list(sys.path)), progress=progress,
        progress_label="episodes", **options)
    result.raise_on_failure()
    return result.records


# ----------------------------------------------------------------------------- statistics
def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (rliable's recommended aggregate)."""
    v = np.sort(np.asarray(values, dtype=float))
    n = len(v)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(np.mean(v[lo:hi])) if hi > lo else float(np.mean(v))


def stratified_bootstrap(strata: list[np.ndarray], statistic, samples: int = BOOTSTRAP_SAMPLES,
                         seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of ``statistic`` over runs resampled within each stratum.

    Strata are an entry's training seeds (one stratum for a policy that is not learned), as
    rliable's stratified bootstrap resamples runs within each task.
    """
    rng = np.random.default_rng(seed)
    stats = np.empty(samples)
    for b in range(samples):
        resampled = [s[rng.integers(0, len(s), len(s))] for s in strata]
        stats[b] = statistic(np.concatenate(resampled))
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(lo), float(hi)


def summarize(records: list[dict]) -> dict:
    """Aggregate one entry on one track."""
    by_variant: dict[str, list[dict]] = {}
    for rec in records:
        by_variant.setdefault(rec["variant"], []).append(rec)
    strata_returns = [np.array([r["return"] for r in rs]) for rs in by_variant.values()]
    true = np.array([r["rmse_true"] for r in records])  # (runs, 3) [m, m, rad]
    mean_true_mm = 1e3 * true.mean(axis=1)
    strata_rmse = [1e3 * np.array([r["rmse_true"] for r in rs]).mean(axis=1)
                   for rs in by_variant.values()]
    returns = np.concatenate(strata_returns)
    return {
        "runs": len(records),
        "variants": sorted(by_variant),
        "rmse_true_mm": (1e3 * true.mean(axis=0)).tolist(),
        "rmse_true_mean_mm": float(mean_true_mm.mean()),
        "rmse_true_mean_ci": stratified_bootstrap(strata_rmse, np.mean),
        "rmse_measured_mm": (1e3 * np.array([r["rmse_measured"] for r in records]).mean(axis=0)
                             ).tolist(),
        "return_iqm": iqm(returns),
        "return_iqm_ci": stratified_bootstrap(strata_returns, iqm),
        "return_mean": float(returns.mean()),
        "max_abs_u": float(max(r["max_abs_u"] for r in records)),
        "tv_u": float(np.mean([r["tv_u"] for r in records])),
        "saturation": float(np.mean([r["saturation"] for r in records])),
        "failure_rate": float(np.mean([r["failed"] for r in records])),
        "median_compute_us": 1e6 * float(np.median([r["median_compute"] for r in records])),
    }


# ----------------------------------------------------------------------------- output
def format_markdown(board: dict) -> str:
    lines = ["# PKMTrack leaderboard", "",
             "Produced by `python -m experiments.leaderboard`.  True-output RMSE per axis "
             "(mm, mm, mrad) and their mean with a 95 % stratified-bootstrap interval; "
             "measured RMSE is paper eq. (40); return IQM with its 95 % interval; max |u| and "
             "TV(u) in N·m; saturation = share of steps with a drive at its limit.", ""]
    for track, entries in board["tracks"].items():
        env_id, kwargs, seed0 = TRACKS[track]
        settings = "".join(f", {k}={v}" for k, v in kwargs.items())
        lines += [f"## Track `{track}`", "",
                  f"`{env_id}`{settings}; evaluation seeds from {seed0}.", "",
                  "| # | entry | true RMSE x, y, φ | mean [95 % CI] | measured RMSE x, y, φ "
                  "| return IQM [95 % CI] | max abs(u) | TV(u) | saturation | failures "
                  "| compute [µs] | runs |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        order = sorted(entries, key=lambda e: entries[e]["rmse_true_mean_mm"])
        for rank, name in enumerate(order, 1):
            s = entries[name]
            lo, hi = s["rmse_true_mean_ci"]
            rlo, rhi = s["return_iqm_ci"]
            lines.append(
                f"| {rank} | {name} | {_fmt3(s['rmse_true_mm'])} | "
                f"{s['rmse_true_mean_mm']:.3f} [{lo:.3f}, {hi:.3f}] | "
                f"{_fmt3(s['rmse_measured_mm'])} | {s['return_iqm']:.1f} [{rlo:.1f}, {rhi:.1f}] | "
                f"{s['max_abs_u']:.3g} | {s['tv_u']:.3g} | {100 * s['saturation']:.0f} % | "
                f"{100 * s['failure_rate']:.0f} % | {s['median_compute_us']:.0f} | {s['runs']} |"
            )
        lines.append("")
    return "\n".join(lines)


def _fmt3(v) -> str:
    return ", ".join(f"{x:.3f}" for x in v)


def plot(board: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = list(board["tracks"])
    fig, axes = plt.subplots(1, len(tracks), figsize=(5 * len(tracks), 0.35 * 16 + 1.5),
                             squeeze=False)
    for ax, track in zip(axes[0], tracks, strict=True):
        entries = board["tracks"][track]
        order = sorted(entries, key=lambda e: entries[e]["rmse_true_mean_mm"])[::-1]
        means = np.array([entries[e]["rmse_true_mean_mm"] for e in order])
        ci = np.array([entries[e]["rmse_true_mean_ci"] for e in order])
        y = np.arange(len(order))
        ax.errorbar(means, y, xerr=[means - ci[:, 0], ci[:, 1] - means], fmt="o", capsize=3)
        ax.set_yticks(y, order, fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("mean true RMSE [mm / mrad] (log)")
        ax.set_title(f"track {track}")
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _meta() -> dict:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    versions = {"python": platform.python_version(), "numpy": np.__version__,
                "gymnasium": gym.__version__, "pkm_track": pkm_env.__version__}
    try:
        import stable_baselines3
        import torch

        versions.update(stable_baselines3=stable_baselines3.__version__, torch=torch.__version__)
    except ImportError:
        pass
    return {"versions": versions, "git_commit": commit or "unknown",
            "machine": {"platform": platform.platform(), "processor": platform.machine(),
                        "cpus": os.cpu_count()}}


# ----------------------------------------------------------------------------- main
def build_jobs(entries: list[str], tracks: list[str], episodes: int, agents: dict,
               users: list[str]) -> list[Job]:
    jobs = []
    for track in tracks:
        seed0 = TRACKS[track][2]
        seeds = range(seed0, seed0 + episodes)
        for entry in entries:
            if entry in BUILTIN:
                jobs += [Job(entry, "", track, s) for s in seeds]
            elif entry in agents:
                jobs += [Job(entry, run.name, track, s) for run in agents[entry] for s in seeds]
        for spec in users:
            jobs += [Job(f"user:{spec}", spec, track, s) for s in seeds]
    return jobs


def assemble(jobs: list[Job], records: dict[str, dict]) -> dict:
    episodes: dict = {}
    for job in jobs:
        episodes.setdefault(job.track, {}).setdefault(job.entry, []).append(records[job.key])
    board: dict = {"tracks": {t: {e: summarize(rs) for e, rs in es.items()}
                              for t, es in episodes.items()}}
    board["episodes"] = {
        t: {e: [{k: r[k] for k in ("job", *DETERMINISTIC)} for r in rs] for e, rs in es.items()}
        for t, es in episodes.items()
    }
    return board


def check(committed: dict, jobs: list[Job], records: dict[str, dict], rtol: float) -> list[str]:
    """Differences between recomputed episodes and the committed JSON (empty if equal)."""
    stored = {r["job"]: r for es in committed.get("episodes", {}).values()
              for rs in es.values() for r in rs}
    diffs = []
    for job in jobs:
        old = stored.get(job.key)
        if old is None:
            diffs.append(f"{job.key}: not in the committed leaderboard")
            continue
        new = records[job.key]
        for key in DETERMINISTIC:
            a, b = np.asarray(old[key], dtype=float), np.asarray(new[key], dtype=float)
            if a.shape != b.shape or not np.allclose(a, b, rtol=rtol, atol=1e-12):
                diffs.append(f"{job.key}: {key} committed {old[key]} recomputed {new[key]}")
    return diffs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--agents", type=Path, default=Path("results/agents"))
    parser.add_argument("--tracks", default=",".join(TRACKS), help="comma-separated")
    parser.add_argument("--entries", default=None,
                        help="comma-separated built-in or agent names (default: all)")
    parser.add_argument("--episodes", type=int, default=EPISODES, help="per track and seed")
    parser.add_argument("--policy", action="append", default=[],
                        help="package.module:factory (called with the env) or a path to an "
                             "SB3 model file or training run; may be repeated")
    parser.add_argument("--check", action="store_true",
                        help="recompute a subset and compare with <out>/leaderboard.json")
    parser.add_argument("--check-episodes", type=int, default=1)
    parser.add_argument("--rtol", type=float, default=1e-7)
    parser.add_argument("--no-progress", action="store_true")
    campaign.add_backend_arguments(parser, workers=1)
    args = parser.parse_args(argv)
    execution = campaign.backend_options(parser, args)

    tracks = [t for t in args.tracks.split(",") if t]
    for t in tracks:
        if t not in TRACKS:
            parser.error(f"unknown track {t!r}; choose from {', '.join(TRACKS)}")
    agents = discover_agents(args.agents)
    known = list(BUILTIN) + list(agents)
    entries = known if args.entries is None else [e for e in args.entries.split(",") if e]
    for e in entries:
        if e not in known:
            parser.error(f"unknown entry {e!r}; known: {', '.join(known)}")
    json_path = args.out / "leaderboard.json"

    if args.check:
        if not json_path.is_file():
            print(f"--check: {json_path} does not exist", file=sys.stderr)
            return 1
        committed = json.loads(json_path.read_text())
        present = {t: set(es) for t, es in committed.get("episodes", {}).items()}
        tracks = [t for t in tracks if t in present]
        entries = [e for e in entries if any(e in present[t] for t in tracks)]
        # One episode per entry, track and agent seed: every policy is exercised.
        jobs = [j for j in build_jobs(entries, tracks, args.check_episodes, agents, [])
                if j.entry in present[j.track]]
        with tempfile.TemporaryDirectory(prefix="leaderboard-check-") as scratch:
            try:
                records = run_jobs(jobs, Path(scratch), args.agents,
                                   progress=not args.no_progress, **execution)
            except campaign.CampaignFailed as exc:
                print(f"--check FAILED: {exc}", file=sys.stderr)
                return 1
        diffs = check(committed, jobs, records, args.rtol)
        if diffs:
            print(f"--check FAILED: {len(diffs)} difference(s) against {json_path}:")
            print("\n".join(f"  {d}" for d in diffs))
            return 1
        print(f"--check passed: {len(jobs)} episodes agree with {json_path}")
        return 0

    # A --policy that cannot be loaded fails here (ValueError), not once per job in workers.
    for spec in args.policy:
        env_id, kwargs, _ = TRACKS[tracks[0]]
        with gym.make(env_id, **kwargs) as env:
            _load_user_policy(spec, env)
    jobs = build_jobs(entries, tracks, args.episodes, agents, args.policy)
    tic = time.perf_counter()
    runs_dir = args.out / "leaderboard_runs"
    try:
        records = run_jobs(jobs, runs_dir, args.agents, progress=not args.no_progress,
                           **execution)
    except campaign.CampaignFailed as exc:
        print(exc, file=sys.stderr)
        return 1
    board = assemble(jobs, records)
    board["meta"] = {**_meta(), "episodes_per_seed": args.episodes,
                     "wall_time_s": time.perf_counter() - tic,
                     "descriptions": {e: BUILTIN[e][0] if e in BUILTIN else
                                      AGENT_NAMES.get(e, e) for e in entries}}
    write_json_atomic(json_path, board)
    md = format_markdown(board)
    tmp = args.out / "leaderboard.md.tmp"
    tmp.write_text(md + "\n")
    os.replace(tmp, args.out / "leaderboard.md")
    try:
        plot(board, args.out / "leaderboard.png")
    except ImportError:
        print("matplotlib not installed: no leaderboard.png", file=sys.stderr)
    print(md)
    return 0


if __name__ == "__main__":
    # Run the importable module's main, so that jobs and functions sent to workers refer to
    # ``experiments.leaderboard`` (which a Ray worker imports) rather than to ``__main__``.
    from experiments.leaderboard import main as _main

    raise SystemExit(_main())
