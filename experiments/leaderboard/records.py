"""Episode records: the job of one episode, the record schema and its validation, the
runner that writes records under ``<out>/leaderboard_runs/``, and resuming (which records
are reused, which are forgotten)."""

from __future__ import annotations

import functools
import glob
import json
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

import pkm_env  # noqa: F401  (registers the environments)
from experiments import campaign
from experiments.evaluation import PHASE_FIELDS, episode_metrics, phase_metrics, run_episode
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

#: Seconds an episode of a user's ``--policy`` may take (``--episode-timeout``): an MPC
#: episode takes ~0.3 s, a learned agent ~1 s; a first compilation in a worker ~20-60 s.
EPISODE_TIMEOUT_S = 300.0


@dataclass(frozen=True)
class EpisodeJob:
    """One episode of the board: entry, variant, track, evaluation seed (a job of
    :mod:`experiments.campaign`, whose record is ``<runs>/<key>.json``).

    ``variant`` is an agent's run folder (``<env>_<n>`` or ``seed<k>``), ``""`` for a built-in
    entry, and for a user's ``--policy`` the digest of its source and keyword arguments
    (:func:`~experiments.leaderboard.entries.user_digest`), so that editing the policy
    invalidates its cached records.  ``options`` holds a user policy's keyword arguments as
    canonical JSON.
    """

    entry: str
    variant: str
    track: str
    seed: int
    options: str = ""

    @property
    def key(self) -> str:
        return f"{self.entry}/{self.track}/{self.variant or 'run'}-{self.seed}"


#: Fields of a record file ``<runs>/<job.key>.json`` (one episode), exactly these.
RECORD_FIELDS = frozenset({"job", "entry", "track", "variant", "seed", "rmse_measured",
                           "rmse_true", "max_abs_u", "tv_u", "saturation", "return", "length",
                           "failed", "termination", "mean_cost", "median_compute",
                           "inconsistencies", "containment", *PHASE_FIELDS})
#: The fields a record written before the tracking-phase metric (pkm-track 0.3) lacks.
PHASE_ERA = "the tracking-phase metric (rmse_tracking, rmse_transient, settling_step)"

#: ``containment`` of a record: the share of steps with each state component (x, y, φ, ẋ, ẏ,
#: φ̇) inside the box the policy's filter reports, then the share with the whole state inside
#: (privileged evaluation, ``experiments.containment``); empty for a policy without a box.
CONTAINMENT_LENGTH = 7

#: Metrics that do not depend on timing; ``--check`` compares these.
DETERMINISTIC = ("rmse_true", "rmse_measured", *PHASE_FIELDS, "return", "max_abs_u", "tv_u",
                 "saturation", "length", "failed", "containment")
#: Per-episode fields kept in the JSON's ``episodes`` section: enough to recompute every
#: summary number from the JSON alone (``--check`` does).
EPISODE_FIELDS = ("job", "variant", "seed", *DETERMINISTIC, "median_compute")


@functools.cache
def episode_steps(track: str) -> int:
    """Steps of a complete episode on ``track`` (the env's ``episode_steps``: the length of
    its reference, since the registrations set no time limit)."""
    env_id, kwargs, _ = TRACKS[track]
    env = gym.make(env_id, **kwargs)
    try:
        return int(env.unwrapped.episode_steps)
    finally:
        env.close()


def is_int(v) -> bool:
    """Whether a value read from JSON is an integer (``True`` and ``False`` are not)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _schema_problem(job: EpisodeJob, record) -> str | None:
    """Exactly :data:`RECORD_FIELDS`, and the job's own key, entry, track, variant, seed."""
    if not isinstance(record, dict):
        return f"must be a JSON object, got {type(record).__name__}"
    missing = sorted(RECORD_FIELDS - set(record))
    if set(PHASE_FIELDS) <= set(missing):
        return (f"was written before {PHASE_ERA}: old records are not mixed with new ones; "
                "re-run it")
    if missing:
        return f"lacks field(s) {', '.join(missing)}"
    extra = sorted(set(record) - RECORD_FIELDS)
    if extra:
        return f"has unknown field(s) {', '.join(extra)}"
    for field, want in (("job", job.key), ("entry", job.entry), ("track", job.track),
                        ("variant", job.variant)):
        if record[field] != want:
            return f"{field} is {record[field]!r}, expected {want!r}"
    if not is_int(record["seed"]) or record["seed"] != job.seed:
        return f"seed is {record['seed']!r}, expected {job.seed}"
    return None


def _metrics_problem(record: dict) -> str | None:
    """RMSEs, torques, TV, compute time and saturation."""
    for field in ("rmse_true", "rmse_measured", "rmse_tracking", "rmse_transient"):
        v = record[field]
        if (not isinstance(v, list) or len(v) != 3
                or not all(_is_real(x) and x >= 0 for x in v)):
            return f"{field} must be 3 finite values >= 0, got {v!r}"
    for field in ("max_abs_u", "tv_u", "median_compute"):
        if not _is_real(record[field]) or record[field] < 0:
            return f"{field} must be finite and >= 0, got {record[field]!r}"
    if not _is_real(record["saturation"]) or not 0 <= record["saturation"] <= 1:
        return f"saturation must be in [0, 1], got {record['saturation']!r}"
    return None


