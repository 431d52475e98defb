"""Campaigns: many independent jobs on a local process pool or a Ray cluster.

A *campaign* is a list of jobs — small picklable values (frozen dataclasses) with a stable
string ``key`` that names the job's record — and a function ``fn(job) -> record`` that runs
one job.  :func:`run` executes the jobs on a backend, in chunks of a few jobs per task, and
yields every ``(job, result)`` to the driver as it finishes; records travel back as values,
so no filesystem is shared between the driver and the workers.  :func:`run_campaign` adds
the driver's side: it reads the records already written (a rerun resumes), validates every
returned record with the caller's callback, writes valid ones atomically through a store and
reports failed jobs by key without aborting the others.

Backends:

* ``"local"`` (default, :mod:`experiments.pool`): ``workers`` spawned processes on this
  machine (in-process when ``workers == 1``).  Workers exit when the driver dies, even by
  ``kill -9``: Linux's parent death signal, a thread that watches the parent pid, and
  end-of-file on their pipe.  A worker that dies is replaced and its chunk re-run up to
  ``max_retries`` times.  Ray is not imported.
* ``"ray"``: ``ray.init(address=address)``; ``address="auto"`` joins a cluster started with
  ``ray start --head``; ``address=None`` uses ``RAY_ADDRESS`` if set (``ray job submit``
  sets it), else starts a new local instance with ``workers`` CPUs and stops it at the end.
  ``max_retries`` re-runs a chunk whose worker process or node died.

A job that raises is reported as a :class:`JobError` (deterministic failures are not retried);
the other jobs go on.

    from experiments.campaign import JsonStore, run_campaign
    result = run_campaign(jobs, fn, JsonStore("out/runs"), validate=check, backend="ray",
                          address="auto")
    result.records   # {key: record} of every valid record, read back or new
    result.failures  # {key: reason} of the jobs without a valid record
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

from experiments.pool import (
    JobError,
    chunk_failed,
    run_chunk,
    run_inline,
    run_local,
    sigint_ignored,
)
from experiments.ray_local import (
    CONNECT_TIMEOUT_S,
    address_problem,
    check_address,
    reap_local_ray_with_driver,
)
from experiments.stores import JsonStore, MemoryStore, PathStore, Store, key_path, set_aside
from experiments.threads import THREAD_VARS, one_thread_default

# The stores (experiments.stores), the address check (experiments.ray_local) and JobError
# (experiments.pool, the local backend) are re-exported: campaign.JsonStore,
# campaign.check_address, campaign.JobError stay where callers found them.
__all__ = ["BACKENDS", "CONNECT_TIMEOUT_S", "CampaignFailed", "CampaignInterrupted",
           "CampaignResult", "JobError",
           "JsonStore", "MemoryStore", "PathStore", "Store", "add_backend_arguments",
           "backend_options", "check_address", "chunk_size_for", "key_path", "run",
           "run_campaign", "set_aside"]

BACKENDS = ("local", "ray")
#: Largest automatic chunk: bounds the work a killed driver loses to ``workers × 8`` jobs
#: while keeping Ray's ~1–2 ms per task below 1 % of a 0.3 s episode (benchmarks/bench_campaign.py).
MAX_AUTO_CHUNK = 8
#: Chunks per worker the automatic chunk size aims at, for load balancing at the end.
CHUNKS_PER_WORKER = 4


class Job(Protocol):
    """What a job must offer: a stable key, a relative POSIX path naming its record."""

    @property
    def key(self) -> str: ...


# ----------------------------------------------------------------------------- backends
def chunk_size_for(jobs: int, workers: int, chunk_size: int | None = None) -> int:
    """Jobs per task: ``chunk_size`` if given, else about ``CHUNKS_PER_WORKER`` chunks per
    worker, between 1 and ``MAX_AUTO_CHUNK``."""
    if chunk_size is not None:
        return chunk_size
    return max(1, min(MAX_AUTO_CHUNK, math.ceil(jobs / (CHUNKS_PER_WORKER * max(workers, 1)))))


def _chunks(jobs: list, size: int) -> list[list]:
    return [jobs[i:i + size] for i in range(0, len(jobs), size)]


def _ray_connect(ray, address: str | None, workers: int | None, num_cpus_per_job: float,
                 runtime_env: dict | None) -> bool:
    """Join or start Ray unless this process already has; whether this call did (and must
    shut it down)."""
    if address is None and os.environ.get("RAY_ADDRESS"):
        address = os.environ["RAY_ADDRESS"]  # set by `ray job submit`, or by the user
    if ray.is_initialized():
        return False
    check_address(address)
    if address is None:
        # A new local instance ("local": not a cluster that `ray start` left running on
        # this machine, which ray.init() would join), inheriting this environment: one
        # BLAS thread per job.
        one_thread_default()
        cpus = (os.cpu_count() or 1) if workers is None else workers * num_cpus_per_job
        ray.init(address="local", num_cpus=int(math.ceil(cpus)), include_dashboard=False,
                 runtime_env=runtime_env)
        reap_local_ray_with_driver()
    else:
        # Workers of `ray start` inherit that shell's environment, not ours, and import
        # numpy before any job runs: the thread variables go in the runtime env.
        env = dict(runtime_env or {})
        env["env_vars"] = {**{v: os.environ.get(v, "1") for v in THREAD_VARS},
                           **env.get("env_vars", {})}
        ray.init(address=address, runtime_env=env)
    return True


def _ray_stream(ray, task, shared: tuple, chunks: list, depth: int, timeout: float | None,
                max_retries: int) -> Iterator[tuple[list, list]]:
    """Keep ``depth`` chunks in flight as Ray tasks; yield each chunk's results as it ends
    (a task past its time limit cancelled, its jobs failed)."""
    queue = deque(range(len(chunks)))
    inflight: dict = {}
    deadline: dict = {}
    try:
        while queue or inflight:
            while queue and len(inflight) < depth:
                index = queue.popleft()
                ref = task.remote(shared[0], chunks[index], shared[1])
                inflight[ref] = index
                if timeout is not None:
                    deadline[ref] = time.monotonic() + timeout * len(chunks[index])
            wait_s = None if not deadline else max(
                0.0, min(deadline.values()) - time.monotonic())
            done, _ = ray.wait(list(inflight), num_returns=1, timeout=wait_s)
            if not done:
                now = time.monotonic()
                for ref in [r for r, t in deadline.items() if t <= now]:
                    index = inflight.pop(ref)
                    deadline.pop(ref)
                    ray.cancel(ref, force=True)
                    yield chunks[index], chunk_failed(
                        chunks[index], f"timed out: no result within {timeout:g} s per "
                        "job; its task was cancelled")
                continue
            for ref in done:
                index = inflight.pop(ref)
                deadline.pop(ref, None)
                try:
                    results = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    results = chunk_failed(chunks[index], f"{type(exc).__name__} after "
                                           f"max_retries={max_retries}: {str(exc)[:500]}")
                yield chunks[index], results
    finally:
        for ref in inflight:
            ray.cancel(ref, force=True)


def _run_ray(jobs, chunk_size, fn, setup, workers: int | None, address: str | None,
             num_cpus_per_job: float, memory_per_job: int | None, max_retries: int,
             runtime_env: dict | None, timeout: float | None = None
             ) -> Iterator[tuple[list, list]]:
    import ray

    started = _ray_connect(ray, address, workers, num_cpus_per_job, runtime_env)
    try:
        if workers is None:
            cpus = ray.cluster_resources().get("CPU", 1.0)
            workers = max(1, int(cpus // num_cpus_per_job))
        chunks = _chunks(jobs, chunk_size_for(len(jobs), workers, chunk_size))
        options: dict[str, Any] = {"num_cpus": num_cpus_per_job, "max_retries": max_retries}
        if memory_per_job is not None:
            options["memory"] = memory_per_job
        task = ray.remote(run_chunk).options(**options)
        shared = (ray.put(fn), None if setup is None else ray.put(setup))
        # Two chunks per worker in flight, so that none idles while the driver writes records;
        # with a time limit one, so that a task starts when it is submitted.
        depth = 2 * workers if timeout is None else workers
        yield from _ray_stream(ray, task, shared, chunks, depth, timeout, max_retries)
    finally:
        if started:
            ray.shutdown()


def _check_run_arguments(backend, workers, chunk_size, max_retries, num_cpus_per_job,
                         memory_per_job, address, runtime_env, timeout) -> None:
    """The ValueError of :func:`run` naming its first bad argument."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer or None, got {workers!r}")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if not isinstance(max_retries, int) or max_retries < 0:
        raise ValueError(f"max_retries must be an integer >= 0, got {max_retries!r}")
    if not num_cpus_per_job > 0:
        raise ValueError(f"num_cpus_per_job must be > 0, got {num_cpus_per_job!r}")
    if memory_per_job is not None and not memory_per_job > 0:
        raise ValueError(f"memory_per_job must be > 0 bytes, got {memory_per_job!r}")
    if backend == "local" and (address is not None or num_cpus_per_job != 1.0
                               or memory_per_job is not None or runtime_env is not None):
        raise ValueError("address, num_cpus_per_job, memory_per_job and runtime_env apply to "
                         "the 'ray' backend only")
    if timeout is not None and not (isinstance(timeout, int | float) and timeout > 0
                                    and math.isfinite(timeout)):
        raise ValueError(f"timeout must be a finite number of seconds > 0, got {timeout!r}")


