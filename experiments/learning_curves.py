"""Learning curves of the committed agents: ``python -m experiments.learning_curves``.

    python -m experiments.learning_curves                         # -> results/user/learning_curves
    python -m experiments.learning_curves --out results/agents    # the committed figures

Every run directory under ``--agents`` — the folders the leaderboard ranks, whatever their
names (:func:`experiments.leaderboard.discover_agents`) — holds ``learning_curve.csv``: the
periodic deterministic evaluation :mod:`experiments.train` makes on the paper reference
(``PKMTrack-v1``, evaluation seeds 900 000+).  Per folder, this plots the **mean over
training seeds** of the scaled true RMSE over the whole episode (the mean over the axes of
RMSE / error_scale, column ``rmse_true_scaled``: what the runs logged while they trained;
the board's headline since 0.3, the tracking phase, would need the runs' checkpoints, which
are not kept), against environment steps, with a 95 %
bootstrap interval over the seeds (the runs are the resampling unit, as on the board).
Horizontal lines give the same whole-episode metric on the leaderboard's ``paper`` track
(``--board``):
the reference MPC, the paper's Exp. 1 MPC (positional, point estimate) with 1.5× of it (the
target for pure learners) and the best classical controller.

Runs trained before the scaled metric log only ``mean_rmse_true_mm``, the mean of mm, mm and
mrad: not comparable, so they are *legacy* runs, left out with a warning on stderr (and
listed in the JSON) until they are retrained; a folder of legacy runs only has no curve.

Outputs (written together, atomically): ``<folder>.png`` per agent folder and
``learning_curves.png`` with all of them, plus ``learning_curves.json`` with the plotted
numbers.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from controllers import registry
from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic
from experiments.leaderboard import (
    REFERENCE,
    agent_summary,
    discover_agents,
    family,
    find_entry,
)
from experiments.stats import stratified_bootstrap

#: The paper's Exp. 1 configuration (positional MPC, point estimate) on the leaderboard.
EXP1 = "mpc-positional-set-point"
#: Pure learners should come within this factor of Exp. 1.
TARGET_FACTOR = 1.5
#: Curve columns read from ``learning_curve.csv``: the board's scaled true RMSE.
STEPS, RMSE = "timesteps", "rmse_true_scaled"
#: The column of runs trained before the scaled metric (the mean of mm, mm and mrad): such a
#: run is a legacy run, never plotted beside the scaled ones.
LEGACY_RMSE = "mean_rmse_true_mm"
#: The combined figure and the JSON (an agent folder may not take these names).
COMBINED = "learning_curves"
#: The y axis of every figure (the training evaluations log the whole-episode RMSE: the
#: board's tracking-phase headline is not in the runs' logs).
Y_LABEL = "scaled true RMSE (whole episode): mean over x, y, φ of RMSE / error_scale"


class LegacyCurve(ValueError):
    """A ``learning_curve.csv`` that logs only :data:`LEGACY_RMSE` (not comparable)."""


def read_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(timesteps, scaled true RMSE)`` of one run's ``learning_curve.csv``.

    Raises :class:`LegacyCurve` for a run that logs only :data:`LEGACY_RMSE`, and
    ``ValueError`` naming the file when it is unreadable, lacks a column, is empty or holds
    a non-finite or negative value.
    """
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it: {exc}") from exc
    if not rows:
        raise ValueError(f"{path}: no evaluation rows")
    if RMSE not in rows[0] and LEGACY_RMSE in rows[0]:
        raise LegacyCurve(f"{path}: a legacy run: it logs {LEGACY_RMSE} (a mean of mm, mm and "
                          f"mrad), not {RMSE}; retrain it to plot it")
    missing = {STEPS, RMSE} - set(rows[0])
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
    try:
        steps = np.array([int(float(r[STEPS])) for r in rows])
        rmse = np.array([float(r[RMSE]) for r in rows])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a number: {exc}") from exc
    if not np.all(np.isfinite(rmse)) or np.any(rmse < 0) or np.any(np.diff(steps) <= 0):
        raise ValueError(f"{path}: RMSEs must be finite and >= 0, steps increasing")
    return steps, rmse


