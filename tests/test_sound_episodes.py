"""Soundness of every sound variant over whole episodes (issue 27): the true state lies in
the sound filter's box at every step of a 700-step episode, on the nominal machine, also
with a declared measurement delay (the delay-compensated box, predicted to now).  For a box
the exact membership test is its bounds (``experiments.evaluation.containment_episode``
compares the box reported after each ``predict`` with the state that observation
measured).  The zonotope's LP membership over whole episodes is in ``test_zonotope.py``."""

from __future__ import annotations

import gymnasium as gym
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from controllers import registry
from experiments.evaluation import containment_episode
from experiments.tracks import TRACKS

SOUND = [name for name in registry.names() if "-sound-" in name]
CASES = [(name, track, {}) for name in SOUND for track in ("paper", "heldout")]
CASES += [(name, "paper", {"delay": d, "declare_delay": True}) for name in SOUND
          for d in (1, 3)]


def test_the_sound_entries_are_the_positional_and_incremental_ones():
    assert sorted(SOUND) == ["mpc-incremental-sound-point", "mpc-positional-sound-point"]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "track", "kwargs"), CASES,
                         ids=[f"{n}-{t}-{k.get('delay', 0)}" for n, t, k in CASES])
def test_the_sound_box_holds_the_true_state_at_every_step(name, track, kwargs):
    env_id, track_kwargs, seed = TRACKS[track]
    env = gym.make(env_id, **track_kwargs, **kwargs)
    episode = containment_episode(env, registry.make(name, env, 0), seed=seed)
    assert episode["termination"] == "" and len(episode["inside"]) == 699
    outside = (~episode["inside"]).any(axis=1).nonzero()[0]
    assert outside.size == 0, f"state outside the box at steps {outside[:10].tolist()}"