def _episode_problem(record: dict, track: str) -> str | None:
    """Length, termination and return of an episode on ``track``."""
    steps = episode_steps(track)
    length = record["length"]
    if not is_int(length) or not 1 <= length <= steps:
        return f"length must be an integer in [1, {steps}], got {length!r}"
    if not isinstance(record["failed"], bool):
        return f"failed must be true or false, got {record['failed']!r}"
    if not isinstance(record["termination"], str) or record["failed"] != bool(
            record["termination"]):
        return f"termination {record['termination']!r} contradicts failed={record['failed']}"
    if not record["failed"] and length != steps:
        return f"length {length} < {steps} steps, yet the episode did not fail"
    settled = record["settling_step"]
    if settled is not None and (record["failed"] or not is_int(settled)
                                or not 0 <= settled < length):
        return (f"settling_step must be null for a failed episode, else null or an integer "
                f"in [0, length={length}), got {settled!r}")
    ret = record["return"]
    if not _is_real(ret) or not 0 <= ret <= length:
        return f"return must be in [0, length={length}], got {ret!r}"
    return None


def _diagnostics_problem(record: dict) -> str | None:
    """The MPC's mean cost, the filter's inconsistencies and the containment shares."""
    cost = record["mean_cost"]
    if cost is not None and (not _is_real(cost) or cost < 0):
        return f"mean_cost must be null or finite and >= 0, got {cost!r}"
    if not is_int(record["inconsistencies"]) or record["inconsistencies"] < 0:
        return f"inconsistencies must be an integer >= 0, got {record['inconsistencies']!r}"
    share = record["containment"]
    if (not isinstance(share, list) or len(share) not in (0, CONTAINMENT_LENGTH)
            or not all(_is_real(v) and 0 <= v <= 1 for v in share)):
        return (f"containment must be [] or {CONTAINMENT_LENGTH} shares in [0, 1], got "
                f"{share!r:.80}")
    return None


def validate_record(job: EpisodeJob, record) -> dict:
    """Check that ``record`` is a complete, plausible episode record of ``job``.

    Returns the record; raises ``ValueError`` naming the first offending field otherwise.
    Checked: a dict with exactly :data:`RECORD_FIELDS`; its own job key, entry, track,
    variant and seed; per-axis RMSEs of length 3, finite, ≥ 0; finite non-negative torques,
    TV and compute time; saturation in [0, 1]; ``1 ≤ length ≤`` the track's episode steps,
    and a full episode unless ``failed`` (which must agree with ``termination``);
    ``0 ≤ return ≤ length`` (every reward is in [0, 1]).  The job runner calls this on every
    record before writing it, and on every record file before counting it; the argument
    order is that of ``experiments.campaign``'s ``validate(job, record)``.
    """
    why = (_schema_problem(job, record) or _metrics_problem(record)
           or _episode_problem(record, job.track) or _diagnostics_problem(record))
    if why is not None:
        raise ValueError(f"record of {job.key}: {why}")
    return record


def read_record(path: Path, job: EpisodeJob) -> dict | None:
    """The valid record of ``job`` at ``path``, or None (the job must run).

    An invalid record — unreadable, not JSON, failing :func:`validate_record`, or a directory
    in its place — is reported on stderr by path and moved aside to ``<path>.invalid[-k]``
    (nothing is deleted), so that the re-run can write its record there.
    """
    if not path.exists():
        return None
    try:
        if path.is_dir():
            raise ValueError("a directory is in its place")
        return validate_record(job, json.loads(path.read_text()))
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        aside = path.with_name(path.name + ".invalid")
        k = 1
        while aside.exists():
            aside, k = path.with_name(f"{path.name}.invalid-{k}"), k + 1
        os.replace(path, aside)
        print(f"invalid record {path}: {exc}; moved to {aside.name}, re-running",
              file=sys.stderr)
        return None


def make_record(job: EpisodeJob, rec, inside=None) -> dict:
    """The record of ``job`` from its :class:`~experiments.evaluation.EpisodeRecord` and, for
    a policy with a filter box, ``inside = {"inside": (T-1, 6) bool, "in_set": (T-1,) bool
    or None}`` (the box against the true state; :func:`experiments.containment.
    containment_episode`)."""
    share: list[float] = []
    if inside is not None and len(inside["inside"]):
        from experiments.containment import containment_fractions

        fractions = containment_fractions(inside["inside"])
        # The whole state: exact membership in the filter's set where it has a test (a
        # constrained zonotope by LP; for a box the same as its bounds), else the box.
        whole = fractions["state"] if inside["in_set"] is None \
            else float(inside["in_set"].mean())
        share = [*fractions["state_per_axis"], whole]
    return {"job": job.key, "entry": job.entry, "track": job.track, "seed": job.seed,
            "variant": job.variant, **episode_metrics(rec), **phase_metrics(rec),
            "containment": share}


def run_job(job: EpisodeJob, agent_dir: str) -> dict:
    """Run one episode (in a worker) and return its record; the driver validates and writes
    it (no filesystem is shared with the workers).  An oracle is handed the true state
    (:func:`~experiments.leaderboard.entries.is_oracle`: the registry's ``oracle`` entries
    and nothing else)."""
    env_id, kwargs, _ = TRACKS[job.track]
    from controllers.policies import MPCPolicy
    from experiments.containment import containment_episode

    env = gym.make(env_id, **kwargs)
    try:
        policy = make_policy(job, env, Path(agent_dir))
        if is_oracle(job.entry):  # the one place the true state is handed to a policy
            return make_record(job, run_episode(env, policy, seed=job.seed, true_state=True))
        if isinstance(policy, MPCPolicy):  # a filter box to hold against the true state
            episode = containment_episode(env, policy, seed=job.seed)
            return make_record(job, episode["record"], episode)
        return make_record(job, run_episode(env, policy, seed=job.seed))
    finally:
        env.close()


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
    seed0 = TRACKS[job.track][2]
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
        groups.setdefault((job.entry, job.variant, job.track, seeds), []).append(job)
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
    first = EpisodeJob(batch.entry, batch.variant, batch.track, batch.seeds[0])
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
    """Delete the cached records of the user's ``--policy`` jobs (``--fresh``): the files the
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
