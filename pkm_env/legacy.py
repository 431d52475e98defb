"""The deprecated ``-v0`` ids: the ``-v1`` environments behind a warning that says what changed.

``gymnasium.make("PKMTrack-v0")`` still works and gives the numbers it always gave (``-v1``
simulates, observes and rewards exactly as ``-v0`` did); it warns once per construction
(``DeprecationWarning``) and keeps the one ``-v0`` behaviour ``-v1`` dropped: its ``spec``
reports the episode length as ``max_episode_steps``, a limit no ``TimeLimit`` enforces.
"""

from __future__ import annotations

import dataclasses
import warnings

import gymnasium as gym
from gymnasium.envs.registration import load_env_creator

#: What a user of a ``-v0`` id is told (the Version History of :class:`pkm_env.env.
#: PKMTrackEnv` lists each change).
WARNING = (
    "pkm-track's -v0 ids are deprecated: use the same id with -v1 (e.g. PKMTrack-v1). "
    "Simulation, observations and rewards are the same; what changed: v1 registers no "
    "TimeLimit and its spec.max_episode_steps is None, not the reference's length (read "
    "env.unwrapped.episode_steps); since 0.1, -v0 itself had gained the robustness knobs, "
    "widened observation bounds for large noise bounds, RuntimeError on a step after the "
    "episode ended and reset's true-state info."
)


def _warn() -> None:
    warnings.warn(WARNING, DeprecationWarning, stacklevel=4)


class EpisodeLengthSpec(gym.Wrapper):
    """``-v0``'s ``spec``: the registration with ``max_episode_steps`` set to the steps of
    the configured reference when no ``TimeLimit`` set one.  Nothing else changes."""

    @property
    def spec(self):
        spec = self.env.spec
        if spec is not None and spec.max_episode_steps is None:
            spec = dataclasses.replace(spec, max_episode_steps=self.env.unwrapped.episode_steps)
        return spec

    @spec.setter
    def spec(self, value) -> None:  # gymnasium.make sets the unwrapped env's, not this one
        self.env.unwrapped.spec = value


def make_env(entry: str, vector_entry: str, **kwargs) -> gym.Env:
    """The entry point of every ``-v0`` id: warn, then build the ``-v1`` entry point
    ``entry`` (``"module:function"``) with ``kwargs`` (``vector_entry`` is the vector one's:
    the registration carries both)."""
    del vector_entry
    _warn()
    return EpisodeLengthSpec(load_env_creator(entry)(**kwargs))


def make_vector_env(entry: str, vector_entry: str, **kwargs):
    """The vector entry point of every ``-v0`` id (the vector env's ``max_episode_steps``
    did not change): warn, then build the ``-v1`` vector entry point ``vector_entry``."""
    del entry
    _warn()
    return load_env_creator(vector_entry)(**kwargs)


make_env.metadata = {"render_modes": ["rgb_array"]}
