"""Observation wrappers for learners: the tracking error in its own units, stacked in time.

* :class:`TrackingErrorFeatures` — the batched transform (plain arrays in, arrays out) from
  ``PKMTrack``'s observation to the error-coordinate observation, with its exact bounds.
* :class:`TrackingErrorObservation` — that transform as a Gymnasium ``ObservationWrapper``.
* :class:`TrackingErrorObservationVector` and :class:`FrameStackVector` — the same for the
  native vector environment, in batch.
* :func:`make_tracking_error_env` / :func:`make_tracking_error_vector_env` — the entry
  points of ``PKMTrackError-v1`` and ``PKMTrackRandomError-v1``: ``PKMTrack`` + the
  transform + ``gymnasium.wrappers.FrameStackObservation`` (flattened), for velocity.

Everything here is computed from the observation alone (measured pose, reference preview,
previous action) and two public constants of the environment (``error_scale`` and the
nominal model's ``workspace_box``): nothing privileged.  The MPC and the other model-based
policies keep consuming the unwrapped observation.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorObservationWrapper, VectorWrapper
from gymnasium.vector.utils import batch_space

from pkm_env.params import N_DRIVES, POSE_DIM
from pkm_env.task import round_up_float32

__all__ = ["TrackingErrorFeatures", "TrackingErrorObservation",
           "TrackingErrorObservationVector", "FrameStackVector", "make_tracking_error_env",
           "make_tracking_error_vector_env", "reset_mask_of", "DEFAULT_FRAME_STACK", "ERROR_IDS"]

#: Frames the registered ``*Error-v1`` environments stack (40 ms at Ts = 10 ms): enough for
#: a learner to difference the noisy poses into a velocity.
DEFAULT_FRAME_STACK = 4

#: The registered learners' ids and the raw-observation id each wraps.
ERROR_IDS = {"PKMTrackError-v1": "PKMTrack-v1", "PKMTrackRandomError-v1": "PKMTrackRandom-v1"}


def _round_up32(high: np.ndarray) -> np.ndarray:
    """``high`` (float64) rounded outward to float32 with a 1e-6 relative margin for the
    float64 arithmetic of the transform, so every float32 feature below it lies inside."""
    return round_up_float32(np.asarray(high, dtype=np.float64) * (1.0 + 1e-6))


@dataclass(frozen=True)
class TrackingErrorFeatures:
    """The error-coordinate observation of ``PKMTrack`` (batched, float32).

    Layout of one output row (length ``3 H + 3 + 4``, ``H = preview``, 37 by default):

    | slice                | content                                                | unit |
    |----------------------|--------------------------------------------------------|------|
    | ``[0:3H]``           | ``(w_{t+k} - y_t) / error_scale``, k = 1..H, (H, 3)     | -    |
    | ``[3H:3H+3]``        | ``y_t / workspace_box``: the measured pose relative to  | -    |
    |                      | the workspace centre (the origin), ~[-1, 1] inside it  |      |
    | ``[3H+3:]``          | the previous action                                    | -    |

    ``y_t`` is the *measured* pose; ``w`` the reference preview of the observation.
    :attr:`high` bounds every row that an observation inside ``source_high`` can give:
    ``|w - y| <= |w|max + |y|max`` per axis, ``|y| <= |y|max``, ``|a| <= 1``.
    """

    preview: int
    error_scale: np.ndarray  # (3,) [m, m, rad]
    workspace_box: np.ndarray  # (3,) [m, m, rad]
    source_high: np.ndarray  # (3 (1 + H) + 4,) float32, the wrapped observation's bound

    @classmethod
    def from_env(cls, env) -> TrackingErrorFeatures:
        """The transform of a ``PKMTrack`` environment (single or vector, wrapped or not)."""
        base = env.unwrapped
        nominal = getattr(base, "nominal_model", None)
        scale = getattr(base, "error_scale", None)
        if nominal is None or scale is None:
            raise ValueError(f"env must be a PKMTrack environment, got {base!r}")
        space = getattr(base, "single_observation_space", None) or base.observation_space
        return cls(nominal.preview, np.asarray(scale, dtype=np.float64).copy(),
                   np.asarray(nominal.workspace_box, dtype=np.float64).copy(),
                   np.asarray(space.high, dtype=np.float32).copy())

    @property
    def source_dim(self) -> int:
        return POSE_DIM * (1 + self.preview) + N_DRIVES

    @property
    def dim(self) -> int:
        return POSE_DIM * self.preview + POSE_DIM + N_DRIVES

    @property
    def slices(self) -> dict[str, slice]:
        """Named slices of an output row."""
        e = POSE_DIM * self.preview
        return {"preview_error": slice(0, e), "pose": slice(e, e + POSE_DIM),
                "previous_action": slice(e + POSE_DIM, e + POSE_DIM + N_DRIVES)}

    @property
    def high(self) -> np.ndarray:
        """Upper bound of every feature (lower = minus this), float32 (dim,)."""
        src = self.source_high.astype(np.float64)
        pose_max, preview_max = src[:POSE_DIM], src[POSE_DIM:POSE_DIM * (1 + self.preview)]
        preview_max = preview_max.reshape(self.preview, POSE_DIM)
        error = (preview_max + pose_max) / self.error_scale
        return _round_up32(np.concatenate([error.ravel(), pose_max / self.workspace_box,
                                           np.ones(N_DRIVES)]))

    @property
    def space(self) -> spaces.Box:
        high = self.high
        return spaces.Box(-high, high, dtype=np.float32)

    def __call__(self, observation) -> np.ndarray:
        """Features (..., dim) float32 of raw observations (..., source_dim)."""
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim == 0 or obs.shape[-1] != self.source_dim:
            raise ValueError(f"observation must have length {self.source_dim}, got shape "
                             f"{obs.shape}")
        h = self.preview
        pose = obs[..., :POSE_DIM]
        preview = obs[..., POSE_DIM:POSE_DIM * (1 + h)].reshape(obs.shape[:-1] + (h, POSE_DIM))
        error = (preview - pose[..., None, :]) / self.error_scale
        out = np.concatenate([error.reshape(obs.shape[:-1] + (POSE_DIM * h,)),
                              pose / self.workspace_box, obs[..., POSE_DIM * (1 + h):]], axis=-1)
        return out.astype(np.float32)


class TrackingErrorObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """``PKMTrack`` with the tracking error as the observation.

    ## Description
    The raw observation gives absolute poses (~0.1 m) in which the quantity that matters,
    the tracking error (~1e-3 m), is a difference of 3 significant digits.  This wrapper
    presents the observation in error coordinates, scaled by the environment's own
    ``error_scale`` (the scale of its reward), so that one unit is one reward scale.

    ## Observation Space
    ``Box(float32)`` of length ``3 H + 3 + 4`` (37 for the default ``H = 10``); layout and
    bounds in :class:`TrackingErrorFeatures`:
    ``[0:3H]`` preview errors ``(w_{t+k} - y_t) / error_scale`` (k = 1..H, row-major (H, 3));
    ``[3H:3H+3]`` the measured pose divided by the usable-workspace half-extent
    ``nominal_model.workspace_box`` (0.15 m, 0.15 m, 0.5 rad), ~[-1, 1] inside it;
    ``[3H+3:]`` the previous action.  Every observation the environment can emit maps
    inside the space (the bounds follow from the environment's ``observation_space``).

    Action space, rewards, starting state and episode end are those of ``PKMTrack-v1``.

    ## Arguments
    ``env``: a ``PKMTrack`` environment (its unwrapped observation, not already wrapped).
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self.features = TrackingErrorFeatures.from_env(env)
        if env.observation_space.shape != (self.features.source_dim,):
            raise ValueError(f"env must give PKMTrack's observation of length "
                             f"{self.features.source_dim}, got {env.observation_space}")
        self.observation_space = self.features.space

    def observation(self, observation):
        return self.features(observation)


class TrackingErrorObservationVector(VectorObservationWrapper):
    """:class:`TrackingErrorObservation` for a ``PKMTrack`` vector environment, in batch."""

    def __init__(self, env: VectorEnv) -> None:
        super().__init__(env)
        self.features = TrackingErrorFeatures.from_env(env)
        self.single_observation_space = self.features.space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

    def observations(self, observations):
        return self.features(observations)


class FrameStackVector(VectorWrapper):
    """The last ``stack_size`` observations of every copy, flattened (oldest first).

    Row ``i`` equals what ``FlattenObservation(FrameStackObservation(env_i, stack_size))``
    gives for a single environment: a new episode (a reset, a ``reset_mask`` reset, or
    Gymnasium's NEXT_STEP autoreset) repeats its first observation ``stack_size`` times.
    Only ``AutoresetMode.NEXT_STEP`` vector environments are supported.
    """

    def __init__(self, env: VectorEnv, stack_size: int) -> None:
        super().__init__(env)
        if isinstance(stack_size, bool) or not isinstance(stack_size, int | np.integer) \
                or stack_size < 1:
            raise ValueError(f"stack_size must be a positive integer, got {stack_size!r}")
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if mode != AutoresetMode.NEXT_STEP:
            raise ValueError(f"FrameStackVector needs a NEXT_STEP autoreset env, got {mode}")
        self.stack_size = int(stack_size)
        single = env.single_observation_space
        if len(single.shape) != 1:
            raise ValueError(f"FrameStackVector stacks flat observations, got {single}")
        self._dim = single.shape[0]
        self.single_observation_space = spaces.Box(
            np.tile(single.low, self.stack_size), np.tile(single.high, self.stack_size),
            dtype=single.dtype)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._frames = np.zeros((self.num_envs, self.stack_size, self._dim), dtype=single.dtype)
        self._restart = np.zeros(self.num_envs, dtype=bool)

    def _stacked(self) -> np.ndarray:
        return self._frames.reshape(self.num_envs, -1).copy()

    def reset(self, *, seed=None, options=None):
        mask, options = reset_mask_of(options)
        obs, info = self.env.reset(seed=seed, options=options)
        rows = slice(None) if mask is None else mask
        self._frames[rows] = obs[rows][:, None, :]
        self._restart[rows] = False
        return self._stacked(), info

    def step(self, actions):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        self._frames[:, :-1] = self._frames[:, 1:].copy()
        self._frames[:, -1] = obs
        restart = self._restart
        if restart.any():  # this step returned their autoreset observation
            self._frames[restart] = obs[restart][:, None, :]
        self._restart = np.logical_or(terminated, truncated)
        return self._stacked(), rewards, terminated, truncated, info


def reset_mask_of(options) -> tuple[np.ndarray | None, dict | None]:
    """``(mask, options)``: a copy of the ``reset_mask`` of a vector reset's ``options`` (None
    if absent) and the options as a new dict, since the environment may pop the mask."""
    if isinstance(options, dict) and "reset_mask" in options:
        return np.array(options["reset_mask"], dtype=bool), dict(options)
    return None, options


def _check_stack(frame_stack) -> int:
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int | np.integer) \
            or frame_stack < 1:
        raise ValueError(f"frame_stack must be a positive integer, got {frame_stack!r}")
    return int(frame_stack)


