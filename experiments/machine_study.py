"""Which machine reproduces Table 1?  ``python -m experiments.machine_study``.

Runs Exp. 1 (positional, point) and Exp. 3 (incremental, point) with the paper's controller
settings on variants of the default machine — every mass and inertia scaled, the platform
inertia set separately, the sample period changed — and prints the measured-RMSE ratios
ours/paper.  ``docs/model.md`` (section 7) discusses the result.

Every (variant, experiment) episode is one job of :mod:`experiments.campaign`
(``--backend``, ``--workers``, ...); with ``--out DIR`` the episode records are written to
``DIR/machine_study_runs/`` and a rerun resumes from them.

    python -m experiments.machine_study --workers 2
    python -m experiments.machine_study --backend ray --address auto --out study
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

import pkm_env  # noqa: F401
from controllers.mpc import MPCWeights
from controllers.policies import MPCPolicy
from experiments import campaign, episodes
from experiments.episodes import EpisodeJob
from experiments.table1 import PAPER_RMSE, UNCONSTRAINED_TORQUE
from pkm_env.robot import RobotParams

__all__ = ["study_job", "EXPERIMENTS", "VARIANTS", "build_jobs", "run_study_job", "variant_name",
           "format_rows", "ratios", "variant_params", "main"]

#: (mass scale of the default machine, platform inertia [kg·m²] or None, Ts [s]).
VARIANTS = (
    (1 / 3, None, 0.01),
    (1.0, None, 0.01),
    (1.0, 0.1, 0.01),
    (1.0, 0.2, 0.01),
    (5 / 3, 0.1, 0.01),
    (10 / 3, None, 0.01),
    (10.0, None, 0.01),
    (100 / 3, None, 0.01),
    (1.0, None, 0.005),
    (10 / 3, None, 0.005),
)
#: The experiments of the study: Table 1 name -> MPC algorithm.
EXPERIMENTS = {"Exp.1": "positional", "Exp.3": "incremental"}
#: Length of every episode [s] (the paper reference), whatever the sample period.
DURATION = 7.0


def variant_name(scale: float, platform_inertia: float | None, Ts: float) -> str:
    """A variant's cell in job keys: ``scale1-inertiadefault-Ts10ms``."""
    inertia = "default" if platform_inertia is None else f"{platform_inertia:g}"
    return f"scale{scale:.6g}-inertia{inertia}-Ts{1e3 * Ts:g}ms"


def variant_params(scale: float, platform_inertia: float | None) -> RobotParams:
    params = RobotParams(torque_limit=UNCONSTRAINED_TORQUE).scaled_masses(scale)
    if platform_inertia is not None:
        params = params.replace(platform_inertia=platform_inertia)
    return params


def study_job(scale: float, platform_inertia: float | None, Ts: float, experiment: str,
              seed: int) -> EpisodeJob:
    """One episode (an :class:`~experiments.episodes.EpisodeJob`): machine variant,
    experiment, noise seed.  The built-in reference lasts :data:`DURATION` at any ``Ts``."""
    kwargs = {"robot_params": variant_params(scale, platform_inertia), "Ts": Ts}
    return EpisodeJob(experiment, "", "PKMTrack-v1", kwargs, seed,
                      variant_name(scale, platform_inertia, Ts))


def _policy(job: EpisodeJob, env) -> MPCPolicy:
    return MPCPolicy.from_env(env, algorithm=EXPERIMENTS[job.entry], weights=MPCWeights.paper())


def run_study_job(job: EpisodeJob) -> dict:
    """One episode of one variant (in a worker): its record (:mod:`experiments.episodes`)."""
    return episodes.run_job(job, _policy)


def build_jobs(seed: int) -> list[EpisodeJob]:
    return [study_job(scale, inertia, Ts, name, seed)
            for scale, inertia, Ts in VARIANTS for name in EXPERIMENTS]


def ratios(scale: float, platform_inertia: float | None, Ts: float, seed: int = 0):
    """Measured-RMSE ratios ours/paper of one variant, computed in this process."""
    out = {}
    for name in EXPERIMENTS:
        record = run_study_job(study_job(scale, platform_inertia, Ts, name, seed))
        out[name] = np.array(record["rmse_measured"]) / np.array(PAPER_RMSE[name])
        out[name + " failed"] = record["failed"]
    return variant_params(scale, platform_inertia), out


def format_rows(records: dict[str, dict], seed: int) -> list[str]:
    """The Markdown table of the study's ``records`` (by job key) of noise seed ``seed``."""
    lines = ["| mass scale | platform mass [kg] | platform inertia [kg·m²] | Ts [ms] "
             "| Exp. 1 ratio x, y, φ | Exp. 3 ratio x, y, φ |", "|---|---|---|---|---|---|"]
    for scale, inertia, Ts in VARIANTS:
        params = variant_params(scale, inertia)
        cells = []
        for name in EXPERIMENTS:
            rec = records[study_job(scale, inertia, Ts, name, seed).key]
            ratio = np.array(rec["rmse_measured"]) / np.array(PAPER_RMSE[name])
            cells.append(", ".join(f"{v:.2f}" for v in ratio)
                         + (" (failed)" if rec["failed"] else ""))
        lines.append(f"| {scale:.2f} | {params.platform_mass:.2f} | "
                     f"{params.platform_inertia:.3g} | {1e3 * Ts:.0f} | {cells[0]} | "
                     f"{cells[1]} |")
    return lines


def main(argv=None) -> int:
    from experiments import cli

    parser = argparse.ArgumentParser(prog="python -m experiments.machine_study",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=cli.int_at_least("--seed", 0), default=0,
                        help="noise seed of the episodes")
    cli.add_out(parser, None, help="write the episode records to OUT/machine_study_runs "
                                   "(resumable)")
    cli.add_progress(parser)
    cli.add_execution(parser, workers=1)
    args = parser.parse_args(argv)
    execution = cli.execution_options(parser, args)
    cli.check_out_folder(parser, args.out)
    jobs = build_jobs(args.seed)
    store = (campaign.MemoryStore() if args.out is None
             else campaign.JsonStore(args.out / "machine_study_runs"))
    cli.announce_compilation()
    result = campaign.run_campaign(jobs, run_study_job, store, episodes.validate_record,
                                   progress=args.progress, progress_label="episodes",
                                   **execution)
    if result.failures:
        print(campaign.CampaignFailed(result.failures), file=sys.stderr)
        return 1
    print("\n".join(format_rows(result.records, args.seed)))
    if args.out is not None:
        cli.report_outputs([args.out / "machine_study_runs"])
    return 0


if __name__ == "__main__":
    # The importable module's main: workers then unpickle ``experiments.machine_study``.
    from experiments.machine_study import main as _main

    raise SystemExit(_main())
