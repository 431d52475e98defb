"""SB3 throughput on PKMTrack: the native-vector adapter against ``DummyVecEnv``.

Measures, on the learners' environment (``PKMTrackRandomError-v1`` by default):

1. raw ``VecEnv`` stepping (random actions, no learning), ``NativeVecEnv`` vs ``DummyVecEnv``;
2. SB3 PPO ``learn`` with each (steps/s, ``n_envs`` copies, PPO settings of
   ``experiments/hyperparams/ppo.yml``);
3. SB3 SAC, TD3 and the residual SAC ``learn`` on one environment past ``learning_starts``
   (steps/s), the settings of ``sac.yml`` / ``td3.yml`` / ``residual.yml``.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_sb3.py --ppo-steps 20000

Wall-clock on a shared machine: run it alone.  One torch thread (as ``experiments.train``).
"""

from __future__ import annotations

from experiments.threads import one_thread_default

one_thread_default()  # before numpy

import argparse  # noqa: E402
import time  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from experiments import cli  # noqa: E402


def _venvs(env_id: str, n: int):
    from stable_baselines3.common.env_util import make_vec_env

    from pkm_env.sb3 import make_sb3_vec_env

    return {"native": lambda: make_sb3_vec_env(env_id, n, seed=0),
            "dummy": lambda: make_vec_env(env_id, n_envs=n, seed=0)}


def bench_stepping(env_id: str, n: int, steps: int) -> dict:
    out = {}
    for name, make in _venvs(env_id, n).items():
        venv = make()
        venv.reset()
        rng = np.random.default_rng(0)
        actions = (0.05 * rng.uniform(-1, 1, (steps, n, 4))).astype(np.float32)
        tic = time.perf_counter()
        for a in actions:
            venv.step(a)
        out[name] = steps * n / (time.perf_counter() - tic)
        venv.close()
    return out


def bench_ppo(env_id: str, n: int, steps: int) -> dict:
    import stable_baselines3 as sb3
    from stable_baselines3.common.vec_env import VecNormalize

    from experiments.hyperparameters import load_hyperparams, normalize_kwargs, sb3_kwargs

    out = {}
    for name, make in _venvs(env_id, n).items():
        hp = load_hyperparams("ppo", env_id)
        venv = VecNormalize(make(), **normalize_kwargs(hp))
        model = sb3.PPO(env=venv, seed=0, device="cpu", verbose=0, **sb3_kwargs(hp))
        tic = time.perf_counter()
        model.learn(total_timesteps=steps)
        out[name] = model.num_timesteps / (time.perf_counter() - tic)
    return out


def bench_off_policy(algo: str, env_id: str, steps: int) -> float:
    """Steps/s of ``learn`` past ``learning_starts``, on the training env of
    ``experiments.train`` (native vector env; ``DummyVecEnv`` + MPC for ``residual``)."""
    import stable_baselines3 as sb3

    from experiments.hyperparameters import load_hyperparams, normalize_kwargs, sb3_kwargs
    from experiments.train import make_env

    hp = load_hyperparams(algo, env_id)
    kwargs = sb3_kwargs(hp)
    start = int(kwargs.get("learning_starts", 100))
    venv = make_env(env_id, algo, 1, 0, float(hp.get("residual_scale", 0.05)),
                    normalize_kwargs(hp))
    cls = {"sac": sb3.SAC, "td3": sb3.TD3, "residual": sb3.SAC}[algo]
    model = cls(env=venv, seed=0, device="cpu", verbose=0, **kwargs)
    model.learn(total_timesteps=start)  # collection only
    tic = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - tic)


def main(argv=None) -> int:
    import torch

    import pkm_env  # noqa: F401

    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="PKMTrackRandomError-v1")
    parser.add_argument("--n-envs", type=cli.int_at_least("--n-envs"), default=8)
    parser.add_argument("--step-steps", type=cli.int_at_least("--step-steps"), default=2000)
    parser.add_argument("--ppo-steps", type=cli.int_at_least("--ppo-steps"), default=20_000)
    parser.add_argument("--off-policy-steps", type=cli.int_at_least("--off-policy-steps"),
                        default=2000)
    args = parser.parse_args(argv)
    if args.env not in gym.registry:
        parser.error(f"--env {args.env!r} is not registered")
    step = bench_stepping(args.env, args.n_envs, args.step_steps)
    print(f"VecEnv.step, {args.n_envs} envs, random actions: native {step['native']:.0f} "
          f"steps/s, DummyVecEnv {step['dummy']:.0f} steps/s "
          f"({step['native'] / step['dummy']:.1f}x)")
    ppo = bench_ppo(args.env, args.n_envs, args.ppo_steps)
    print(f"PPO learn, {args.n_envs} envs, {args.ppo_steps} steps: native "
          f"{ppo['native']:.0f} steps/s, DummyVecEnv {ppo['dummy']:.0f} steps/s "
          f"({ppo['native'] / ppo['dummy']:.2f}x)")
    for algo in ("sac", "td3", "residual"):
        rate = bench_off_policy(algo, args.env, args.off_policy_steps)
        print(f"{algo.upper()} learn, 1 env, {args.off_policy_steps} steps after "
              f"learning_starts: {rate:.0f} steps/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
