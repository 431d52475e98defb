"""Does the filter's box hold the true state?  ``python -m experiments.containment``.

Privileged evaluation (the policy never sees it): after every ``env.step`` the true state
``x_t = (info["true_pose"], info["true_velocity"])`` is compared with the box
``[lower, upper]`` that the policy's filter reports for that step
(``policy.diagnostics(0)`` after ``predict`` on the observation of ``x_t``).  The fractions of
steps with each state component inside, with the whole pose inside and with the whole state
inside are the *containment* figures of ``results/table1.md`` and of the MPC entries of the
leaderboard.

The CLI runs the study of ``docs/model.md`` ("Model-error bound"): positional and
incremental point MPC with the paper's rho (``filter="set"``) and the sound filter
(``filter="sound"``) on ``PKMTrack-v1``, ``PKMTrackRandom-v1`` and the +20 % mass track,
printing containment per axis and the true RMSE (the price of the wider box).
"""

from __future__ import annotations

import argparse
import sys
import time

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401  (registers the environments)
from experiments.tracks import TRACKS as _BOARD_TRACKS
from pkm_env.robot import POSE_DIM

__all__ = ["TrueStateRecorder", "containment_episode", "containment_fractions",
           "summarize_containment", "TRACKS", "main"]

#: The three tracks of the study, the board's (:mod:`experiments.tracks`): (env id, env kwargs).
TRACKS = {name: (env_id, kwargs) for name, (env_id, kwargs, _) in _BOARD_TRACKS.items()}

AXES = ("x", "y", "phi", "x_dot", "y_dot", "phi_dot")


class TrueStateRecorder(gym.Wrapper):
    """Records the true state ``(info["true_pose"], info["true_velocity"])`` after each step."""

    def __init__(self, env) -> None:
        super().__init__(env)
        self.states: list[np.ndarray] = []

    def reset(self, **kwargs):
        self.states = []
        return self.env.reset(**kwargs)

    def step(self, action):
        out = self.env.step(action)
        info = out[-1]
        self.states.append(np.concatenate([info["true_pose"], info["true_velocity"]]))
        return out


def containment_episode(env, policy, seed: int, options: dict | None = None) -> dict:
    """Run one episode (``experiments.evaluation.run_episode``) and compare the policy's box
    with the true state at every step.

    ``policy`` must have ``predict`` and ``diagnostics(row)`` returning an object with
    ``lower`` and ``upper`` (6,) (``MPCPolicy``).  The box the policy reports after ``predict``
    on the observation of ``x_t`` is compared with ``x_t`` for ``t = 1 … T-1`` (the prior box
    of ``t = 0`` is not a filter output; after the last step nothing is predicted).  Returns
    ``record`` (the ``EpisodeRecord``), ``inside (T-1, 6)`` bool, ``excess (T-1, 6)``
    (distance outside the box, 0 inside), ``half_width (T-1, 6)``, ``true_error (T, 3)`` and
    ``termination``.
    """
    from experiments.evaluation import run_episode

    recorder = TrueStateRecorder(env)
    boxes = []  # the box reported after each predict (copies: the filter updates in place)
    in_set = []  # exact membership of the state in the filter's set, tested at the step

    def record_box(step, diag):
        boxes.append((np.array(diag.lower, dtype=float), np.array(diag.upper, dtype=float)))
        contains = getattr(diag, "contains", None)
        if contains is not None:
            # The recorder holds the state this observation measured (none yet at t = 0,
            # whose prior set is not a filter output and is dropped below).
            in_set.append(bool(contains(np.asarray(recorder.states[-1], dtype=float)))
                          if recorder.states else True)

    record = run_episode(recorder, policy, seed=seed, options=options, callback=record_box)
    states = np.array(recorder.states[:-1])
    lower = np.array([b[0] for b in boxes[1:]])
    upper = np.array([b[1] for b in boxes[1:]])
    return {
        "record": record,
        "in_set": np.array(in_set[1:], dtype=bool) if in_set else None,
        "inside": (states >= lower) & (states <= upper),
        "excess": np.maximum(lower - states, 0.0) + np.maximum(states - upper, 0.0),
        "half_width": 0.5 * (upper - lower),
        "true_error": record.true_error,
        "termination": record.termination,
    }


def containment_fractions(inside: np.ndarray) -> dict:
    """Per-axis, whole-pose and whole-state fractions of the steps in ``inside (T, 6)``."""
    inside = np.asarray(inside, dtype=bool)
    return {
        "state_per_axis": inside.mean(axis=0).tolist(),
        "pose": float(inside[:, :POSE_DIM].all(axis=1).mean()),
        "state": float(inside.all(axis=1).mean()),
    }


def summarize_containment(episodes: list[dict]) -> dict:
    """Containment over all steps of ``episodes`` (pooled), per axis and as a whole."""
    inside = np.concatenate([e["inside"] for e in episodes])
    excess = np.concatenate([e["excess"] for e in episodes])
    half = np.concatenate([e["half_width"] for e in episodes])
    err = [np.sqrt(np.mean(e["true_error"] ** 2, axis=0)) for e in episodes]
    return {
        "steps": int(len(inside)),
        **containment_fractions(inside),
        "max_excess": excess.max(axis=0).tolist(),
        "median_half_width": np.median(half, axis=0).tolist(),
        "rmse_true": np.mean(err, axis=0).tolist(),
        "failures": int(sum(e["termination"] != "" for e in episodes)),
    }


def _study(track: str, algorithm: str, filt: str, seeds, incremental_form,
           bar=None) -> dict:
    from controllers.policies import MPCPolicy

    env_id, kwargs = TRACKS["heldout" if track == "random" else track]
    env = gym.make(env_id, **kwargs)
    extra = {} if incremental_form is None else {"incremental_form": incremental_form}
    policy = MPCPolicy.from_env(env, algorithm=algorithm, filter=filt, **extra)
    episodes = []
    for seed in seeds:
        episodes.append(containment_episode(env, policy, seed))
        if bar is not None:
            bar.update(1)
    env.close()
    return summarize_containment(episodes)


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
    from experiments.evaluation import progress_bar
    from experiments.io import write_json_atomic
    from experiments.provenance import metadata

    seeds = args.seeds
    cli.announce_compilation()
    bound = model_error_bound(nominal_model_of(gym.make("PKMTrack-v1")))
    print("model-error bound (x, y, φ, ẋ, ẏ, φ̇):", ", ".join(f"{v:.3g}" for v in bound))
    rows = []
    tic = time.perf_counter()
    configs = [(t, a, f) for t in args.tracks for a in args.algorithms for f in args.filters]
    bar = progress_bar(len(configs) * len(seeds), "containment", args.progress)
    try:
        for track, algorithm, filt in configs:
            form = args.incremental_form if algorithm == "incremental" else None
            rows.append({"track": track, "algorithm": algorithm, "filter": filt,
                         "incremental_form": form,
                         "containment": _study(track, algorithm, filt, seeds, form, bar)})
    finally:
        bar.close()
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
