"""Train a stable-baselines3 agent on PKMTrack: ``python -m experiments.train``.

    OMP_NUM_THREADS=1 python -m experiments.train --algo sac --env PKMTrackRandomError-v1 \
        --seed 0 --timesteps 300000

Algorithms (RL Zoo's names): ``ppo``, ``sac``, ``td3``; from sb3-contrib ``ppo_lstm``
(RecurrentPPO), ``tqc`` and ``crossq``; and ``residual`` / ``residual_ref``, SAC learning a
bounded correction on top of the Exp. 1 MPC / of the reference MPC (whose increment is then
taken from its own output, ``MPCPolicy(increment_from="planned")``).  ``--framework jax``
trains the off-policy ones with sbx.
Hyperparameters come from ``experiments/hyperparams/<algo>.yml``
in RL Zoo's format (the entry of the environment id, else ``default``); the same files train
under RL Zoo unmodified.  The learners' ids ``PKMTrackError-v1`` / ``PKMTrackRandomError-v1``
(:mod:`pkm_env.wrappers`) stack frames *inside* the environment and ``VecNormalize`` wraps
the vector environment outside: the order SB3's off-policy replay buffer needs.  PPO, SAC and
TD3 run on the native vector environment (:mod:`pkm_env.sb3`); the residual agent on SB3's
``DummyVecEnv`` (its MPC runs per copy).

The run directory is RL Zoo's: ``<out>/<algo>/<env_id>_<seed + 1>/`` (RL Zoo numbers its
experiments from 1) — by default ``--out`` is a fresh ``results/runs/<UTC time>``, so a run
never lands on a committed agent; an existing run directory is replaced only with
``--overwrite`` — holding

* ``<env_id>.zip`` — the SB3 model (no replay buffer), as ``rl_zoo3.train`` saves it,
* ``<env_id>/vecnormalize.pkl`` — SB3's ``VecNormalize`` (when ``normalize``),
* ``<env_id>/config.yml``, ``<env_id>/args.yml`` — the hyperparameters and arguments in RL
  Zoo's files, so that ``python -m rl_zoo3.enjoy --folder <out> --algo <algo> --env <env_id>
  --exp-id <seed + 1> --gym-packages pkm_env`` replays the agent (not the residual agent,
  whose MPC RL Zoo does not know),
* ``learning_curve.csv`` and ``learning_curve.png`` — periodic deterministic evaluation on
  the ``paper`` reference (PKMTrack-v1),
* ``metadata.json`` — versions, git commit, hyperparameters, seed, timesteps, wall time.

``SAC.load(run / f"{env_id}.zip")`` + ``VecNormalize.load(run / env_id / "vecnormalize.pkl",
venv)`` + ``evaluate_policy`` work on it; :func:`controllers.agents.load_agent` turns it into a
policy on the raw observation (what the leaderboard feeds).

Every argument is validated before training starts.  The run is assembled in a staging
directory and renamed into place only when complete: an interrupted run leaves the previous
complete run intact.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import tempfile
import time
from collections import OrderedDict
from datetime import datetime, timezone
from pathlib import Path

import gymnasium as gym
import numpy as np
import yaml

import pkm_env  # noqa: F401  (registers the environments)
from controllers.agents import (
    ALGORITHMS,
    FRAMEWORKS,
    RESIDUAL_BASES,
    AgentPolicy,
    ResidualMPCEnv,
    algorithm_class,
    observation_features,
)
from controllers.observer import FILTERED_IDS, OBSERVER_FILTERS
from controllers.policies import MPCPolicy
from experiments.cli import finite_number, int_at_least
from experiments.evaluation import episode_metrics, run_episode
from experiments.hyperparameters import (
    HYPERPARAMS,
    check_hyperparameters,
    load_hyperparams,
    normalize_kwargs,
    sb3_kwargs,
)
from experiments.io import write_json_atomic
from experiments.provenance import metadata as provenance
from pkm_env import DEFAULT_ERROR_SCALE
from pkm_env.wrappers import DEFAULT_FRAME_STACK, ERROR_IDS, TrackingErrorFeatures

__all__ = ["ALGOS", "DEFAULT_ENV", "EVAL_SEED", "train", "load_hyperparams", "sb3_kwargs",
           "normalize_kwargs", "make_env", "check_arguments", "check_hyperparameters",
           "run_directory", "run_name",
           "base_id", "observation_kind", "frame_stack_of", "add_observation_arguments",
           "observation_kwargs", "default_out", "main"]

ALGOS = tuple(ALGORITHMS)
#: The training environment of the committed agents: random references (the evaluation's
#: ``heldout`` family, other seeds), the learners' observation.
DEFAULT_ENV = "PKMTrackRandomError-v1"
#: Episodes of the periodic evaluation (deterministic, paper reference, fixed seeds).
EVAL_SEED = 900_000
#: Smallest component of a training reward's ``error_scale`` [m, m, rad]: a nanometre, a
#: millionth of the measurement-noise bound.  Nothing smaller means anything, and towards the
#: subnormal range the features ``(w - y) / error_scale`` overflow float32: NaN tensors.
MIN_ERROR_SCALE = 1e-9


def base_id(env_id: str) -> str:
    """The raw-observation id of ``env_id`` (``PKMTrackRandomError-v1``: ``PKMTrackRandom-v1``)."""
    return ERROR_IDS.get(env_id, FILTERED_IDS.get(env_id, env_id))


def observation_kind(env_id: str) -> str:
    """``"tracking_error"``, ``"filtered"`` or ``"raw"``: what an agent on ``env_id`` sees."""
    if env_id in ERROR_IDS:
        return "tracking_error"
    return "filtered" if env_id in FILTERED_IDS else "raw"


def frame_stack_of(env_id: str, env_kwargs: dict | None) -> int:
    """Frames the agent sees: the ``frame_stack`` argument of a *Error-v1 id, else 1."""
    if env_id not in ERROR_IDS:
        return 1
    return int((env_kwargs or {}).get("frame_stack", DEFAULT_FRAME_STACK))


def make_env(env_id: str, algo: str, n_envs: int, seed: int, residual_scale: float,
             normalize: dict | None, env_kwargs: dict | None = None):
    """The training ``VecEnv``: native vector env (or ``DummyVecEnv`` for the residual agent),
    ``VecMonitor``, then ``VecNormalize`` outside."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from pkm_env.sb3 import make_sb3_vec_env

    if algo in RESIDUAL_BASES:
        kwargs = dict(env_kwargs or {})
        stack = frame_stack_of(env_id, kwargs)
        kwargs.pop("frame_stack", None)

        def wrapper(env):
            features = TrackingErrorFeatures.from_env(env) if env_id in ERROR_IDS else None
            env = ResidualMPCEnv(env, residual_scale, RESIDUAL_BASES[algo], features=features)
            if stack > 1:
                env = gym.wrappers.FlattenObservation(
                    gym.wrappers.FrameStackObservation(env, stack))
            return env

        venv = make_vec_env(base_id(env_id), n_envs=n_envs, seed=seed, wrapper_class=wrapper,
                            env_kwargs=kwargs)
    else:
        venv = make_sb3_vec_env(env_id, n_envs, seed=seed, env_kwargs=env_kwargs)
    if normalize is not None:
        venv = VecNormalize(venv, **normalize)
    return venv


