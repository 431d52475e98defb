"""The board's episodes: its jobs (:func:`board_job`, an :class:`~experiments.episodes.
EpisodeJob` per entry, track and seed; the record schema is the one of every study,
:mod:`experiments.episodes`), the runner that writes records under
``<out>/leaderboard_runs/`` (batched per entry), and resuming (which records are reused,
which are forgotten)."""

from __future__ import annotations

import functools
import glob
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

import pkm_env  # noqa: F401  (registers the environments)
from experiments import campaign, episodes
from experiments.episodes import (
    DETERMINISTIC,
    EpisodeJob,
    make_record,
    read_record,
    validate_record,
)
from experiments.io import write_text_atomic
from experiments.leaderboard.entries import (
    TRACKS,
    USER,
    agent_digest,
    is_builtin,
    is_oracle,
    make_policy,
)
from experiments.threads import one_thread_default

__all__ = ["board_job", "EPISODE_FIELDS", "EPISODE_TIMEOUT_S", "run_job", "run_jobs",
           "init_worker", "plan_batches", "run_batch", "BatchJob", "BatchStore"]

#: Seconds an episode of a user's ``--policy`` may take (``--episode-timeout``): an MPC
#: episode takes ~0.3 s, a learned agent ~1 s; a first compilation in a worker ~20-60 s.
EPISODE_TIMEOUT_S = 300.0
#: Per-episode fields kept in the JSON's ``episodes`` section: enough to recompute every
#: summary number from the JSON alone (``--check`` does).
EPISODE_FIELDS = ("job", "variant", "seed", *DETERMINISTIC, "median_compute")


def board_job(entry: str, variant: str, track: str, seed: int, options: str = "") -> EpisodeJob:
    """One episode of the board (an :class:`~experiments.episodes.EpisodeJob` whose ``cell``
    is the track): entry, variant, track, evaluation seed.

    ``variant`` is an agent's run folder (``<env>_<n>`` or ``seed<k>``), ``""`` for a built-in
    entry, and for a user's ``--policy`` the digest of its source and keyword arguments
    (:func:`~experiments.leaderboard.entries.user_digest`), so that editing the policy
    invalidates its cached records.  ``options`` holds a user policy's keyword arguments as
    canonical JSON.
    """
    env_id, kwargs, _ = TRACKS[track]
    return EpisodeJob(entry, variant, env_id, kwargs, seed, track, options)


def run_job(job: EpisodeJob, agent_dir: str) -> dict:
    """Run one episode of the board (in a worker) and return its record; the driver
    validates and writes it (no filesystem is shared with the workers).  An oracle is handed
    the true state (:func:`~experiments.leaderboard.entries.is_oracle`: the registry's
    ``oracle`` entries and nothing else)."""
    return episodes.run_job(job, functools.partial(make_policy, agent_dir=Path(agent_dir)),
                            true_state=is_oracle(job.entry))


