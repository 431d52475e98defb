"""Learning curves of the committed agents: ``python -m experiments.learning_curves``.

    python -m experiments.learning_curves                         # -> results/user/learning_curves
    python -m experiments.learning_curves --out results/agents    # the committed figures

Every run directory under ``--agents`` (:func:`experiments.leaderboard.discover_agents`) holds
``learning_curve.csv``: the periodic deterministic evaluation :mod:`experiments.train` makes
on the paper reference (``PKMTrack-v0``, evaluation seeds 900 000+).  Per algorithm, this
plots the **mean over training seeds** of the true RMSE (mean of the three axes' RMSEs, in
mm, mm and mrad, the unit the training logs use) against environment steps, with a 95 %
bootstrap interval over the seeds (the runs are the resampling unit, as in
:func:`experiments.stats.stratified_bootstrap`).  Horizontal lines give, on the same metric
from the leaderboard's ``paper`` track (``--board``), the reference MPC, the paper's Exp. 1
MPC (positional, point estimate) with 1.5× of it (the issue-10 target for pure learners) and
the best classical controller.

Outputs (written together, atomically): ``<algo>.png`` per algorithm and ``learning_curves.png``
with all algorithms, plus ``learning_curves.json`` with the plotted numbers.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from controllers import registry
from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic
from experiments.leaderboard import AGENT_NAMES, REFERENCE, discover_agents, family, find_entry
from experiments.stats import stratified_bootstrap

#: The paper's Exp. 1 configuration (positional MPC, point estimate) on the leaderboard.
EXP1 = "mpc-positional-set-point"
#: Pure learners should come within this factor of Exp. 1 (issue 10's target).
TARGET_FACTOR = 1.5
#: Curve columns read from ``learning_curve.csv``.
STEPS, RMSE = "timesteps", "rmse_true_scaled"
#: The column of runs trained before the scaled metric (the mean of mm, mm and mrad): read
#: only when a run lacks ``RMSE``, until every committed run has been retrained.
LEGACY_RMSE = "mean_rmse_true_mm"


def read_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(timesteps, mean true RMSE)`` of one run's ``learning_curve.csv``.

    Raises ``ValueError`` naming the file when it is unreadable, lacks a column, is empty or
    holds a non-finite or negative value.
    """
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it: {exc}") from exc
    if not rows:
        raise ValueError(f"{path}: no evaluation rows")
    column = RMSE if RMSE in rows[0] else LEGACY_RMSE
    missing = {STEPS, column} - set(rows[0])
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
    try:
        steps = np.array([int(float(r[STEPS])) for r in rows])
        rmse = np.array([float(r[column]) for r in rows])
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
    """Label -> mean true RMSE (mm, mm, mrad averaged, as in the curves) on the ``paper``
    track of a leaderboard: the reference MPC, Exp. 1, 1.5× Exp. 1 and the best classical
    controller, each labelled with its name on the board (a board written before the naming
    grammar of :mod:`controllers.registry` has the old names).  Raises ``ValueError`` if the
    board lacks one of them."""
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
        return float(np.mean(paper[named(name)]["rmse_true_mm"]))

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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for k, (algo, c) in enumerate(curves.items()):
        n = len(c["per_run"])
        ax.plot(c["timesteps"], c["mean"], color=f"C{k}", lw=1.6,
                label=f"{AGENT_NAMES.get(algo, algo)} (mean of {n} seeds, 95 % CI)")
        ax.fill_between(c["timesteps"], c["ci_low"], c["ci_high"], color=f"C{k}", alpha=0.2)
    for style, (label, y) in zip(_LINE_STYLES, lines.items(), strict=False):
        ax.axhline(y, color="k", ls=style, lw=0.9, label=f"{label}: {y:.3f}")
    ax.set_xscale("log")  # off-policy budgets (3e5) and PPO's (2e6) on one axis
    ax.set_yscale("log")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("true RMSE, mean of x, y, φ [mm, mm, mrad]")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


def build(agent_dir: Path, board: dict) -> tuple[dict, dict]:
    """``(curves by algorithm, reference lines)`` for :func:`write`."""
    found = discover_agents(agent_dir)
    if not found:
        raise ValueError(f"no agent runs under {agent_dir}")
    curves = {algo: aggregate([read_curve(run / "learning_curve.csv") for run in runs])
              for algo, runs in found.items()}
    for algo, runs in found.items():
        curves[algo]["runs"] = [str(r.relative_to(agent_dir)) for r in runs]
    return curves, reference_lines(board)


def write(curves: dict, lines: dict, out: Path) -> list[Path]:
    """Write ``<algo>.png``, ``learning_curves.png`` and ``learning_curves.json`` to ``out``."""
    import matplotlib.pyplot as plt

    names = [f"{algo}.png" for algo in curves] + ["learning_curves.png", "learning_curves.json"]
    targets = [out / n for n in names]
    with atomic_outputs(*targets) as temps:
        figures = [(_figure({a: c}, lines, f"{AGENT_NAMES.get(a, a)}: learning curve on the "
                            "paper reference"), t)
                   for (a, c), t in zip(curves.items(), temps, strict=False)]
        figures.append((_figure(curves, lines, "Learning curves on the paper reference"),
                        temps[len(curves)]))
        for fig, tmp in figures:
            try:
                save_figure_atomic(fig, tmp, format="png", dpi=100)
            finally:
                plt.close(fig)
        write_json_atomic(temps[-1], {"curves": curves, "reference_lines": lines})
    return targets


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=Path, default=Path("results/agents"),
                        help="agent folder (default results/agents)")
    parser.add_argument("--board", type=Path, default=Path("results/leaderboard.json"),
                        help="leaderboard JSON for the reference lines")
    parser.add_argument("--out", type=Path, default=Path("results/user/learning_curves"),
                        help="output folder (default results/user/learning_curves)")
    args = parser.parse_args(argv)
    import json

    try:
        board = json.loads(args.board.read_text())
    except (OSError, ValueError) as exc:
        print(f"error: --board {args.board}: {exc}", file=sys.stderr)
        return 2
    try:
        curves, lines = build(args.agents, board)
        paths = write(curves, lines, args.out)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for algo, c in curves.items():
        final = c["mean"][-1]
        print(f"{algo:9s} {len(c['per_run'])} runs, final mean true RMSE {final:.3f} "
              f"[{c['ci_low'][-1]:.3f}, {c['ci_high'][-1]:.3f}] at {c['timesteps'][-1]} steps")
    for label, y in lines.items():
        print(f"{label}: {y:.3f}")
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