class _CurveCallback:
    """Evaluate every ``freq`` steps on the paper reference; keep the learning curve."""

    def __init__(self, env_id, algo, residual_scale, freq, episodes, env_kwargs):
        from stable_baselines3.common.callbacks import BaseCallback

        outer = self
        self.rows: list[dict] = []
        self.start = time.perf_counter()

        class Callback(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps % freq < self.training_env.num_envs:
                    outer.evaluate(self.model, self.num_timesteps)
                return True

        self.callback = Callback()
        kwargs = {k: v for k, v in (env_kwargs or {}).items()
                  if k not in ("frame_stack", "filter")}
        self.eval_env = gym.make("PKMTrack-v1", **kwargs)
        self.algo, self.residual_scale = algo, residual_scale
        self.frame_stack = frame_stack_of(env_id, env_kwargs)
        self.features = observation_features(env_id, env_kwargs)
        self.episodes = episodes

    def policy(self, model) -> AgentPolicy:
        """The model as it would be saved now, behind the common predict signature."""
        from stable_baselines3.common.vec_env import unwrap_vec_normalize

        norm = unwrap_vec_normalize(model.get_env())
        stats = {} if norm is None else {
            "obs_mean": norm.obs_rms.mean, "obs_var": norm.obs_rms.var,
            "clip_obs": norm.clip_obs, "epsilon": norm.epsilon}
        residual = None
        if self.algo in RESIDUAL_BASES:
            residual = (MPCPolicy.from_env(self.eval_env, **RESIDUAL_BASES[self.algo]),
                        self.residual_scale)
        return AgentPolicy(model, residual=residual, frame_stack=self.frame_stack,
                           features=self.features, padding="reset", **stats)

    def evaluate(self, model, timesteps: int) -> None:
        policy = self.policy(model)
        runs = [episode_metrics(run_episode(self.eval_env, policy, EVAL_SEED + k))
                for k in range(self.episodes)]
        returns = [r["return"] for r in runs]
        # Per axis in its own unit, and the board's headline metric: the mean over axes of
        # RMSE / the default error_scale (nothing averages mm with mrad), whatever scale
        # this run's reward was given.
        rmse = np.mean([r["rmse_true"] for r in runs], axis=0)
        scale = np.asarray(DEFAULT_ERROR_SCALE, dtype=np.float64)
        self.rows.append({
            "timesteps": timesteps,
            "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)),
            "mean_length": float(np.mean([r["length"] for r in runs])),
            "rmse_true_scaled": float(np.mean(rmse / scale)),
            "rmse_true_x_mm": 1e3 * float(rmse[0]),
            "rmse_true_y_mm": 1e3 * float(rmse[1]),
            "rmse_true_phi_mrad": 1e3 * float(rmse[2]),
            "wall_time_s": time.perf_counter() - self.start,
        })


def _plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    t = [r["timesteps"] for r in rows]
    m = np.array([r["mean_return"] for r in rows])
    s = np.array([r["std_return"] for r in rows])
    ax.plot(t, m, marker="o", ms=3)
    ax.fill_between(t, m - s, m + s, alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return (paper reference)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def default_out() -> Path:
    """A fresh folder for a new run: ``results/runs/<UTC time>`` (never a committed agent)."""
    from experiments.cli import repo_path

    return repo_path("results/runs") / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def run_name(env_id: str, seed: int) -> str:
    """RL Zoo's experiment folder name: ``<env_id>_<seed + 1>`` (its ids start at 1)."""
    return f"{env_id}_{int(seed) + 1}"


def run_directory(out: Path, algo: str, seed: int, env_id: str = DEFAULT_ENV) -> Path:
    """Where :func:`train` writes: ``<out>/<algo>/<env_id>_<seed + 1>``."""
    return Path(out) / algo / run_name(env_id, seed)


def check_arguments(algo, env_id, seed, timesteps, out, eval_freq, eval_episodes,
                    overwrite, env_kwargs=None) -> tuple[int | None, int, int]:
    """Validate :func:`train`'s arguments (``ValueError`` naming the argument); returns
    ``(timesteps, eval_freq, eval_episodes)`` as ints."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    if env_id not in gym.registry:
        raise ValueError(f"env_id {env_id!r} is not a registered Gymnasium environment")
    if algo in RESIDUAL_BASES and env_id in FILTERED_IDS:
        raise ValueError(f"the residual agent's MPC runs its own filter; env_id must not be an "
                         f"estimator-fed id ({sorted(FILTERED_IDS)}), got {env_id!r}")
    entry = str(gym.spec(env_id).entry_point)
    if not entry.startswith(("pkm_env.", "controllers.observer:")):
        raise ValueError(f"env_id must be a PKMTrack environment (PKMTrack*-v1), got "
                         f"{env_id!r} ({entry})")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) \
            or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}")
    if timesteps is not None:
        timesteps = _positive_int(timesteps, "timesteps")
    eval_freq = _positive_int(eval_freq, "eval_freq")
    eval_episodes = _positive_int(eval_episodes, "eval_episodes")
    if env_kwargs is not None and not isinstance(env_kwargs, dict):
        raise ValueError(f"env_kwargs must be a dict, got {env_kwargs!r}")
    _check_error_scale((env_kwargs or {}).get("error_scale"))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out {out} exists and is not a directory")
    run_dir = run_directory(out, algo, seed, env_id)
    if run_dir.exists() and not overwrite:
        raise ValueError(f"run directory {run_dir} exists; pass overwrite=True (--overwrite) "
                         "to replace it, or choose another out")
    return timesteps, eval_freq, eval_episodes


def _check_error_scale(scale) -> None:
    """``ValueError`` for an ``error_scale`` with a component below :data:`MIN_ERROR_SCALE`
    (its shape and type are the environment's to check)."""
    try:
        values = np.asarray(scale, dtype=np.float64)
    except (TypeError, ValueError):
        return
    if scale is not None and not np.all(values >= MIN_ERROR_SCALE):  # NaN fails too
        raise ValueError(f"env_kwargs error_scale must be finite numbers >= "
                         f"{MIN_ERROR_SCALE:g} (m, m, rad), got {scale!r}")


def _yaml_dump(path: Path, data: dict) -> None:
    """RL Zoo's files: an ``OrderedDict`` with sorted keys, dumped by ``yaml.dump``."""
    path.write_text(yaml.dump(OrderedDict(sorted(data.items()))))


def train(algo: str, env_id: str, seed: int, timesteps: int | None, out: Path,
          eval_freq: int = 10_000, eval_episodes: int = 2, progress: bool = True,
          env_kwargs: dict | None = None, hyperparams: dict | None = None,
          overwrite: bool = False, framework: str = "torch") -> Path:
    """Train one agent and write its run directory ``<out>/<algo>/<env_id>_<seed + 1>``;
    returns it.

    ``hyperparams`` override entries of the hyperparameter file (RL Zoo names and formats);
    ``env_kwargs`` go to the environment (e.g. ``{"frame_stack": 8}`` for a *Error-v1 id,
    ``{"filter": "sound"}`` for a *Filtered-v1 id).  ``framework="jax"`` trains with sbx
    (:data:`controllers.agents.JAX_ALGORITHMS`), several times faster off-policy on a CPU.

    Raises ``ValueError`` naming the argument — before any training — for an unknown
    ``algo`` or ``env_id``, a negative or non-integer ``seed``, ``timesteps``, ``eval_freq``
    or ``eval_episodes`` below 1, ``out`` that is a file, an existing run directory
    without ``overwrite=True``, or a ``frame_stack`` hyperparameter (see :func:`sb3_kwargs`).
    """
    timesteps, eval_freq, eval_episodes = check_arguments(
        algo, env_id, seed, timesteps, out, eval_freq, eval_episodes, overwrite, env_kwargs)
    out = Path(out)
    run_dir = run_directory(out, algo, seed, env_id)
    hp = {**load_hyperparams(algo, env_id), **(hyperparams or {})}
    if timesteps is None:  # RL Zoo writes it as a float (!!float 3e5)
        timesteps = _positive_int(int(float(hp["n_timesteps"])), "n_timesteps of the yml")
    cls = algorithm_class(algo, framework)  # ValueError if sbx is missing or has no algo
    check_hyperparameters(hp)
    kwargs = sb3_kwargs(hp)  # validates before anything is built
    # The tree the run is trained from: a commit made while it trains must not be credited.
    started_from = provenance()
    import torch

    torch.set_num_threads(1)  # small networks: one thread is faster and reproducible
    config = {k: v for k, v in hp.items() if k != "n_timesteps"}
    n_envs = int(hp.get("n_envs", 1))
    normalize = normalize_kwargs(hp)
    residual_scale = float(hp.get("residual_scale", 0.05))
    env_kwargs = dict(env_kwargs or {})
    frame_stack = frame_stack_of(env_id, env_kwargs)
    venv = make_env(env_id, algo, n_envs, seed, residual_scale, normalize, env_kwargs)
    model = cls(env=venv, seed=seed, device="cpu", verbose=0, **kwargs)
    curve = _CurveCallback(env_id, algo, residual_scale, eval_freq, eval_episodes, env_kwargs)
    tic = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=curve.callback, progress_bar=progress)
    if not curve.rows or curve.rows[-1]["timesteps"] != model.num_timesteps:
        curve.evaluate(model, model.num_timesteps)
    wall = time.perf_counter() - tic

    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out, prefix=f".{algo}-{run_dir.name}-"))
    staging.chmod(0o755)
    try:
        model.save(staging / f"{env_id}.zip")
        stats = staging / env_id
        stats.mkdir()
        if normalize is not None:
            model.get_vec_normalize_env().save(str(stats / "vecnormalize.pkl"))
        # RL Zoo's config.yml: the entry as read (n_timesteps included), strings unevaluated.
        _yaml_dump(stats / "config.yml", {**hp, "n_timesteps": timesteps})
        _yaml_dump(stats / "args.yml", {
            "algo": algo, "env": env_id, "env_kwargs": env_kwargs or None, "seed": seed,
            "n_timesteps": timesteps, "gym_packages": ["pkm_env"],
            "conf_file": str(HYPERPARAMS / f"{algo}.yml"),
            "hyperparams": dict(hyperparams) if hyperparams else None, "device": "cpu",
            "vec_env": "dummy" if algo in RESIDUAL_BASES else "pkm_env.sb3.NativeVecEnv",
            "trained_with": "experiments.train",
        })
        with (staging / "learning_curve.csv").open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(curve.rows[0]))
            writer.writeheader()
            writer.writerows(curve.rows)
        _plot(curve.rows, staging / "learning_curve.png", f"{algo} seed {seed} on {env_id}")
        meta = {
            "format": "rl-zoo", "model": f"{env_id}.zip",
            "algo": algo, "env_id": env_id, "seed": seed, "timesteps": int(model.num_timesteps),
            "wall_time_s": wall, "hyperparameters": config, "normalize": normalize is not None,
            "framework": framework,
            "residual_scale": residual_scale if algo in RESIDUAL_BASES else None,
            "frame_stack": frame_stack,
            "observation": observation_kind(env_id),
            "mpc": RESIDUAL_BASES.get(algo),
            "env_kwargs": env_kwargs, **started_from, "final_eval": curve.rows[-1],
        }
        write_json_atomic(staging / "metadata.json", meta)
        _replace_directory(staging, run_dir, overwrite)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    venv.close()
    return run_dir


