"""Table 1 of the paper (Exp. 1–4), reproduced on ``PKMTrack-v1`` and set beside the paper.

``python -m experiments.table1`` runs every experiment over ``--episodes`` noise seeds
(default 20) on the ``paper`` reference with the paper's settings (section 5.1: rho = 1e-6,
r = 1e-3, N = 10, Q_yw = I, Q_u = 1e-2 I, Q_du = 2.5e-5 I) and a torque limit high enough
never to act, and prints the table with the paper's twelve RMSE values and the ratios, the
true-output RMSE beside the value the paper's numbers imply for it, torques, saturation,
filter containment per axis, and the paper's claims (PASS/FAIL lines).  Nothing is written
unless ``--out DIR`` is given; then ``DIR/table1.json`` and ``DIR/table1.md`` appear together,
only once both are complete (``--out results`` regenerates the committed files).

Rows: Exp. 1–4 as in the paper, the incremental ones in the MPC's default form (the model
form of ``docs/model.md``); Exp. 3p and 4p the incremental MPC as printed
(``incremental_form="printed"``, eq. 24–25 taken literally); Exp. 2* and 4* the exact
(``optimal``) point selection.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Sequence
from typing import NamedTuple

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401  (registers the environments)
from controllers.mpc import MPCWeights
from controllers.policies import MPCPolicy
from experiments import campaign, cli, episodes
from experiments.episodes import EpisodeJob
from experiments.io import atomic_outputs
from experiments.provenance import metadata
from pkm_env.robot import RobotParams

__all__ = ["Experiment", "table1_job", "EXPERIMENTS", "PAPER_RMSE", "PAPER_SETTINGS", "run_table",
           "summarize", "format_table", "claims", "band_summary", "implied_true_rmse",
           "make_policy", "env_kwargs", "paper_row", "main"]


class Experiment(NamedTuple):
    """One row of the table: the ``MPCPolicy`` configuration."""

    algorithm: str
    estimate: str
    selection: str | None
    incremental_form: str | None = None
    """Passed to ``MPCPolicy`` when not ``None``; ``None`` keeps the policy's default."""

    def policy_kwargs(self) -> dict:
        kwargs = {"algorithm": self.algorithm, "estimate": self.estimate,
                  "selection": self.selection}
        if self.incremental_form is not None:
            kwargs["incremental_form"] = self.incremental_form
        return kwargs


