"""pkm-track: a redundantly actuated planar parallel robot under bounded noise.

Importing the package registers the Gymnasium environments ``PKMTrack-v1`` (the paper's
reference trajectory) and ``PKMTrackRandom-v1`` (a new random reference at every reset),
and for learners ``PKMTrackError-v1`` / ``PKMTrackRandomError-v1``: the same environments
with the tracking-error observation and a frame stack (:mod:`pkm_env.wrappers`;
``gymnasium.make("PKMTrackError-v1", frame_stack=8)`` changes the stack), and
``PKMTrackFiltered-v1`` / ``PKMTrackRandomFiltered-v1``: observed through the MPC's set filter
(:mod:`controllers.observer`, registered by name so that this package never imports it;
``gymnasium.make("PKMTrackFiltered-v1", filter="sound")`` runs the sound filter).  The
``-v0`` ids still resolve, with a ``DeprecationWarning`` (:mod:`pkm_env.legacy`).
"""

#: The release: the project's one version source (pyproject.toml reads it; ``controllers`` and
#: ``experiments`` re-export it; CHANGELOG.md has a section per release).
__version__ = "0.3.0"

from gymnasium.envs.registration import register

# The registrations set no time limit (``max_episode_steps``): every episode truncates at the
# end of its reference (700 steps of the default 7 s reference at Ts = 10 ms), its length is
# ``env.unwrapped.episode_steps``.
#: The modules of this package with compiled kernels (numba, ``cache=True``), by import name:
#: what :func:`pkm_env.kernels_warmup.warmup` compiles.  ``controllers.COMPILED_MODULES``
#: extends it with the controllers' (one list for the warm-up and the cold-cache notice;
#: a test checks it against the ``@njit`` sites of the source).
COMPILED_MODULES = ("pkm_env.kernels_machine", "pkm_env.kernels_lsu", "pkm_env.kernels_task")
#: Default per-axis scale of the reward's tracking error (x, y [m], phi [rad]): 5 mm, 5 mm,
#: 10 mrad.  Studies that normalise errors "as the reward does" read it from here.
DEFAULT_ERROR_SCALE = (5e-3, 5e-3, 1e-2)
#: The current version of every id (``PKMTrack-v1`` …); ``-v0`` is deprecated.
VERSION = 1
#: The ids' names -> (reference, entry point module:function prefix).  The estimator-fed ones
#: live with the filter (controllers.observer) and are registered by name, so that importing
#: pkm_env never imports controllers.
ENV_NAMES = {
    "PKMTrack": ("paper", "pkm_env.env:PKMTrackEnv", "pkm_env.vector_env:PKMTrackVectorEnv"),
    "PKMTrackRandom": ("random", "pkm_env.env:PKMTrackEnv",
                       "pkm_env.vector_env:PKMTrackVectorEnv"),
    "PKMTrackError": ("paper", "pkm_env.wrappers:make_tracking_error_env",
                      "pkm_env.wrappers:make_tracking_error_vector_env"),
    "PKMTrackRandomError": ("random", "pkm_env.wrappers:make_tracking_error_env",
                            "pkm_env.wrappers:make_tracking_error_vector_env"),
    "PKMTrackFiltered": ("paper", "controllers.observer:make_filtered_env",
                         "controllers.observer:make_filtered_vector_env"),
    "PKMTrackRandomFiltered": ("random", "controllers.observer:make_filtered_env",
                               "controllers.observer:make_filtered_vector_env"),
}


def current_id(env_id: str) -> str:
    """The ``-v1`` id of a pkm-track id (``"PKMTrackRandomError-v0"`` ->
    ``"PKMTrackRandomError-v1"``; a current id is returned as it is): how a run trained on a
    deprecated id, whose environment ``-v1`` reproduces exactly, is evaluated."""
    name, sep, version = str(env_id).rpartition("-v")
    if not sep or name not in ENV_NAMES or version not in ("0", str(VERSION)):
        raise ValueError(f"env_id must be one of pkm-track's ids "
                         f"({', '.join(f'{n}-v{VERSION}' for n in ENV_NAMES)}, or -v0), "
                         f"got {env_id!r}")
    return f"{name}-v{VERSION}"


for _name, (_reference, _entry, _vector) in ENV_NAMES.items():
    register(id=f"{_name}-v{VERSION}", entry_point=_entry, vector_entry_point=_vector,
             kwargs={"reference": _reference})
    register(id=f"{_name}-v0", entry_point="pkm_env.legacy:make_env",
             vector_entry_point="pkm_env.legacy:make_vector_env",
             kwargs={"reference": _reference, "entry": _entry, "vector_entry": _vector})
