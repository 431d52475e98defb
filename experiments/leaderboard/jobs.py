"""The episodes of a board: every entry × track × evaluation seed (× an agent's runs)."""

from __future__ import annotations

from pathlib import Path

from experiments.episodes import EpisodeJob
from experiments.leaderboard.entries import TRACKS, USER, canonical, is_builtin, user_digest
from experiments.leaderboard.records import board_job


def build_jobs(entries: list[str], tracks: list[str], episodes: int,
               agents: dict[str, list[Path]],
               users: list[tuple[str, str]] = ()) -> list[EpisodeJob]:
    """Every episode to run, track by track: ``episodes`` seeds from the track's first
    evaluation seed for each entry (built-in entries under their canonical names; each run of
    an agent in ``agents``, :func:`~experiments.leaderboard.entries.discover_agents`) and
    each user policy.  ``users`` are ``(spec, kwargs as canonical JSON)`` pairs, or
    ``(spec, kwargs, digest)`` with the digest made already (from the files a worker found
    the policy to depend on: :func:`~experiments.leaderboard.entries.probe_user_policy`)."""
    jobs = []
    users = [(user[0], user[1], user[2] if len(user) > 2 else user_digest(user[0], user[1]))
             for user in users]
    for track in tracks:
        seed0 = TRACKS[track][2]
        seeds = range(seed0, seed0 + episodes)
        for entry in entries:
            if is_builtin(entry):
                jobs += [board_job(canonical(entry), "", track, s) for s in seeds]
            elif entry in agents:
                jobs += [board_job(entry, run.name, track, s) for run in agents[entry]
                         for s in seeds]
        for spec, options, digest in users:
            jobs += [board_job(f"{USER}{spec}", digest, track, s, options) for s in seeds]
    return jobs
