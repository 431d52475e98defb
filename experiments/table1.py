"""Table 1 of the paper (Exp. 1–4), reproduced on ``PKMTrack-v0`` and set beside the paper.

``python -m experiments.table1`` runs every experiment over ``--seeds`` noise seeds (default
20) on the ``paper`` reference with the paper's settings (section 5.1: rho = 1e-6,
r = 1e-3, N = 10, Q_yw = I, Q_u = 1e-2 I, Q_du = 2.5e-5 I) and a torque limit high enough
never to act, prints the table with the paper's twelve RMSE values and the ratios, checks
the paper's claims (PASS/FAIL lines), and writes ``results/table1.json`` and
``results/table1.md``.  Exp. 2* and 4* use the exact (``optimal``) point selection.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401  (registers the environments)
from controllers.mpc import MPCWeights
from controllers.policies import MPCPolicy
from experiments.evaluation import (
    episode_metrics,
    progress_bar,
    run_episode,
    write_json_atomic,
)
from pkm_env.robot import RobotParams

#: The experiments: (algorithm, estimate, selection).  Exp. 2 and 4 use the paper's
#: "properly selected points": the 2^6 box corners and the centre.
EXPERIMENTS = {
    "Exp.1": ("positional", "point", None),
    "Exp.2": ("positional", "set", "vertices"),
    "Exp.3": ("incremental", "point", None),
    "Exp.4": ("incremental", "set", "vertices"),
    "Exp.2*": ("positional", "set", "optimal"),
    "Exp.4*": ("incremental", "set", "optimal"),
}

#: Table 1 of the paper: RMSE_i (eq. 40) of x, y, phi [m, m, rad].
PAPER_RMSE = {
    "Exp.1": [0.694e-3, 0.705e-3, 0.705e-3],
    "Exp.2": [0.694e-3, 0.721e-3, 0.731e-3],
    "Exp.3": [0.622e-3, 0.633e-3, 0.669e-3],
    "Exp.4": [0.626e-3, 0.644e-3, 0.678e-3],
}

#: "High enough not to act": far above any torque the MPC asks for in these runs [N·m].
UNCONSTRAINED_TORQUE = 1.0e4

#: Section 5.1 of the paper.
PAPER_SETTINGS = {"rho": 1e-6, "r": 1e-3, "N": 10}


def env_kwargs() -> dict:
    """The environment of the study: the default machine with the torque limit lifted."""
    return {
        "reference": "paper",
        "rho": PAPER_SETTINGS["rho"],
        "r": PAPER_SETTINGS["r"],
        "robot_params": RobotParams(torque_limit=UNCONSTRAINED_TORQUE),
    }


def _run(job: tuple[str, int]) -> tuple[str, int, dict]:
    name, seed = job
    algorithm, estimate, selection = EXPERIMENTS[name]
    env = gym.make("PKMTrack-v0", **env_kwargs())
    policy = MPCPolicy.from_env(
        env, algorithm=algorithm, estimate=estimate, selection=selection,
        N=PAPER_SETTINGS["N"], weights=MPCWeights.paper(), seed=seed,
    )
    metrics = episode_metrics(run_episode(env, policy, seed=seed))
    env.close()
    return name, seed, metrics


def run_table(seeds: int, workers: int, names=tuple(EXPERIMENTS), progress: bool = True) -> dict:
    """Run the experiments and return the per-experiment summary (the JSON's content)."""
    jobs = [(name, seed) for name in names for seed in range(seeds)]
    results: dict[str, list[dict]] = {name: [None] * seeds for name in names}
    bar = progress_bar(len(jobs), "Table 1", progress)
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            for name, seed, metrics in pool.map(_run, jobs, chunksize=2):
                results[name][seed] = metrics
                bar.update(1)
    else:
        for job in jobs:
            name, seed, metrics = _run(job)
            results[name][seed] = metrics
            bar.update(1)
    bar.close()
    return {name: summarize(name, runs) for name, runs in results.items()}


def summarize(name: str, runs: list[dict]) -> dict:
    """Mean and standard deviation over seeds, and the paper's values beside them."""

    def stat(key):
        values = np.array([run[key] for run in runs], dtype=float)
        return values.mean(axis=0).tolist(), values.std(axis=0, ddof=1).tolist()

    meas, meas_std = stat("rmse_measured")
    true, true_std = stat("rmse_true")
    out = {
        "algorithm": EXPERIMENTS[name][0],
        "estimate": EXPERIMENTS[name][1],
        "selection": EXPERIMENTS[name][2] or "center",
        "seeds": len(runs),
        "rmse_measured": meas,
        "rmse_measured_std": meas_std,
        "rmse_true": true,
        "rmse_true_std": true_std,
        "max_abs_u": float(np.mean([r["max_abs_u"] for r in runs])),
        "tv_u": float(np.mean([r["tv_u"] for r in runs])),
        "mean_cost": float(np.mean([r["mean_cost"] for r in runs])),
        "inconsistencies": float(np.mean([r["inconsistencies"] for r in runs])),
        "median_solve_time": float(np.median([r["median_compute"] for r in runs])),
        "failures": int(sum(r["failed"] for r in runs)),
    }
    base = name.rstrip("*")
    if base in PAPER_RMSE:
        out["paper"] = PAPER_RMSE[base]
        out["ratio"] = (np.array(meas) / np.array(PAPER_RMSE[base])).tolist()
    return out


def claims(table: dict) -> list[tuple[str, bool, str]]:
    """The paper's claims, judged from the numbers: (claim, passed, evidence)."""
    out = []
    for pos, inc in (("Exp.1", "Exp.3"), ("Exp.2", "Exp.4")):
        p, i = np.array(table[pos]["rmse_measured"]), np.array(table[inc]["rmse_measured"])
        out.append((
            f"incremental below positional on every axis ({inc} vs {pos})",
            bool(np.all(i < p)),
            f"{_mm(i)} vs {_mm(p)}",
        ))
    for point, setest in (("Exp.1", "Exp.2"), ("Exp.3", "Exp.4")):
        jp, js = table[point]["mean_cost"], table[setest]["mean_cost"]
        out.append((
            f"set estimate of lower mean cost J than point estimate ({setest} vs {point})",
            bool(js < jp),
            f"{js:.4g} vs {jp:.4g}",
        ))
        p, s = np.array(table[point]["rmse_measured"]), np.array(table[setest]["rmse_measured"])
        rel = np.abs(s / p - 1)
        out.append((
            f"set and point RMSE within 5 % of each other ({setest} vs {point})",
            bool(np.all(rel <= 0.05)),
            "relative differences " + ", ".join(f"{100 * v:.1f} %" for v in rel),
        ))
    return out


def _mm(v) -> str:
    return "(" + ", ".join(f"{1e3 * x:.3f}" for x in v) + ")e-3"


def format_table(table: dict) -> str:
    """Markdown: our measured RMSE beside the paper's, then the extra columns."""
    lines = [
        "| Exp. | algorithm | estimate | RMSE x ±std | RMSE y ±std | RMSE φ ±std "
        "| paper (x, y, φ) | ratio ours/paper |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        cells = [
            f"{1e3 * m:.3f} ± {1e3 * s:.3f}"
            for m, s in zip(row["rmse_measured"], row["rmse_measured_std"], strict=True)
        ]
        paper = ", ".join(f"{1e3 * v:.3f}" for v in row["paper"]) if "paper" in row else "–"
        ratio = ", ".join(f"{v:.2f}" for v in row["ratio"]) if "ratio" in row else "–"
        est = row["estimate"] if row["estimate"] == "point" else f"set ({row['selection']})"
        lines.append(f"| {name} | {row['algorithm']} | {est} | " + " | ".join(cells)
                     + f" | {paper} | {ratio} |")
    lines += [
        "",
        "RMSE in 1e-3 (m, m, rad), on the measured outputs as in eq. (40).  Beyond the paper:",
        "",
        "| Exp. | true RMSE x, y, φ [1e-3] | max abs(u) [N·m] | TV(u) [N·m] | mean J_t "
        "| filter inconsistencies | median step [µs] | failures |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        true = ", ".join(f"{1e3 * v:.3f}" for v in row["rmse_true"])
        lines.append(
            f"| {name} | {true} | {row['max_abs_u']:.3g} | {row['tv_u']:.3g} | "
            f"{row['mean_cost']:.4g} | {row['inconsistencies']:.1f} | "
            f"{1e6 * row['median_solve_time']:.0f} | {row['failures']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="noise seeds per experiment")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.seeds < 2:
        parser.error("--seeds must be at least 2 (a standard deviation needs two runs)")
    tic = time.perf_counter()
    table = run_table(args.seeds, args.workers, progress=not args.no_progress)
    wall = time.perf_counter() - tic
    text = format_table(table)
    verdicts = claims(table)
    claim_lines = [f"{'PASS' if ok else 'FAIL'}  {claim}: {why}" for claim, ok, why in verdicts]
    print(text)
    print()
    print("\n".join(claim_lines))
    print(f"\n{len(EXPERIMENTS)} experiments x {args.seeds} seeds in {wall:.1f} s")
    meta = {
        "settings": {**PAPER_SETTINGS, "Q_yw": 1.0, "Q_u": 1e-2, "Q_du": 2.5e-5,
                     "torque_limit": UNCONSTRAINED_TORQUE, "reference": "paper"},
        "seeds": args.seeds,
        "wall_time_s": wall,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }
    write_json_atomic(args.out / "table1.json", {
        **table,
        "claims": [{"claim": c, "passed": ok, "evidence": why} for c, ok, why in verdicts],
        "meta": meta,
    })
    md = ("# Table 1 reproduced\n\nProduced by `python -m experiments.table1` "
          f"({args.seeds} noise seeds per experiment).\n\n{text}\n\n## The paper's claims\n\n"
          + "\n".join(f"- {line}" for line in claim_lines) + "\n")
    tmp = args.out / "table1.md.tmp"
    tmp.write_text(md)
    os.replace(tmp, args.out / "table1.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
