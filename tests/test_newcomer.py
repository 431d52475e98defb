"""Regression tests of the defects a newcomer hit: each fails on the code before its fix."""

from __future__ import annotations

import argparse
import json
import math
import pickle
import re

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401
from controllers.agents import load_agent
from controllers.baselines import ComputedTorquePolicy
from experiments import campaign
from experiments.train import train


def _backend_error(capsys, *argv) -> str:
    parser = argparse.ArgumentParser()
    campaign.add_backend_arguments(parser)
    args = parser.parse_args(["--backend", "ray", *argv])
    with pytest.raises(SystemExit) as exc:
        campaign.backend_options(parser, args)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize("flag, value", [("--num-cpus-per-job", "inf"),
                                         ("--num-cpus-per-job", "nan"),
                                         ("--num-cpus-per-job", "1e-9"),
                                         ("--memory-per-job", "inf"),
                                         ("--memory-per-job", "1e-9")])
def test_ray_reservations_are_checked_by_the_parser(flag, value, capsys):
    """inf gave an OverflowError deep in the run, 1e-9 MiB passed and failed later."""
    assert flag in _backend_error(capsys, flag, value)


@pytest.mark.parametrize("env_id", ["PKMTrackError-v1", "PKMTrackRandomError-v1",
                                    "PKMTrackFiltered-v1"])
def test_human_render_mode_is_honoured_like_the_raw_env(env_id):
    """rl_zoo3.enjoy asks for "human": the raw id got Gymnasium's HumanRendering, the learner
    ids raised a ValueError."""
    with pytest.warns(UserWarning, match="HumanRendering"):
        env = gym.make(env_id, render_mode="human")
    assert type(env).__name__ == "HumanRendering"
    assert gym.make("PKMTrack-v1", render_mode="rgb_array").render_mode == "rgb_array"


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    return train("ppo", "PKMTrackRandomError-v1", seed=0, timesteps=4096,
                 out=tmp_path_factory.mktemp("runs"), eval_freq=10**9, eval_episodes=1,
                 progress=False)


@pytest.mark.parametrize("episode_start", ["yes", [2], np.array([None]), [True, False, True]])
def test_agent_episode_start_is_checked_like_the_mpc(episode_start, ppo_run):
    env = gym.make("PKMTrack-v1")
    agent = load_agent(ppo_run, env)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="episode_start"):
        agent.predict(obs, episode_start=episode_start)
    agent.predict(obs, episode_start=np.array([True]))  # the good form still works


def _copy_run(run, tmp_path):
    import shutil

    target = tmp_path / run.parent.name / run.name
    shutil.copytree(run, target)
    return target


@pytest.mark.parametrize("field, value", [("mean", np.nan), ("var", -1.0), ("var", np.inf),
                                          ("clip_obs", 0.0)])
def test_bad_normalisation_statistics_name_the_file_and_field(field, value, ppo_run,
                                                              tmp_path):
    run = _copy_run(ppo_run, tmp_path)
    path = run / "PKMTrackRandomError-v1" / "vecnormalize.pkl"
    norm = pickle.loads(path.read_bytes())
    if field == "clip_obs":
        norm.clip_obs = value
    else:
        getattr(norm.obs_rms, field)[0] = value
    norm.venv, norm.class_attributes, norm.returns = None, {}, None  # what pickling drops
    path.write_bytes(pickle.dumps(norm))
    with pytest.raises(ValueError, match=f"vecnormalize.pkl.*{field}"):
        load_agent(run, gym.make("PKMTrack-v1"))


@pytest.mark.parametrize("edit, field", [({"normalize": False}, "normalize"),
                                         ({"env_kwargs": [1]}, "env_kwargs")])
def test_contradictory_metadata_is_refused(edit, field, ppo_run, tmp_path):
    run = _copy_run(ppo_run, tmp_path)
    meta = json.loads((run / "metadata.json").read_text())
    (run / "metadata.json").write_text(json.dumps({**meta, **edit}))
    with pytest.raises(ValueError, match=field):
        load_agent(run, gym.make("PKMTrack-v1"))


@pytest.mark.parametrize("kwargs, name", [({"env_id": "CartPole-v1"}, "env_id"),
                                          ({"env_id": "Pendulum-v1"}, "env_id"),
                                          ({"seed": 2**32}, "seed")])
def test_train_refuses_before_any_work(kwargs, name, tmp_path):
    args = {"algo": "sac", "env_id": "PKMTrackRandomError-v1", "seed": 0, "timesteps": 10,
            "out": tmp_path, **kwargs}
    with pytest.raises(ValueError, match=name):
        train(**args, progress=False)
    assert not any(tmp_path.iterdir())


def test_a_bad_constructor_argument_fails_in_the_constructor():
    """A non-finite prior velocity bound used to fail only at the first predict."""
    env = gym.make("PKMTrack-v1")
    with pytest.raises(ValueError, match="initial_velocity_bound"):
        ComputedTorquePolicy.from_env(env, initial_velocity_bound=np.inf)


