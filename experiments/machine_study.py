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
import math
import sys
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401
from controllers.mpc import MPCWeights
from controllers.policies import MPCPolicy
from experiments import campaign
from experiments.evaluation import episode_metrics, run_episode
from experiments.table1 import PAPER_RMSE, UNCONSTRAINED_TORQUE
from pkm_env.robot import RobotParams

__all__ = ["StudyJob", "EXPERIMENTS", "VARIANTS", "build_jobs", "run_study_job", "check_record",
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


@dataclass(frozen=True)
class StudyJob:
    """One episode: machine variant, experiment, noise seed."""

    scale: float
    platform_inertia: float | None
    Ts: float
    experiment: str
    seed: int

    @property
    def key(self) -> str:
        inertia = "default" if self.platform_inertia is None else f"{self.platform_inertia:g}"
        return (f"scale{self.scale:.6g}-inertia{inertia}-Ts{1e3 * self.Ts:g}ms/"
                f"{self.experiment}/seed{self.seed}")


def variant_params(scale: float, platform_inertia: float | None) -> RobotParams:
    params = RobotParams(torque_limit=UNCONSTRAINED_TORQUE).scaled_masses(scale)
    if platform_inertia is not None:
        params = params.replace(platform_inertia=platform_inertia)
    return params


def run_study_job(job: StudyJob) -> dict:
    """One episode of one variant (in a worker): its record."""
    params = variant_params(job.scale, job.platform_inertia)
    steps = int(round(DURATION / job.Ts))
    env = gym.make("PKMTrack-v1", robot_params=params, Ts=job.Ts, max_episode_steps=steps)
    policy = MPCPolicy.from_env(env, algorithm=EXPERIMENTS[job.experiment],
                                weights=MPCWeights.paper())
    metrics = episode_metrics(run_episode(env, policy, seed=job.seed))
    env.close()
    return {"key": job.key, "rmse_measured": metrics["rmse_measured"],
            "failed": metrics["failed"], "length": metrics["length"]}


def check_record(job: StudyJob, record) -> None:
    """The driver's check of a record: its key, three finite RMSE values, a failure flag."""
    if not isinstance(record, dict) or record.get("key") != job.key:
        raise ValueError(f"record of {job.key} is not this job's")
    rmse = record.get("rmse_measured")
    if not (isinstance(rmse, list) and len(rmse) == 3 and all(
            isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in rmse)):
        raise ValueError(f"record of {job.key}: rmse_measured must be 3 finite values >= 0")
    if not isinstance(record.get("failed"), bool):
        raise ValueError(f"record of {job.key}: failed must be true or false")


def build_jobs(seed: int) -> list[StudyJob]:
    return [StudyJob(scale, inertia, Ts, name, seed)
            for scale, inertia, Ts in VARIANTS for name in EXPERIMENTS]


def ratios(scale: float, platform_inertia: float | None, Ts: float, seed: int = 0):
    """Measured-RMSE ratios ours/paper of one variant, computed in this process."""
    out = {}
    for name in EXPERIMENTS:
        record = run_study_job(StudyJob(scale, platform_inertia, Ts, name, seed))
        out[name] = np.array(record["rmse_measured"]) / np.array(PAPER_RMSE[name])
        out[name + " failed"] = record["failed"]
    return variant_params(scale, platform_inertia), out


def format_rows(jobs: list[StudyJob], records: dict[str, dict]) -> list[str]:
    lines = ["| mass scale | platform mass [kg] | platform inertia [kg·m²] | Ts [ms] "
             "| Exp. 1 ratio x, y, φ | Exp. 3 ratio x, y, φ |", "|---|---|---|---|---|---|"]
    by_variant: dict[tuple, dict[str, dict]] = {}
    for job in jobs:
        by_variant.setdefault((job.scale, job.platform_inertia, job.Ts), {})[job.experiment] = \
            records[job.key]
    for (scale, inertia, Ts), recs in by_variant.items():
        params = variant_params(scale, inertia)
        cells = []
        for name in EXPERIMENTS:
            rec = recs[name]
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
    result = campaign.run_campaign(jobs, run_study_job, store, check_record,
                                   progress=args.progress, progress_label="episodes",
                                   **execution)
    if result.failures:
        print(campaign.CampaignFailed(result.failures), file=sys.stderr)
        return 1
    print("\n".join(format_rows(jobs, result.records)))
    if args.out is not None:
        cli.report_outputs([args.out / "machine_study_runs"])
    return 0


if __name__ == "__main__":
    # The importable module's main: workers then unpickle ``experiments.machine_study``.
    from experiments.machine_study import main as _main

    raise SystemExit(_main())
