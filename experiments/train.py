"""Train a stable-baselines3 agent on PKMTrack: ``python -m experiments.train``.

    python -m experiments.train --algo sac --env PKMTrack-v0 --seed 0 --timesteps 60000

Algorithms: ``ppo``, ``sac``, ``td3`` and ``residual`` (SAC learning a bounded correction on
top of ``MPCPolicy``'s torque).  Hyperparameters come from ``experiments/hyperparams/<algo>.yml``
in RL Zoo's format (the entry of the environment id, else ``default``).  The run directory
(``--out``/``<algo>/seed<k>``) receives

* ``model.zip`` — the SB3 model (no replay buffer),
* ``normalization.json`` — the observation-normalisation statistics (when ``normalize``),
* ``learning_curve.csv`` and ``learning_curve.png`` — periodic deterministic evaluation on
  the ``paper`` reference (PKMTrack-v0),
* ``metadata.json`` — versions, git commit, hyperparameters, seed, timesteps, wall time.

Files are written atomically; an interrupted run leaves the previous complete run intact.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import yaml

import pkm_env  # noqa: F401  (registers the environments)
from controllers.agents import RESIDUAL_MPC, AgentPolicy, ResidualMPCEnv
from controllers.policies import MPCPolicy
from experiments.evaluation import episode_metrics, run_episode, write_json_atomic

HYPERPARAMS = Path(__file__).parent / "hyperparams"
ALGOS = ("ppo", "sac", "td3", "residual")
#: Episodes of the periodic evaluation (deterministic, paper reference, fixed seeds).
EVAL_SEED = 900_000


def load_hyperparams(algo: str, env_id: str, directory: Path = HYPERPARAMS) -> dict:
    """The RL-Zoo-format entry for ``env_id`` (or ``default``) of ``<directory>/<algo>.yml``."""
    path = directory / f"{algo}.yml"
    if not path.is_file():
        raise ValueError(f"no hyperparameter file {path}")
    table = yaml.safe_load(path.read_text())
    entry = table.get(env_id, table.get("default"))
    if entry is None:
        raise ValueError(f"{path} has neither {env_id!r} nor 'default'")
    return dict(entry)


def _zoo_value(text):
    """RL Zoo writes ``policy_kwargs`` and ``normalize`` as Python expressions."""
    if not isinstance(text, str):
        return text
    import torch.nn as nn

    return eval(text, {"__builtins__": {}}, {"dict": dict, "nn": nn})  # noqa: S307


def make_env(env_id: str, algo: str, n_envs: int, seed: int, residual_scale: float,
             normalize: dict | None, frame_stack: int, env_kwargs: dict | None = None):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize

    def wrapper(env):
        return ResidualMPCEnv(env, residual_scale) if algo == "residual" else env

    venv = make_vec_env(env_id, n_envs=n_envs, seed=seed, wrapper_class=wrapper,
                        env_kwargs=env_kwargs)
    # Stack, then normalise the stacked observation: off-policy algorithms store the
    # un-normalised observation of the outermost VecNormalize in their replay buffer.
    if frame_stack > 1:
        venv = VecFrameStack(venv, frame_stack)
    if normalize is not None:
        venv = VecNormalize(venv, **normalize)
    return venv


class _CurveCallback:
    """Evaluate every ``freq`` steps on the paper reference; keep the learning curve."""

    def __init__(self, env_id, algo, residual_scale, frame_stack, freq, episodes, env_kwargs):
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
        self.eval_env = gym.make(env_id.replace("Random", ""), **(env_kwargs or {}))
        self.algo, self.residual_scale, self.frame_stack = algo, residual_scale, frame_stack
        self.episodes = episodes

    def policy(self, model) -> AgentPolicy:
        """The model as it would be saved now, behind the common predict signature."""
        from stable_baselines3.common.vec_env import unwrap_vec_normalize

        norm = unwrap_vec_normalize(model.get_env())
        stats = {} if norm is None else {
            "obs_mean": norm.obs_rms.mean, "obs_var": norm.obs_rms.var,
            "clip_obs": norm.clip_obs, "epsilon": norm.epsilon}
        residual = None
        if self.algo == "residual":
            residual = (MPCPolicy.from_env(self.eval_env, **RESIDUAL_MPC), self.residual_scale)
        return AgentPolicy(model, residual=residual, frame_stack=self.frame_stack, **stats)

    def evaluate(self, model, timesteps: int) -> None:
        policy = self.policy(model)
        runs = [episode_metrics(run_episode(self.eval_env, policy, EVAL_SEED + k))
                for k in range(self.episodes)]
        returns = [r["return"] for r in runs]
        self.rows.append({
            "timesteps": timesteps,
            "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)),
            "mean_length": float(np.mean([r["length"] for r in runs])),
            "mean_rmse_true_mm": 1e3 * float(np.mean([r["rmse_true"] for r in runs])),
            "wall_time_s": time.perf_counter() - self.start,
        })


def _git_commit() -> str:
    """HEAD of the repository, with ``+dirty`` if tracked files had uncommitted changes."""
    def git(*args) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=10).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (commit or "unknown") + ("+dirty" if commit and dirty else "")


def _versions() -> dict:
    import stable_baselines3
    import torch

    return {"python": platform.python_version(), "numpy": np.__version__,
            "gymnasium": gym.__version__, "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "pkm_track": pkm_env.__version__,
            "machine": platform.machine()}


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


def train(algo: str, env_id: str, seed: int, timesteps: int | None, out: Path,
          eval_freq: int = 10_000, eval_episodes: int = 2, progress: bool = True,
          env_kwargs: dict | None = None, hyperparams: dict | None = None) -> Path:
    """Train one agent and write its run directory; returns the directory.

    ``hyperparams`` override entries of the hyperparameter file (RL Zoo names and formats).
    """
    import stable_baselines3 as sb3
    import torch

    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    torch.set_num_threads(1)  # small networks: one thread is faster and reproducible
    hp = {**load_hyperparams(algo, env_id), **(hyperparams or {})}
    timesteps = int(hp.pop("n_timesteps")) if timesteps is None else int(timesteps)
    hp.pop("n_timesteps", None)
    config = dict(hp)
    n_envs = int(hp.pop("n_envs", 1))
    normalize = _zoo_value(hp.pop("normalize", False))
    if normalize is True:
        normalize = {}
    normalize = normalize or None
    residual_scale = float(hp.pop("residual_scale", 0.05))
    frame_stack = int(hp.pop("frame_stack", 1))
    if "policy_kwargs" in hp:
        hp["policy_kwargs"] = _zoo_value(hp["policy_kwargs"])
    noise_type, noise_std = hp.pop("noise_type", None), hp.pop("noise_std", None)
    venv = make_env(env_id, algo, n_envs, seed, residual_scale, normalize, frame_stack,
                    env_kwargs)
    if noise_type is not None:
        from stable_baselines3.common.noise import NormalActionNoise

        if noise_type != "normal":
            raise ValueError(f"noise_type {noise_type!r} not supported (use 'normal')")
        hp["action_noise"] = NormalActionNoise(np.zeros(4), noise_std * np.ones(4))
    cls = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3, "residual": sb3.SAC}[algo]
    model = cls(env=venv, seed=seed, device="cpu", verbose=0, **hp)
    curve = _CurveCallback(env_id, algo, residual_scale, frame_stack, eval_freq, eval_episodes,
                           env_kwargs)
    tic = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=curve.callback, progress_bar=progress)
    if not curve.rows or curve.rows[-1]["timesteps"] != model.num_timesteps:
        curve.evaluate(model, model.num_timesteps)
    wall = time.perf_counter() - tic

    run_dir = out / algo / f"seed{seed}"
    staging = Path(tempfile.mkdtemp(dir=out, prefix=f".{algo}-seed{seed}-"))
    staging.chmod(0o755)
    try:
        model.save(staging / "model.zip")
        if normalize is not None:
            final = curve.policy(model)
            write_json_atomic(staging / "normalization.json", {
                "obs_mean": final.obs_mean.tolist(), "obs_var": final.obs_var.tolist(),
                "clip_obs": float(final.clip_obs), "epsilon": float(final.epsilon),
            })
        with (staging / "learning_curve.csv").open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(curve.rows[0]))
            writer.writeheader()
            writer.writerows(curve.rows)
        _plot(curve.rows, staging / "learning_curve.png", f"{algo} seed {seed} on {env_id}")
        meta = {
            "algo": algo, "env_id": env_id, "seed": seed, "timesteps": int(model.num_timesteps),
            "wall_time_s": wall, "hyperparameters": config, "normalize": normalize is not None,
            "residual_scale": residual_scale if algo == "residual" else None,
            "frame_stack": frame_stack,
            "mpc": RESIDUAL_MPC if algo == "residual" else None,
            "env_kwargs": env_kwargs or {}, "git_commit": _git_commit(),
            "versions": _versions(), "final_eval": curve.rows[-1],
        }
        write_json_atomic(staging / "metadata.json", meta)
        if run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, run_dir)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    venv.close()
    return run_dir


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=ALGOS, required=True)
    parser.add_argument("--env", default="PKMTrack-v0")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timesteps", type=int, default=None,
                        help="default: n_timesteps of the hyperparameter file")
    parser.add_argument("--out", type=Path, default=Path("results/agents"))
    parser.add_argument("--eval-freq", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    run_dir = train(args.algo, args.env, args.seed, args.timesteps, args.out,
                    args.eval_freq, args.eval_episodes, not args.no_progress)
    meta = json.loads((run_dir / "metadata.json").read_text())
    print(f"{run_dir}: {meta['timesteps']} steps in {meta['wall_time_s']:.0f} s, "
          f"final return {meta['final_eval']['mean_return']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
