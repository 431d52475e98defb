"""``python -m experiments.robustness``: parse and validate the command line, then build the
jobs, run them on the campaign layer (resumable records) and write the study."""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time
from pathlib import Path

from experiments import campaign, cli
from experiments.leaderboard import (
    BUILTIN,
    agent_summary,
    canonical,
    discover_agents,
    forget_retrained_agents,
    init_worker,
    is_builtin,
)
from experiments.provenance import metadata
from experiments.robustness.grid import GRID, RENAMED, THRESHOLD, parse_grid
from experiments.robustness.report import write_study
from experiments.robustness.study import (
    build_jobs,
    default_entries,
    families,
    level_text,
    run_job,
    summarize_study,
    validate_record,
)

DESCRIPTION = "The PKMTrack robustness study: python -m experiments.robustness."
EPILOG = """\
examples:
  python -m experiments.robustness --workers 2                  # -> results/user/robustness
  python -m experiments.robustness --workers 2 --out results/robustness   # the committed one
  python -m experiments.robustness --knobs mass,delay --entries mpc-incremental-set-point
  python -m experiments.robustness --grid "mass_mismatch=1:1.5:2;outlier_probability=0:0.2"

Knobs, levels, the summary and the answers: docs/robustness.md."""

#: Where a default run writes (never the committed results/robustness).
DEFAULT_OUT = Path("results/user/robustness")
#: The committed board a default study takes its agents from.
BOARD = Path("results/leaderboard.json")
#: Noise seeds per level of a built-in entry, and per committed run of an agent.
EPISODES = 10
EPISODES_PER_RUN = 2
#: The study's files in ``--out`` besides one ``robustness_<knob>.png`` per knob.
STUDY_FILES = ("robustness.json", "robustness.md")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m experiments.robustness`` (``docs/cli.md``)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.robustness",
                                     description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_out(parser, DEFAULT_OUT, help=f"output folder (default <repository>/{DEFAULT_OUT});"
                " its runs/ holds the episode records a rerun resumes from")
    parser.add_argument("--agents", type=Path, default=cli.repo_path("results/agents"),
                        help="folder of the committed agents (default <repository>/"
                             "results/agents)")
    parser.add_argument("--board", type=Path, default=None,
                        help="committed board whose best agent per learned family a default "
                             f"study includes (default <repository>/{BOARD})")
    cli.add_entries(parser, None, help="comma-separated built-in or agent names (default: "
                    "experiments.robustness.grid.CONTROLLERS and the best committed agent of "
                    "each learned family)")
    cli.add_list(parser, "--knobs", list(GRID), choices=list(GRID), renamed=RENAMED,
                 help="comma-separated knobs, by the environment argument they set")
    parser.add_argument("--grid", default="",
                        help="levels replacing the default ones: knob=l1:l2:...;knob=... "
                             "(each must include the knob's nominal level)")
    cli.add_episodes(parser, EPISODES,
                     help=f"noise seeds per level of a built-in entry (default {EPISODES})")
    parser.add_argument("--episodes-per-run", type=cli.int_at_least("--episodes-per-run"),
                        default=EPISODES_PER_RUN,
                        help="noise seeds per level of each committed run of an agent "
                             f"(default {EPISODES_PER_RUN})")
    parser.add_argument("--threshold", default=THRESHOLD,
                        type=cli.finite_number("--threshold must be finite and > 0", strict=True),
                        help=f"scaled true RMSE of the summary's tolerated ranges (default "
                             f"{THRESHOLD:g})")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a study in --out made with another grid or other "
                             "entries (its figures of other knobs are removed)")
    cli.add_progress(parser)
    cli.add_execution(parser, workers=1)
    return parser


def _check_levels(parser, levels: dict[str, tuple[float, ...]]) -> None:
    """Every level must have a key of its own and make a valid environment (the env's own
    ValueError, named here)."""
    from pkm_env.task import TaskConfig

    for name, values in levels.items():
        for v in values:
            # Records and cells are keyed by level_text (6 significant digits): a level it
            # rounds would share a key with another level, or with the nominal cell.
            if float(level_text(v)) != v:
                parser.error(f"--grid: level {v!r} of {name} has more significant digits than "
                             f"the study's keys keep ({level_text(v)}); give at most 6")
            try:
                TaskConfig(**GRID[name].env_kwargs(v))
            except (TypeError, ValueError) as exc:
                parser.error(f"--grid: level {v:g} of {name} is not a valid task: {exc}")


