"""``python -m experiments.leaderboard``: parse and validate the command line, then build
the jobs, run them, and write or check the board."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from experiments import campaign, cli
from experiments.cli import int_at_least
from experiments.episodes import EpisodeJob
from experiments.leaderboard import records as episode_records
from experiments.leaderboard import user_board
from experiments.leaderboard.check import run_check
from experiments.leaderboard.entries import (
    BUILTIN,
    DEFAULT_BUILTIN,
    EPISODES,
    REFERENCE,
    TRACKS,
    USER,
    agent_summary,
    canonical,
    describe_agent,
    description,
    discover_agents,
    find_entry,
    is_builtin,
    user_digest,
)
from experiments.leaderboard.jobs import build_jobs
from experiments.leaderboard.report import write_board
from experiments.leaderboard.summary import SCHEMA, add_scores, assemble, score_anchors_of
from experiments.provenance import metadata

#: The files of a board in ``--out``.
BOARD_FILES = ("leaderboard.json", "leaderboard.md", "leaderboard.png")

DESCRIPTION = "The PKMTrack leaderboard: python -m experiments.leaderboard."
EPILOG = """\
examples:
  python -m experiments.leaderboard --workers 2                # -> results/user/leaderboard
  python -m experiments.leaderboard --workers 2 --out results  # the committed board
  python -m experiments.leaderboard --backend ray --address auto   # on a Ray cluster
  python -m experiments.leaderboard --policy mypkg.mymodule:make_policy --tracks paper
  python -m experiments.leaderboard --check

