"""Tests of experiments.train (SB3 agents on PKMTrack, RL Zoo's format) and
controllers.agents (loading them).

Budgets are tiny: PPO runs one rollout (8 envs x 512 steps); SAC, TD3 and the residual agent
stay below ``learning_starts`` (SB3 only collects) except where a test overrides it, so the
tests check the pipeline -- run directory, metadata, checkpoint round trip in SB3, RL Zoo and
``load_agent``, determinism, error handling -- not learning.
"""

from __future__ import annotations

import csv
import json
import pickle
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from _agents import sb3_episode_returns

import pkm_env  # also registers the environments
from controllers.agents import RESIDUAL_MPC, AgentPolicy, load_agent
from controllers.policies import MPCPolicy
from experiments.evaluation import episode_metrics, run_episode
from experiments.train import EVAL_SEED, load_hyperparams, sb3_kwargs, train

REPO = Path(__file__).resolve().parents[1]
ENV_ID = "PKMTrackRandomError-v1"  # the training env of the campaign
EVAL_ID = "PKMTrack-v1"  # what the leaderboard feeds a loaded agent: the raw observation
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RUN_FILES = {f"{ENV_ID}.zip", f"{ENV_ID}/vecnormalize.pkl", f"{ENV_ID}/config.yml",
             f"{ENV_ID}/args.yml", "learning_curve.csv", "learning_curve.png", "metadata.json"}
BIG = 10**9  # eval_freq: only the final evaluation runs
ZOO_ENV = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}


def _train(algo, out, timesteps, **kwargs):
    return train(algo, ENV_ID, seed=0, timesteps=timesteps, out=out, eval_freq=BIG,
                 eval_episodes=1, progress=False, **kwargs)


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    return _train("ppo", tmp_path_factory.mktemp("agents"), 4096)


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """SAC with gradient steps (learning_starts lowered): the replay buffer receives the
    stacked observation (the frame stack is inside the env, VecNormalize outside).

    Regression: VecFrameStack outside VecNormalize made SB3's off-policy replay buffer
    receive the unstacked original observation ('could not broadcast input array from shape
    (1,37) into shape (1,296)')."""
    return _train("sac", tmp_path_factory.mktemp("agents_sac"), 300,
                  hyperparams={"learning_starts": 100})


@pytest.fixture(scope="module")
def sac_unstacked_run(tmp_path_factory):
    """SAC with frame_stack 1: the unstacked code path of AgentPolicy."""
    return _train("sac", tmp_path_factory.mktemp("agents_sac1"), 300,
                  env_kwargs={"frame_stack": 1})


@pytest.fixture(scope="module")
def td3_run(tmp_path_factory):
    return _train("td3", tmp_path_factory.mktemp("agents_td3"), 300,
                  hyperparams={"learning_starts": 100})


@pytest.fixture(scope="module")
def residual_run(tmp_path_factory):
    return _train("residual", tmp_path_factory.mktemp("agents_residual"), 200)


