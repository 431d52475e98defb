"""The default environments reproduce the episodes recorded before the knobs.

``tests/data/default_episodes.npz`` holds seeded episodes of ``PKMTrack-v1``,
``PKMTrackRandom-v1`` and their vector environments (autoresets included), recorded by
``tests/_default_episodes.py`` at commit 75dccb9 (``main`` before the robustness knobs; the
module's docstring says how).  Replaying their actions must give the same observations,
rewards, flags and infos — with no argument, and with every robustness knob passed at its
default value:

* flags, lengths and integers exactly, floats to :data:`RTOL`: numba compiles the kernels for
  the host CPU, and another CPU (FMA, vector width) rounds a few last bits differently (seen:
  5e-15 relative on a new machine); any knob that acted at its default would show far above;
* the two ways of asking for the defaults bit for bit against each other, on this machine.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests import _default_episodes as rec

FIXTURE = Path(__file__).parent / "data" / "default_episodes.npz"
#: Relative tolerance on floats against the fixture (recorded on another machine).
RTOL = 1e-12

#: Every robustness knob at its default value, spelled out (in other types where allowed).
DEFAULTS = {
    "friction_mismatch": 1, "payload_mass": 0.0, "payload_inertia": 0, "payload_time": 3.5,
    "wrench": (0.0, 0.0, 0.0), "wrench_profile": "step", "wrench_time": 1.0,
    "wrench_bandwidth": 2.0, "noise_scale": 1.0, "outlier_probability": 0,
    "outlier_size": 10.0, "speed": 1.0, "delay": 0,
}


def test_defaults_name_every_knob():
    from pkm_env.knobs import KNOBS
    from pkm_env.task import TaskConfig

    assert tuple(DEFAULTS) == KNOBS
    config = TaskConfig()
    for name, value in DEFAULTS.items():
        assert np.all(getattr(config, name) == value), name


@pytest.fixture(scope="module")
def recorded():
    with np.load(FIXTURE) as data:
        return {key: data[key] for key in data.files}


def _check(recorded, name: str, got: dict) -> None:
    for key, value in got.items():
        want = recorded[f"{name}/{key}"]
        assert value.dtype == want.dtype, (name, key)
        assert value.shape == want.shape, (name, key)
        if np.issubdtype(want.dtype, np.floating):
            np.testing.assert_allclose(value, want, rtol=RTOL, atol=RTOL * np.abs(want).max(),
                                       err_msg=f"{name}/{key}")
        else:
            np.testing.assert_array_equal(value, want, err_msg=f"{name}/{key}")
    fields = {k.split("/", 1)[1] for k in recorded if k.startswith(name + "/")}
    assert fields == set(got) | {"actions"}


#: Every recorded episode with its replay: single environments, then vector ones.
EPISODES = [(e, rec.replay_single) for e in rec.SINGLE] + [(e, rec.replay_vector)
                                                          for e in rec.VECTOR]


@pytest.mark.parametrize("knobs", [{}, DEFAULTS], ids=["no-arguments", "explicit-defaults"])
@pytest.mark.parametrize(("episode", "replay"), EPISODES, ids=[e[0] for e, _ in EPISODES])
def test_env_reproduces_recorded_episode(recorded, episode, replay, knobs):
    name, env_id, seed, _, _ = episode
    got = replay(env_id, seed, recorded[f"{name}/actions"], **knobs)
    _check(recorded, name, got)


def _same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("episode", rec.SINGLE[:2], ids=[e[0] for e in rec.SINGLE[:2]])
def test_explicit_defaults_are_bit_identical_to_no_arguments(recorded, episode):
    name, env_id, seed, _, _ = episode
    actions = recorded[f"{name}/actions"]
    _same(rec.replay_single(env_id, seed, actions), rec.replay_single(env_id, seed, actions,
                                                                       **DEFAULTS))
    name, env_id, seed, _, _ = rec.VECTOR[0]
    actions = recorded[f"{name}/actions"]
    _same(rec.replay_vector(env_id, seed, actions), rec.replay_vector(env_id, seed, actions,
                                                                       **DEFAULTS))


def test_recorded_episodes_cover_truncation_termination_and_autoreset(recorded):
    assert recorded["paper_pd/truncated"][-1] and len(recorded["paper_pd/reward"]) == 700
    assert recorded["random_pd/truncated"][-1]
    assert recorded["paper_random/terminated"][-1]
    assert recorded["vector_paper/terminated"].sum(axis=0)[0] > 2  # several autoresets
