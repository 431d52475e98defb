"""Figures 3–8 of the paper, reproduced: ``python -m experiments.figures``.

* Figures 3, 4, 6, 7 — time histories of the control errors ``w - y`` (true and measured)
  and of the drive torques for Exp. 1–4 (one noise seed).
* Figures 5 and 8 — ``||c_z||`` (eq. 37) over the candidate points of the set estimate
  (the 2^6 box corners and the centre) at t = 1 … 6 s for Exp. 2 and Exp. 4, the chosen
  minimum marked with a filled blue circle and the exact box minimum (BVLS) as a line.

PNGs are written with matplotlib's Agg backend to ``--out`` (default
``results/user/figures``; ``--out results/figures`` regenerates the committed ones), all of
them renamed into place only once every figure is complete.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import gymnasium as gym
import numpy as np

from experiments.evaluation import run_episode
from experiments.io import atomic_outputs
from experiments.table1 import EXPERIMENTS, env_kwargs, make_policy

__all__ = ["history_figure", "cost_figure", "HISTORY_FIGURES", "COST_FIGURES", "main"]

HISTORY_FIGURES = {"Exp.1": 3, "Exp.2": 4, "Exp.3": 6, "Exp.4": 7}
COST_FIGURES = {"Exp.2": 5, "Exp.4": 8}
COST_TIMES = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
_AXES = ("x [mm]", "y [mm]", "φ [mrad]")


def _rollout(name: str, seed: int):
    """One episode of experiment ``name`` by :func:`experiments.evaluation.run_episode`, with
    the cost over the candidate points recorded at :data:`COST_TIMES`."""
    env = gym.make("PKMTrack-v1", **env_kwargs())
    policy = make_policy(env, name)
    Ts = policy.model.Ts
    snapshot_steps = {int(round(t / Ts)) for t in COST_TIMES}
    snapshots = {}

    def snapshot(step, diag):
        if step in snapshot_steps:
            corners = np.array(list(itertools.product(*zip(diag.lower, diag.upper,
                                                            strict=True))))
            candidates = np.vstack([0.5 * (diag.lower + diag.upper), corners])
            best = diag.problem.optimal_point(diag.lower, diag.upper)
            snapshots[step * Ts] = (
                np.sqrt(diag.problem.cost(candidates)),
                np.sqrt(diag.cost),
                np.sqrt(diag.problem.cost(best)),
            )

    record = run_episode(env, policy, seed, callback=snapshot)
    env.close()
    t = np.arange(1, len(record.reward) + 1) * Ts
    # The figures plot w - y: the record holds y - w.
    return t, -record.true_error, -record.measured_error, record.torque, snapshots


def _path(out: Path, name: str, number: int, kind: str = "") -> Path:
    return out / f"figure{number}_{name.replace('.', '').lower()}{kind}.png"


def history_figure(name: str, number: int, data, out: Path) -> Path:
    """Figure 3, 4, 6 or 7 of experiment ``name`` as a PNG in the directory ``out``."""
    path = _path(out, name, number)
    _save(_history(name, number, data), path)
    return path


def cost_figure(name: str, number: int, data, out: Path) -> Path:
    """Figure 5 or 8 of experiment ``name`` as a PNG in the directory ``out``."""
    path = _path(out, name, number, "_cost")
    _save(_cost(name, number, data), path)
    return path


def _history(name: str, number: int, data):
    import matplotlib.pyplot as plt

    t, true_err, meas_err, torque, _ = data
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for i, ax in enumerate(axes[:3]):
        ax.plot(t, 1e3 * meas_err[:, i], color="0.75", lw=0.6, label="w - y measured")
        ax.plot(t, 1e3 * true_err[:, i], color="C0", lw=1.0, label="w - y true")
        ax.set_ylabel(_AXES[i])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    for j in range(torque.shape[1]):
        axes[3].plot(t, torque[:, j], lw=0.8, label=f"u{j + 1}")
    axes[3].set_ylabel("torque [N·m]")
    axes[3].set_xlabel("t [s]")
    axes[3].legend(loc="upper right", fontsize=8, ncol=4)
    axes[3].grid(alpha=0.3)
    algorithm, estimate, selection, form = EXPERIMENTS[name]
    form = f", {form or 'default'} form" if algorithm == "incremental" else ""
    fig.suptitle(f"Figure {number}: control errors and actions ({name}: {algorithm}{form}, "
                 f"{estimate}{'' if selection is None else ' / ' + selection})")
    fig.tight_layout()
    return fig


def _cost(name: str, number: int, data):
    import matplotlib.pyplot as plt

    snapshots = data[4]
    fig, axes = plt.subplots(2, 3, figsize=(10, 6))
    for ax, (time, (costs, chosen, optimum)) in zip(axes.ravel(), sorted(snapshots.items()),
                                                     strict=False):
        ax.plot(np.arange(len(costs)), costs, "o", ms=3, mfc="none", color="0.4",
                label="candidates (0 = centre)")
        k = int(np.argmin(costs))
        ax.plot(k, chosen, "o", ms=7, color="C0", label="chosen minimum")
        ax.axhline(optimum, color="C3", lw=0.8, ls="--", label="box minimum (BVLS)")
        ax.set_title(f"t = {time:.0f} s")
        ax.set_xlabel("candidate point")
        ax.set_ylabel("‖c_z‖")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Figure {number}: cost over the set estimate ({name})")
    fig.tight_layout()
    return fig


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path, dpi=110, format="png")
    finally:
        plt.close(fig)


def main(argv=None) -> int:
    from experiments import cli

    parser = argparse.ArgumentParser(prog="python -m experiments.figures",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=cli.int_at_least("--seed", 0), default=0,
                        help="noise seed of the runs")
    cli.add_out(parser, "results/user/figures")
    cli.add_progress(parser)
    args = parser.parse_args(argv)
    cli.check_out_folder(parser, args.out)
    import matplotlib

    from experiments.evaluation import progress_bar

    matplotlib.use("Agg")
    figures = []  # (experiment, figure number, drawing, file name suffix)
    for name, number in HISTORY_FIGURES.items():
        figures.append((name, number, _history, ""))
        if name in COST_FIGURES:
            figures.append((name, COST_FIGURES[name], _cost, "_cost"))
    paths = [_path(args.out, name, number, kind) for name, number, _, kind in figures]
    cli.announce_compilation()
    bar = progress_bar(len(figures), "figures", args.progress)
    # A failure half-way leaves the previous figures untouched.
    try:
        with atomic_outputs(*paths) as temps:
            data = {}
            for (name, number, draw, _), tmp in zip(figures, temps, strict=True):
                if name not in data:
                    data[name] = _rollout(name, args.seed)
                _save(draw(name, number, data[name]), tmp)
                bar.update(1)
    finally:
        bar.close()
    cli.report_outputs(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
