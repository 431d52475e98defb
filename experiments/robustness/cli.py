"""``python -m experiments.robustness``: parse and validate the command line, then build the
jobs, run them on the campaign layer (resumable records) and write the study."""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from pathlib import Path

from experiments import campaign, cli
from experiments.leaderboard.entries import (
    BUILTIN,
    agent_summary,
    canonical,
    discover_agents,
    is_builtin,
)
from experiments.leaderboard.records import forget_retrained_agents, init_worker
from experiments.provenance import metadata
from experiments.robustness.grid import KNOBS, THRESHOLD, parse_grid
from experiments.robustness.report import write_study
from experiments.robustness.study import (
    build_jobs,
    committed_best,
    default_entries,
    families,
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
  python -m experiments.robustness --grid "mass=1:1.5:2;outliers=0:0.2"

Knobs, levels, the summary and the answers: docs/robustness.md."""

#: Where a default run writes (never the committed results/robustness).
DEFAULT_OUT = Path("results/user/robustness")
#: Noise seeds per level of a built-in entry, and per committed run of an agent.
EPISODES = 10
EPISODES_PER_RUN = 2


def _threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--threshold must be a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"--threshold must be finite and > 0, got {text}")
    return value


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
    parser.add_argument("--board", type=Path, default=cli.repo_path("results/leaderboard.json"),
                        help="committed board whose best agent per learned family a default "
                             "study includes")
    cli.add_entries(parser, None, help="comma-separated built-in or agent names (default: "
                    "experiments.robustness.grid.CONTROLLERS and the best committed agent of "
                    "each learned family)")
    cli.add_list(parser, "--knobs", list(KNOBS), choices=list(KNOBS),
                 help=f"comma-separated, of {', '.join(KNOBS)} (default: all)")
    parser.add_argument("--grid", default="",
                        help="levels replacing the default ones: knob=l1:l2:...;knob=... "
                             "(each must include the knob's nominal level)")
    cli.add_episodes(parser, EPISODES,
                     help=f"noise seeds per level of a built-in entry (default {EPISODES})")
    parser.add_argument("--episodes-per-run", type=cli.int_at_least("--episodes-per-run"),
                        default=EPISODES_PER_RUN,
                        help="noise seeds per level of each committed run of an agent "
                             f"(default {EPISODES_PER_RUN})")
    parser.add_argument("--threshold", type=_threshold, default=THRESHOLD,
                        help=f"scaled true RMSE of the summary's tolerated ranges (default "
                             f"{THRESHOLD:g})")
    cli.add_progress(parser)
    cli.add_execution(parser, workers=1)
    return parser


def _check_levels(parser, levels: dict[str, tuple[float, ...]]) -> None:
    """Every level must make a valid environment: the env's own ValueError, named here."""
    from pkm_env.task import TaskConfig

    for name, values in levels.items():
        for v in values:
            try:
                TaskConfig(**KNOBS[name].env_kwargs(v))
            except (TypeError, ValueError) as exc:
                parser.error(f"--grid: level {v:g} of {name} is not a valid task: {exc}")


def parse(argv=None) -> dict:
    """Parse and validate every argument before any work (``SystemExit`` 2 naming the bad
    argument)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    execution = cli.execution_options(parser, args)
    cli.check_out_folder(parser, args.out, ["robustness.json", "robustness.md"])
    if args.agents.exists() and not args.agents.is_dir():
        parser.error(f"--agents {args.agents} exists and is not a directory")
    knobs = args.knobs
    if not knobs:
        parser.error("--knobs is empty")
    try:
        override = parse_grid(args.grid)
    except ValueError as exc:
        parser.error(str(exc))
    if set(override) - set(knobs):
        parser.error(f"--grid sets {', '.join(sorted(set(override) - set(knobs)))}, not in "
                     "--knobs")
    levels = {k: override.get(k, KNOBS[k].levels) for k in knobs}
    _check_levels(parser, levels)
    agents = discover_agents(args.agents)
    if args.entries is None:
        entries = default_entries(committed_best(args.board), agents)
    else:
        entries = args.entries
        if not entries:
            parser.error("--entries is empty")
        for e in entries:
            if not is_builtin(e) and e not in agents:
                parser.error(f"unknown entry {e!r}; known: {', '.join([*BUILTIN, *agents])}")
        entries = [canonical(e) if is_builtin(e) else e for e in entries]
        if len(set(entries)) != len(entries):
            parser.error(f"--entries names an entry twice: {','.join(args.entries)}")
    used = {e: runs for e, runs in agents.items() if e in entries}
    for name, runs in used.items():
        agent_summary(name, runs)  # runs of one folder that disagree fail here
    return {"out": args.out, "agent_dir": args.agents, "entries": entries, "agents": used,
            "grid": levels, "episodes": args.episodes,
            "episodes_per_run": args.episodes_per_run, "threshold": args.threshold,
            "progress": args.progress, "execution": execution}


def main(argv=None) -> int:
    """Run the study; returns the exit status."""
    s = parse(argv)
    cli.announce_compilation()
    jobs = build_jobs(s["entries"], s["grid"], s["episodes"], s["agents"],
                      s["episodes_per_run"])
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
    print(md)
    cli.report_outputs(paths)
    return 0