def init_worker(paths: list[str]) -> None:
    """Set up a worker (called before each chunk of jobs, so idempotent): one BLAS and one
    torch thread (see experiments/__init__.py; a torch reduction split over other thread
    counts could change an agent's last digits) and the user's import path for --policy
    modules."""
    one_thread_default()
    sys.path[:0] = [p for p in paths if p not in sys.path]
    # torch reads OMP_NUM_THREADS when it is imported; one already imported is set here.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def run_jobs(jobs: list[EpisodeJob], runs_dir: Path, agent_dir: Path, workers: int | None = 1,
             progress: bool = True, *, validate: Callable | None = None,
             episode_timeout: float | None = None, **options) -> dict[str, dict]:
    """Run the jobs without a valid record under ``runs_dir``; return every record by key.

    Records are validated at the driver (``validate(job, record)``, default
    :func:`validate_record`) and written atomically there; an invalid stored record is re-run.
    ``options`` go to :func:`experiments.campaign.run` (``backend``, ``address``,
    ``chunk_size``, ``num_cpus_per_job``, ...).  The jobs of a user's ``--policy`` (user
    code) always run in worker processes, each within ``episode_timeout`` seconds (default
    :data:`EPISODE_TIMEOUT_S`): one that exits, crashes or hangs fails that job only.
    Raises :class:`experiments.campaign.CampaignFailed` naming the jobs that failed, after
    every other job was written.  The counts of episodes run and read back go to stderr.
    """
    validate = validate or validate_record
    one_by_one = [j for j in jobs if j.entry.startswith(USER) or is_oracle(j.entry)]
    records, ran, resumed, failures = {}, 0, 0, {}
    if len(one_by_one) < len(jobs):  # built-in controllers and agents: a batch per entry
        plan = plan_batches(jobs, runs_dir, validate)
        records.update(plan.stored)
        resumed += len(plan.stored)
        result = campaign.run_campaign(
            plan.batches, functools.partial(run_batch, agent_dir=str(agent_dir)),
            BatchStore(runs_dir), batch_validator(validate), workers=workers,
            setup=functools.partial(init_worker, list(sys.path)), progress=progress,
            progress_label="episode batches", keep=lambda job, record: record,
            **options)
        for batch_records in result.records.values():
            records.update(batch_records)
        ran += sum(len(b.keep) for b in plan.batches if b.key in result.records)
        failures.update(result.failures)
    if one_by_one:
        if any(job.entry.startswith(USER) for job in one_by_one):
            options.setdefault("isolate", True)
            options.setdefault("timeout", episode_timeout or EPISODE_TIMEOUT_S)
        result = campaign.run_campaign(
            one_by_one, functools.partial(run_job, agent_dir=str(agent_dir)),
            campaign.JsonStore(runs_dir), validate, workers=workers,
            setup=functools.partial(init_worker, list(sys.path)), progress=progress,
            progress_label="episodes", **options)
        records.update(result.records)
        ran, resumed = ran + result.ran, resumed + result.resumed
        failures.update(result.failures)
    print(f"{ran} episode(s) run, {resumed} read back from {runs_dir}", file=sys.stderr)
    if failures:
        raise campaign.CampaignFailed(failures)
    return records


# ----------------------------------------------------------------------------- batches
# An entry's episodes as batches: one vector environment and one batched ``predict`` per step
# for the evaluation seeds of an entry (experiments.batched.run_episodes), while the store
# keeps one record per episode.  Which episodes share a batch is fixed so that a record never
# depends on what else was asked for: a built-in controller keeps one estimator per row, so
# any grouping gives the records of single episodes bit for bit and a batch holds just the
# episodes without a record; a learned agent evaluates its rows in one network pass, whose
# float32 rounding may depend on the batch, so its batches are the aligned blocks of BLOCK
# seeds from the track's first evaluation seed, always run whole (a record asked for alone,
# e.g. by --check, is computed in the same block as on the full board) and only the episodes
# asked for are kept.
#: Seeds of an agent's batch: the board's evaluation episodes per track.
BLOCK = 20


@dataclass(frozen=True)
class BatchJob:
    """The episodes of one entry, variant and track run as one batch on ``seeds``; the
    records of ``keep`` (a subset of the seeds' jobs) are what it returns."""

    entry: str
    variant: str
    track: str
    seeds: tuple[int, ...]
    keep: tuple[EpisodeJob, ...] = ()

    @property
    def key(self) -> str:
        return (f"{self.entry}/{self.track}/{self.variant or 'run'}-batch-"
                f"{self.seeds[0]}-{len(self.seeds)}")


@dataclass
class Plan:
    """The batches to run and the valid records already stored, by job key."""

    batches: list[BatchJob]
    stored: dict[str, dict]


def _block(job: EpisodeJob) -> tuple[int, ...]:
    seed0 = TRACKS[job.cell][2]
    start = seed0 + (job.seed - seed0) // BLOCK * BLOCK
    return tuple(range(start, start + BLOCK))


def plan_batches(jobs: list[EpisodeJob], runs_dir: Path, validate: Callable) -> Plan:
    """The batches of the built-in and agent ``jobs`` (a user's ``--policy`` and the oracles
    run one by one) without a valid record under ``runs_dir``; an invalid record is moved
    aside and run again (:func:`read_record`)."""
    store = campaign.JsonStore(runs_dir)
    stored, groups = {}, {}
    for job in jobs:
        if job.entry.startswith(USER) or is_oracle(job.entry):
            continue
        record = read_record(store.path(job), job)
        if record is not None:
            try:
                validate(job, record)
            except ValueError:
                record = None
        if record is not None:
            stored[job.key] = record
            continue
        seeds = () if is_builtin(job.entry) else _block(job)
        groups.setdefault((job.entry, job.variant, job.cell, seeds), []).append(job)
    batches = []
    for (entry, variant, track, seeds), members in groups.items():
        members.sort(key=lambda j: j.seed)
        if seeds:  # an agent: its whole block
            batches.append(BatchJob(entry, variant, track, seeds, tuple(members)))
        else:  # a controller: the missing episodes, at most BLOCK to a batch
            for k in range(0, len(members), BLOCK):
                part = tuple(members[k:k + BLOCK])
                batches.append(BatchJob(entry, variant, track, tuple(j.seed for j in part),
                                        part))
    return Plan(batches, stored)