def run(jobs: Iterable, fn: Callable, backend: str = "local", workers: int | None = 1,
        address: str | None = None, *, chunk_size: int | None = None,
        num_cpus_per_job: float = 1.0, memory_per_job: int | None = None,
        max_retries: int = 3, setup: Callable | None = None,
        runtime_env: dict | None = None, isolate: bool = False,
        timeout: float | None = None) -> Iterator[tuple[Any, Any]]:
    """Run ``fn(job)`` for every job; yield ``(job, result)`` in order of completion.

    ``result`` is what ``fn`` returned, or a :class:`JobError` when the job raised or its
    worker died more than ``max_retries`` times.  ``fn``, the jobs, ``setup`` and the results
    must be picklable (module-level functions, ``functools.partial`` of them, dataclasses).

    Arguments:
        backend: ``"local"`` or ``"ray"`` (module docstring).
        workers: local processes (1: in this process); for Ray the CPUs of a local instance
            and the tasks kept busy (``None``: every CPU of the cluster / ``num_cpus_per_job``).
        address: Ray only: ``"auto"``, ``"ray://host:10001"`` or ``"host:6379"``; ``None``:
            ``RAY_ADDRESS`` if set, else a new local instance.
        chunk_size: jobs per task (default :func:`chunk_size_for`).
        num_cpus_per_job, memory_per_job: Ray resources of one task (CPUs; bytes).
        max_retries: re-runs of a chunk whose worker process died.
        setup: called in the worker before each chunk (must be idempotent), e.g. to set the
            import path or thread counts.
        runtime_env: Ray only, passed to ``ray.init`` (e.g. ``{"working_dir": "."}`` to ship
            the code to a cluster whose nodes do not have it).
        isolate: local only: run the jobs in a worker process even when ``workers == 1``, so
            that a job that exits, crashes or hangs cannot take the driver with it (code the
            user supplied runs so).
        timeout: seconds per job; a chunk not done within ``timeout × its jobs`` has its
            worker killed (Ray: its task cancelled) and its jobs reported as timed out (not
            retried).  Implies ``isolate`` and one job per chunk unless ``chunk_size`` is set.
    """
    jobs = list(jobs)
    _check_run_arguments(backend, workers, chunk_size, max_retries, num_cpus_per_job,
                         memory_per_job, address, runtime_env, timeout)
    if backend == "local" and workers is None:
        workers = os.cpu_count() or 1
    if not jobs:
        return
    if timeout is not None and chunk_size is None:
        chunk_size = 1  # the time limit is per job: a chunk of one fails one job
    if backend == "ray":
        stream = _run_ray(jobs, chunk_size, fn, setup, workers, address, num_cpus_per_job,
                          memory_per_job, max_retries, runtime_env, timeout)
    else:
        chunks = _chunks(jobs, chunk_size_for(len(jobs), workers, chunk_size))
        inline = workers == 1 and not isolate and timeout is None
        stream = (run_inline(chunks, fn, setup) if inline
                  else run_local(chunks, fn, setup, workers, max_retries, timeout))
    with _closing(stream):
        for chunk, results in stream:
            yield from zip(chunk, results, strict=True)