def aggregate(curves: list[tuple[np.ndarray, np.ndarray]], seed: int = 0) -> dict:
    """Mean and 95 % bootstrap interval over runs at the steps every run evaluated.

    Returns ``{"timesteps", "mean", "ci_low", "ci_high", "per_run"}`` (lists; ``per_run`` is
    runs × steps).  Raises ``ValueError`` if the runs share no evaluation step.
    """
    common = sorted(set.intersection(*(set(s.tolist()) for s, _ in curves)))
    if not common:
        raise ValueError("the runs share no evaluation step")
    per_run = np.array([[dict(zip(s.tolist(), r.tolist(), strict=True))[t] for t in common]
                        for s, r in curves])
    lo, hi = zip(*(stratified_bootstrap(per_run[:, j], seed=seed) for j in range(len(common))),
                 strict=True)
    return {"timesteps": common, "mean": per_run.mean(axis=0).tolist(),
            "ci_low": list(lo), "ci_high": list(hi), "per_run": per_run.tolist()}


def reference_lines(board: dict) -> dict[str, float]:
    """Label -> scaled true RMSE (``rmse_true_scaled``, the curves' metric) on the ``paper``
    track of a leaderboard: the reference MPC, Exp. 1, 1.5× Exp. 1 and the best classical
    controller, each labelled with its name on the board (a board written before the naming
    grammar of :mod:`controllers.registry` has the old names).  Raises ``ValueError`` if the
    board lacks one of them or their scaled RMSE."""
    try:
        paper = board["tracks"]["paper"]
    except (KeyError, TypeError) as exc:
        raise ValueError("the leaderboard has no 'paper' track") from exc

    def named(name):
        found = find_entry(paper, name)
        if found is None:
            old = "".join(f" or {a!r}" for a in registry.spec(name).aliases)
            raise ValueError(f"the leaderboard's paper track has no entry {name!r}{old}")
        return found

    def value(name):
        summary = paper[named(name)]
        if RMSE not in summary:
            raise ValueError(f"the leaderboard's paper track has no {RMSE} for {name!r}")
        return float(summary[RMSE])

    classical = [n for n in paper if family(n) == "classical"]
    if not classical:
        raise ValueError("the leaderboard's paper track has no classical controller")
    best = min(classical, key=value)
    return {f"reference MPC ({named(REFERENCE)})": value(REFERENCE),
            f"Exp. 1 MPC ({named(EXP1)})": value(EXP1),
            f"{TARGET_FACTOR:g}× Exp. 1 (target)": TARGET_FACTOR * value(EXP1),
            f"best classical ({best})": value(best)}


_LINE_STYLES = ("-", "--", ":", "-.")