# ============================================================================ issue 18, round 2
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
import time  # noqa: E402

from experiments.cli import REPO_ROOT  # noqa: E402

#: A user policy module whose predict misbehaves on its ``CALL``-th call (the first call is
#: the check the leaderboard makes before the episodes): MODE exit / sysexit / segfault / hang.
BAD_POLICY = textwrap.dedent("""
    import os, sys, time
    import numpy as np

    MODE, CALL = {mode!r}, {call}

    class Bad:
        calls = 0

        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            Bad.calls += 1
            if Bad.calls >= CALL:
                if MODE == "exit":
                    os._exit(0)
                if MODE == "sysexit":
                    raise SystemExit(3)
                if MODE == "segfault":
                    import ctypes
                    ctypes.string_at(0)
                if MODE == "hang":
                    while True:
                        time.sleep(1)
            return np.zeros(4, dtype=np.float32), state

    def make(env):
        return Bad()
""")


def _board_cli(tmp_path, *argv, timeout=240):
    """``python -m experiments.leaderboard`` in a subprocess (a policy may kill its process);
    returns (exit code, stdout, stderr, seconds)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO_ROOT)]),
           "OPENBLAS_NUM_THREADS": "1"}
    tic = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "experiments.leaderboard", "--agents",
                           str(tmp_path / "no_agents"), "--tracks", "paper", "--no-progress",
                           *argv], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout, check=False)
    return done.returncode, done.stdout, done.stderr, time.perf_counter() - tic


def _bad_policy(tmp_path, mode, call) -> str:
    name = f"bad_{mode}_{call}"
    (tmp_path / f"{name}.py").write_text(BAD_POLICY.format(mode=mode, call=call))
    (tmp_path / "no_agents").mkdir(exist_ok=True)
    return f"{name}:make"


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["exit", "sysexit", "segfault"])
def test_a_policy_that_kills_its_process_fails_its_jobs_not_the_driver(mode, tmp_path):
    """Defect 4: with --workers 1 the policy ran in the driver: os._exit(0) ended the run with
    exit 0 and no board, SystemExit(3) silently, a segfault killed the driver."""
    spec = _bad_policy(tmp_path, mode, call=2)
    code, out, err, _ = _board_cli(tmp_path, "--policy", spec, "--episodes", "2",
                                   "--max-retries", "0", "--out", str(tmp_path / "board"))
    assert code == 1, err
    for seed in (20000, 20001):  # each job is reported by its key
        assert f"user:{spec}/paper/" in err and f"-{seed}" in err, err
    assert ("SystemExit: 3" in err) if mode == "sysexit" else ("worker died" in err), err
    assert not (tmp_path / "board" / "leaderboard.json").exists()


@pytest.mark.slow
def test_a_policy_that_dies_when_first_stepped_is_reported_before_the_episodes(tmp_path):
    spec = _bad_policy(tmp_path, "exit", call=1)
    code, _, err, _ = _board_cli(tmp_path, "--policy", spec, "--episodes", "1",
                                 "--out", str(tmp_path / "board"))
    assert code == 2 and f"--policy {spec!r}" in err and "worker died" in err, err
    assert "Traceback" not in err


@pytest.mark.slow
def test_a_policy_that_never_returns_times_out_and_its_job_fails(tmp_path):
    """Defect 3: a predict that never returns blocked the board forever."""
    spec = _bad_policy(tmp_path, "hang", call=2)
    code, _, err, seconds = _board_cli(tmp_path, "--policy", spec, "--episodes", "1",
                                       "--episode-timeout", "10", "--out",
                                       str(tmp_path / "board"), timeout=120)
    assert code == 1 and "timed out" in err and f"user:{spec}/paper/" in err, err
    assert seconds < 90
    # Hanging at the first step: the check before the episodes times out the same way.
    spec = _bad_policy(tmp_path, "hang", call=1)
    code, _, err, _ = _board_cli(tmp_path, "--policy", spec, "--episode-timeout", "5",
                                 "--out", str(tmp_path / "board"), timeout=120)
    assert code == 2 and "timed out" in err, err


def test_an_unreachable_ray_address_is_an_error_in_seconds(tmp_path):
    """Defect 2: --address 127.0.0.1:1 (nothing there) hung for minutes in ray.init."""
    (tmp_path / "no_agents").mkdir()
    code, _, err, seconds = _board_cli(tmp_path, "--backend", "ray", "--address",
                                       "127.0.0.1:1", "--entries", "zero", "--episodes", "1",
                                       "--out", str(tmp_path / "board"), timeout=100)
    assert code == 2 and "--address 127.0.0.1:1" in err and "no Ray cluster" in err, err
    assert seconds < 60
    with pytest.raises(ConnectionError, match="127.0.0.1:1"):
        campaign.check_address("127.0.0.1:1")


def test_the_digest_of_a_run_directory_covers_its_nested_files(tmp_path):
    """Defect 5: the digest read only the top-level files: a replaced
    <env_id>/vecnormalize.pkl reused stale records."""
    from experiments.leaderboard.entries import user_digest

    run = tmp_path / "sac" / "PKMTrack-v1_1"
    (run / "PKMTrack-v1").mkdir(parents=True)
    (run / "PKMTrack-v1.zip").write_bytes(b"model")
    (run / "PKMTrack-v1" / "vecnormalize.pkl").write_bytes(b"statistics")
    before = user_digest(str(run))
    (run / "PKMTrack-v1" / "vecnormalize.pkl").write_bytes(b"other statistics")
    assert user_digest(str(run)) != before


HELPER_FACTORY = """
import numpy as np
from {helper} import LEVEL

