"""Where a score comes from: the true error against time.  ``python -m experiments.error_time``.

    python -m experiments.error_time                        # -> results/user/error_time
    python -m experiments.error_time --out results/figures  # the committed figure

Per track of the leaderboard and per entry, the scaled true error norm of every step —
``sqrt(mean_i (e_i / error_scale_i)^2)``, the per-step quantity whose RMS over time is the
board's scaled RMSE up to the order of the means — over the board's evaluation seeds: its
median and 10-90 % band against time on a log scale, with the settling window
(:data:`experiments.evaluation.SETTLING_STEPS`) marked.  The default entries are the oracle
(the floor), the reference, the best other MPC and the best learned entry of the committed
board (``--board``, by the overall IQM), and the paper's Exp. 1.  An agent's episodes go
round its training runs (seed ``k`` uses run ``k mod runs``).

It also tabulates, per entry and track, the median settling step for several band widths
(``json["settling"]``): the data behind :data:`~experiments.evaluation.SETTLING_BAND`.

Outputs, written together atomically: ``error_time.png`` and ``error_time.json``; the
episodes are kept under ``<out>/error_time_runs/`` (one JSON file each) so that a rerun
resumes.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

from experiments import campaign, cli
from experiments.episodes import EpisodeJob
from experiments.evaluation import SETTLING_STEPS, error_norm, run_episode
from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic
from experiments.leaderboard.entries import (
    EPISODES,
    REFERENCE,
    TRACKS,
    discover_agents,
    family_of,
    is_oracle,
    make_policy,
)
from experiments.leaderboard.records import board_job, init_worker
from experiments.leaderboard.summary import ERROR_SCALE, FLOOR, SCHEMA
from experiments.provenance import metadata

__all__ = ["default_entries", "error_series", "summarize_series", "main"]

#: The paper's Exp. 1 (positional MPC, point estimate).
EXP1 = "mpc-positional-set-point"
#: Bands on the scaled error norm tabulated for the settling-band choice
#: (``json["settling"]``; the board's is :data:`~experiments.evaluation.SETTLING_BAND`).
BANDS = (0.05, 0.1, 0.2)
#: The learned families (an agent's family from its runs' metadata).
LEARNED = ("model-free RL", "RL with memory", "RL with estimator", "residual RL")


def default_entries(board: dict, agents: dict[str, list[Path]]) -> list[str]:
    """The oracle, the reference, the best other MPC and the best learned entry of the
    committed ``board`` (by its overall IQM; left out where the board has none), Exp. 1."""
    overall = board.get("overall") or {}
    by_score = sorted(overall, key=lambda e: -overall[e]["iqm"])
    best_mpc = next((e for e in by_score if overall[e].get("family") == "MPC"
                     and e not in (REFERENCE, EXP1)), None)
    best_learned = next((e for e in by_score if overall[e].get("family") in LEARNED
                         and e in agents), None)
    return [e for e in (FLOOR, REFERENCE, best_mpc, best_learned, EXP1) if e is not None]


def error_series(job: EpisodeJob, agent_dir: str) -> dict:
    """One episode (in a worker): its per-step true error (T, 3) [m, m, rad]."""
    import gymnasium as gym

    import pkm_env  # noqa: F401  (registers the environments)

    env_id, kwargs, _ = TRACKS[job.cell]
    with gym.make(env_id, **kwargs) as env:
        policy = make_policy(job, env, Path(agent_dir))
        rec = run_episode(env, policy, seed=job.seed, true_state=is_oracle(job.entry))
    return {"job": job.key, "true_error": rec.true_error.tolist(),
            "failed": rec.termination != "", "steps": rec.steps}


def _validate(job: EpisodeJob, record) -> None:
    err = np.asarray(record.get("true_error") if isinstance(record, dict) else None,
                     dtype=float)
    if record.get("job") != job.key or err.ndim != 2 or err.shape[1] != 3 or not len(err) \
            or not np.all(np.isfinite(err)):
        raise ValueError(f"not an error series of {job.key}")


def _settling_step(norm: np.ndarray, band: float, failed: bool) -> float:
    """The first step after which ``norm`` stays within ``band``; inf if never (or failed)."""
    outside = np.flatnonzero(norm > band)
    last = int(outside[-1]) + 1 if len(outside) else 0
    return np.inf if failed or last == len(norm) else float(last)


def summarize_series(records: list[dict]) -> dict:
    """Median and 10/90 % quantiles per step of the scaled error norm (an episode that ended
    early is left out of the steps it did not run), the median settling step per band."""
    steps = max(r["steps"] for r in records)
    norms = np.full((len(records), steps), np.nan)
    per_episode = [error_norm(r["true_error"], ERROR_SCALE) for r in records]
    for k, norm in enumerate(per_episode):
        norms[k, :len(norm)] = norm
    q10, q50, q90 = np.nanquantile(norms, [0.1, 0.5, 0.9], axis=0)
    settling = {}
    for band in BANDS:
        med = float(np.median([_settling_step(n, band, r["failed"])
                               for n, r in zip(per_episode, records, strict=True)]))
        settling[f"{band:g}"] = med if np.isfinite(med) else None
    return {"median": q50.tolist(), "q10": q10.tolist(), "q90": q90.tolist(),
            "episodes": len(records), "failed": int(sum(r["failed"] for r in records)),
            "settling_step": settling}


def plot(series: dict, tracks: list[str], families: dict[str, str]):
    """One panel per track: median and 10-90 % band per entry (labelled with its family),
    log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tracks), figsize=(5.2 * len(tracks), 4.2), squeeze=False,
                             sharey=True)
    entries = list(next(iter(series.values())))
    colours = {e: f"C{k}" for k, e in enumerate(entries)}
    for ax, track in zip(axes[0], tracks, strict=True):
        for entry, s in series[track].items():
            t = np.arange(1, len(s["median"]) + 1)
            ax.fill_between(t, s["q10"], s["q90"], color=colours[entry], alpha=0.15,
                            linewidth=0)
            ax.plot(t, s["median"], color=colours[entry], linewidth=1.2,
                    label=f"{entry} ({families[entry]})")
        ax.axvspan(1, SETTLING_STEPS, color="0.85", zorder=0)
        ax.text(SETTLING_STEPS / 2, 0.97, "transient", transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize=8, color="0.35")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("step (10 ms)")
        ax.set_title(f"track {track}")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("scaled true error norm (median, 10-90 %)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0.5 / fig.get_figheight(), 1, 1))
    return fig


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m experiments.error_time",
                                     description=__doc__.split("\n\n")[0])
    cli.add_entries(parser, None, help="comma-separated entries (default: the oracle, the "
                    "reference, the best other MPC and learner of --board, Exp. 1)")
    cli.add_tracks(parser)
    cli.add_episodes(parser, EPISODES)
    parser.add_argument("--board", type=cli.repo_path, default=cli.repo_path(
        "results/leaderboard.json"), help="the committed board the default entries come from")
    parser.add_argument("--agents", type=cli.repo_path, default=cli.repo_path("results/agents"),
                        help="the agents' folder (default results/agents)")
    cli.add_out(parser, "results/user/error_time")
    cli.add_progress(parser)
    cli.add_execution(parser, workers=1)
    args = parser.parse_args(argv)
    args.execution = cli.execution_options(parser, args)
    cli.check_out_folder(parser, args.out, ("error_time.png", "error_time.json"))
    return args