def _replace_directory(staging: Path, run_dir: Path, overwrite: bool) -> None:
    """Move the complete ``staging`` onto ``run_dir``.  An old run (only with ``overwrite``)
    is first renamed aside and deleted only after the new one is in place."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if run_dir.exists():
        if not overwrite:  # it appeared while we trained: keep both, lose nothing
            kept = Path(tempfile.mkdtemp(dir=run_dir.parent, prefix=f"{run_dir.name}.new-"))
            os.replace(staging, kept)
            raise ValueError(f"run directory {run_dir} appeared during training; the new run "
                             f"is in {kept} (pass --overwrite to replace)")
        old = Path(tempfile.mkdtemp(dir=run_dir.parent, prefix=f".{run_dir.name}-old-"))
        os.replace(run_dir, old / run_dir.name)
    try:
        os.replace(staging, run_dir)
    except BaseException:
        if old is not None:
            os.replace(old / run_dir.name, run_dir)
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


_positive_scale = finite_number("--error-scale takes three finite numbers > 0 (x, y [m], "
                                "phi [rad])", strict=True)


def _error_scale(text: str) -> float:
    """``--error-scale``'s type: a finite number of at least :data:`MIN_ERROR_SCALE`."""
    value = _positive_scale(text)
    if value < MIN_ERROR_SCALE:
        raise argparse.ArgumentTypeError(f"--error-scale {text} is below {MIN_ERROR_SCALE:g}, "
                                         "the smallest error scale (m, rad) it takes")
    return value


