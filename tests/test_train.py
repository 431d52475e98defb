"""Tests of experiments.train (SB3 agents on PKMTrack) and controllers.agents (loading them).

Budgets are tiny: PPO runs one rollout (4 envs x 1024 steps); SAC and the residual agent stay
below ``learning_starts`` (SB3 only collects), so the tests check the pipeline -- run
directory, metadata, checkpoint round trip, determinism, error handling, RL Zoo
compatibility -- not learning.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import experiments.train as train_mod
import pkm_env  # noqa: F401  (registers the environments)
from controllers.agents import RESIDUAL_MPC, AgentPolicy, load_agent
from controllers.policies import MPCPolicy
from experiments.evaluation import episode_metrics, run_episode
from experiments.train import EVAL_SEED, load_hyperparams, train

REPO = Path(__file__).resolve().parents[1]
ENV_ID = "PKMTrack-v0"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RUN_FILES = {"model.zip", "normalization.json", "learning_curve.csv", "learning_curve.png",
             "metadata.json"}
BIG = 10**9  # eval_freq: only the final evaluation runs

def _train(algo, out, timesteps):
    return train(algo, ENV_ID, seed=0, timesteps=timesteps, out=out, eval_freq=BIG,
                 eval_episodes=1, progress=False)


def _without_frame_stack(algo, env_id, directory=train_mod.HYPERPARAMS):
    hp = _original_load_hyperparams(algo, env_id, directory)
    hp["frame_stack"] = 1
    return hp


_original_load_hyperparams = train_mod.load_hyperparams


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("agents")
    return _train("ppo", out, 4096)


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """SAC with the committed hyperparameters (frame_stack 8, normalised observations).

    Regression: VecFrameStack outside VecNormalize made SB3's off-policy replay buffer
    receive the unstacked 37-dim original observation for a 296-dim space (ValueError
    'could not broadcast input array from shape (1,37) into shape (1,296)').
    """
    return _train("sac", tmp_path_factory.mktemp("agents_sac"), 300)


@pytest.fixture(scope="module")
def sac_unstacked_run(tmp_path_factory):
    """SAC with frame_stack 1: the unstacked code path of AgentPolicy."""
    out = tmp_path_factory.mktemp("agents_sac1")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_mod, "load_hyperparams", _without_frame_stack)
        return _train("sac", out, 300)


@pytest.fixture(scope="module")
def residual_run(tmp_path_factory):
    return _train("residual", tmp_path_factory.mktemp("agents_residual"), 200)


# ----------------------------------------------------------------------------- run directory
def check_run_dir(run_dir: Path, algo: str, min_steps: int, frame_stack: int):
    assert run_dir.name == "seed0" and run_dir.parent.name == algo
    assert RUN_FILES <= {p.name for p in run_dir.iterdir()}
    assert not [p for p in run_dir.parent.parent.iterdir() if p.name.startswith(".")], \
        "staging directory left behind"
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["algo"] == algo and meta["env_id"] == ENV_ID and meta["seed"] == 0
    assert meta["timesteps"] >= min_steps
    assert meta["wall_time_s"] > 0
    assert meta["normalize"] is True and meta["frame_stack"] == frame_stack
    versions = meta["versions"]
    for key in ("python", "numpy", "gymnasium", "stable_baselines3", "torch", "pkm_track"):
        assert isinstance(versions[key], str) and versions[key], key
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", meta["git_commit"])
    hp = meta["hyperparameters"]
    expected = load_hyperparams(algo, ENV_ID)
    expected.pop("n_timesteps")
    if frame_stack == 1:
        expected["frame_stack"] = 1
    assert hp == expected
    with (run_dir / "learning_curve.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and {"timesteps", "mean_return", "mean_rmse_true_mm"} <= set(rows[0])
    assert int(rows[-1]["timesteps"]) == meta["timesteps"]
    assert float(rows[-1]["mean_return"]) == pytest.approx(meta["final_eval"]["mean_return"])
    assert (run_dir / "learning_curve.png").read_bytes()[:8] == PNG_MAGIC
    norm = json.loads((run_dir / "normalization.json").read_text())
    assert set(norm) == {"obs_mean", "obs_var", "clip_obs", "epsilon"}
    # Statistics of what the agent sees: the (MPC-augmented) observation, stacked.
    obs_dim = (37 + (4 if algo == "residual" else 0)) * frame_stack
    assert len(norm["obs_mean"]) == len(norm["obs_var"]) == obs_dim
    assert all(v >= 0 for v in norm["obs_var"])
    return meta


def test_ppo_run_directory(ppo_run):
    meta = check_run_dir(ppo_run, "ppo", 4096, frame_stack=8)
    assert meta["hyperparameters"]["n_steps"] == 1024 and meta["hyperparameters"]["n_envs"] == 4
    assert meta["residual_scale"] is None and meta["mpc"] is None


def test_sac_run_directory(sac_run, sac_unstacked_run):
    check_run_dir(sac_run, "sac", 300, frame_stack=8)
    check_run_dir(sac_unstacked_run, "sac", 300, frame_stack=1)


def test_residual_run_directory(residual_run):
    meta = check_run_dir(residual_run, "residual", 200, frame_stack=8)
    assert meta["residual_scale"] == 0.05 and meta["mpc"] == RESIDUAL_MPC


def test_unknown_algorithm(tmp_path):
    with pytest.raises(ValueError):
        train("dqn", ENV_ID, seed=0, timesteps=10, out=tmp_path, progress=False)


# ----------------------------------------------------------------------------- loading
def rollout(policy, env, seed, steps):
    obs, _ = env.reset(seed=seed)
    observations, actions = [], []
    for k in range(steps):
        action, state = policy.predict(obs, episode_start=np.array([k == 0]),
                                       deterministic=True)
        assert state is None
        assert action.shape == (4,) and action.dtype == np.float32
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        observations.append(obs)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return observations, np.array(actions)


ALL_RUNS = ["ppo_run", "sac_run", "sac_unstacked_run", "residual_run"]


@pytest.mark.parametrize("fixture", ALL_RUNS)
def test_load_agent_predicts_deterministically(fixture, request):
    run_dir = request.getfixturevalue(fixture)
    env = gym.make(ENV_ID)
    first = load_agent(run_dir, env)
    assert isinstance(first, AgentPolicy)
    observations, actions = rollout(first, env, seed=3, steps=60)
    second = load_agent(run_dir, env)  # a fresh load replays the same actions
    for k, obs in enumerate(observations):
        a, _ = second.predict(obs, episode_start=np.array([k == 0]), deterministic=True)
        np.testing.assert_array_equal(a, actions[k])
    batch, _ = second.predict(np.stack(observations[:3]), episode_start=np.ones(3, bool))
    assert batch.shape == (3, 4)


@pytest.mark.parametrize("fixture", ALL_RUNS)
def test_loaded_agent_reproduces_the_final_evaluation(fixture, request):
    """The checkpoint + normalisation on disk are the policy that was evaluated in training."""
    run_dir = request.getfixturevalue(fixture)
    meta = json.loads((run_dir / "metadata.json").read_text())
    env = gym.make(ENV_ID)
    m = episode_metrics(run_episode(env, load_agent(run_dir, env), EVAL_SEED))
    assert m["return"] == pytest.approx(meta["final_eval"]["mean_return"], rel=1e-9)
    assert m["length"] == meta["final_eval"]["mean_length"]


def test_residual_agent_stays_near_its_mpc(residual_run):
    env = gym.make(ENV_ID)
    agent = load_agent(residual_run, env)
    mpc = MPCPolicy.from_env(env, **RESIDUAL_MPC)
    obs, _ = env.reset(seed=5)
    for k in range(30):
        action, _ = agent.predict(obs, episode_start=k == 0)
        base, _ = mpc.predict(obs, episode_start=k == 0)
        assert np.all(np.abs(action - base) <= 0.05 + 1e-6)
        obs, *_ = env.step(action)
    with pytest.raises(ValueError, match="env"):
        load_agent(residual_run)


# ----------------------------------------------------------------------------- bad checkpoints
def _truncate(path: Path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _zip_with(path: Path, replace: dict):
    src = zipfile.ZipFile(path)
    entries = {n: src.read(n) for n in src.namelist()}
    src.close()
    with zipfile.ZipFile(path, "w") as z:
        for name, data in entries.items():
            for suffix, new in replace.items():
                if name.endswith(suffix):
                    data = new
            z.writestr(name, data)


def _foreign_zip(path: Path):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("readme.txt", "not a stable-baselines3 model")


CORRUPTIONS = {
    "model-missing": ("model.zip", lambda d: (d / "model.zip").unlink()),
    "model-truncated": ("model.zip", lambda d: _truncate(d / "model.zip")),
    "model-garbage": ("model.zip", lambda d: (d / "model.zip").write_bytes(b"garbage" * 99)),
    "model-empty": ("model.zip", lambda d: (d / "model.zip").write_bytes(b"")),
    "model-bad-data-json": ("model.zip", lambda d: _zip_with(d / "model.zip",
                                                             {"data": b"{not json"})),
    "norm-missing": ("normalization.json", lambda d: (d / "normalization.json").unlink()),
    "norm-garbage": ("normalization.json",
                     lambda d: (d / "normalization.json").write_text("{not json")),
    "norm-truncated": ("normalization.json", lambda d: _truncate(d / "normalization.json")),
    "norm-not-a-dict": ("normalization.json",
                        lambda d: (d / "normalization.json").write_text("[1, 2]")),
    "meta-missing": ("metadata.json", lambda d: (d / "metadata.json").unlink()),
    "meta-garbage": ("metadata.json", lambda d: (d / "metadata.json").write_text("{oops")),
    "meta-truncated": ("metadata.json", lambda d: _truncate(d / "metadata.json")),
    "meta-no-algo": ("metadata.json", lambda d: (d / "metadata.json").write_text("{}")),
    "meta-unknown-algo": ("metadata.json",
                          lambda d: (d / "metadata.json").write_text('{"algo": "dqn"}')),
}
CORRUPTIONS.update({
    "meta-not-a-dict": ("metadata.json", lambda d: (d / "metadata.json").write_text("[]")),
    "model-bad-weights": (
        "model.zip", lambda d: _zip_with(d / "model.zip", {".pth": b"garbage"})),
    "model-zip-without-data": ("model.zip", lambda d: _foreign_zip(d / "model.zip")),
    "norm-wrong-length": (
        "normalization.json",
        lambda d: (d / "normalization.json").write_text(json.dumps(
            {"obs_mean": [0.0] * 5, "obs_var": [1.0] * 5, "clip_obs": 10.0, "epsilon": 1e-8}))),
})


def _corrupt_copy(src: Path, dst: Path, mutate) -> Path:
    shutil.copytree(src, dst)
    mutate(dst)
    return dst


def _load_and_predict(run_dir):
    env = gym.make(ENV_ID)
    policy = load_agent(run_dir, env)
    obs, _ = env.reset(seed=0)
    policy.predict(obs)


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_bad_checkpoint_gives_value_error_naming_the_file(case, ppo_run, tmp_path):
    filename, mutate = CORRUPTIONS[case]
    run_dir = _corrupt_copy(ppo_run, tmp_path / "run", mutate)
    with pytest.raises(ValueError, match=re.escape(filename)):
        _load_and_predict(run_dir)


# ----------------------------------------------------------------------------- RL Zoo
def _zoo(tmp_path, *extra):
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", ENV_ID,
           "--gym-packages", "pkm_env", "-n", "2000", "-f", str(tmp_path / "logs"),
           "--seed", "0", *extra]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    models = list((tmp_path / "logs").rglob(f"{ENV_ID}.zip"))
    assert models, proc.stdout[-2000:]
    return proc, models[0]


def test_rl_zoo_trains_on_the_environment(tmp_path):
    _, model = _zoo(tmp_path)
    assert model.stat().st_size > 0
    # A plain (unstacked, unnormalised) SB3 model: the leaderboard's --policy path loader.
    from experiments.leaderboard import _load_user_policy

    env = gym.make(ENV_ID)
    policy = _load_user_policy(str(model), env)
    _, actions = rollout(policy, env, seed=0, steps=5)
    assert actions.shape[1] == 4


def test_rl_zoo_accepts_our_hyperparameter_file(tmp_path):
    proc, model = _zoo(tmp_path, "--conf-file", str(REPO / "experiments/hyperparams/ppo.yml"))
    text = proc.stdout + proc.stderr
    assert "Stacking 8 frames" in text
    assert "Normalization activated" in text
    assert "Using 4 environments" in text
    assert list(model.parent.rglob("vecnormalize.pkl"))


def test_overwrite_replaces_a_run_only_when_asked(tmp_path):
    """Issue 12 item 13: a second run into the same folder is refused (nothing trained, the
    first run intact) unless overwrite=True, which replaces it completely."""
    first = _train("sac", tmp_path, 50)
    meta = (first / "metadata.json").read_text()
    with pytest.raises(ValueError, match="overwrite"):
        _train("sac", tmp_path, 50)
    assert (first / "metadata.json").read_text() == meta
    again = train("sac", ENV_ID, seed=0, timesteps=60, out=tmp_path, eval_freq=BIG,
                  eval_episodes=1, progress=False, overwrite=True)
    assert again == first
    assert json.loads((again / "metadata.json").read_text())["timesteps"] == 60
    assert sorted(p.name for p in (tmp_path / "sac").iterdir()) == ["seed0"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
