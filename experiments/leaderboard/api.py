"""Evaluate a policy in this process, exactly as the board does:
:func:`evaluate`, PKMTrack's counterpart of stable-baselines3's ``evaluate_policy``.

    from experiments.leaderboard import evaluate

    result = evaluate(my_policy, track="paper")        # the board's 20 seeds of the track
    result.score                                       # 100 = the reference MPC
    result.summary["rmse_true_mm"]                     # the board's row of the entry
    [ep["rmse_true"] for ep in result.episodes]        # one record per episode

Every episode is the board's own (:func:`~experiments.leaderboard.records.run_job`: the
track's environment, ``run_episode``, the record and its validation), and the summary and
score come from the board's functions (:func:`~experiments.leaderboard.summary.assemble`,
:func:`~experiments.leaderboard.summary.add_scores` against the committed board's reference
row): a policy scores here what ``python -m experiments.leaderboard --policy`` gives it.  No
worker process and no file: the policy's exceptions reach the caller with their traceback.
"""

from __future__ import annotations

import json
import numbers
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from experiments import cli
from experiments.episodes import validate_record
from experiments.leaderboard.entries import (
    EPISODES,
    IN_PROCESS,
    TRACKS,
    USER,
    canonical,
    is_builtin,
)
from experiments.leaderboard.records import board_job, run_job
from experiments.leaderboard.summary import add_scores, assemble, score_anchors_of

__all__ = ["Evaluation", "board_seeds", "evaluate"]

#: The committed board whose reference row anchors the score (repository-relative).
COMMITTED_BOARD = "results/leaderboard.json"
#: The committed agents, for a policy given as an agent folder's path.
AGENTS = "results/agents"


@dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate` measured: the ``track``, the ``entry`` name the board would
    give the policy, the ``seeds``, one record per episode (``episodes``, the fields of
    :data:`~experiments.episodes.RECORD_FIELDS`, SI units) and the board's row
    (``summary``, with ``score`` and ``score_ci``)."""

    track: str
    entry: str
    seeds: tuple[int, ...]
    episodes: tuple[dict, ...]
    summary: dict

    @property
    def score(self) -> float | None:
        """100 × the reference's scaled RMSE / this policy's on the track (higher is
        better); None without a committed board to anchor it."""
        return self.summary.get("score")


def board_seeds(track: str, episodes: int = EPISODES) -> list[int]:
    """The board's evaluation seeds of ``track``: ``episodes`` seeds from its first one."""
    if track not in TRACKS:
        raise ValueError(f"track must be one of {', '.join(TRACKS)}, got {track!r}")
    first = TRACKS[track][2]
    return list(range(first, first + episodes))


def evaluate(policy, track: str = "paper", seeds: Iterable[int] | None = None, *,
             name: str = "policy", committed: str | Path | None = None) -> Evaluation:
    """Run ``policy`` on the board's episodes of ``track`` in this process.

    Parameters
    ----------
    policy : an object with stable-baselines3's ``predict`` (:class:`controllers.policies.
        Policy`; *one* object serves every episode, reset by ``episode_start``), the name of
        a built-in entry (built per episode, as on the board), or a ``--policy`` spec
        (``package.module:factory``, ``path/to/file.py:factory``, an SB3 model or run).
    track : ``paper``, ``heldout`` or ``mismatch`` (:data:`~experiments.leaderboard.
        entries.TRACKS`).
    seeds : evaluation seeds (default :func:`board_seeds`: the board's 20 of the track).
    name : the entry's name for an object (``user:in-process:<name>``).
    committed : the board whose reference row anchors the score (default
        ``<repository>/results/leaderboard.json``; missing: ``score`` is None).

    ``ValueError`` naming the argument for an unknown track, bad seeds or a ``policy``
    without ``predict``, before any episode runs.
    """
    seeds = _checked_seeds(track, seeds)
    entry, handover = _entry_of(policy, name)
    jobs = [board_job(entry, "", track, seed) for seed in seeds]
    agent_dir = str(cli.repo_path(AGENTS))
    try:
        if handover is not None:
            IN_PROCESS[handover] = policy
        records = {job.key: validate_record(job, run_job(job, agent_dir)) for job in jobs}
    finally:
        if handover is not None:
            IN_PROCESS.pop(handover, None)
    board = assemble(jobs, records)
    add_scores(board, score_anchors_of(_read_board(committed), [track]))
    return Evaluation(track=track, entry=entry, seeds=tuple(seeds),
                      episodes=tuple(records[job.key] for job in jobs),
                      summary=board["tracks"][track][entry])


def _checked_seeds(track: str, seeds) -> list[int]:
    if track not in TRACKS:
        raise ValueError(f"track must be one of {', '.join(TRACKS)}, got {track!r}")
    if seeds is None:
        return board_seeds(track)
    given = seeds
    seeds = [] if isinstance(seeds, str | bytes) else list(seeds)
    if not seeds or not all(isinstance(s, numbers.Integral) and not isinstance(s, bool)
                            and s >= 0 for s in seeds):
        raise ValueError(f"seeds must be a non-empty list of integers >= 0, got {given!r}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds names a seed twice: {seeds}")
    return [int(s) for s in seeds]


def _entry_of(policy, name: str) -> tuple[str, str | None]:
    """The board's entry name of ``policy``, and the :data:`IN_PROCESS` key of an object."""
    if isinstance(policy, str):
        return (canonical(policy), None) if is_builtin(policy) else (f"{USER}{policy}", None)
    if not callable(getattr(policy, "predict", None)):
        raise ValueError(f"policy must have stable-baselines3's predict (or be a built-in "
                         f"entry's name or a --policy spec), got {type(policy).__name__}")
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    key = f"in-process:{name}"
    if key in IN_PROCESS:
        raise ValueError(f"name {name!r}: another evaluate() of that name is running")
    return f"{USER}{key}", key


def _read_board(committed) -> dict:
    """The committed board, or {} if there is none (the score is then None)."""
    path = cli.repo_path(COMMITTED_BOARD) if committed is None else Path(committed)
    try:
        board = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except ValueError as exc:
        raise ValueError(f"committed {path}: not a board's JSON ({exc})") from None
    return board if isinstance(board, dict) else {}