def make_tracking_error_env(frame_stack: int = DEFAULT_FRAME_STACK, **kwargs) -> gym.Env:
    """``PKMTrackEnv(**kwargs)`` + :class:`TrackingErrorObservation` + ``frame_stack``
    frames (``FrameStackObservation``, flattened to ``frame_stack * 37`` values, oldest
    first).  The entry point of ``PKMTrackError-v1`` / ``PKMTrackRandomError-v1``;
    ``gymnasium.make`` adds the time limit and the checkers outside."""
    from pkm_env.env import PKMTrackEnv

    frame_stack = _check_stack(frame_stack)
    env = TrackingErrorObservation(PKMTrackEnv(**kwargs))
    if frame_stack > 1:
        env = gym.wrappers.FlattenObservation(
            gym.wrappers.FrameStackObservation(env, frame_stack))
    return env


def make_tracking_error_vector_env(num_envs: int = 1, frame_stack: int = DEFAULT_FRAME_STACK,
                                   **kwargs) -> VectorEnv:
    """The native vector environment (``PKMTrackVectorEnv``) with the same observation as
    :func:`make_tracking_error_env`, computed in batch; ``gymnasium.make_vec`` calls it."""
    from pkm_env.vector_env import PKMTrackVectorEnv

    frame_stack = _check_stack(frame_stack)
    env = TrackingErrorObservationVector(PKMTrackVectorEnv(num_envs=num_envs, **kwargs))
    return FrameStackVector(env, frame_stack) if frame_stack > 1 else env


# gymnasium.make reads an entry point's ``metadata`` to decide how to honour a render mode the
# environment lacks ("human" becomes "rgb_array" + HumanRendering, as for PKMTrack-v1); a
# function has none unless given one.
make_tracking_error_env.metadata = {"render_modes": ["rgb_array"]}
