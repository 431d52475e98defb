"""The PKMTrack leaderboard: ``python -m experiments.leaderboard``.

Ranks every built-in policy (:mod:`controllers.registry`) and every committed agent under
``results/agents`` on three tracks with fixed evaluation seeds (``paper``, ``heldout``,
``mismatch``); ``docs/leaderboard.md`` describes the tracks, the records and resuming,
``--check``, ``--policy`` and the entry names (old names are aliases).

    python -m experiments.leaderboard --workers 2                # -> results/user/leaderboard
    python -m experiments.leaderboard --workers 2 --out results  # the committed board
    python -m experiments.leaderboard --backend ray --address auto   # on a Ray cluster
    python -m experiments.leaderboard --policy mypkg.mymodule:make_policy --tracks paper
    python -m experiments.leaderboard --policy examples/pd_policy.py:make_policy
    python -m experiments.leaderboard --check

In a Python session, :func:`evaluate` runs a policy on a track's episodes exactly as the board
does (:mod:`~experiments.leaderboard.api`).

Modules: :mod:`~experiments.leaderboard.entries` (tracks, entries, agents, user policies),
:mod:`~experiments.leaderboard.records` (episode jobs, records, the runner, resuming),
:mod:`~experiments.leaderboard.summary` (intervals over runs, the score, the overall section),
:mod:`~experiments.leaderboard.report` (Markdown, figure, writing the board),
:mod:`~experiments.leaderboard.jobs` (the episodes of a board),
:mod:`~experiments.leaderboard.check` (``--check``), :mod:`~experiments.leaderboard.cli`
(the command line), :mod:`~experiments.leaderboard.user_board` (a ``--policy`` board's
folder, nearest entries and the check that it left results/ alone).
"""

from experiments.episodes import (
    CONTAINMENT_LENGTH,
    DETERMINISTIC,
    RECORD_FIELDS,
    EpisodeJob,
    read_record,
    validate_record,
)
from experiments.evaluation import episode_metrics
from experiments.leaderboard.api import Evaluation, board_seeds, evaluate
from experiments.leaderboard.check import (
    MAX_DIFFS,
    check,
    committed_jobs,
    compare_markdown,
    run_check,
    schema_problem,
)
from experiments.leaderboard.cli import main, parse
from experiments.leaderboard.entries import (
    AGENT_NAMES,
    BUILTIN,
    DEFAULT_BUILTIN,
    EPISODES,
    REFERENCE,
    TRACKS,
    agent_digest,
    agent_family,
    agent_summary,
    canonical,
    describe_agent,
    description,
    discover_agents,
    family_of,
    find_entry,
    is_builtin,
    load_user_policy,
    make_policy,
    user_digest,
)
from experiments.leaderboard.jobs import build_jobs
from experiments.leaderboard.records import (
    EPISODE_FIELDS,
    board_job,
    forget_retrained_agents,
    forget_user_records,
    init_worker,
    run_job,
    run_jobs,
)
from experiments.leaderboard.report import (
    family,
    format_markdown,
    plot,
    reference_label,
    write_board,
)
from experiments.leaderboard.summary import (
    COMMITTED,
    ERROR_SCALE,
    HEADLINE,
    SCHEMA,
    add_scores,
    assemble,
    overall,
    overall_matrix,
    rank_order,
    rows_of,
    run_matrix,
    run_means,
    score_anchors_of,
    score_of,
    summarize,
    tracks_of,
)

__all__ = [
    "AGENT_NAMES", "BUILTIN", "COMMITTED", "DEFAULT_BUILTIN", "CONTAINMENT_LENGTH", "DETERMINISTIC",
    "EPISODES", "EPISODE_FIELDS", "ERROR_SCALE", "HEADLINE",
    "MAX_DIFFS", "RECORD_FIELDS", "REFERENCE", "SCHEMA", "TRACKS", "EpisodeJob", "Evaluation",
    "add_scores", "agent_digest", "agent_family", "agent_summary", "assemble",
    "board_job", "board_seeds", "build_jobs", "evaluate", "init_worker",
    "canonical", "check", "committed_jobs", "compare_markdown", "describe_agent",
    "description", "discover_agents", "episode_metrics", "family",
    "family_of", "find_entry", "forget_retrained_agents", "forget_user_records",
    "format_markdown", "is_builtin", "load_user_policy", "main", "make_policy", "overall",
    "overall_matrix", "parse", "plot", "rank_order", "read_record", "reference_label",
    "rows_of", "run_check", "run_job", "run_jobs", "run_matrix", "run_means",
    "schema_problem", "score_anchors_of", "score_of", "summarize", "tracks_of",
    "user_digest", "validate_record", "write_board",
]