class _closing:
    """Close a generator (stopping its workers) when the consumer stops early."""

    def __init__(self, gen):
        self.gen = gen

    def __enter__(self):
        return self.gen

    def __exit__(self, *exc):
        self.gen.close()


# ----------------------------------------------------------------------------- driver
@dataclass
class CampaignResult:
    """What a campaign produced: every valid record by key, and the jobs without one."""

    records: dict[str, Any] = field(default_factory=dict)
    failures: dict[str, str] = field(default_factory=dict)
    resumed: int = 0  # records read back from the store
    ran: int = 0  # jobs executed by this call
    invalid_on_disk: list[str] = field(default_factory=list)  # stored records re-run

    def raise_on_failure(self) -> None:
        if self.failures:
            raise CampaignFailed(self.failures)


class CampaignFailed(RuntimeError):
    """Some jobs have no valid record; the others were written."""

    def __init__(self, failures: dict[str, str]):
        self.failures = dict(failures)
        lines = "\n".join(f"  {k}: {v.splitlines()[0] if v else ''}"
                          for k, v in sorted(failures.items()))
        super().__init__(f"{len(failures)} job(s) failed (the others were written; a rerun "
                         f"runs only these):\n{lines}")


class CampaignInterrupted(SystemExit):
    """Ctrl-C stopped a campaign: its workers were stopped and every valid record returned
    before is kept (``kept`` of ``total``; a rerun resumes from them).  A ``SystemExit``
    with status 130, the shell's for an interrupt: a command ends without a traceback."""

    def __init__(self, kept: int, total: int):
        super().__init__(130)
        self.kept, self.total = kept, total