def _board_problem(board) -> str | None:
    """What makes ``board`` unusable as a leaderboard (its ``overall`` rows: an object with
    a ``family`` string and a finite ``iqm`` each), None if nothing."""
    if not isinstance(board, dict) or not isinstance(board.get("overall"), dict):
        return "is not a leaderboard (a JSON object with an 'overall' object)"
    for name, row in board["overall"].items():
        if not isinstance(row, dict) or not isinstance(row.get("family"), str):
            return f"overall[{name!r}] is not an object with a 'family' string: {row!r}"
        iqm = row.get("iqm")
        if isinstance(iqm, bool) or not isinstance(iqm, int | float) or not math.isfinite(iqm):
            return f"overall[{name!r}] has no finite 'iqm' (got {iqm!r})"
    return None


def _read_board(parser, path: Path | None) -> dict:
    """The board a default study takes its agents from: ``--board``, else the committed one
    (``{}`` if the repository has none).  Anything else than a leaderboard is a parser
    error naming what is wrong."""
    if path is None:
        path = cli.repo_path(BOARD)
        if not path.exists():
            return {}
    try:
        board = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        parser.error(f"--board {path}: cannot read it as JSON: {exc}")
    problem = _board_problem(board)
    if problem:
        parser.error(f"--board {path}: {problem}")
    return board


def _entries(parser, args, agents: dict) -> list[str]:
    """``--entries`` checked and canonical, or the default study's (``--board``)."""
    if args.entries is None:
        return default_entries(_read_board(parser, args.board), agents)
    if args.board is not None:
        parser.error("--board picks the agents of a default study; it has no effect with "
                     "--entries")
    entries = args.entries
    for e in entries:
        if not is_builtin(e) and e not in agents:
            parser.error(f"unknown entry {e!r}; known: {', '.join([*BUILTIN, *agents])}")
    entries = [canonical(e) if is_builtin(e) else e for e in entries]
    if len(set(entries)) != len(entries):
        parser.error(f"--entries names an entry twice: {','.join(args.entries)}")
    return entries


def figure_names(knobs) -> list[str]:
    """The figure files of a study of ``knobs`` (``robustness_<knob>.png``)."""
    return [f"robustness_{name}.png" for name in knobs]


