"""sb3-contrib learners (RecurrentPPO, TQC, CrossQ) and the estimator-fed observation:
RL Zoo trains and replays them with our files, experiments.train writes them, and
load_agent runs them on the raw observation exactly as SB3 runs them on their own env.

Budgets are a few hundred steps: these test the pipeline, not learning.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from _agents import sb3_episode_returns

import pkm_env  # noqa: F401  (registers the environments)
from controllers.agents import algorithm_class, load_agent
from controllers.observer import FilterObserver
from experiments.evaluation import episode_metrics, run_episode
from experiments.train import EVAL_SEED, train

#: RL Zoo and sb3-contrib trainings: `pytest -m slow`.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
ZOO_ENV = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
FILTERED = "PKMTrackRandomFiltered-v1"
ERROR = "PKMTrackRandomError-v1"
#: (algo, env id, extra RL Zoo arguments, steps)
ZOO_CASES = [
    ("ppo_lstm", ERROR, ["--env-kwargs", "frame_stack:1"], 4096),
    ("tqc", FILTERED, ["--hyperparams", "learning_starts:100"], 300),
    ("crossq", FILTERED, ["--hyperparams", "learning_starts:100"], 300),
    ("ppo", FILTERED, [], 4096),
]


def _run(module, *args, cwd):
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600, env=ZOO_ENV)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout + proc.stderr


@pytest.mark.parametrize("algo, env_id, extra, n", ZOO_CASES)
def test_rl_zoo_trains_and_enjoys_with_our_files(algo, env_id, extra, n, tmp_path):
    logs = tmp_path / "logs"
    text = _run("rl_zoo3.train", "--algo", algo, "--env", env_id, "--gym-packages", "pkm_env",
                "-n", str(n), "-f", str(logs), "--seed", "0", "--eval-freq", "-1",
                "--conf-file", str(REPO / f"experiments/hyperparams/{algo}.yml"), *extra,
                cwd=REPO)
    assert "Normalization activated" in text
    run = logs / algo / f"{env_id}_1"
    assert (run / f"{env_id}.zip").is_file(), text[-2000:]
    out = _run("rl_zoo3.enjoy", "--algo", algo, "--env", env_id, "--gym-packages", "pkm_env",
               "-f", str(logs), "--exp-id", "1", "--no-render", "-n", "50", "--deterministic",
               *(extra if algo == "ppo_lstm" else []),  # the one-frame env again
               cwd=REPO)
    assert "Loading" in out
    # The Zoo's own run, read by load_agent on the raw observation, acts as under SB3.
    env = gym.make("PKMTrack-v1")
    agent = load_agent(run, env)
    ours = episode_metrics(run_episode(env, agent, EVAL_SEED))["return"]
    kwargs = {"frame_stack": 1} if algo == "ppo_lstm" else {}
    theirs = sb3_episode_returns(run, algo, env_id, [EVAL_SEED], env_kwargs=kwargs)
    assert theirs == pytest.approx([ours], abs=1e-5)


@pytest.mark.parametrize("algo, env_id, kwargs, n", [
    ("ppo_lstm", ERROR, {"frame_stack": 1}, 4096),
    ("tqc", FILTERED, {}, 200),
    ("ppo", FILTERED, {"filter": "sound"}, 4096),
])
def test_train_writes_runs_that_load_agent_replays(algo, env_id, kwargs, n, tmp_path):
    hyper = {"learning_starts": 100} if algo == "tqc" else None
    run = train(algo, env_id, seed=0, timesteps=n, out=tmp_path, eval_freq=10**9,
                eval_episodes=1, progress=False, env_kwargs=kwargs, hyperparams=hyper)
    env = gym.make("PKMTrack-v1")
    agent = load_agent(run, env)
    assert agent.recurrent == (algo == "ppo_lstm")
    if env_id == FILTERED:
        assert isinstance(agent.features, FilterObserver)
        assert agent.features.filter == kwargs.get("filter", "set")
    first = episode_metrics(run_episode(env, agent, EVAL_SEED))
    again = episode_metrics(run_episode(env, load_agent(run, env), EVAL_SEED))
    assert first["return"] == again["return"]  # deterministic, state reset between episodes
    second = episode_metrics(run_episode(env, agent, EVAL_SEED))  # same object, new episode
    assert second["return"] == first["return"]
    theirs = sb3_episode_returns(run, algo, env_id, [EVAL_SEED], env_kwargs=kwargs)
    assert theirs == pytest.approx([first["return"]], abs=1e-5)


def test_residual_on_a_filtered_id_is_refused(tmp_path):
    with pytest.raises(ValueError, match="env_id"):
        train("residual", FILTERED, seed=0, timesteps=100, out=tmp_path, progress=False)


def test_unknown_algorithm_lists_the_known_ones():
    with pytest.raises(ValueError, match="ppo_lstm"):
        algorithm_class("a3c")


def test_planned_increment_is_the_applied_one_when_nothing_changes_the_action():
    """increment_from="planned" equals the default when the machine receives the policy's
    own action, bit for bit; when a correction is added after the policy it differs."""
    from controllers.policies import MPCPolicy

    def actions(increment_from, correction):
        env = gym.make("PKMTrack-v1")
        policy = MPCPolicy.from_env(env, increment_from=increment_from)
        obs, _ = env.reset(seed=1)
        out = []
        for t in range(150):
            action, _ = policy.predict(obs)
            out.append(action)
            applied = np.clip(action + (correction if t % 2 else 0.0), -1, 1).astype(np.float32)
            obs, *_ = env.step(applied)
        return np.array(out)

    np.testing.assert_array_equal(actions("applied", 0.0), actions("planned", 0.0))
    # A constant correction on odd steps: the applied-base MPC integrates it away (its next
    # action moves by about minus the correction); the planned-base one keeps its own plan.
    applied, planned = actions("applied", 0.02), actions("planned", 0.02)
    assert not np.array_equal(applied, planned)
    with pytest.raises(ValueError, match="increment_from"):
        MPCPolicy.from_env(gym.make("PKMTrack-v1"), increment_from="measured")


def test_residual_on_the_reference_trains_and_loads(tmp_path):
    from controllers.agents import REFERENCE_RESIDUAL_MPC

    run = train("residual_ref", ERROR, seed=0, timesteps=300, out=tmp_path, eval_freq=10**9,
                eval_episodes=1, progress=False, hyperparams={"learning_starts": 100})
    meta = __import__("json").loads((run / "metadata.json").read_text())
    assert meta["mpc"] == REFERENCE_RESIDUAL_MPC
    env = gym.make("PKMTrack-v1")
    agent = load_agent(run, env)
    mpc, scale = agent.residual
    assert mpc.increment_from == "planned" and mpc.algorithm == "incremental"
    first = episode_metrics(run_episode(env, agent, EVAL_SEED))
    assert first["return"] == pytest.approx(meta["final_eval"]["mean_return"], rel=1e-9)


def test_rl_zoo_trains_and_enjoys_sbx_runs_through_experiments_zoo(tmp_path):
    """`python -m experiments.zoo` is RL Zoo with sbx's classes: it trains an sbx SAC with our
    file and replays it, and replays the committed sbx SAC, which plain RL Zoo cannot load."""
    logs = tmp_path / "logs"
    text = _run("experiments.zoo", "train", "--algo", "sac", "--env", ERROR, "--gym-packages",
                "pkm_env", "-n", "300", "-f", str(logs), "--seed", "0", "--eval-freq", "-1",
                "--hyperparams", "learning_starts:100",
                "--conf-file", str(REPO / "experiments/hyperparams/sac.yml"), cwd=REPO)
    assert "Normalization activated" in text
    run = logs / "sac" / f"{ERROR}_1"
    import sbx

    assert isinstance(sbx.SAC.load(run / f"{ERROR}.zip"), sbx.SAC)
    # The committed runs were trained on -v0 and keep its name (-v1 is the same env).
    for folder, env_id in ((logs, ERROR), (REPO / "results" / "agents",
                                           "PKMTrackRandomError-v0")):
        out = _run("experiments.zoo", "enjoy", "--algo", "sac", "--env", env_id,
                   "--gym-packages", "pkm_env", "-f", str(folder), "--exp-id", "1",
                   "--no-render", "-n", "50", "--deterministic", cwd=REPO)
        assert "Loading" in out
