"""pkm-track: a redundantly actuated planar parallel robot under bounded noise.

Importing the package registers the Gymnasium environments ``PKMTrack-v0`` (the paper's
reference trajectory) and ``PKMTrackRandom-v0`` (a new random reference at every reset).
"""

__version__ = "0.1.0"

from gymnasium.envs.registration import register

#: Steps of the default 7 s reference at the default Ts = 10 ms.
EPISODE_STEPS = 700

register(
    id="PKMTrack-v0",
    entry_point="pkm_env.env:PKMTrackEnv",
    vector_entry_point="pkm_env.vector_env:PKMTrackVectorEnv",
    max_episode_steps=EPISODE_STEPS,
    kwargs={"reference": "paper"},
)
register(
    id="PKMTrackRandom-v0",
    entry_point="pkm_env.env:PKMTrackEnv",
    vector_entry_point="pkm_env.vector_env:PKMTrackVectorEnv",
    max_episode_steps=EPISODE_STEPS,
    kwargs={"reference": "random"},
)
