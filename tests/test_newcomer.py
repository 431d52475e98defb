"""Regression tests of the defects a newcomer hit: each fails on the code before its fix."""

from __future__ import annotations

import argparse
import json
import pickle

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


@pytest.mark.parametrize("env_id", ["PKMTrackError-v0", "PKMTrackRandomError-v0",
                                    "PKMTrackFiltered-v0"])
def test_human_render_mode_is_honoured_like_the_raw_env(env_id):
    """rl_zoo3.enjoy asks for "human": the raw id got Gymnasium's HumanRendering, the learner
    ids raised a ValueError."""
    with pytest.warns(UserWarning, match="HumanRendering"):
        env = gym.make(env_id, render_mode="human")
    assert type(env).__name__ == "HumanRendering"
    assert gym.make("PKMTrack-v0", render_mode="rgb_array").render_mode == "rgb_array"


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    return train("ppo", "PKMTrackRandomError-v0", seed=0, timesteps=4096,
                 out=tmp_path_factory.mktemp("runs"), eval_freq=10**9, eval_episodes=1,
                 progress=False)


@pytest.mark.parametrize("episode_start", ["yes", [2], np.array([None]), [True, False, True]])
def test_agent_episode_start_is_checked_like_the_mpc(episode_start, ppo_run):
    env = gym.make("PKMTrack-v0")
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
    path = run / "PKMTrackRandomError-v0" / "vecnormalize.pkl"
    norm = pickle.loads(path.read_bytes())
    if field == "clip_obs":
        norm.clip_obs = value
    else:
        getattr(norm.obs_rms, field)[0] = value
    norm.venv, norm.class_attributes, norm.returns = None, {}, None  # what pickling drops
    path.write_bytes(pickle.dumps(norm))
    with pytest.raises(ValueError, match=f"vecnormalize.pkl.*{field}"):
        load_agent(run, gym.make("PKMTrack-v0"))


@pytest.mark.parametrize("edit, field", [({"normalize": False}, "normalize"),
                                         ({"env_kwargs": [1]}, "env_kwargs")])
def test_contradictory_metadata_is_refused(edit, field, ppo_run, tmp_path):
    run = _copy_run(ppo_run, tmp_path)
    meta = json.loads((run / "metadata.json").read_text())
    (run / "metadata.json").write_text(json.dumps({**meta, **edit}))
    with pytest.raises(ValueError, match=field):
        load_agent(run, gym.make("PKMTrack-v0"))


@pytest.mark.parametrize("kwargs, name", [({"env_id": "CartPole-v1"}, "env_id"),
                                          ({"env_id": "Pendulum-v1"}, "env_id"),
                                          ({"seed": 2**32}, "seed")])
def test_train_refuses_before_any_work(kwargs, name, tmp_path):
    args = {"algo": "sac", "env_id": "PKMTrackRandomError-v0", "seed": 0, "timesteps": 10,
            "out": tmp_path, **kwargs}
    with pytest.raises(ValueError, match=name):
        train(**args, progress=False)
    assert not any(tmp_path.iterdir())


def test_a_bad_constructor_argument_fails_in_the_constructor():
    """A non-finite prior velocity bound used to fail only at the first predict."""
    env = gym.make("PKMTrack-v0")
    with pytest.raises(ValueError, match="initial_velocity_bound"):
        ComputedTorquePolicy.from_env(env, initial_velocity_bound=np.inf)
