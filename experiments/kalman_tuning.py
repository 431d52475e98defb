"""Tune the Kalman filter's process covariance for a fair Gaussian rival:
``python -m experiments.kalman_tuning``.

The textbook Kalman filter of the LSU model takes ``Q = diag(rho^2 / 3)``, i.e. it believes
the linearised model to 1e-6 — no practitioner would run it so on a nonlinear machine.  This
script searches the inflation ``(s_pose, s_vel)`` of ``Q`` (pose block and velocity block,
``KalmanFilter.from_box(..., process_scale=...)``) on a log grid, for the MPC with a Kalman
filter (``mpc-positional-kalman-point`` of :mod:`controllers.registry`: positional, point
estimate) and for the computed-torque baseline (``computed-torque``), on the nominal
``paper`` track with *training* seeds (default 100–104) disjoint from every evaluation seed
of the leaderboard (paper 20000+, heldout 10000+, mismatch 30000+).

Score of one configuration: the mean over the training seeds of
``sum_i RMSE_true,i / error_scale_i`` (x, y, phi normalised by the env's error scale 5 mm,
5 mm, 10 mrad, so that millimetres and milliradians are not added raw); an episode that ends
early scores infinity.  The search is a coarse grid (every second decade) followed by one
refinement to the neighbouring decades of the best point.  The chosen values are the
constants ``controllers.kalman.TUNED_PROCESS_SCALE`` and
``controllers.baselines.TUNED_CT_PROCESS_SCALE``; ``docs/tuning.md`` holds the table.

Outputs (``kalman_tuning.json``, ``kalman_tuning.md``) go to ``--out`` (default
``results/user/kalman_tuning`` of the repository), written atomically once the search is
complete.  ``--workers N`` (or ``--backend ray``) evaluates the grid points of each stage in
parallel; the rows are the same.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import pkm_env  # registers the environments
from controllers import registry
from experiments.evaluation import episode_metrics, run_episode
from experiments.io import atomic_outputs, write_json_atomic
from experiments.provenance import metadata

__all__ = ["POLICIES", "score", "search", "main"]

#: Leaderboard evaluation seeds start here; training seeds must stay below.
FIRST_EVALUATION_SEED = 10000

#: Normalisation of the per-axis errors: ``PKMTrack-v1``'s default ``error_scale``
#: (5 mm, 5 mm, 10 mrad), the scale of its reward.
ERROR_SCALE = pkm_env.DEFAULT_ERROR_SCALE


#: The tuned policies, by their names in :mod:`controllers.registry` (``--policies`` takes
#: their aliases too, e.g. ``mpc-kalman``): each is built with ``process_scale=(s_pose,
#: s_vel)``.  The MPC is the positional one, as in docs/tuning.md (whose tables this search
#: made); the leaderboard's ``mpc-kalman`` is the same policy.
POLICIES = ("mpc-positional-kalman-point", "computed-torque")


def score(metrics: list[dict], error_scale) -> float:
    """Mean over episodes of ``sum_i rmse_true_i / error_scale_i``; inf if any episode failed."""
    if any(m["failed"] for m in metrics):
        return float("inf")
    scale = np.asarray(error_scale, dtype=float)
    return float(np.mean([np.sum(np.asarray(m["rmse_true"]) / scale) for m in metrics]))


def _evaluate(policy_name: str, scale: tuple[float, float], seeds) -> dict:
    env = gym.make("PKMTrack-v1")
    policy = registry.make(policy_name, env, seed=0, process_scale=scale)
    metrics = [episode_metrics(run_episode(env, policy, seed=s)) for s in seeds]
    env.close()
    return {
        "policy": policy_name,
        "process_scale": list(scale),
        "score": score(metrics, ERROR_SCALE),
        "rmse_true": np.mean([m["rmse_true"] for m in metrics], axis=0).tolist(),
        "failures": int(sum(m["failed"] for m in metrics)),
    }


@dataclass(frozen=True)
class PointJob:
    """One grid point of the search (a job of :mod:`experiments.campaign`)."""

    policy: str
    pose: int
    velocity: int
    seeds: tuple[int, ...]

    @property
    def key(self) -> str:
        return f"{self.policy}/{self.pose:+d}{self.velocity:+d}"


def _evaluate_point(job: PointJob) -> dict:
    row = _evaluate(job.policy, (10.0**job.pose, 10.0**job.velocity), list(job.seeds))
    row["exponents"] = [job.pose, job.velocity]
    return row


def search(policy_name: str, pose_exponents, velocity_exponents, seeds,
           refine: bool = True, log=None, progress: bool = False, **execution) -> list[dict]:
    """Evaluate the grid ``10^pose_exponents x 10^velocity_exponents`` (then the neighbouring
    decades of the best point if ``refine``); returns every evaluated row.  The points of
    each stage are jobs of :mod:`experiments.campaign` (``execution``: ``workers``,
    ``backend``, ... of :func:`experiments.campaign.run`); the rows do not depend on them."""
    from experiments import campaign
    from experiments.evaluation import progress_bar

    done: dict[tuple[int, int], dict] = {}

    def run(points, label):
        jobs = [PointJob(policy_name, p, v, tuple(seeds)) for p, v in dict.fromkeys(points)
                if (p, v) not in done]
        bar = progress_bar(len(jobs), f"{policy_name} {label}", progress)
        try:
            for job, row in campaign.run(jobs, _evaluate_point, **execution):
                bar.update(1)
                if isinstance(row, campaign.JobError):
                    raise RuntimeError(f"grid point {job.key} failed: {row.error}\n"
                                       f"{row.traceback}")
                done[(job.pose, job.velocity)] = row
                if log is not None:
                    print(f"{policy_name}: 1e{job.pose:+d}, 1e{job.velocity:+d} -> score "
                          f"{row['score']:.4f}", file=log)
        finally:
            bar.close()

    run(itertools.product(pose_exponents, velocity_exponents), "grid")
    if refine:
        p0, v0 = min(done, key=lambda k: done[k]["score"])
        run(itertools.product((p0 - 1, p0, p0 + 1), (v0 - 1, v0, v0 + 1)), "refinement")
    return sorted(done.values(), key=lambda r: tuple(r["exponents"]))


def format_tables(results: dict[str, list[dict]]) -> str:
    """One Markdown table per policy: score over the (pose, velocity) grid, best in bold."""
    out = []
    for name, rows in results.items():
        best = min(rows, key=lambda r: r["score"])
        pose = sorted({r["exponents"][0] for r in rows})
        vel = sorted({r["exponents"][1] for r in rows})
        table = {tuple(r["exponents"]): r for r in rows}
        out.append(f"### {name}\n\nScore (mean of Σ RMSE_true,i / error_scale_i; lower is "
                   "better) per `process_scale = (s_pose, s_vel)`; – not evaluated.\n")
        out.append("| s_pose \\ s_vel | " + " | ".join(f"1e{v}" for v in vel) + " |")
        out.append("|---|" + "---|" * len(vel))
        for p in pose:
            cells = []
            for v in vel:
                row = table.get((p, v))
                if row is None:
                    cells.append("–")
                else:
                    text = f"{row['score']:.4f}" if np.isfinite(row["score"]) else "fail"
                    cells.append(f"**{text}**" if row is best else text)
            out.append(f"| 1e{p} | " + " | ".join(cells) + " |")
        rmse = ", ".join(f"{1e3 * v:.3f}" for v in best["rmse_true"])
        out.append(f"\nBest: `process_scale = (1e{best['exponents'][0]}, "
                   f"1e{best['exponents'][1]})`, true RMSE x, y, φ = {rmse} (1e-3 m, m, rad).")
        base = table.get((0, 0))
        if base is not None:
            rmse0 = ", ".join(f"{1e3 * v:.3f}" for v in base["rmse_true"])
            out.append(f"Untuned (1, 1): score {base['score']:.4f}, true RMSE {rmse0}.\n")
    return "\n".join(out)


def _exponents(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one exponent")
    if any(abs(v) > 20 for v in values):
        raise argparse.ArgumentTypeError("exponents must lie in [-20, 20]")
    return values


def _policy(text: str) -> str:
    """A ``--policies`` name (or an alias of it in the registry) as its registry name."""
    try:
        return _policy_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _policy_name(text: str) -> str:
    try:
        name = registry.canonical_name(text)
    except ValueError:
        name = None
    if name not in POLICIES:
        raise ValueError(f"--policies must be among {', '.join(POLICIES)}, got {text!r}")
    return name


def main(argv=None) -> int:
    from experiments import cli

    parser = argparse.ArgumentParser(prog="python -m experiments.kalman_tuning",
                                     description=__doc__.splitlines()[0])
    cli.add_entries(parser, list(POLICIES), convert=_policy_name,
                    help="registry names (or aliases), comma-separated")
    cli.add_removed(parser, "--policies", "use --entries (every command's name for entries)")
    parser.add_argument("--pose-exponents", type=_exponents, default=[0, 2, 4, 6],
                        help="log10 of s_pose, comma-separated (default 0,2,4,6)")
    parser.add_argument("--velocity-exponents", type=_exponents, default=[0, 2, 4, 6, 8],
                        help="log10 of s_vel, comma-separated (default 0,2,4,6,8)")
    cli.add_seeds(parser, "100-104", count_flag=None,
                  help="training seeds on the paper track, below 10000 (default 100-104)")
    parser.add_argument("--no-refine", action="store_true")
    cli.add_out(parser, "results/user/kalman_tuning")
    cli.add_progress(parser)
    cli.add_execution(parser, workers=1)
    args = parser.parse_args(argv)
    execution = cli.execution_options(parser, args)
    if any(s < 0 or s >= FIRST_EVALUATION_SEED for s in args.seeds):
        parser.error(f"--seeds must lie in [0, {FIRST_EVALUATION_SEED}): the leaderboard "
                     "evaluates from there")
    cli.check_out_folder(parser, args.out, ("kalman_tuning.json", "kalman_tuning.md"))
    if args.out.resolve() == (cli.REPO_ROOT / "results").resolve():
        parser.error("--out must not be results/ itself (it holds the committed results)")
    cli.announce_compilation()
    tic = time.perf_counter()
    results = {name: search(name, args.pose_exponents, args.velocity_exponents, args.seeds,
                            refine=not args.no_refine, log=sys.stderr, progress=args.progress,
                            **execution)
               for name in args.entries}
    wall = time.perf_counter() - tic
    text = format_tables(results)
    print(text)
    print(f"\n{sum(len(r) for r in results.values())} configurations x {len(args.seeds)} "
          f"seeds in {wall:.0f} s", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    md = (f"# Kalman process-covariance search\n\nProduced by `python -m "
          f"experiments.kalman_tuning` (paper track, seeds {args.seeds}).\n\n{text}\n")
    targets = (args.out / "kalman_tuning.json", args.out / "kalman_tuning.md")
    with atomic_outputs(*targets) as (tmp_json, tmp_md):
        write_json_atomic(tmp_json, {"seeds": args.seeds, "wall_time_s": wall,
                                     "results": results, "meta": metadata()})
        tmp_md.write_text(md)
    cli.report_outputs(targets)
    return 0


if __name__ == "__main__":
    # The importable module's main: workers then unpickle ``experiments.kalman_tuning``.
    from experiments.kalman_tuning import main as _main

    raise SystemExit(_main())