def add_observation_arguments(parser: argparse.ArgumentParser) -> None:
    """The learner-side options shared by ``train`` and ``sweep``."""
    parser.add_argument("--action-cost", default=None,
                        type=finite_number("--action-cost must be a finite number >= 0"),
                        help="the training reward's effort weight (env argument action_cost; "
                             "default the env's 0.1); evaluations rank by RMSE either way")
    parser.add_argument("--error-scale", nargs=3, default=None, type=_error_scale,
                        metavar=("X", "Y", "PHI"),
                        help="the training reward's error scale in m, m, rad (env argument "
                             "error_scale, also the unit of the tracking-error features; "
                             "default the env's 5e-3 5e-3 1e-2); evaluations rank by the "
                             "board's scale either way")
    parser.add_argument("--frame-stack", type=int_at_least("--frame-stack", 1), default=None,
                        help=f"frames of a *Error-v1 env (default {DEFAULT_FRAME_STACK})")
    parser.add_argument("--observer-filter", choices=OBSERVER_FILTERS, default=None,
                        help="the filter of a *Filtered-v1 env (default set)")
    parser.add_argument("--framework", choices=FRAMEWORKS, default="torch",
                        help="torch: stable-baselines3 / sb3-contrib (default); jax: sbx")


def observation_kwargs(parser: argparse.ArgumentParser, args) -> dict | None:
    """``env_kwargs`` of ``--frame-stack`` / ``--observer-filter`` (checked against --env),
    ``--action-cost`` and ``--error-scale``."""
    if args.frame_stack is not None and args.env not in ERROR_IDS:
        parser.error(f"--frame-stack needs one of {sorted(ERROR_IDS)}, got --env {args.env}")
    if args.observer_filter is not None and args.env not in FILTERED_IDS:
        parser.error(f"--observer-filter needs one of {sorted(FILTERED_IDS)}, got --env "
                     f"{args.env}")
    kwargs = {}
    if args.frame_stack is not None:
        kwargs["frame_stack"] = args.frame_stack
    if args.observer_filter is not None:
        kwargs["filter"] = args.observer_filter
    if args.action_cost is not None:
        kwargs["action_cost"] = args.action_cost
    if args.error_scale is not None:
        kwargs["error_scale"] = list(args.error_scale)
    return kwargs or None