def _writable(path: Path) -> bool:
    """Whether files can be created in ``path``, or in its nearest existing ancestor when it
    does not exist yet (nothing is created to find out)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path.is_dir() and os.access(path, os.W_OK | os.X_OK)


def _check_outputs(parser, out: Path, knobs, jobs) -> None:
    """Every path the study will write — its files, ``runs/`` and every record's folder —
    must be writable before the first episode."""
    cli.check_out_folder(parser, out, [*STUDY_FILES, *figure_names(knobs)])
    runs = out / "runs"
    if runs.exists() and not runs.is_dir():
        parser.error(f"--out: {runs} (the episode records) exists and is not a directory")
    for folder in (out, runs):
        if not _writable(folder):
            parser.error(f"--out: {folder} is not writable")
    store = campaign.JsonStore(runs)
    for folder in sorted({store.path(job).parent for job in jobs}):
        while folder != runs:
            if folder.exists() and not folder.is_dir():
                parser.error(f"--out: {folder} (a folder of episode records) is a file")
            folder = folder.parent


def _previous_study(parser, out: Path, grid: dict, entries: list[str]) -> None:
    """Refuse to replace a study in ``out`` made with another grid or other entries (or one
    that cannot be read), unless ``--overwrite``; a rerun of the same study resumes."""
    present = [p.name for p in (out / n for n in (*STUDY_FILES,
                                                    *figure_names([*GRID, *RENAMED])))
               if p.exists()]
    if not present:
        return
    try:
        old = json.loads((out / "robustness.json").read_text())
        same = ({k: v["levels"] for k, v in old["knobs"].items()}
                == {k: list(v) for k, v in grid.items()}
                and sorted(old["families"]) == sorted(entries))
        why = "was made with another grid or other entries"
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError):
        same, why = False, "holds study files but no readable robustness.json"
    if not same:
        parser.error(f"--out {out} {why} ({', '.join(present)}); choose another --out, or "
                     "pass --overwrite to replace that study")


def parse(argv=None) -> dict:
    """Parse and validate every argument before any work (``SystemExit`` 2 naming the bad
    argument)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    execution = cli.execution_options(parser, args)
    cli.check_out_folder(parser, args.out, STUDY_FILES)
    if args.agents.exists() and not args.agents.is_dir():
        parser.error(f"--agents {args.agents} exists and is not a directory")
    knobs = args.knobs
    try:
        override = parse_grid(args.grid)
    except ValueError as exc:
        parser.error(str(exc))
    if set(override) - set(knobs):
        parser.error(f"--grid sets {', '.join(sorted(set(override) - set(knobs)))}, not in "
                     "--knobs")
    levels = {k: override.get(k, GRID[k].levels) for k in knobs}
    _check_levels(parser, levels)
    agents = discover_agents(args.agents)
    entries = _entries(parser, args, agents)
    used = {e: runs for e, runs in agents.items() if e in entries}
    for name, runs in used.items():
        agent_summary(name, runs)  # runs of one folder that disagree fail here
    jobs = build_jobs(entries, levels, args.episodes, used, args.episodes_per_run)
    _check_outputs(parser, args.out, knobs, jobs)
    if not args.overwrite:
        _previous_study(parser, args.out, levels, entries)
    return {"out": args.out, "agent_dir": args.agents, "entries": entries, "agents": used,
            "grid": levels, "episodes": args.episodes, "jobs": jobs,
            "episodes_per_run": args.episodes_per_run, "threshold": args.threshold,
            "progress": args.progress, "execution": execution}


def remove_stale_figures(out: Path, written) -> list[Path]:
    """Delete every ``robustness_<knob>.png`` in ``out`` that this study did not write (an
    earlier study's, of another knob, of a knob's name before 0.4, or from a run without
    matplotlib); returns them."""
    stale = [out / n for n in figure_names([*GRID, *RENAMED])
             if out / n not in set(written) and (out / n).is_file()]
    for path in stale:
        path.unlink()
    return stale


def main(argv=None) -> int:
    """Run the study; returns the exit status."""
    s = parse(argv)
    cli.announce_compilation()
    jobs = s["jobs"]
    runs_dir = s["out"] / "runs"
    for run in forget_retrained_agents(jobs, runs_dir, s["agent_dir"]):
        print(f"{run}: the run changed since its records were made; evaluating it again",
              file=sys.stderr)
    print(f"{len(jobs)} episodes: {len(s['entries'])} entries, "
          f"{sum(len(v) for v in s['grid'].values())} levels of {len(s['grid'])} knobs",
          file=sys.stderr)
    tic = time.perf_counter()
    result = campaign.run_campaign(
        jobs, functools.partial(run_job, agent_dir=str(s["agent_dir"])),
        campaign.JsonStore(runs_dir), validate_record,
        setup=functools.partial(init_worker, list(sys.path)), progress=s["progress"],
        progress_label="episodes", **s["execution"])
    try:
        result.raise_on_failure()
    except campaign.CampaignFailed as exc:
        print(exc, file=sys.stderr)
        return 1
    study = summarize_study(jobs, result.records, s["grid"], families(s["entries"], s["agents"]),
                            s["threshold"])
    study["episodes"], study["episodes_per_run"] = s["episodes"], s["episodes_per_run"]
    # The time is this invocation's: a resumed study reads most episodes back.
    study["meta"] = {**metadata(), "wall_time_s": time.perf_counter() - tic,
                     "workers": s["execution"].get("workers"), "jobs": len(jobs),
                     "episodes_run": result.ran, "episodes_read_back": result.resumed}
    md, paths = write_study(study, s["out"])
    for path in remove_stale_figures(s["out"], paths):
        print(f"removed {path}: a figure of an earlier study", file=sys.stderr)
    print(md)
    cli.report_outputs(paths)
    return 0