def run_batch(batch: BatchJob, agent_dir: str) -> dict[str, dict]:
    """Run one batch (in a worker); the records of its ``keep`` jobs by key."""
    from controllers.policies import MPCPolicy
    from experiments.batched import run_episodes

    env_id, kwargs, _ = TRACKS[batch.track]
    first = board_job(batch.entry, batch.variant, batch.track, batch.seeds[0])
    with gym.make(env_id, **kwargs) as env:
        policy = make_policy(first, env, Path(agent_dir))
    boxes = isinstance(policy, MPCPolicy)
    recs, inside = run_episodes(env_id, kwargs, policy, list(batch.seeds), containment=boxes)
    by_seed = dict(zip(batch.seeds, zip(recs, inside, strict=True), strict=True))
    return {job.key: make_record(job, *by_seed[job.seed]) for job in batch.keep}


class BatchStore:
    """A batch's records in the one-file-per-episode store: never read back whole (what is
    stored was found by :func:`plan_batches`), each record written atomically as it comes."""

    def __init__(self, root: Path) -> None:
        self._episodes = campaign.JsonStore(root)

    def load(self, batch: BatchJob):
        return None

    def save(self, batch: BatchJob, records: dict[str, dict]) -> None:
        for job in batch.keep:
            self._episodes.save(job, records[job.key])

    def set_aside(self, batch: BatchJob) -> str:  # pragma: no cover - load never fails
        return ""

    def discard_partial(self, batch: BatchJob) -> None:
        for job in batch.keep:
            self._episodes.discard_partial(job)

    def where(self, batch: BatchJob) -> str:
        return str(self._episodes.root / batch.key)


def batch_validator(validate: Callable) -> Callable:
    """``validate(job, record)`` of one episode, applied to every record of a batch."""

    def check(batch: BatchJob, records) -> None:
        if not isinstance(records, dict) or set(records) != {j.key for j in batch.keep}:
            raise ValueError(f"batch {batch.key}: not the records of its episodes")
        for job in batch.keep:
            validate(job, records[job.key])

    return check


# ----------------------------------------------------------------------------- resume
def forget_retrained_agents(jobs: list[EpisodeJob], runs_dir: Path, agent_dir: Path) -> list[str]:
    """Delete the cached records of every agent run whose files changed since its records
    were made (retrained into the same folder), so that they are run again; returns the runs
    (``entry/variant``) that were forgotten.

    ``<runs_dir>/<entry>/<variant>.digest`` holds
    :func:`~experiments.leaderboard.entries.agent_digest` of the run the records belong to;
    records without one (older boards) count as stale too.
    """
    forgotten = []
    agent_runs = {(j.entry, j.variant) for j in jobs
                  if not is_builtin(j.entry) and not j.entry.startswith(USER)}
    for entry, variant in sorted(agent_runs):
        digest = agent_digest(agent_dir / entry / variant)
        stamp = runs_dir / entry / f"{variant}.digest"
        if stamp.is_file() and stamp.read_text().strip() == digest:
            continue
        stale = sorted((runs_dir / entry).glob(f"*/{glob.escape(variant)}-*.json"))
        for path in stale:
            path.unlink()
        if stale:
            forgotten.append(f"{entry}/{variant}")
        write_text_atomic(stamp, digest + "\n")
    return forgotten


def forget_user_records(jobs: list[EpisodeJob], runs_dir: Path) -> int:
    """Delete the cached records of the user's ``--policy`` jobs (``--overwrite``): the files the
    store wrote (:func:`experiments.campaign.key_path`, which escapes ``..`` and ``%`` in a
    spec); returns how many were deleted."""
    store = campaign.JsonStore(runs_dir)
    deleted = 0
    for job in jobs:
        if job.entry.startswith(USER):
            path = store.path(job)
            if path.is_file():
                path.unlink()
                deleted += 1
    return deleted