def _board(path: Path) -> dict:
    try:
        board = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return board if isinstance(board, dict) and board.get("schema") == SCHEMA else {}


def main(argv=None) -> int:
    args = parse(argv)
    agents = discover_agents(args.agents) if args.agents.is_dir() else {}
    entries = args.entries or default_entries(_board(args.board), agents)
    jobs = []
    for track in args.tracks:
        seed0 = TRACKS[track][2]
        for entry in entries:
            runs = agents.get(entry)
            jobs += [board_job(entry, runs[k % len(runs)].name if runs else "", track,
                               seed0 + k) for k in range(args.episodes)]
    cli.announce_compilation()
    result = campaign.run_campaign(
        jobs, functools.partial(error_series, agent_dir=str(args.agents)),
        campaign.JsonStore(args.out / "error_time_runs"), _validate,
        setup=functools.partial(init_worker, list(sys.path)), progress=args.progress,
        progress_label="episodes", **args.execution)
    result.raise_on_failure()
    series = {t: {e: summarize_series([result.records[j.key] for j in jobs
                                       if j.cell == t and j.entry == e]) for e in entries}
              for t in args.tracks}
    families = {e: family_of(e, agents) for e in entries}
    data = {"meta": metadata(), "settling_steps": SETTLING_STEPS,
            "error_scale": list(ERROR_SCALE), "entries": entries, "families": families,
            "series": series,
            "settling": {t: {e: s["settling_step"] for e, s in rows.items()}
                         for t, rows in series.items()}}
    fig = plot(series, args.tracks, families)
    paths = [args.out / "error_time.png", args.out / "error_time.json"]
    with atomic_outputs(*paths) as temps:
        save_figure_atomic(fig, temps[0], format="png", dpi=110)
        write_json_atomic(temps[1], data)
    print(json.dumps(data["settling"], indent=1))
    cli.report_outputs(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
