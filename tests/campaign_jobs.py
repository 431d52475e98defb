"""Jobs for tests/test_campaign.py that misbehave on purpose.  A module of its own (not the
test file) so that spawned and Ray workers import it as ``tests.campaign_jobs``."""

from __future__ import annotations

import math
import os
import signal
from dataclasses import dataclass
from pathlib import Path

from experiments import leaderboard


@dataclass(frozen=True)
class FaultyEpisode:
    """A leaderboard episode with a fault: ``""`` none, ``"crash-once"`` (the worker process
    kills itself on the first attempt, recorded in ``marker``), ``"crash-always"``,
    ``"raise"`` (a deterministic exception), ``"nan"`` (returns a record with a NaN RMSE)."""

    episode: leaderboard.EpisodeJob
    fault: str = ""
    marker: str = ""

    @property
    def key(self) -> str:
        return self.episode.key


def faulty_episode(job: FaultyEpisode) -> dict:
    if job.fault == "crash-once" and not Path(job.marker).exists():
        Path(job.marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    if job.fault == "crash-always":
        os.kill(os.getpid(), signal.SIGKILL)
    if job.fault == "raise":
        raise RuntimeError(f"deterministic failure of {job.key}")
    record = leaderboard.run_job(job.episode, agent_dir="")
    if job.fault == "nan":
        record["rmse_true"] = [math.nan, 0.0, 0.0]
    return record


def check(job: FaultyEpisode, record) -> None:
    leaderboard.validate_record(job.episode, record)


@dataclass(frozen=True)
class Sleepy:
    """A job that takes ``seconds`` (``math.inf``: never returns)."""

    name: str
    seconds: float

    @property
    def key(self) -> str:
        return self.name


def sleepy(job: Sleepy) -> dict:
    import time

    deadline = time.monotonic() + job.seconds
    while time.monotonic() < deadline:
        time.sleep(0.05)
    return {"key": job.key}