class Constant:
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.full(4, LEVEL, dtype=np.float32), state

def make(env):
    return Constant()
"""


@pytest.mark.slow
def test_editing_a_helper_module_of_a_policy_invalidates_its_records(tmp_path, monkeypatch,
                                                                     capsys):
    """Defect 6: the cache hashed only the factory's file; an edited helper it imports
    reused stale records."""
    from experiments import leaderboard

    helper = f"helper_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{helper}.py").write_text("LEVEL = 0.0\n")
    (tmp_path / f"factory_{helper}.py").write_text(HELPER_FACTORY.format(helper=helper))
    (tmp_path / "agents").mkdir()
    monkeypatch.syspath_prepend(str(tmp_path))
    argv = ["--policy", f"factory_{helper}:make", "--out", str(tmp_path / "board"),
            "--agents", str(tmp_path / "agents"), "--tracks", "paper", "--episodes", "1",
            "--no-progress"]

    def ran() -> int:
        capsys.readouterr()
        assert leaderboard.main(argv) == 0
        return int(re.search(r"(\d+) episode\(s\) run", capsys.readouterr().err).group(1))

    assert ran() == 1
    assert ran() == 0  # cached
    (tmp_path / f"{helper}.py").write_text("LEVEL = 0.0  # edited\n")
    assert ran() == 1


def test_fresh_deletes_the_records_of_a_spec_with_dot_dot(tmp_path):
    """Defect 7: --overwrite deleted an unescaped path, not the record the store wrote."""
    from experiments.leaderboard.records import board_job, forget_user_records

    runs = tmp_path / "runs"
    job = board_job("user:models/../models/model.zip", "abc", "paper", 20000)
    store = campaign.JsonStore(runs)
    store.save(job, {"job": job.key})
    assert store.path(job).is_file()
    assert forget_user_records([job], runs) == 1
    assert not store.path(job).exists()


def test_a_board_file_that_is_a_directory_is_refused_before_any_work(tmp_path, monkeypatch):
    """Defect 10: a leaderboard.json directory in --out ran every episode, then failed."""
    from experiments import leaderboard
    from experiments.leaderboard import records

    out = tmp_path / "board"
    (out / "leaderboard.json").mkdir(parents=True)
    (tmp_path / "agents").mkdir()
    monkeypatch.setattr(records, "run_jobs", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises(SystemExit) as exc:
        leaderboard.main(["--out", str(out), "--agents", str(tmp_path / "agents"),
                          "--entries", "zero", "--tracks", "paper", "--episodes", "1"])
    assert exc.value.code == 2


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_a_job_past_its_time_limit_fails_alone(workers):
    """The campaign layer's per-job time limit (--episode-timeout): the job that hangs is
    reported as timed out, every other job returns, on one worker or several."""
    from tests.campaign_jobs import Sleepy, sleepy

    jobs = [Sleepy("hangs", math.inf), *(Sleepy(f"quick-{k}", 0.1) for k in range(4))]
    tic = time.perf_counter()
    results = dict(campaign.run(jobs, sleepy, workers=workers, timeout=3.0))
    assert time.perf_counter() - tic < 60
    outcome = {job.key: result for job, result in results.items()}
    assert isinstance(outcome["hangs"], campaign.JobError)
    assert "timed out" in outcome["hangs"].error
    assert all(outcome[f"quick-{k}"] == {"key": f"quick-{k}"} for k in range(4))


ACTION_ONLY = """
import numpy as np

class ActionOnly:
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.zeros(4, dtype=np.float32)

def make(env):
    return ActionOnly()
"""


def test_a_predict_returning_only_the_action_is_refused_before_the_episodes(tmp_path,
                                                                           monkeypatch):
    """Defect 12: "too many values to unpack" deep in the episodes."""
    from experiments import leaderboard
    from experiments.leaderboard import records

    name = f"action_only_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(ACTION_ONLY)
    (tmp_path / "agents").mkdir()
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(records, "run_jobs", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises(ValueError, match=r"--policy .*predict must return \(action, state\)"):
        leaderboard.main(["--policy", f"{name}:make", "--out", str(tmp_path / "board"),
                          "--agents", str(tmp_path / "agents"), "--tracks", "paper",
                          "--no-progress"])