Entries, tracks, records, --check and --policy: docs/leaderboard.md."""


@dataclass
class Settings:
    """The validated command line."""

    out: Path
    agent_dir: Path
    tracks: list[str]
    entries: list[str]  # canonical names of built-in entries, agent names
    entries_given: bool  # --entries was given (--check then recomputes only these)
    agents: dict[str, list[Path]]  # discover_agents(agent_dir)
    agent_info: dict[str, dict]  # entries.agent_summary of each agent (family, description)
    policies: list[str]  # --policy specs
    options: str  # their keyword arguments as canonical JSON ("" for none)
    episodes: int
    committed: Path
    check: bool
    check_episodes: int
    rtol: float
    fresh: bool
    progress: bool
    execution: dict = field(default_factory=dict)  # experiments.campaign.run options
    episode_timeout: float | None = None  # --episode-timeout (None: the default)
    policy_sources: dict = field(default_factory=dict)  # --policy -> files of its digest
    protected: dict = field(default_factory=dict)  # user_board.snapshot of results/ (--policy)

    @property
    def runs_dir(self) -> Path:
        return self.out / "leaderboard_runs"


# ----------------------------------------------------------------------------- parse
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m experiments.leaderboard``."""
    parser = argparse.ArgumentParser(prog="python -m experiments.leaderboard",
                                     description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder (default: <repository>/results/user/leaderboard; "
                             "with --policy: <repository>/results/user/<name>; with --check: "
                             "<repository>/results, the committed board; --out results "
                             "regenerates the committed board)")
    parser.add_argument("--agents", type=Path, default=cli.repo_path("results/agents"),
                        help="agent folder (default <repository>/results/agents)")
    cli.add_tracks(parser, default=list(TRACKS), choices=list(TRACKS))
    cli.add_entries(parser, None, help="comma-separated built-in (or old built-in) or agent "
                                       "names (default: all; with --policy: none)")
    cli.add_episodes(parser, EPISODES, help=f"per track and entry, from the track's first "
                                            f"evaluation seed (default {EPISODES})")
    cli.add_removed(parser, "--seeds", "the board's evaluation seeds are fixed per track; "
                                       "give their count with --episodes N")
    parser.add_argument("--policy", action="append", default=[],
                        help="package.module:factory or path/to/file.py:factory (called as "
                             "factory(env, **kwargs)), or a path to an SB3 model file or "
                             "training run; may be repeated (examples/README.md)")
    parser.add_argument("--policy-kwargs", default="{}",
                        help="JSON object of keyword arguments for the --policy factories")
    parser.add_argument("--overwrite", action="store_true",
                        help="re-run the --policy episodes and replace their cached records")
    cli.add_removed(parser, "--fresh", "use --overwrite (the same, under every command's name)",
                    nargs=0)
    parser.add_argument("--episode-timeout", type=cli.finite_number(
                            "--episode-timeout must be a finite number of seconds > 0",
                            strict=True), default=None, metavar="S",
                        help="seconds an episode of a --policy may take before its worker is "
                             f"killed and the episode reported failed (default "
                             f"{_default_episode_timeout():g})")
    parser.add_argument("--board", type=Path,
                        default=cli.repo_path("results/leaderboard.json"),
                        help=f"committed board whose {REFERENCE} row a --policy board shows "
                             "(default <repository>/results/leaderboard.json)")
    parser.add_argument("--check", action="store_true",
                        help="recompute a subset and compare with <out>/leaderboard.json")
    parser.add_argument("--check-episodes", type=int_at_least("--check-episodes"), default=1)
    parser.add_argument("--rtol", type=cli.finite_number("--rtol must be a finite number >= 0"),
                        default=1e-7)
    cli.add_progress(parser)
    cli.add_execution(parser, workers=1)
    return parser


def _default_episode_timeout() -> float:
    from experiments.leaderboard.records import EPISODE_TIMEOUT_S

    return EPISODE_TIMEOUT_S


def _default_out(args) -> Path:
    """A default run never replaces the committed board in results/; defaults are the
    repository's folders, wherever the command is run from."""
    if args.check:
        return cli.repo_path("results")
    if args.policy:
        try:  # as cli.policy_kwargs_json writes them when valid (parse refuses them otherwise)
            kwargs = json.loads(args.policy_kwargs)
            options = json.dumps(kwargs, sort_keys=True, separators=(",", ":")) if kwargs else ""
        except ValueError:
            options = args.policy_kwargs
        return cli.repo_path("results/user") / user_board.output_name(args.policy, options)
    return cli.repo_path("results/user/leaderboard")


def _refuse_policy_check(parser, args) -> None:
    """``--check`` recomputes committed rows: the ``--policy`` options have no meaning there
    and are refused rather than ignored."""
    given = [flag for flag, on in (("--policy", args.policy), ("--overwrite", args.overwrite),
                                   ("--policy-kwargs", args.policy_kwargs.strip() != "{}"))
             if on]
    if args.check and given:
        parser.error(f"--check recomputes entries of the committed board and compares them; "
                     f"it does not take {', '.join(given)} (make the --policy board without "
                     "--check)")


def _refuse_smaller_board(parser, out: Path, planned: int) -> None:
    """A ``--policy`` run never replaces a board of more episodes in ``out``."""
    held = user_board.board_episodes(out / "leaderboard.json")
    if held is not None and held > planned:
        parser.error(f"--out {out} holds a board of {held} episodes; this run makes {planned} "
                     "and would replace it: give --episodes and --tracks that cover it, "
                     "another --out, or delete that board first")


def _protected(out: Path) -> dict[str, str]:
    """The snapshot of results/ a ``--policy`` run must leave as it found it (its --out and
    results/user/, the scratch space of every run, excepted)."""
    root = cli.repo_path("results")
    return {"root": str(root),
            "files": user_board.snapshot(root, [out, cli.repo_path("results/user")])}


def _report_tampering(settings: Settings) -> bool:
    """Whether the ``--policy`` run changed files under results/ it must not touch (each
    then named on stderr)."""
    if not settings.protected:
        return False
    root = Path(settings.protected["root"])
    after = user_board.snapshot(root, [settings.out, cli.repo_path("results/user")])
    changed = user_board.changes(settings.protected["files"], after)
    if changed:
        print(f"the --policy run changed {len(changed)} file(s) under {root} that no policy "
              "may touch (its board is not a fair entry): " + "; ".join(changed[:20])
              + (" ..." if len(changed) > 20 else ""), file=sys.stderr)
    return bool(changed)


def _entries(parser, args, agents: dict) -> list[str]:
    """``--entries`` as canonical names (an old name of a built-in entry is its alias)."""
    if args.entries is None:
        return [] if args.policy else list(DEFAULT_BUILTIN) + list(agents)
    entries = list(args.entries)
    for e in entries:
        if not is_builtin(e) and e not in agents:
            parser.error(f"unknown entry {e!r}; known: {', '.join([*BUILTIN, *agents])} (or "
                         "an old name of a built-in entry, docs/leaderboard.md)")
    entries = [canonical(e) for e in entries]
    if len(set(entries)) != len(entries):
        parser.error(f"--entries names an entry twice: {','.join(args.entries)!r}")
    return entries


class PolicyError(ValueError):
    """A ``--policy`` that cannot be built or stepped (the command prints it, exit 2)."""


def _probe_policies(parser, specs: list[str], options: str, track: str,
                    timeout: float) -> dict[str, list[str]]:
    """Import, build and step every ``--policy`` once in a worker process (user code never
    runs in the driver), within ``timeout`` seconds each: ``parser.error`` for a spec that
    cannot be imported, ``ValueError`` for a policy that cannot be built; returns the files
    each policy's records depend on (its digest's sources)."""
    import functools

    from experiments.leaderboard.entries import ProbeJob, probe_user_policy
    from experiments.leaderboard.records import init_worker

    # On this machine whatever the backend (a local worker process; no Ray instance for it).
    sources = {}
    jobs = [ProbeJob(spec, options, track) for spec in specs]
    for job, outcome in campaign.run(jobs, probe_user_policy, isolate=True, timeout=timeout,
                                     max_retries=0, setup=functools.partial(
                                         init_worker, list(sys.path))):
        if isinstance(outcome, campaign.JobError):
            raise PolicyError(f"--policy {job.spec!r}: building and stepping it once in a "
                              f"worker failed: {outcome.error}")
        if "usage" in outcome:
            parser.error(outcome["usage"])
        if "error" in outcome:
            raise PolicyError(outcome["error"])
        sources[job.spec] = outcome["sources"]
    return sources


def parse(argv=None) -> Settings:
    """Parse and validate every argument, before any work or any file is touched
    (``SystemExit`` 2 naming the bad argument; ``ValueError`` for a ``--policy`` that
    cannot be built or an agent folder laid out wrongly)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    execution = campaign.backend_options(parser, args)
    tracks = list(args.tracks)
    _refuse_policy_check(parser, args)
    args.out = args.out if args.out is not None else _default_out(args)
    for name in ("out", "agents"):
        path = getattr(args, name)
        if path.exists() and not path.is_dir():
            parser.error(f"--{name} {path} exists and is not a directory")
    if not args.check:
        cli.check_out_folder(parser, args.out, BOARD_FILES)
    agents = discover_agents(args.agents)
    # Read every agent's metadata now: runs of one folder that disagree fail here.
    agent_info = {name: agent_summary(name, runs) for name, runs in agents.items()}
    entries = _entries(parser, args, agents)
    if not entries and not args.policy:
        parser.error("--entries is empty")
    options = cli.policy_kwargs_json(parser, args.policy_kwargs)
    if args.policy and not args.check and (
            args.out.resolve() == args.board.resolve().parent):
        parser.error(f"--out {args.out} holds the committed board {args.board}: a "
                     "--policy board is written elsewhere (default results/user/<name>)")
    if args.episode_timeout is not None and not args.policy:
        parser.error("--episode-timeout applies to --policy episodes only")
    timeout = args.episode_timeout or _default_episode_timeout()
    protected = {}
    if args.policy:
        _refuse_smaller_board(parser, args.out, user_board.planned_episodes(
            tracks, args.episodes, entries, agents, args.policy))
        protected = _protected(args.out)  # before any user code runs, the probe's too
    # A --policy that cannot be loaded fails here, not once per job in workers.
    sources = _probe_policies(parser, args.policy, options, tracks[0], timeout)
    return Settings(out=args.out, agent_dir=args.agents, tracks=tracks, entries=entries,
                    entries_given=args.entries is not None, agents=agents,
                    agent_info=agent_info,
                    policies=list(args.policy), options=options, episodes=args.episodes,
                    committed=args.board, check=args.check,
                    check_episodes=args.check_episodes, rtol=args.rtol, fresh=args.overwrite,
                    progress=args.progress, execution=execution,
                    episode_timeout=args.episode_timeout, policy_sources=sources,
                    protected=protected)


# ----------------------------------------------------------------------------- run
def _run(settings: Settings, jobs: list[EpisodeJob]) -> dict[str, dict] | None:
    """Every job's record (resumed from ``<out>/leaderboard_runs`` where valid), or None
    after reporting the jobs that failed."""
    if settings.fresh:
        deleted = episode_records.forget_user_records(jobs, settings.runs_dir)
        print(f"--overwrite: deleted {deleted} cached record(s) of the --policy episodes",
              file=sys.stderr)
    elif settings.policies:
        store = campaign.JsonStore(settings.runs_dir)
        cached = sum(store.path(j).is_file() for j in jobs if j.entry.startswith(USER))
        if cached:
            print(f"reusing {cached} cached record(s) of the --policy episodes from "
                  f"{settings.runs_dir.resolve()} (keyed by the digest of the policy's files "
                  "and kwargs); --overwrite re-runs them", file=sys.stderr)
    for run in episode_records.forget_retrained_agents(jobs, settings.runs_dir,
                                                       settings.agent_dir):
        print(f"{run}: the run changed since its records were made; evaluating it again",
              file=sys.stderr)
    try:
        return episode_records.run_jobs(jobs, settings.runs_dir, settings.agent_dir,
                                        progress=settings.progress,
                                        episode_timeout=settings.episode_timeout,
                                        **settings.execution)
    except campaign.CampaignFailed as exc:
        print(exc, file=sys.stderr)
        return None


def _read_committed(path: Path) -> dict:
    """The committed board (for the reference row and the score anchors), or {}."""
    try:
        committed = json.loads(path.read_text())
        if not isinstance(committed, dict):
            raise ValueError("not a JSON object")
        if committed.get("schema") != SCHEMA:
            raise ValueError(f"written by an older version (schema {committed.get('schema')}; "
                             f"this version writes schema {SCHEMA}, ranked by the "
                             "tracking-phase RMSE): its rows are not mixed with new ones; "
                             "regenerate it with python -m experiments.leaderboard --out "
                             "results")
        return committed
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        print(f"ignoring the committed board {path}: {exc}", file=sys.stderr)
        return {}


def _committed_reference(committed: dict, tracks: list[str], entries: list[str]) -> dict:
    """The committed board's reference row per track (unless it is being recomputed), under
    the reference's canonical name (a board before the naming grammar has the old one)."""
    if REFERENCE in entries:
        return {}
    required = {"rmse_tracking_scaled", "rmse_tracking_scaled_ci", "rmse_true_scaled",
                "rmse_true_mm", "return_iqm", "return_mean"}
    rows = {}
    for t in tracks:
        section = committed.get("tracks", {}).get(t, {})
        name = find_entry(section, REFERENCE) if isinstance(section, dict) else None
        row = section.get(name) if name is not None else None
        if isinstance(row, dict) and required <= set(row):
            rows[t] = {REFERENCE: row}
    return rows


def families(settings: Settings) -> dict[str, str]:
    """The family of every agent of the board, from its runs' metadata."""
    return {name: info["family"] for name, info in settings.agent_info.items()}


def _description(settings: Settings, entry: str) -> str:
    """One line on an entry; an agent's from its runs' metadata (read once, in parse)."""
    if entry in settings.agent_info:
        return describe_agent(entry, settings.agent_info[entry])
    return description(entry)


def _board(settings: Settings, jobs: list[EpisodeJob], records: dict[str, dict],
           wall_time: float) -> dict:
    """The board of the records, with its metadata, the reference row of a ``--policy``
    board and the scores."""
    board = assemble(jobs, records, families(settings))
    # The committed board gives a --policy board its reference row, and any board without
    # the reference on it the anchors of its scores.
    committed = {} if REFERENCE in settings.entries else _read_committed(settings.committed)
    users = {j.entry: {"spec": j.entry.removeprefix(USER), "options": j.options,
                       "digest": j.variant} for j in jobs if j.entry.startswith(USER)}
    board["meta"] = {**metadata(), "episodes_per_seed": settings.episodes,
                     "wall_time_s": wall_time,
                     "descriptions": {e: _description(settings, e)
                                      for e in settings.entries}}
    agents = {e: settings.agent_info[e] for e in settings.entries if e in settings.agent_info}
    if agents:
        board["meta"]["agents"] = agents
    if users:
        board["meta"]["user_policies"] = users
        reference = _committed_reference(committed, settings.tracks, settings.entries)
        # The committed entries ranked next to the user's row: where it stands.
        for track, rows in user_board.nearest_committed(committed, board,
                                                        settings.tracks).items():
            reference.setdefault(track, {}).update(rows)
        if reference:
            board["reference"] = reference
            board["meta"]["reference_from"] = str(settings.committed)
    add_scores(board, score_anchors_of(committed, settings.tracks))
    return board


def main(argv=None) -> int:
    """Run the leaderboard (or ``--check`` it); returns the exit status."""
    settings = parse(argv)
    if settings.check:
        return run_check(settings.out / "leaderboard.json", tracks=settings.tracks,
                         entries=settings.entries if settings.entries_given else None,
                         agent_dir=settings.agent_dir, agents=settings.agents,
                         families=families(settings),
                         check_episodes=settings.check_episodes, rtol=settings.rtol,
                         progress=settings.progress, **settings.execution)
    users = [(spec, settings.options,
              user_digest(spec, settings.options, settings.policy_sources.get(spec)))
             for spec in settings.policies]
    jobs = build_jobs(settings.entries, settings.tracks, settings.episodes, settings.agents,
                      users)
    if settings.policies and not settings.committed.is_file():
        print(f"no committed board at {settings.committed}: the --policy board has no "
              "reference row (--board names it)", file=sys.stderr)
    cli.announce_compilation()
    tic = time.perf_counter()
    records = _run(settings, jobs)
    if records is None:
        _report_tampering(settings)
        return 1
    board = _board(settings, jobs, records, time.perf_counter() - tic)
    print(write_board(board, settings.out))
    cli.report_outputs(settings.out / name for name in BOARD_FILES
                       if (settings.out / name).is_file())
    return 1 if _report_tampering(settings) else 0