# ----------------------------------------------------------------------------- run directory
def check_run_dir(run_dir: Path, algo: str, min_steps: int, frame_stack: int,
                  overrides: dict | None = None):
    assert run_dir.name == f"{ENV_ID}_1" and run_dir.parent.name == algo
    assert RUN_FILES <= {p.relative_to(run_dir).as_posix() for p in run_dir.rglob("*")}
    assert not [p for p in run_dir.parent.parent.iterdir() if p.name.startswith(".")], \
        "staging directory left behind"
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["format"] == "rl-zoo" and meta["model"] == f"{ENV_ID}.zip"
    assert meta["algo"] == algo and meta["env_id"] == ENV_ID and meta["seed"] == 0
    assert meta["timesteps"] >= min_steps
    assert meta["wall_time_s"] > 0
    assert meta["normalize"] is True and meta["frame_stack"] == frame_stack
    assert meta["observation"] == "tracking_error"
    versions = meta["versions"]
    for key in ("python", "numpy", "gymnasium", "stable_baselines3", "torch", "pkm_track"):
        assert isinstance(versions[key], str) and versions[key], key
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", meta["git_commit"])
    expected = {**load_hyperparams(algo, ENV_ID), **(overrides or {})}
    config = yaml.load((run_dir / ENV_ID / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert dict(config) == {**expected, "n_timesteps": min_steps}  # RL Zoo's config.yml
    expected.pop("n_timesteps")
    assert meta["hyperparameters"] == expected
    args = yaml.load((run_dir / ENV_ID / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["env"] == ENV_ID and args["algo"] == algo and args["seed"] == 0
    with (run_dir / "learning_curve.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and {"timesteps", "mean_return", "rmse_true_scaled", "rmse_true_x_mm",
                     "rmse_true_y_mm", "rmse_true_phi_mrad"} <= set(rows[0])
    assert "mean_rmse_true_mm" not in rows[0]  # nothing averages mm with mrad
    assert int(rows[-1]["timesteps"]) == meta["timesteps"]
    assert float(rows[-1]["mean_return"]) == pytest.approx(meta["final_eval"]["mean_return"])
    assert (run_dir / "learning_curve.png").read_bytes()[:8] == PNG_MAGIC
    with (run_dir / ENV_ID / "vecnormalize.pkl").open("rb") as fh:
        norm = pickle.load(fh)
    # Statistics of what the agent sees: the (MPC-augmented) features, stacked.
    obs_dim = (37 + (4 if algo == "residual" else 0)) * frame_stack
    assert norm.obs_rms.mean.shape == norm.obs_rms.var.shape == (obs_dim,)
    assert norm.norm_obs and not norm.norm_reward
    assert np.all(norm.obs_rms.var >= 0) and norm.obs_rms.count > 1
    return meta


def test_ppo_run_directory(ppo_run):
    meta = check_run_dir(ppo_run, "ppo", 4096, frame_stack=4)
    assert meta["hyperparameters"]["n_steps"] == 512 and meta["hyperparameters"]["n_envs"] == 8
    assert meta["residual_scale"] is None and meta["mpc"] is None


def test_off_policy_run_directories(sac_run, sac_unstacked_run, td3_run):
    check_run_dir(sac_run, "sac", 300, frame_stack=4, overrides={"learning_starts": 100})
    check_run_dir(sac_unstacked_run, "sac", 300, frame_stack=1)
    check_run_dir(td3_run, "td3", 300, frame_stack=4, overrides={"learning_starts": 100})


def test_residual_run_directory(residual_run):
    meta = check_run_dir(residual_run, "residual", 200, frame_stack=4)
    assert meta["residual_scale"] == 0.05 and meta["mpc"] == RESIDUAL_MPC


def test_the_curve_keeps_the_boards_scale_when_the_reward_is_rescaled(tmp_path):
    """A run trained with a tighter reward scale (env argument error_scale) still reports the
    board's metric: RMSE / the default error_scale, not RMSE / its own reward scale."""
    run = _train("sac", tmp_path, 300, hyperparams={"learning_starts": 100},
                 env_kwargs={"error_scale": [1e-3, 1e-3, 2e-3]})
    with (run / "learning_curve.csv").open() as fh:
        row = list(csv.DictReader(fh))[-1]
    per_axis = np.array([float(row[f"rmse_true_{k}"]) for k in ("x_mm", "y_mm", "phi_mrad")])
    board = np.mean(per_axis / (1e3 * np.asarray(pkm_env.DEFAULT_ERROR_SCALE)))
    assert float(row["rmse_true_scaled"]) == pytest.approx(board, rel=1e-6)
    assert float(row["rmse_true_scaled"]) < np.mean(per_axis / np.array([1.0, 1.0, 2.0]))


def test_frame_stack_hyperparameter_is_refused(tmp_path):
    with pytest.raises(ValueError, match="frame_stack"):
        _train("sac", tmp_path, 10, hyperparams={"frame_stack": 4})
    assert not list(tmp_path.iterdir())


def test_rl_zoo_linear_schedules_decay_to_zero_and_bad_ones_are_refused():
    kwargs = sb3_kwargs({"learning_rate": "lin_3e-4", "clip_range": "lin_0.2", "gamma": 0.9})
    lr, clip = kwargs["learning_rate"], kwargs["clip_range"]
    # SB3 calls a schedule with the fraction of training remaining: 1 at the start, 0 at the end.
    assert [lr(f) for f in (1.0, 0.5, 0.0)] == pytest.approx([3e-4, 1.5e-4, 0.0])
    assert clip(0.25) == pytest.approx(0.05) and kwargs["gamma"] == 0.9
    assert pickle.loads(pickle.dumps(lr))(0.5) == pytest.approx(1.5e-4)  # saved with the model
    for text in ("exp_3e-4", "lin_", "lin_x", "lin_-1", "lin_nan"):
        with pytest.raises(ValueError, match=f"learning_rate must be .*{re.escape(text)}"):
            sb3_kwargs({"learning_rate": text})


def test_unknown_algorithm(tmp_path):
    with pytest.raises(ValueError, match="algo"):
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


ALL_RUNS = ["ppo_run", "sac_run", "sac_unstacked_run", "td3_run", "residual_run"]


@pytest.mark.parametrize("fixture", ALL_RUNS)
def test_load_agent_predicts_deterministically(fixture, request):
    run_dir = request.getfixturevalue(fixture)
    env = gym.make(EVAL_ID)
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
    env = gym.make(EVAL_ID)
    m = episode_metrics(run_episode(env, load_agent(run_dir, env), EVAL_SEED))
    assert m["return"] == pytest.approx(meta["final_eval"]["mean_return"], rel=1e-9)
    assert m["length"] == meta["final_eval"]["mean_length"]


def test_residual_agent_stays_near_its_mpc(residual_run):
    env = gym.make(EVAL_ID)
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


MODEL = f"{ENV_ID}.zip"
NORM = f"{ENV_ID}/vecnormalize.pkl"


def _foreign_pickle(path: Path):
    path.write_bytes(pickle.dumps({"not": "a VecNormalize"}))


def _wrong_length_pickle(path: Path):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    norm = VecNormalize.load(str(path), DummyVecEnv([lambda: gym.make(ENV_ID)]))
    norm.obs_rms.mean = norm.obs_rms.mean[:5]
    norm.save(str(path))


CORRUPTIONS = {
    "model-missing": (MODEL, lambda d: (d / MODEL).unlink()),
    "model-truncated": (MODEL, lambda d: _truncate(d / MODEL)),
    "model-garbage": (MODEL, lambda d: (d / MODEL).write_bytes(b"garbage" * 99)),
    "model-empty": (MODEL, lambda d: (d / MODEL).write_bytes(b"")),
    "model-bad-data-json": (MODEL, lambda d: _zip_with(d / MODEL, {"data": b"{not json"})),
    "model-bad-weights": (MODEL, lambda d: _zip_with(d / MODEL, {".pth": b"garbage"})),
    "model-zip-without-data": (MODEL, lambda d: _foreign_zip(d / MODEL)),
    "norm-missing": ("vecnormalize.pkl", lambda d: (d / NORM).unlink()),
    "norm-garbage": ("vecnormalize.pkl", lambda d: (d / NORM).write_bytes(b"garbage")),
    "norm-truncated": ("vecnormalize.pkl", lambda d: _truncate(d / NORM)),
    "norm-not-vecnormalize": ("vecnormalize.pkl", lambda d: _foreign_pickle(d / NORM)),
    "norm-wrong-length": ("vecnormalize.pkl", lambda d: _wrong_length_pickle(d / NORM)),
    "meta-missing": ("metadata.json", lambda d: [(d / "metadata.json").unlink(),
                                                 (d / ENV_ID / "args.yml").unlink()]),
    "meta-garbage": ("metadata.json", lambda d: (d / "metadata.json").write_text("{oops")),
    "meta-truncated": ("metadata.json", lambda d: _truncate(d / "metadata.json")),
    "meta-not-a-dict": ("metadata.json", lambda d: (d / "metadata.json").write_text("[]")),
    "meta-no-algo": ("metadata.json", lambda d: _edit_meta(d, algo=None)),
    "meta-unknown-algo": ("metadata.json", lambda d: _edit_meta(d, algo="dqn")),
    "meta-wrong-model": ("metadata.json", lambda d: _edit_meta(d, model="model.zip")),
    "meta-wrong-frames": ("metadata.json", lambda d: _edit_meta(d, frame_stack=3)),
}


def _edit_meta(run_dir: Path, **changes):
    path = run_dir / "metadata.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def _corrupt_copy(src: Path, dst: Path, mutate) -> Path:
    shutil.copytree(src, dst)
    mutate(dst)
    return dst


def _load_and_predict(run_dir):
    env = gym.make(EVAL_ID)
    policy = load_agent(run_dir, env)
    obs, _ = env.reset(seed=0)
    policy.predict(obs)


def test_without_metadata_a_run_is_read_as_rl_zoo_writes_it(ppo_run, tmp_path):
    run_dir = _corrupt_copy(ppo_run, tmp_path / "run", lambda d: (d / "metadata.json").unlink())
    env = gym.make(EVAL_ID)
    _, expected = rollout(load_agent(ppo_run, env), env, seed=1, steps=20)
    np.testing.assert_array_equal(rollout(load_agent(run_dir, env), env, seed=1, steps=20)[1],
                                  expected)


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_bad_checkpoint_gives_value_error_naming_the_file(case, ppo_run, tmp_path):
    filename, mutate = CORRUPTIONS[case]
    run_dir = _corrupt_copy(ppo_run, tmp_path / "run", mutate)
    with pytest.raises(ValueError, match=re.escape(filename)):
        _load_and_predict(run_dir)


# ----------------------------------------------------------------------------- SB3, RL Zoo
def _run(module, *args, cwd):
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300, env=ZOO_ENV)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def _zoo_train(tmp_path, algo, env_id, n, *extra):
    logs = tmp_path / "logs"
    text = _run("rl_zoo3.train", "--algo", algo, "--env", env_id, "--gym-packages", "pkm_env",
                "-n", str(n), "-f", str(logs), "--seed", "0", "--eval-freq", "-1", *extra,
                cwd=REPO)
    run = logs / algo / f"{env_id}_1"
    assert (run / f"{env_id}.zip").is_file(), text[-2000:]
    return text, run


@pytest.mark.slow
def test_rl_zoo_trains_on_the_environment(tmp_path):
    _, run = _zoo_train(tmp_path, "ppo", EVAL_ID, 2000)
    # A plain (unstacked, unnormalised) SB3 model: the leaderboard's --policy path loader.
    from experiments.leaderboard import load_user_policy

    env = gym.make(EVAL_ID)
    policy = load_user_policy(str(run / f"{EVAL_ID}.zip"), env)
    _, actions = rollout(policy, env, seed=0, steps=5)
    assert actions.shape[1] == 4
    # The whole Zoo run directory too (raw observation, no normalisation, no stack).
    agent = load_agent(run, env)
    assert agent.features is None and agent.obs_mean is None and agent.frame_stack == 1
    np.testing.assert_array_equal(rollout(agent, env, seed=0, steps=5)[1], actions)
    # A Zoo run with VecFrameStack (frame_stack in config.yml) is refused, not misread.
    config = run / EVAL_ID / "config.yml"
    assert config.read_text().startswith("!!python/object/apply:collections.OrderedDict")
    config.write_text(config.read_text() + "  - - frame_stack\n    - 4\n")
    with pytest.raises(ValueError, match="frame_stack"):
        load_agent(run, env)


@pytest.mark.slow
@pytest.mark.parametrize("algo, n", [("ppo", 4096), ("sac", 300), ("td3", 300)])
def test_rl_zoo_trains_with_our_hyperparameter_files_unmodified(algo, n, tmp_path):
    extra = [] if algo == "ppo" else ["--hyperparams", "learning_starts:100"]  # updates too
    text, run = _zoo_train(tmp_path, algo, ENV_ID, n, "--conf-file",
                           str(REPO / f"experiments/hyperparams/{algo}.yml"), *extra)
    assert "Normalization activated" in text
    assert "Stacking" not in text  # the stack is inside the env, not a VecFrameStack
    if algo == "ppo":
        assert "Using 8 environments" in text
    assert (run / ENV_ID / "vecnormalize.pkl").is_file()
    # What RL Zoo trained replays under RL Zoo.
    out = _run("rl_zoo3.enjoy", "--algo", algo, "--env", ENV_ID, "--gym-packages", "pkm_env",
               "-f", str(tmp_path / "logs"), "--exp-id", "1", "--no-render", "-n", "50",
               "--deterministic", cwd=REPO)
    assert "Loading" in out
    # load_agent reads RL Zoo's own run (no metadata.json) as SB3 alone does.
    assert not (run / "metadata.json").exists()
    env = gym.make(EVAL_ID)
    agent = load_agent(run, env)
    assert agent.frame_stack == 4 and agent.padding == "reset"
    ours = episode_metrics(run_episode(env, agent, EVAL_SEED))["return"]
    np.testing.assert_allclose(sb3_episode_returns(run, algo, ENV_ID, [EVAL_SEED]), [ours],
                               atol=1e-5)


@pytest.mark.parametrize("fixture, algo", [("sac_run", "sac"), ("ppo_run", "ppo"),
                                           ("td3_run", "td3")])
def test_sb3_alone_loads_and_evaluates_our_run(fixture, algo, request):
    """SB3's API on the run directory gives the returns load_agent gives on the raw env."""
    run_dir = request.getfixturevalue(fixture)
    seeds = [EVAL_SEED, EVAL_SEED + 1]
    sb3_returns = sb3_episode_returns(run_dir, algo, ENV_ID, seeds)
    env = gym.make(EVAL_ID)
    ours = [episode_metrics(run_episode(env, load_agent(run_dir, env), s))["return"]
            for s in seeds]
    np.testing.assert_allclose(sb3_returns, ours, atol=1e-5)  # Monitor rounds to 1e-6


@pytest.mark.slow
def test_rl_zoo_enjoy_replays_our_run(sac_run):
    out = _run("rl_zoo3.enjoy", "--algo", "sac", "--env", ENV_ID, "--gym-packages", "pkm_env",
               "-f", str(sac_run.parent.parent), "--exp-id", "1", "--no-render", "-n", "800",
               "--deterministic", cwd=REPO)
    assert f"Loading {sac_run / ENV_ID}.zip" in out
    assert re.search(r"Mean reward: [0-9.]+", out), out[-1000:]


@pytest.mark.slow
def test_committed_agents_load_in_every_tool():
    """Every committed agent — in RL Zoo's layout, trained from a clean commit — is found by
    the leaderboard and loads through load_agent; the pure learners give the same episode
    under their framework's own API (Algo.load + VecNormalize.load + evaluate_policy on their
    training env)."""
    from controllers.agents import RESIDUAL_BASES
    from experiments.leaderboard import discover_agents

    env = gym.make(EVAL_ID)
    found = discover_agents(REPO / "results" / "agents")
    assert {"ppo", "sac", "residual-ref", "ppo-filtered-sound", "ppo-lstm",
            "crossq-filtered-sound"} <= set(found)
    assert all(len(runs) >= 5 for runs in found.values()), found  # five seeds or more
    for runs in found.values():
        for run in runs:
            env_id = run.name.rsplit("_", 1)[0]
            assert (run / f"{env_id}.zip").is_file(), run
            meta = json.loads((run / "metadata.json").read_text())
            assert meta["git_dirty"] is False and "dirty" not in meta["git_commit"], run
            agent = load_agent(run, env)
            if meta["algo"] in RESIDUAL_BASES:  # the residual agent needs its MPC
                continue
            # evaluate_policy sums the run's own training reward (--action-cost, --error-scale):
            # the same episode, scored as it was trained.
            reward = {k: v for k, v in (meta.get("env_kwargs") or {}).items()
                      if k in ("action_cost", "error_scale")}
            with gym.make(EVAL_ID, **reward) as run_env:
                ours = episode_metrics(run_episode(run_env, agent, EVAL_SEED))["return"]
            assert sb3_episode_returns(run, meta["algo"], env_id, [EVAL_SEED],
                                       meta.get("framework", "torch"),
                                       meta.get("env_kwargs")) == \
                pytest.approx([ours], abs=1e-5), run


def test_agents_of_release_0_1_still_load_and_act_as_trained():
    """A TD3 agent of release 0.1 (raw observation stacked as SB3's VecFrameStack), kept in
    tests/data converted to RL Zoo's layout (``frame_padding: zero``), loads through
    load_agent and reproduces the final evaluation recorded when it was trained (paper
    reference, evaluation seeds 900 000+; the kernels changed in the last bits since)."""
    run = REPO / "tests" / "data" / "agents-0.1" / "td3" / "PKMTrackRandom-v0_1"
    recorded = json.loads((run / "metadata.json").read_text())["final_eval"]
    env = gym.make(EVAL_ID)
    agent = load_agent(run, env)
    assert agent.padding == "zero" and agent.features is None and agent.frame_stack == 8
    runs = [episode_metrics(run_episode(env, agent, EVAL_SEED + k)) for k in range(2)]
    assert np.mean([r["length"] for r in runs]) == recorded["mean_length"]
    assert np.mean([r["return"] for r in runs]) == pytest.approx(recorded["mean_return"],
                                                                  rel=2e-3)
    assert 1e3 * np.mean([r["rmse_true"] for r in runs]) == pytest.approx(
        recorded["mean_rmse_true_mm"], rel=0.05)


def test_overwrite_replaces_a_run_only_when_asked(tmp_path):
    """Issue 12 item 13: a second run into the same folder is refused (nothing trained, the
    first run intact) unless overwrite=True, which replaces it completely."""
    first = _train("sac", tmp_path, 48)  # multiples of train_freq 8
    meta = (first / "metadata.json").read_text()
    with pytest.raises(ValueError, match="overwrite"):
        _train("sac", tmp_path, 48)
    assert (first / "metadata.json").read_text() == meta
    again = train("sac", ENV_ID, seed=0, timesteps=64, out=tmp_path, eval_freq=BIG,
                  eval_episodes=1, progress=False, overwrite=True)
    assert again == first
    assert json.loads((again / "metadata.json").read_text())["timesteps"] == 64
    assert sorted(p.name for p in (tmp_path / "sac").iterdir()) == [f"{ENV_ID}_1"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_provenance_is_the_tree_training_started_from(tmp_path, monkeypatch):
    """A commit (or an edit) made while a run trains is not credited to it: the metadata
    records the git state read before training."""
    import experiments.train as train_module

    state = {"git_commit": "0" * 40, "git_dirty": False}
    monkeypatch.setattr(train_module, "provenance", lambda: dict(state))
    evaluate = train_module._CurveCallback.evaluate

    def evaluate_then_commit(self, model, timesteps):
        evaluate(self, model, timesteps)
        state.update(git_commit="1" * 40, git_dirty=True)

    monkeypatch.setattr(train_module._CurveCallback, "evaluate", evaluate_then_commit)
    run = train("sac", ENV_ID, seed=0, timesteps=48, out=tmp_path, eval_freq=16,
                eval_episodes=1, progress=False)
    meta = json.loads((run / "metadata.json").read_text())
    assert state["git_commit"] == "1" * 40  # the tree did change during training
    assert meta["git_commit"] == "0" * 40 and meta["git_dirty"] is False


def test_leaderboard_evaluates_an_agent_retrained_into_the_same_folder_again(
        sac_run, sac_unstacked_run, tmp_path, capsys):
    """A cached record belongs to the run it was computed from: after the run folder is
    replaced by another agent, the board shows the new agent's numbers, not the cache's."""
    from experiments import leaderboard

    agents, out = tmp_path / "agents", tmp_path / "board"
    folder = agents / "sac" / sac_run.name

    def board_rmse():
        assert leaderboard.main(["--out", str(out), "--agents", str(agents), "--tracks",
                                 "paper", "--episodes", "1", "--entries", "sac",
                                 "--no-progress"]) == 0
        board = json.loads((out / "leaderboard.json").read_text())
        return board["tracks"]["paper"]["sac"]["rmse_true_mm"]

    shutil.copytree(sac_run, folder)
    first = board_rmse()
    assert board_rmse() == first  # unchanged run: served from the cache
    assert "evaluating it again" not in capsys.readouterr().err
    shutil.rmtree(folder)
    shutil.copytree(sac_unstacked_run, folder)  # "retrained" into the same folder
    second = board_rmse()
    env = gym.make(EVAL_ID)
    direct = episode_metrics(run_episode(env, load_agent(folder, env),
                                         leaderboard.TRACKS["paper"][2]))
    assert second != first
    assert second == pytest.approx((1e3 * np.asarray(direct["rmse_true"])).tolist())
    assert f"sac/{sac_run.name}" in capsys.readouterr().err


def test_a_run_copied_one_level_too_high_is_an_error(sac_run, tmp_path):
    from experiments.leaderboard import discover_agents

    shutil.copytree(sac_run, tmp_path / "sac")  # agents/sac/<files> instead of agents/sac/<run>/
    with pytest.raises(ValueError, match="a run goes in a folder of its own"):
        discover_agents(tmp_path)


def test_leaderboard_discovers_both_layouts(tmp_path):
    from experiments.leaderboard import discover_agents

    for name in ("seed0", f"{ENV_ID}_1", f"{ENV_ID}_2", f".{ENV_ID}_1-k_3", "notes"):
        (tmp_path / "ppo" / name).mkdir(parents=True)
    (tmp_path / "ppo" / "README_1").write_text("a file, not a run")
    found = discover_agents(tmp_path)
    assert [p.name for p in found["ppo"]] == [f"{ENV_ID}_1", f"{ENV_ID}_2", "seed0"]


def test_a_run_of_the_0_1_format_is_refused_saying_how_to_convert_it(tmp_path):
    """Issue 28: the legacy reader is gone; its format gets a message, not a traceback."""
    from controllers.agent_runs import read_run

    run = tmp_path / "seed0"
    run.mkdir()
    (run / "model.zip").write_bytes(b"weights")
    (run / "normalization.json").write_text("{}")
    with pytest.raises(ValueError, match="pkm-track 0.1.*vecnormalize.pkl.*frame_padding"):
        read_run(run)
    (run / "metadata.json").write_text(json.dumps({"algo": "td3", "env_id": "PKMTrack-v1"}))
    with pytest.raises(ValueError, match="field 'format' must be 'rl-zoo'"):
        load_agent(run)


def test_a_run_is_read_into_one_frozen_description():
    import dataclasses

    from controllers.agent_runs import AgentRun, read_run

    run = read_run(REPO / "tests" / "data" / "agents-0.1" / "td3" / "PKMTrackRandom-v0_1")
    assert isinstance(run, AgentRun) and (run.algo, run.framework) == ("td3", "torch")
    assert run.env_id == "PKMTrackRandom-v0" and run.normalization.name == "vecnormalize.pkl"
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.algo = "sac"