def run_campaign(jobs: Iterable, fn: Callable, store: Store,
                 validate: Callable[[Any, Any], None] | None = None, *,
                 progress: bool = False, progress_label: str = "jobs",
                 log: Callable[[str], None] | None = None,
                 keep: Callable[[Any, Any], Any] | None = None,
                 **run_options) -> CampaignResult:
    """Run the jobs without a valid record in ``store``; validate and save each result.

    ``validate(job, record)`` raises ``ValueError`` for a record that must not be written (a
    record read back from the store that fails it is reported through ``log``, set aside by
    ``store.set_aside`` — nothing is deleted — and re-run).
    Failures — exceptions, dead workers, invalid records — are collected by key in the result;
    the campaign never stops for one.  ``keep(job, record)`` (default: the record) is what
    ``result.records`` holds of each valid record, e.g. its metadata rather than megabytes of
    artifacts.  ``run_options`` go to :func:`run`.
    """
    from experiments.evaluation import progress_bar

    jobs = list(jobs)
    log = log or (lambda message: print(message, file=sys.stderr))
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        dupes = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"job keys must be unique; repeated: {', '.join(dupes[:5])}")
    check = validate or (lambda job, record: None)
    keep = keep or (lambda job, record: record)
    result = CampaignResult()
    todo = []
    for job in jobs:
        try:
            record = store.load(job)
            if record is not None:
                check(job, record)
        except ValueError as exc:
            result.invalid_on_disk.append(job.key)
            aside = store.set_aside(job)
            log(f"invalid record {store.where(job)} ({exc}): moved to {aside}, running "
                f"{job.key} again")
            record = None
        if record is None:
            store.discard_partial(job)
            todo.append(job)
        else:
            result.records[job.key] = keep(job, record)
            result.resumed += 1
    bar = progress_bar(len(todo), progress_label, progress)
    stream = run(todo, fn, **run_options)
    try:
        for job, outcome in stream:
            result.ran += 1
            bar.update(1)
            if isinstance(outcome, JobError):
                result.failures[job.key] = outcome.error + (
                    "\n" + outcome.traceback if outcome.traceback else "")
                log(f"job {job.key} failed: {outcome.error}")
                continue
            try:
                check(job, outcome)
            except ValueError as exc:
                result.failures[job.key] = f"invalid record: {exc}"
                log(f"job {job.key} returned an invalid record, not written: {exc}")
                continue
            store.save(job, outcome)
            result.records[job.key] = keep(job, outcome)
    except KeyboardInterrupt:
        with sigint_ignored():  # a second Ctrl-C must not break the shutdown
            stream.close()  # stops the workers (local pool, Ray tasks)
            bar.close()
        where = f" in {store.root}" if isinstance(store, PathStore) else " (in memory only)"
        log(f"interrupted: {len(result.records)} of {len(jobs)} records kept{where}; "
            "rerun the same command to resume from them")
        raise CampaignInterrupted(len(result.records), len(jobs)) from None
    finally:
        stream.close()
        bar.close()
    return result


