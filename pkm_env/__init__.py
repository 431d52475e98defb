"""pkm-track: a redundantly actuated planar parallel robot under bounded noise.

Importing the package registers the Gymnasium environments ``PKMTrack-v0`` (the paper's
reference trajectory) and ``PKMTrackRandom-v0`` (a new random reference at every reset),
and for learners ``PKMTrackError-v0`` / ``PKMTrackRandomError-v0``: the same environments
with the tracking-error observation and a frame stack (:mod:`pkm_env.wrappers`;
``gymnasium.make("PKMTrackError-v0", frame_stack=8)`` changes the stack), and
``PKMTrackFiltered-v0`` / ``PKMTrackRandomFiltered-v0``: observed through the MPC's set filter
(:mod:`controllers.observer`, registered by name so that this package never imports it;
``gymnasium.make("PKMTrackFiltered-v0", filter="sound")`` runs the sound filter).
"""

#: The release: the project's one version source (pyproject.toml reads it; ``controllers`` and
#: ``experiments`` re-export it; CHANGELOG.md has a section per release).
__version__ = "0.3.0"

from gymnasium.envs.registration import register

# The registrations set no time limit (``max_episode_steps``): every episode truncates at the
# end of its reference (700 steps of the default 7 s reference at Ts = 10 ms).
#: The modules of this package with compiled kernels (numba, ``cache=True``), by import name:
#: what :func:`pkm_env.kernels_warmup.warmup` compiles.  ``controllers.COMPILED_MODULES``
#: extends it with the controllers' (one list for the warm-up and the cold-cache notice;
#: a test checks it against the ``@njit`` sites of the source).
COMPILED_MODULES = ("pkm_env.kernels_machine", "pkm_env.kernels_lsu", "pkm_env.kernels_task")
#: Default per-axis scale of the reward's tracking error (x, y [m], phi [rad]): 5 mm, 5 mm,
#: 10 mrad.  Studies that normalise errors "as the reward does" read it from here.
DEFAULT_ERROR_SCALE = (5e-3, 5e-3, 1e-2)

register(
    id="PKMTrack-v0",
    entry_point="pkm_env.env:PKMTrackEnv",
    vector_entry_point="pkm_env.vector_env:PKMTrackVectorEnv",
    kwargs={"reference": "paper"},
)
register(
    id="PKMTrackRandom-v0",
    entry_point="pkm_env.env:PKMTrackEnv",
    vector_entry_point="pkm_env.vector_env:PKMTrackVectorEnv",
    kwargs={"reference": "random"},
)
# The learners' ids: a wrapper module's entry points around the raw environment.  The
# estimator-fed ones live with the filter (controllers.observer) and are registered by name,
# so that importing pkm_env never imports controllers.
for _id, _reference, _entry in (
    ("PKMTrackError-v0", "paper", "pkm_env.wrappers:make_tracking_error"),
    ("PKMTrackRandomError-v0", "random", "pkm_env.wrappers:make_tracking_error"),
    ("PKMTrackFiltered-v0", "paper", "controllers.observer:make_filtered"),
    ("PKMTrackRandomFiltered-v0", "random", "controllers.observer:make_filtered"),
):
    register(
        id=_id,
        entry_point=f"{_entry}_env",
        vector_entry_point=f"{_entry}_vector_env",
        kwargs={"reference": _reference},
    )