def _figure(curves: dict[str, dict], lines: dict[str, float], title: str):
    """One figure: a line with its interval per agent folder, the reference lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2 + 0.16 * (len(curves) + len(lines))))
    for k, (name, c) in enumerate(curves.items()):
        n = len(c["per_run"])
        ax.plot(c["timesteps"], c["mean"], color=f"C{k}", lw=1.6,
                label=f"{name}, {c['family']} (mean of {n} seeds, 95 % CI)")
        ax.fill_between(c["timesteps"], c["ci_low"], c["ci_high"], color=f"C{k}", alpha=0.2)
    for style, (label, y) in zip(_LINE_STYLES, lines.items(), strict=False):
        ax.axhline(y, color="k", ls=style, lw=0.9, label=f"{label}: {y:.4f}")
    ax.set_xscale("log")  # off-policy budgets (3e5) and PPO's (2e6) on one axis
    ax.set_yscale("log")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(Y_LABEL, fontsize=8)
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    # Below the axes, never over a curve (the curves span the whole plot).
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2,
              frameon=False)
    fig.tight_layout()
    return fig


def _folder_curves(name: str, runs: list[Path], agent_dir: Path,
                   legacy: list[str]) -> dict | None:
    """The aggregate curve of one agent folder over its runs that log :data:`RMSE`; appends
    its legacy runs to ``legacy`` (with a warning on stderr).  None if every run is legacy."""
    curves, used = [], []
    for run in runs:
        label = str(run.relative_to(agent_dir))
        try:
            curves.append(read_curve(run / "learning_curve.csv"))
        except LegacyCurve as exc:
            print(f"warning: skipping {exc}", file=sys.stderr)
            legacy.append(label)
            continue
        used.append(label)
    if not curves:
        return None
    return {**aggregate(curves), "runs": used, "family": agent_summary(name, runs)["family"]}


def build(agent_dir: Path, board: dict) -> tuple[dict, dict, list[str]]:
    """``(curves by agent folder, reference lines, legacy runs)`` for :func:`write`: the
    folders of :func:`~experiments.leaderboard.discover_agents`, each over its runs that log
    the scaled RMSE; the legacy runs are left out (warned on stderr).  Raises ``ValueError``
    if there is no run, or no run but legacy ones."""
    found = discover_agents(agent_dir)
    if not found:
        raise ValueError(f"no agent runs under {agent_dir}")
    if COMBINED in found:
        raise ValueError(f"agent folder {agent_dir / COMBINED}: the name of the combined "
                         "figure; rename the folder")
    legacy: list[str] = []
    curves = {}
    for name, runs in found.items():
        curve = _folder_curves(name, runs, agent_dir, legacy)
        if curve is not None:
            curves[name] = curve
    if not curves:
        raise ValueError(f"no agent run under {agent_dir} logs {RMSE}: only legacy runs "
                         f"({LEGACY_RMSE}, not comparable), e.g. {legacy[0]}; retrain them")
    return curves, reference_lines(board), legacy


def write(curves: dict, lines: dict, out: Path, legacy: list[str] = (),
          progress: bool = False) -> list[Path]:
    """Write ``<folder>.png``, ``learning_curves.png`` and ``learning_curves.json`` (with the
    legacy runs left out) to ``out``; ``progress``: a bar over the figures on stderr."""
    import matplotlib.pyplot as plt

    from experiments.evaluation import progress_bar

    names = [f"{name}.png" for name in curves] + [f"{COMBINED}.png", f"{COMBINED}.json"]
    targets = [out / n for n in names]
    with atomic_outputs(*targets) as temps:
        figures = [(({a: c}, f"{a}: learning curve on the paper reference"), t)
                   for (a, c), t in zip(curves.items(), temps, strict=False)]
        figures.append(((curves, "Learning curves on the paper reference"),
                        temps[len(curves)]))
        bar = progress_bar(len(figures), "figures", progress)
        try:
            for (shown, title), tmp in figures:
                fig = _figure(shown, lines, title)
                try:
                    save_figure_atomic(fig, tmp, format="png", dpi=100)
                finally:
                    plt.close(fig)
                bar.update(1)
        finally:
            bar.close()
        write_json_atomic(temps[-1], {"metric": RMSE, "curves": curves,
                                      "reference_lines": lines, "legacy_runs": list(legacy)})
    return targets


def main(argv=None) -> int:
    from experiments import cli

    parser = argparse.ArgumentParser(prog="python -m experiments.learning_curves",
                                     description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=Path, default=cli.repo_path("results/agents"),
                        help="agent folder (default <repository>/results/agents)")
    parser.add_argument("--board", type=Path, default=cli.repo_path("results/leaderboard.json"),
                        help="leaderboard JSON for the reference lines (default "
                             "<repository>/results/leaderboard.json)")
    cli.add_out(parser, "results/user/learning_curves")
    cli.add_progress(parser)
    args = parser.parse_args(argv)
    cli.check_out_folder(parser, args.out, [f"{COMBINED}.png", f"{COMBINED}.json"])
    import json

    try:
        board = json.loads(args.board.read_text())
    except (OSError, ValueError) as exc:
        print(f"error: --board {args.board}: {exc}", file=sys.stderr)
        return 2
    try:
        curves, lines, legacy = build(args.agents, board)
        paths = write(curves, lines, args.out, legacy, progress=args.progress)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name, c in curves.items():
        final = c["mean"][-1]
        print(f"{name:14s} {len(c['per_run'])} runs, final mean scaled true RMSE {final:.4f} "
              f"[{c['ci_low'][-1]:.4f}, {c['ci_high'][-1]:.4f}] at {c['timesteps'][-1]} steps")
    for label, y in lines.items():
        print(f"{label}: {y:.4f}")
    if legacy:
        print(f"left out {len(legacy)} legacy run(s) without {RMSE}: {', '.join(legacy)}",
              file=sys.stderr)
    cli.report_outputs(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