#: The experiments.  Exp. 2 and 4 use the paper's "properly selected points": the 2^6 box
#: corners and the centre.
EXPERIMENTS = {
    "Exp.1": Experiment("positional", "point", None),
    "Exp.2": Experiment("positional", "set", "vertices"),
    "Exp.3": Experiment("incremental", "point", None),
    "Exp.4": Experiment("incremental", "set", "vertices"),
    "Exp.3p": Experiment("incremental", "point", None, "printed"),
    "Exp.4p": Experiment("incremental", "set", "vertices", "printed"),
    "Exp.2*": Experiment("positional", "set", "optimal"),
    "Exp.4*": Experiment("incremental", "set", "optimal"),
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

#: The paper's bands for a reproduced entry (relative to the paper's value).
TARGET_BAND, AIM_BAND = 0.25, 0.15


def paper_row(name: str) -> str:
    """The paper's experiment a row reproduces: ``Exp.3p``, ``Exp.3*`` -> ``Exp.3``."""
    return name.rstrip("*").removesuffix("p")


def implied_true_rmse(measured_rmse, r=PAPER_SETTINGS["r"]) -> np.ndarray:
    """The true-output RMSE that a measured RMSE (eq. 40) implies: ``sqrt(RMSE^2 - r^2/3)``.

    The measurement noise ``n_t ~ U(-r, r)`` is independent of the tracking error and has
    variance ``r^2/3``, so ``E[(e + n)^2] = E[e^2] + r^2/3``.  A measured RMSE below the
    noise floor implies 0.
    """
    measured = np.asarray(measured_rmse, dtype=float)
    return np.sqrt(np.maximum(measured**2 - np.asarray(r, dtype=float) ** 2 / 3.0, 0.0))


def env_kwargs() -> dict:
    """The environment of the study: the default machine with the torque limit lifted."""
    return {
        "reference": "paper",
        "rho": PAPER_SETTINGS["rho"],
        "r": PAPER_SETTINGS["r"],
        "robot_params": RobotParams(torque_limit=UNCONSTRAINED_TORQUE),
    }


def make_policy(env, name: str, seed: int = 0) -> MPCPolicy:
    """The ``MPCPolicy`` of experiment ``name`` with the paper's weights and horizon."""
    return MPCPolicy.from_env(env, **EXPERIMENTS[name].policy_kwargs(), N=PAPER_SETTINGS["N"],
                              weights=MPCWeights.paper(), seed=seed)


def table1_job(name: str, seed: int) -> EpisodeJob:
    """One episode of Table 1 (an :class:`~experiments.episodes.EpisodeJob`): experiment
    ``name`` with noise seed ``seed`` on the study's environment (:func:`env_kwargs`)."""
    return EpisodeJob(name, "", "PKMTrack-v1", env_kwargs(), seed, "table1")


def _policy(job: EpisodeJob, env) -> MPCPolicy:
    return make_policy(env, job.entry, job.seed)


def _incremental_form(name: str) -> str | None:
    """The incremental form experiment ``name`` predicts with (None for a positional MPC)."""
    with gym.make("PKMTrack-v1", **env_kwargs()) as env:
        policy = make_policy(env, name)
    return getattr(policy, "incremental_form", None) if policy.algorithm == "incremental" \
        else None


def run_table(seeds: int | Sequence[int], workers: int = 1, names=tuple(EXPERIMENTS),
              progress: bool = True, **execution) -> dict:
    """Run the experiments and return the per-experiment summary (the JSON's content).

    ``seeds``: the noise seeds, or their count ``n`` for seeds ``0 … n-1``.  The episodes are
    jobs of :mod:`experiments.campaign` (``execution``: its ``backend``, ``address``,
    ``chunk_size`` … of :func:`experiments.campaign.run`); the numbers do not depend on the
    backend or the worker count.
    """
    seeds = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    jobs = [table1_job(name, seed) for name in names for seed in seeds]
    result = campaign.run_campaign(jobs, functools.partial(episodes.run_job, make_policy=_policy),
                                   campaign.MemoryStore(), episodes.validate_record,
                                   workers=workers,
                                   progress=progress, progress_label="Table 1", **execution)
    result.raise_on_failure()
    return {name: summarize(name, [result.records[table1_job(name, s).key]
                                   for s in seeds]) for name in names}


def summarize(name: str, runs: list[dict]) -> dict:
    """Mean and standard deviation over seeds of the records ``runs`` of experiment ``name``
    (:mod:`experiments.episodes`), and the paper's values beside them."""

    def stat(key):
        values = np.array([run[key] for run in runs], dtype=float)
        return values.mean(axis=0).tolist(), values.std(axis=0, ddof=1).tolist()

    exp = EXPERIMENTS[name]
    meas, meas_std = stat("rmse_measured")
    true, true_std = stat("rmse_true")
    cont = np.array([run["containment"] for run in runs], dtype=float)  # (seeds, 8)
    out = {
        "algorithm": exp.algorithm,
        "estimate": exp.estimate,
        "selection": exp.selection or "center",
        "incremental_form": _incremental_form(name),
        "seeds": len(runs),
        "rmse_measured": meas,
        "rmse_measured_std": meas_std,
        "rmse_true": true,
        "rmse_true_std": true_std,
        "max_abs_u": float(np.mean([r["max_abs_u"] for r in runs])),
        "tv_u": float(np.mean([r["tv_u"] for r in runs])),
        "saturation": float(np.mean([r["saturation"] for r in runs])),
        "mean_cost": float(np.mean([r["mean_cost"] for r in runs])),
        "inconsistencies": float(np.mean([r["inconsistencies"] for r in runs])),
        "containment": cont[:, :6].mean(axis=0).tolist(),
        "containment_pose": float(cont[:, 6].mean()),
        "containment_state": float(cont[:, 7].mean()),
        "median_solve_time": float(np.median([r["median_compute"] for r in runs])),
        "failures": int(sum(r["failed"] for r in runs)),
    }
    base = paper_row(name)
    if base in PAPER_RMSE:
        paper = np.array(PAPER_RMSE[base])
        implied = implied_true_rmse(paper)
        out["paper"] = PAPER_RMSE[base]
        out["ratio"] = (np.array(meas) / paper).tolist()
        out["paper_implied_true"] = implied.tolist()
        out["ratio_true"] = (np.array(true) / implied).tolist()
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


def band_summary(table: dict) -> list[str]:
    """How many of the paper's 12 entries lie within ±25 % (and ±15 %), per incremental form."""
    lines = []
    for rows in (("Exp.1", "Exp.2", "Exp.3", "Exp.4"), ("Exp.1", "Exp.2", "Exp.3p", "Exp.4p")):
        if not all(r in table for r in rows):
            continue
        label = f"incremental {table[rows[2]].get('incremental_form') or 'default'} form"
        dev = np.abs(np.concatenate([np.array(table[r]["ratio"]) for r in rows]) - 1.0)
        lines.append(f"{label} ({', '.join(rows)}): {int(np.sum(dev <= TARGET_BAND))} of 12 "
                     f"entries within ±{100 * TARGET_BAND:.0f} % of the paper, "
                     f"{int(np.sum(dev <= AIM_BAND))} within ±{100 * AIM_BAND:.0f} %")
    return lines


def _mm(v) -> str:
    return "(" + ", ".join(f"{1e3 * x:.3f}" for x in v) + ")e-3"


def _triple(values) -> str:
    return ", ".join(f"{1e3 * v:.3f}" for v in values)


def _estimate(row) -> str:
    est = row["estimate"] if row["estimate"] == "point" else f"set ({row['selection']})"
    form = row.get("incremental_form")
    return est if row["algorithm"] != "incremental" or form is None else f"{est}, {form}"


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
        paper = _triple(row["paper"]) if "paper" in row else "–"
        ratio = ", ".join(f"{v:.2f}" for v in row["ratio"]) if "ratio" in row else "–"
        lines.append(f"| {name} | {row['algorithm']} | {_estimate(row)} | " + " | ".join(cells)
                     + f" | {paper} | {ratio} |")
    lines += [
        "",
        "RMSE in 1e-3 (m, m, rad), on the measured outputs as in eq. (40).  The measured RMSE",
        "cannot fall far below the noise floor r/√3 = 0.577e-3; the true-output RMSE and the",
        "value the paper's entry implies for it, √(RMSE² − r²/3), show what that floor hides:",
        "",
        "| Exp. | true RMSE x, y, φ [1e-3] | paper implied √(RMSE² − r²/3) | ratio true/implied "
        "| max abs(u) [N·m] | TV(u) [N·m] | saturated | mean J_t | filter inconsistencies "
        "| median step [µs] | failures |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        implied = _triple(row["paper_implied_true"]) if "paper_implied_true" in row else "–"
        ratio = (", ".join(f"{v:.2f}" for v in row["ratio_true"]) if "ratio_true" in row
                 else "–")
        lines.append(
            f"| {name} | {_triple(row['rmse_true'])} | {implied} | {ratio} | "
            f"{row['max_abs_u']:.3g} | {row['tv_u']:.3g} | {100 * row['saturation']:.1f} % | "
            f"{row['mean_cost']:.4g} | {row['inconsistencies']:.1f} | "
            f"{1e6 * row['median_solve_time']:.0f} | {row['failures']} |"
        )
    lines += [
        "",
        "TV(u) = Σ_t Σ_j |u_t,j − u_t−1,j| over the episode (u_0 = 0); saturated: share of steps",
        "with a drive at its torque limit (never, with the limit lifted as here).  Filter",
        "containment (privileged: the true state against the filter's box, steps 1 … T−1):",
        "",
        "| Exp. | x | y | φ | ẋ | ẏ | φ̇ | whole pose | whole state |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        cells = " | ".join(f"{100 * v:.2f} %" for v in row["containment"])
        lines.append(f"| {name} | {cells} | {100 * row['containment_pose']:.2f} % | "
                     f"{100 * row['containment_state']:.2f} % |")
    return "\n".join(lines)


def _parse(argv):
    parser = argparse.ArgumentParser(prog="python -m experiments.table1",
                                     description=__doc__.splitlines()[0])
    cli.add_episodes(parser, None, minimum=2,
                     help="noise seeds 0 … N-1 per experiment (default 20; at least 2: a "
                          "standard deviation needs two runs)")
    cli.add_seeds(parser, None, help="the noise seeds instead, e.g. 0-19 or 0,3,5 "
                                     "(at least two)")
    cli.add_list(parser, "--experiments", list(EXPERIMENTS), choices=list(EXPERIMENTS),
                 help="rows to run, comma-separated")
    cli.add_out(parser, None, help="folder for table1.json and table1.md")
    cli.add_progress(parser)
    cli.add_execution(parser, workers=1)
    args = parser.parse_args(argv)
    args.execution = cli.execution_options(parser, args)
    if args.seeds is None:
        args.seeds = list(range(20 if args.episodes is None else args.episodes))
    elif args.episodes is not None:
        parser.error("--seeds and --episodes exclude each other: give the seeds or their count")
    elif len(args.seeds) < 2:
        parser.error("--seeds must list at least 2 seeds (a standard deviation needs two runs)")
    cli.check_out_folder(parser, args.out, ("table1.json", "table1.md"))
    return args


def _seed_text(seeds: list[int]) -> str:
    """``20 noise seeds`` for seeds 0 … 19 (the committed files' words), else with the list."""
    if seeds == list(range(len(seeds))):
        return f"{len(seeds)} noise seeds"
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{len(seeds)} noise seeds, {seeds[0]}-{seeds[-1]},"
    return f"{len(seeds)} noise seeds, {','.join(map(str, seeds))},"


def main(argv=None) -> int:
    args = _parse(argv)
    names = [n for n in EXPERIMENTS if n in args.experiments]  # the table's own order
    cli.announce_compilation()
    tic = time.perf_counter()
    table = run_table(args.seeds, names=names, progress=args.progress, **args.execution)
    wall = time.perf_counter() - tic
    text = format_table(table)
    needed = {"Exp.1", "Exp.2", "Exp.3", "Exp.4"}
    verdicts = claims(table) if needed <= set(table) else []
    claim_lines = [f"{'PASS' if ok else 'FAIL'}  {claim}: {why}" for claim, ok, why in verdicts]
    bands = band_summary(table)
    print(text)
    print()
    print("\n".join(claim_lines + bands))
    seeds = args.seeds
    print(f"\n{len(names)} experiments x {len(seeds)} seeds in {wall:.1f} s", file=sys.stderr)
    if args.out is None:
        return 0
    meta = {
        "settings": {**PAPER_SETTINGS, "Q_yw": 1.0, "Q_u": 1e-2, "Q_du": 2.5e-5,
                     "torque_limit": UNCONSTRAINED_TORQUE, "reference": "paper"},
        # The count for seeds 0 … n-1 (the committed files' form), else the list.
        "seeds": len(seeds) if seeds == list(range(len(seeds))) else seeds,
        "wall_time_s": wall,
        **metadata(),
    }
    data = {
        **table,
        "claims": [{"claim": c, "passed": ok, "evidence": why} for c, ok, why in verdicts],
        "bands": bands,
        "meta": meta,
    }
    md = ("# Table 1 reproduced\n\nProduced by `python -m experiments.table1` "
          f"({_seed_text(seeds)} per experiment).\n\n{text}\n\n"
          "## The paper's claims\n\n"
          + "\n".join(f"- {line}" for line in claim_lines + bands) + "\n")
    targets = (args.out / "table1.json", args.out / "table1.md")
    with atomic_outputs(*targets) as (tmp_json, tmp_md):
        tmp_json.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        tmp_md.write_text(md)
    cli.report_outputs(targets)
    return 0


if __name__ == "__main__":
    # The importable module's main, so that jobs reach Ray workers as ``experiments.table1``.
    from experiments.table1 import main as _main

    raise SystemExit(_main())
