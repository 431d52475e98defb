"""A trained run evaluated by its framework's own API, shared by the agent tests."""

from pathlib import Path

import gymnasium as gym

from controllers.agents import algorithm_class


def sb3_episode_returns(run_dir: Path, algo: str, env_id: str, seeds, framework="torch",
                        env_kwargs=None) -> list[float]:
    """``Algo.load`` + ``VecNormalize.load`` + ``evaluate_policy``, one episode per seed, on
    the paper-reference id of the run's training env (``env_id`` without ``Random``)."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    model = algorithm_class(algo, framework).load(Path(run_dir) / f"{env_id}.zip", device="cpu")
    kwargs = env_kwargs or {}
    returns = []
    for seed in seeds:
        venv = DummyVecEnv([lambda: Monitor(gym.make(env_id.replace("Random", ""), **kwargs))])
        venv = VecNormalize.load(str(Path(run_dir) / env_id / "vecnormalize.pkl"), venv)
        venv.training, venv.norm_reward = False, False
        venv.seed(seed)
        rewards, _ = evaluate_policy(model, venv, n_eval_episodes=1, deterministic=True,
                                     return_episode_rewards=True)
        returns += rewards
    return returns