def main(argv=None) -> int:
    from experiments import cli

    parser = argparse.ArgumentParser(prog="python -m experiments.train",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=ALGOS, required=True)
    parser.add_argument("--env", default=DEFAULT_ENV)
    parser.add_argument("--seed", type=int_at_least("--seed", 0), default=0)
    parser.add_argument("--timesteps", type=int_at_least("--timesteps", 1), default=None,
                        help="default: n_timesteps of the hyperparameter file")
    parser.add_argument("--out", type=Path, default=None,
                        help="root of <algo>/<env>_<seed+1> (default: a fresh "
                             "<repository>/results/runs/<time>)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing <out>/<algo>/<env>_<seed+1>")
    parser.add_argument("--eval-freq", type=int_at_least("--eval-freq", 1), default=10_000)
    parser.add_argument("--eval-episodes", type=int_at_least("--eval-episodes", 1), default=2)
    cli.add_progress(parser)
    add_observation_arguments(parser)
    args = parser.parse_args(argv)
    out = default_out() if args.out is None else args.out
    env_kwargs = observation_kwargs(parser, args)
    try:
        check_arguments(args.algo, args.env, args.seed, args.timesteps, out, args.eval_freq,
                        args.eval_episodes, args.overwrite, env_kwargs)
    except ValueError as exc:
        parser.error(str(exc))
    cli.announce_compilation()
    run_dir = train(args.algo, args.env, args.seed, args.timesteps, out, args.eval_freq,
                    args.eval_episodes, args.progress, env_kwargs=env_kwargs,
                    overwrite=args.overwrite, framework=args.framework)
    meta = json.loads((run_dir / "metadata.json").read_text())
    print(f"{run_dir}: {meta['timesteps']} steps in {meta['wall_time_s']:.0f} s, "
          f"final return {meta['final_eval']['mean_return']:.1f}")
    cli.report_outputs([run_dir])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
