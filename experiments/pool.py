"""The campaign's local backend: spawned worker processes that die with their driver.

:func:`run_local` feeds chunks of jobs to ``workers`` processes over pipes, replaces a worker
that dies (its chunk re-run up to ``max_retries`` times) and kills one whose chunk outlives
its time limit (its jobs fail, not retried); :func:`run_inline` runs the chunks in this
process.  Both yield ``(chunk, results)``: one result or :class:`JobError` per job, in order
(:func:`run_chunk`, also what a Ray task runs).  Workers exit when the driver dies, even by
``kill -9``: Linux's parent death signal, a thread that watches the parent pid, and
end-of-file on their pipe.  :func:`experiments.campaign.run` is the public entry point.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass

__all__ = ["PARENT_POLL_S", "JobError", "chunk_failed", "run_chunk", "run_inline", "run_local",
           "sigint_ignored"]

#: Seconds between two checks of the parent pid in a local worker.
PARENT_POLL_S = 0.2


@dataclass(frozen=True)
class JobError:
    """A job without a result: it raised, or its worker died more than ``max_retries`` times."""

    key: str
    error: str  # "ExceptionType: message"
    traceback: str = ""

    def __str__(self) -> str:
        return f"{self.key}: {self.error}"


def chunk_failed(chunk: list, reason: str) -> list[JobError]:
    """Every job of a chunk failed for one ``reason`` (its worker died, or it timed out)."""
    return [JobError(job.key, reason) for job in chunk]


def run_chunk(fn: Callable, chunk: list, setup: Callable | None) -> list:
    """Run a chunk of jobs in a worker: one result or :class:`JobError` per job, in order."""
    if setup is not None:
        setup()
    out = []
    for job in chunk:
        try:
            out.append(fn(job))
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - reported by key at the driver
            # SystemExit too: a job calling sys.exit() fails that job, not the campaign.
            out.append(JobError(job.key, f"{type(exc).__name__}: {exc}",
                                traceback.format_exc()))
    return out


def _die_with_parent(parent_pid: int) -> None:
    """Make this process exit when ``parent_pid`` (the driver) dies, however it dies."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL))
        except (OSError, AttributeError):  # no prctl: the watcher thread below suffices
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


@contextlib.contextmanager
def sigint_ignored():
    """Ignore Ctrl-C in this block (main thread only: elsewhere signals cannot be set).  A
    worker spawned inside inherits it while it imports, so a Ctrl-C that reaches the whole
    process group prints no traceback of its own; the driver handles it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _worker_main(conn, parent_pid: int, fn: Callable, setup: Callable | None) -> None:
    """A local worker: receive ``(index, chunk)``, send ``(index, results)``; stop on ``None``
    or when the driver's end of the pipe closes."""
    _die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group: the driver handles it and stops the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        index, chunk = message
        results = run_chunk(fn, chunk, setup)
        try:
            conn.send((index, results))
        except (EOFError, OSError, BrokenPipeError):
            return
        except Exception as exc:  # noqa: BLE001 - an unpicklable result
            conn.send((index, [JobError(job.key, f"result cannot be sent to the driver: {exc}")
                               for job in chunk]))


def run_inline(chunks, fn, setup) -> Iterator[tuple[list, list]]:
    """The chunks in this process, one after the other."""
    for chunk in chunks:
        yield chunk, run_chunk(fn, chunk, setup)


def _answered(conn) -> bool:
    """Whether a worker's result waits on its pipe (a worker that answered just in time is
    not timed out)."""
    try:
        return conn.poll()
    except (EOFError, OSError):
        return False


def _stop(proc, wait_s: float) -> None:
    """Join a worker, killing it if it is still alive after ``wait_s``."""
    proc.join(timeout=wait_s)
    if proc.is_alive():
        proc.kill()
        proc.join()