# ----------------------------------------------------------------------------- CLI
#: Smallest per-task reservations Ray can express (its resource unit; 1 MiB of memory).
MIN_CPUS_PER_JOB = 1e-4
MIN_MEMORY_PER_JOB = 1.0


def add_backend_arguments(parser: argparse.ArgumentParser, workers: int = 1) -> None:
    """``--backend``, ``--address``, ``--workers``, ``--num-cpus-per-job``,
    ``--memory-per-job``, ``--chunk-size``, ``--max-retries`` (see :func:`run`)."""
    group = parser.add_argument_group("execution (experiments.campaign)")
    group.add_argument("--backend", choices=BACKENDS, default="local",
                       help="local process pool (default) or Ray")
    group.add_argument("--address", default=None,
                       help="Ray cluster to join ('auto' for one started with `ray start "
                            "--head`); default: RAY_ADDRESS if set, else a new local Ray "
                            "instance")
    group.add_argument("--workers", type=int, default=None,
                       help=f"local: processes (default {workers}; 1 = in this process); "
                            "ray: CPUs of a local instance, or tasks kept running on a "
                            "cluster (default: all CPUs)")
    parser.set_defaults(local_workers_default=workers)
    group.add_argument("--num-cpus-per-job", type=float, default=None,
                       help="ray: CPUs reserved per task (default 1)")
    group.add_argument("--memory-per-job", type=float, default=None,
                       help="ray: memory reserved per task [MiB]")
    group.add_argument("--chunk-size", type=int, default=None,
                       help=f"jobs per task (default: ~{CHUNKS_PER_WORKER} per worker, "
                            f"at most {MAX_AUTO_CHUNK})")
    group.add_argument("--max-retries", type=int, default=3,
                       help="re-runs of a task whose worker process died")


def backend_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict:
    """Check the execution arguments (``parser.error`` names a bad one) and return the
    keyword arguments of :func:`run`."""
    ray_only = {"--address": args.address, "--num-cpus-per-job": args.num_cpus_per_job,
                "--memory-per-job": args.memory_per_job}
    given = [flag for flag, value in ray_only.items() if value is not None]
    if args.backend == "local" and given:
        parser.error(f"{', '.join(given)} appl{'y' if len(given) > 1 else 'ies'} to "
                     "--backend ray only")
    for flag, value, least in (("--workers", args.workers, 1),
                               ("--chunk-size", args.chunk_size, 1),
                               ("--max-retries", args.max_retries, 0)):
        if value is not None and value < least:
            parser.error(f"{flag} must be >= {least}, got {value}")
    # Ray counts resources in units of 1e-4 and memory in bytes: smaller values round to 0.
    for flag, value, least, unit in (
            ("--num-cpus-per-job", args.num_cpus_per_job, MIN_CPUS_PER_JOB, ""),
            ("--memory-per-job", args.memory_per_job, MIN_MEMORY_PER_JOB, " MiB")):
        if value is not None and not (math.isfinite(value) and least <= value):
            parser.error(f"{flag} must be a finite number >= {least}{unit}, got {value}")
    workers = args.workers
    if workers is None and args.backend == "local":
        workers = getattr(args, "local_workers_default", 1)
    options: dict[str, Any] = {"backend": args.backend, "workers": workers,
                               "chunk_size": args.chunk_size, "max_retries": args.max_retries}
    if args.backend == "ray":
        problem = address_problem(args.address)  # seconds, where ray.init could hang
        if problem:
            parser.error(problem)
        options.update(address=args.address, num_cpus_per_job=args.num_cpus_per_job or 1.0)
        if args.memory_per_job is not None:
            options["memory_per_job"] = int(args.memory_per_job * 2**20)
    return options
