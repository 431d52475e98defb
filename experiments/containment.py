"""Does the filter's box hold the true state?  ``python -m experiments.containment``.

Privileged evaluation (the policy never sees it; :func:`experiments.evaluation.
containment_episode` measures it): the fractions of steps with each state component inside
the filter's box, with the whole pose inside and with the whole state inside are the
*containment* of every record of :mod:`experiments.episodes`: the figures of
``results/table1.md`` and of the MPC entries of the leaderboard.

The CLI runs the study of ``docs/model.md`` ("Model-error bound"): positional and
incremental point MPC with the paper's rho (``filter="set"``) and the sound filter
(``filter="sound"``) on ``PKMTrack-v1``, ``PKMTrackRandom-v1`` and the +20 % mass track,
printing containment per axis and the true RMSE (the price of the wider box).  Its episodes
are :class:`~experiments.episodes.EpisodeJob` s, one record each, pooled per configuration.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401  (registers the environments)
from experiments import campaign, episodes
from experiments.episodes import EpisodeJob
from experiments.tracks import TRACKS as _BOARD_TRACKS

__all__ = ["study_job", "summarize_containment", "TRACKS", "main"]

#: The three tracks of the study, the board's (:mod:`experiments.tracks`): (env id, env kwargs).
TRACKS = {name: (env_id, kwargs) for name, (env_id, kwargs, _) in _BOARD_TRACKS.items()}


def study_job(track: str, algorithm: str, filt: str, incremental_form: str | None,
              seed: int) -> EpisodeJob:
    """One episode of the study: the point MPC ``algorithm`` with filter ``filt`` (and
    ``incremental_form``, None for the policy's default) on ``track``, noise seed ``seed``."""
    env_id, kwargs = TRACKS[track]
    options = {"algorithm": algorithm, "filter": filt}
    if incremental_form is not None:
        options["incremental_form"] = incremental_form
    return EpisodeJob(f"mpc-{algorithm}-{filt}", "", env_id, kwargs, seed, track,
                      json.dumps(options, sort_keys=True))


def _policy(job: EpisodeJob, env):
    from controllers.policies import MPCPolicy

    return MPCPolicy.from_env(env, **json.loads(job.options))


def summarize_containment(records: list[dict]) -> dict:
    """Containment over all steps of the episodes ``records`` (pooled: each episode weighs
    with its compared steps, ``length - 1``), per axis and as a whole; the mean true RMSE
    and the failures."""
    shares = np.array([r["containment"] for r in records], dtype=float)  # (n, 8)
    steps = np.array([r["length"] - 1 for r in records], dtype=float)
    pooled = (steps @ shares) / steps.sum()
    return {
        "steps": int(steps.sum()),
        "state_per_axis": pooled[:6].tolist(),
        "pose": float(pooled[6]),
        "state": float(pooled[7]),
        "rmse_true": np.mean([r["rmse_true"] for r in records], axis=0).tolist(),
        "failures": int(sum(r["failed"] for r in records)),
    }


def _format(rows: list[dict]) -> str:
    lines = [
        "| track | algorithm | filter | state in box per axis (x, y, φ, ẋ, ẏ, φ̇) [%] "
        "| pose [%] | state [%] | true RMSE x, y, φ [1e-3] | failures |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c = r["containment"]
        per = ", ".join(f"{100 * v:.2f}" for v in c["state_per_axis"])
        rmse = ", ".join(f"{1e3 * v:.3f}" for v in c["rmse_true"])
        lines.append(f"| {r['track']} | {r['algorithm']} | {r['filter']} | {per} | "
                     f"{100 * c['pose']:.2f} | {100 * c['state']:.2f} | {rmse} | "
                     f"{c['failures']} |")
    return "\n".join(lines)


#: The first noise seed of ``--episodes N`` (seeds 40000 … 40000 + N - 1).
FIRST_SEED = 40000


def main(argv=None) -> int:
    from experiments import cli

    parser = argparse.ArgumentParser(prog="python -m experiments.containment",
                                     description=__doc__.splitlines()[0])
    cli.add_episodes(parser, None, help=f"noise seeds per configuration, {FIRST_SEED} … "
                                        f"{FIRST_SEED} + N - 1 (default 5)")
    cli.add_seeds(parser, None, help="the noise seeds instead, e.g. 40000-40004")
    cli.add_removed(parser, "--first-seed", "give the seeds themselves, e.g. --seeds "
                                            "40000-40004")
    cli.add_tracks(parser, default=list(TRACKS), choices=list(TRACKS))
    cli.add_list(parser, "--algorithms", ["positional", "incremental"],
                 choices=["positional", "incremental"])
    cli.add_list(parser, "--filters", ["set", "sound"], choices=["set", "sound"])
    parser.add_argument("--incremental-form", choices=["model", "printed"], default=None,
                        help="passed to MPCPolicy (default: the policy's own default)")
    cli.add_out(parser, None, help="folder for containment.json")
    cli.add_progress(parser)
    args = parser.parse_args(argv)
    if args.seeds is None:
        args.seeds = list(range(FIRST_SEED, FIRST_SEED + (args.episodes or 5)))
    elif args.episodes is not None:
        parser.error("--seeds and --episodes exclude each other: give the seeds or their count")
    if args.out is not None and args.out.suffix == ".json" and not args.out.is_dir():
        parser.error(f"--out is a folder (it receives containment.json), got the file name "
                     f"{args.out}; e.g. --out {args.out.with_suffix('')}")
    cli.check_out_folder(parser, args.out, ["containment.json"])
    from controllers.model_error import model_error_bound
    from controllers.policies import nominal_model_of
    from experiments.io import write_json_atomic
    from experiments.provenance import metadata

    seeds = args.seeds
    cli.announce_compilation()
    bound = model_error_bound(nominal_model_of(gym.make("PKMTrack-v1")))
    print("model-error bound (x, y, φ, ẋ, ẏ, φ̇):", ", ".join(f"{v:.3g}" for v in bound))
    rows = []
    tic = time.perf_counter()
    configs = [(t, a, f, args.incremental_form if a == "incremental" else None)
               for t in args.tracks for a in args.algorithms for f in args.filters]
    jobs = {config: [study_job(*config, seed) for seed in seeds] for config in configs}
    result = campaign.run_campaign([j for js in jobs.values() for j in js],
                                   functools.partial(episodes.run_job, make_policy=_policy),
                                   campaign.MemoryStore(), episodes.validate_record,
                                   progress=args.progress, progress_label="containment")
    result.raise_on_failure()
    for (track, algorithm, filt, form), js in jobs.items():
        rows.append({"track": track, "algorithm": algorithm, "filter": filt,
                     "incremental_form": form, "containment": summarize_containment(
                         [result.records[j.key] for j in js])})
    print(_format(rows))
    print(f"\n{len(rows)} configurations x {len(seeds)} seeds in "
          f"{time.perf_counter() - tic:.0f} s", file=sys.stderr)
    if args.out is not None:
        target = args.out / "containment.json"
        write_json_atomic(target, {"seeds": seeds, "model_error_bound": bound.tolist(),
                                   "rows": rows, "meta": metadata()})
        cli.report_outputs([target])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