class _Pool:
    """The driver's side of the local workers: which worker runs which chunk, and until when."""

    def __init__(self, chunks, fn, setup, workers: int, max_retries: int,
                 timeout: float | None) -> None:
        import multiprocessing

        self.ctx = multiprocessing.get_context("spawn")  # fork is unsafe beside threads
        self.chunks, self.fn, self.setup = chunks, fn, setup
        self.workers, self.max_retries, self.timeout = workers, max_retries, timeout
        self.queue = deque(range(len(chunks)))
        self.attempts = [0] * len(chunks)
        self.pool: dict = {}  # connection -> [process, index of the chunk it runs or None]
        self.deadline: dict = {}  # connection -> time by which its chunk must be done

    def start(self) -> None:
        ours, theirs = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main,
                                args=(theirs, os.getpid(), self.fn, self.setup),
                                daemon=True, name="campaign-worker")
        with sigint_ignored():
            proc.start()
        theirs.close()
        self.pool[ours] = [proc, None]

    def replenish(self) -> None:
        """Start a worker if chunks wait and the pool is short of one."""
        if self.queue and len(self.pool) < self.workers:
            self.start()

    def working(self) -> bool:
        return bool(self.queue) or any(i is not None for _, i in self.pool.values())

    def dispatch(self) -> None:
        """Hand the next chunk to every idle worker."""
        for conn, slot in self.pool.items():
            if slot[1] is None and self.queue:
                slot[1] = self.queue.popleft()
                if self.timeout is not None:
                    self.deadline[conn] = time.monotonic() \
                        + self.timeout * len(self.chunks[slot[1]])
                try:
                    conn.send((slot[1], self.chunks[slot[1]]))
                except OSError:  # died meanwhile: its sentinel reports it below
                    pass

    def expire(self, expired: list) -> Iterator[tuple[list, list]]:
        """A chunk ran out of time: kill its worker, fail its jobs (no retry: a job that hangs
        would hang again), replace the worker."""
        for conn in expired:
            proc, index = self.pool.pop(conn)
            self.deadline.pop(conn, None)
            proc.kill()
            proc.join()
            conn.close()
            yield self.chunks[index], chunk_failed(
                self.chunks[index], f"timed out: no result within {self.timeout:g} s per job; "
                "its worker was killed")
            self.replenish()

    def receive(self, ready, sentinels: dict) -> Iterator[tuple[list, list]]:
        """A worker's pipe or sentinel fired: its results, or its death."""
        conn = sentinels.get(ready, ready)
        if conn not in self.pool:
            return  # already handled through its other handle
        message = None
        try:
            if conn.poll():
                message = conn.recv()
        except (EOFError, OSError):  # end of file: the worker is gone
            pass
        if message is not None:
            self.pool[conn][1] = None
            self.deadline.pop(conn, None)
            yield self.chunks[message[0]], message[1]
            if ready is conn:
                return
        yield from self.bury(conn)

    def bury(self, conn) -> Iterator[tuple[list, list]]:
        """The worker died (its sentinel fired, or its pipe closed): replace it and re-run the
        chunk it was running, or give up on that chunk."""
        proc, index = self.pool.pop(conn)
        self.deadline.pop(conn, None)
        _stop(proc, 5.0)
        conn.close()
        if index is not None:
            self.attempts[index] += 1
            if self.attempts[index] > self.max_retries:
                yield self.chunks[index], chunk_failed(
                    self.chunks[index], f"worker died {self.attempts[index]} times "
                    f"(exit code {proc.exitcode}); max_retries={self.max_retries}")
            else:
                self.queue.appendleft(index)
        self.replenish()

    def close(self) -> None:
        for conn in self.pool:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
        for conn, (proc, _) in self.pool.items():
            _stop(proc, 2.0)
            conn.close()

    def run(self) -> Iterator[tuple[list, list]]:
        from multiprocessing.connection import wait

        try:
            for _ in range(min(self.workers, len(self.chunks))):
                self.start()
            while self.working():
                self.dispatch()
                sentinels = {slot[0].sentinel: conn for conn, slot in self.pool.items()}
                busy = {c: t for c, t in self.deadline.items()
                        if c in self.pool and self.pool[c][1] is not None}
                wait_s = None if not busy else max(0.0, min(busy.values()) - time.monotonic())
                ready_list = wait([*self.pool, *sentinels], timeout=wait_s)
                now = time.monotonic()
                expired = [c for c, t in busy.items() if t <= now and not _answered(c)]
                if expired:
                    yield from self.expire(expired)
                    continue
                for ready in ready_list:
                    yield from self.receive(ready, sentinels)
        finally:
            self.close()


def run_local(chunks, fn, setup, workers: int, max_retries: int,
              timeout: float | None = None) -> Iterator[tuple[list, list]]:
    """The chunks on ``workers`` spawned processes (module docstring)."""
    yield from _Pool(chunks, fn, setup, workers, max_retries, timeout).run()
