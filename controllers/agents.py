"""Learned policies: stable-baselines3 agents and the residual agent on top of the MPC.

* :class:`ResidualMPCEnv` — a Gymnasium wrapper for *training* the residual agent: the
  agent's action ``a_res`` in [-1, 1]^4 is added, scaled by ``residual_scale``, to the action
  of an :class:`~controllers.policies.MPCPolicy` that runs inside the wrapper on the same
  observations; the agent observes the environment's observation followed by the MPC action.
* :class:`AgentPolicy` — a trained agent (SB3 model + observation normalisation) behind the
  common ``predict`` signature, taking raw ``PKMTrack`` observations; for a residual agent it
  runs its MPC itself.
* :func:`load_agent` — load a run directory written by ``experiments.train`` or
  ``rl_zoo3.train`` (RL Zoo's layout; :mod:`controllers.agent_runs` reads it into an
  :class:`~controllers.agent_runs.AgentRun`, :meth:`AgentPolicy.from_run` loads that).

stable-baselines3 and torch are imported lazily: they are the ``rl`` extra.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from controllers.agent_runs import (
    ALGORITHMS,
    FRAMEWORKS,
    JAX_ALGORITHMS,
    REFERENCE_RESIDUAL_MPC,
    RESIDUAL_BASES,
    RESIDUAL_MPC,
    AgentRun,
    evaluated_id,
    read_run,
)
from controllers.policies import MPCPolicy
from controllers.policy_base import episode_starts, nominal_model_of
from pkm_env.validation import rows

__all__ = ["ResidualMPCEnv", "AgentPolicy", "load_agent", "RESIDUAL_MPC", "ALGORITHMS",
           "RESIDUAL_BASES", "REFERENCE_RESIDUAL_MPC", "algorithm_class",
           "observation_features"]

def algorithm_class(algo: str, framework: str = "torch"):
    """The class of an algorithm of :data:`ALGORITHMS`: stable-baselines3 / sb3-contrib
    (``framework="torch"``) or sbx (``"jax"``, :data:`JAX_ALGORITHMS`); imported now."""
    import importlib

    if not isinstance(algo, str) or algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {algo!r}")
    if framework not in FRAMEWORKS:
        raise ValueError(f"framework must be one of {FRAMEWORKS}, got {framework!r}")
    if framework == "jax":
        if algo not in JAX_ALGORITHMS:
            raise ValueError(f"algo {algo!r} has no sbx (JAX) implementation; framework 'jax' "
                             f"takes one of {sorted(JAX_ALGORITHMS)}")
        # Asks XLA for one thread, as one torch thread (small networks, one training per
        # core).  JAX 0.10's CPU client still starts one pool thread per core, which spin
        # beside a second training: pin each such run to its core (taskset -c k).
        os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false "
                                           "intra_op_parallelism_threads=1")
        try:
            sbx = importlib.import_module("sbx")
        except ImportError as exc:
            raise ValueError("framework 'jax' needs sbx: pip install -e \".[jax]\"") from exc
        return getattr(sbx, JAX_ALGORITHMS[algo])
    module, name = ALGORITHMS[algo]
    return getattr(importlib.import_module(module), name)

class ResidualMPCEnv(gym.Wrapper):
    """Training wrapper: action = clip(MPC action + ``residual_scale`` × agent action).

    Observation: the wrapped observation — or ``features(observation)``, e.g. a
    :class:`pkm_env.wrappers.TrackingErrorFeatures` — followed by the MPC's (clipped,
    normalised) action, so the agent sees what it corrects.  The MPC always consumes the raw
    observation.  ``info["mpc_action"]`` records the MPC action too.
    """

    def __init__(self, env: gym.Env, residual_scale: float = 0.05, mpc_kwargs=None,
                 features=None) -> None:
        super().__init__(env)
        if not 0 < residual_scale <= 1:
            raise ValueError(f"residual_scale must be in (0, 1], got {residual_scale}")
        self.residual_scale = float(residual_scale)
        self.mpc = MPCPolicy(nominal_model_of(env), **(mpc_kwargs or RESIDUAL_MPC))
        self.features = features
        inner = env.observation_space if features is None else features.space
        low = np.concatenate([inner.low, -np.ones(4, np.float32)])
        high = np.concatenate([inner.high, np.ones(4, np.float32)])
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self._mpc_action = np.zeros(4, np.float32)

    def _augment(self, obs, start: bool) -> np.ndarray:
        self._mpc_action, _ = self.mpc.predict(obs, episode_start=np.array([start]))
        seen = obs if self.features is None else self.features(obs)
        return np.concatenate([seen, self._mpc_action]).astype(np.float32)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._augment(obs, True), info

    def step(self, action):
        residual = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        combined = np.clip(self._mpc_action + self.residual_scale * residual, -1.0, 1.0)
        obs, reward, terminated, truncated, info = self.env.step(combined)
        info["mpc_action"] = self._mpc_action
        return self._augment(obs, False), reward, terminated, truncated, info


class AgentPolicy:
    """A trained SB3 agent with the common ``predict`` signature on raw observations.

    Parameters
    ----------
    model : a stable-baselines3 model.
    obs_mean, obs_var : observation-normalisation statistics (``VecNormalize``), or None.
    clip_obs, epsilon : ``VecNormalize``'s clipping and epsilon.
    residual : for a residual agent, ``(MPCPolicy, residual_scale)``.
    frame_stack : number of consecutive observations the agent sees (a single observation
        holds no velocity); the normalisation statistics are those of the stacked observation.
    features : the transform from the raw observation to what the agent sees (e.g.
        :class:`pkm_env.wrappers.TrackingErrorFeatures`), or None for the raw observation.
    padding : how a new episode's stack starts: ``"zero"`` (SB3's ``VecFrameStack``, the
        agents trained before the learners' observation) or ``"reset"`` (Gymnasium's
        ``FrameStackObservation``: the first observation repeated).
    name : label used by the leaderboard.

    ``predict`` takes one raw observation ``(obs_dim,)`` or a batch ``(n, obs_dim)`` of
    finite values; anything else raises ``ValueError`` naming ``observation`` and leaves the
    frame stack (and the residual agent's MPC) untouched.
    """

    def __init__(self, model, obs_mean=None, obs_var=None, clip_obs: float = 10.0,
                 epsilon: float = 1e-8, residual=None, frame_stack: int = 1,
                 name: str = "agent", features=None, padding: str = "zero") -> None:
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, int | np.integer) \
                or frame_stack < 1:
            raise ValueError(f"frame_stack must be a positive integer, got {frame_stack!r}")
        if padding not in ("zero", "reset"):
            raise ValueError(f"padding must be 'zero' or 'reset', got {padding!r}")
        space = getattr(model, "observation_space", None)
        shape = getattr(space, "shape", None)
        if shape is None or len(shape) != 1:
            raise ValueError(f"model must observe a flat vector, its observation space is "
                             f"{space!r}")
        if shape[0] % frame_stack:
            raise ValueError(f"frame_stack {frame_stack} does not divide the model's "
                             f"observation size {shape[0]}")
        extra = 4 if residual is not None else 0
        frame = shape[0] // int(frame_stack) - extra  # what one frame holds of the env's
        if features is not None and frame != features.dim:
            raise ValueError(f"the model observes {frame_stack} frames of {frame + extra} "
                             f"values; the features give {features.dim + extra}")
        #: Size of one raw observation this agent accepts.
        self.obs_dim = frame if features is None else features.source_dim
        if self.obs_dim < 1:
            raise ValueError(f"frame_stack {frame_stack} leaves no room for an observation in "
                             f"the model's {shape[0]} inputs")
        self.features = features
        self.padding = padding
        self.model = model
        self.obs_mean = None if obs_mean is None else np.asarray(obs_mean, dtype=np.float64)
        self.obs_var = None if obs_var is None else np.asarray(obs_var, dtype=np.float64)
        self.clip_obs, self.epsilon = clip_obs, epsilon
        self.residual = residual
        self.frame_stack = int(frame_stack)
        self.name = name
        self._stack: np.ndarray | None = None
        #: A recurrent model (sb3-contrib's RecurrentPPO) keeps its LSTM state here, one row
        #: per observation row, reset by ``episode_start`` (the caller's ``state`` is unused).
        self.recurrent = hasattr(getattr(model, "policy", None), "lstm_actor")
        self._hidden = None
        self._hidden_rows = 0

    @classmethod
    def from_run(cls, run: AgentRun, env=None) -> AgentPolicy:
        """The agent of a run (:func:`controllers.agent_runs.read_run`): its model, what it
        observes (checked against the model's input size and ``env``'s observation), its
        normalisation and, for a residual agent, its MPC rebuilt on ``env``'s nominal model.
        Raises ``ValueError`` naming the file and the field that does not fit."""
        if env is not None and not isinstance(getattr(env, "observation_space", None),
                                              spaces.Box):
            raise ValueError(f"env must be a PKMTrack environment (a Gymnasium env with a Box "
                             f"observation space) or None, got {type(env).__name__}")
        if run.residual and env is None:
            raise ValueError("a residual agent needs env= to rebuild its MPC")
        try:
            model = algorithm_class(run.algo, run.framework).load(run.model_path, device="cpu")
        except Exception as exc:  # zip, pickle, torch and SB3 errors all mean corrupt
            raise ValueError(f"agent model {run.model_path} is corrupt: {exc!r}") from exc
        size = int(np.prod(getattr(model.observation_space, "shape", None) or (0,)))
        features = _features(run)
        raw = features.dim if features is not None else _raw_observation_size(run, env)
        extra = 4 if run.residual else 0
        expected = (raw + extra) * run.frame_stack
        if size != expected:
            raise ValueError(f"agent metadata {run.metadata_path}: field 'frame_stack' does not "
                             f"match the model: it observes {size} values, {run.frame_stack} "
                             f"frames of {raw + extra} would be {expected}, got "
                             f"{run.frame_stack}")
        if features is not None and env is not None and \
                int(np.prod(env.observation_space.shape)) != features.source_dim:
            raise ValueError(f"agent {run.path}: env observes {env.observation_space.shape}, "
                             f"the agent was trained on observations of length "
                             f"{features.source_dim}")
        mean = var = None
        clip_obs, epsilon = 10.0, 1e-8
        if run.normalization is not None:
            mean, var, clip_obs, epsilon = _vecnormalize_stats(run.normalization, size)
        residual = None
        if run.residual:
            try:
                mpc = MPCPolicy.from_env(env, **run.mpc)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"agent metadata {run.metadata_path}: field 'mpc' is not a "
                                 f"valid set of MPCPolicy arguments ({exc}), got "
                                 f"{run.mpc!r}") from exc
            residual = (mpc, run.residual_scale)
        return cls(model, mean, var, clip_obs, epsilon, residual, frame_stack=run.frame_stack,
                   name=run.name, features=features, padding=run.frame_padding)

    def _normalize(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_mean is None:
            return obs.astype(np.float32)
        z = (obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon)
        return np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)

    def _check_observation(self, observation) -> np.ndarray:
        return rows(observation, "observation", self.obs_dim)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = self._check_observation(observation)  # before any state changes
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        # MPCPolicy's checks (a boolean or one per row), also before any state changes.
        starts = episode_starts(episode_start, len(batch))
        if self.residual is not None:
            mpc, scale = self.residual
            base, _ = mpc.predict(batch, episode_start=starts)
        if self.features is None:
            seen = batch
        elif getattr(self.features, "stateful", False):  # an observer: one filter per row
            seen = self.features(batch, starts)
        else:
            seen = self.features(batch)
        agent_obs = seen if self.residual is None else np.concatenate([seen, base], axis=1)
        stacked = self._stacked(agent_obs.astype(np.float32),
                                None if episode_start is None else starts)
        if self.recurrent:
            if self._hidden is None or self._hidden_rows != len(batch):
                self._hidden, self._hidden_rows = None, len(batch)
                starts = np.ones(len(batch), dtype=bool)
            action, self._hidden = self.model.predict(
                self._normalize(stacked), state=self._hidden, episode_start=starts,
                deterministic=deterministic)
        else:
            action, _ = self.model.predict(self._normalize(stacked), deterministic=deterministic)
        action = np.clip(action, -1.0, 1.0)
        if self.residual is not None:
            action = np.clip(base + scale * action, -1.0, 1.0)
        action = action.astype(np.float32)
        return (action[0] if single else action), state


    def _stacked(self, obs: np.ndarray, episode_start) -> np.ndarray:
        """Append ``obs`` (n, d) to each row's history; a new episode starts from zeros
        (``padding="zero"``, SB3's ``VecFrameStack``) or from its first observation repeated
        (``"reset"``, Gymnasium's ``FrameStackObservation``).  Rows are new episodes when
        the batch size changes."""
        if self.frame_stack == 1:
            return obs
        n, d = obs.shape
        if self._stack is None or self._stack.shape[0] != n:
            self._stack = np.zeros((n, d * self.frame_stack), dtype=np.float32)
            restart = np.ones(n, dtype=bool)
        elif episode_start is not None:
            restart = np.broadcast_to(np.asarray(episode_start, dtype=bool), (n,)).copy()
        else:
            restart = np.zeros(n, dtype=bool)
        if self.padding == "zero":
            self._stack[restart] = 0.0
        self._stack = np.roll(self._stack, -d, axis=1)
        self._stack[:, -d:] = obs
        if self.padding == "reset" and restart.any():
            self._stack[restart] = np.tile(obs[restart], self.frame_stack)
        return self._stack.copy()


def load_agent(run_dir: str | Path, env=None) -> AgentPolicy:
    """Load a run written by ``experiments.train`` (or ``rl_zoo3.train``) as a policy on the
    raw observation: :meth:`AgentPolicy.from_run` of :func:`controllers.agent_runs.read_run`.

    The agent sees what it saw in training: a ``*Error-v1`` id means
    :class:`pkm_env.wrappers.TrackingErrorFeatures` of the raw observation, ``frame_stack``
    frames as Gymnasium's ``FrameStackObservation``; a ``*Filtered-v1`` id the set filter's
    features; observations normalised by the run's ``vecnormalize.pkl``.  ``env`` (a
    ``PKMTrack`` environment) is needed for residual agents, whose MPC is rebuilt from its
    nominal model.  Raises ``ValueError`` naming the file (and the field) that is missing,
    corrupt or contradicts the model.
    """
    return AgentPolicy.from_run(read_run(run_dir), env)


def observation_features(env_id: str, env_kwargs: dict | None = None):
    """What an agent trained on ``env_id`` sees, as a transform of the raw observation:
    ``None`` (a raw-observation id), :class:`pkm_env.wrappers.TrackingErrorFeatures`
    (``*Error-v1``) or a fresh :class:`controllers.observer.FilterObserver` (``*Filtered-v1``,
    stateful: it takes ``episode_start``).  ``env_kwargs`` are the training env's; the
    wrapper's own (``frame_stack``, ``filter``) are not passed to the raw environment."""
    from controllers.observer import FILTERED_IDS, FilterObserver, ObserverLayout
    from pkm_env.wrappers import ERROR_IDS, TrackingErrorFeatures

    kwargs = dict(env_kwargs or {})
    env_id = evaluated_id(env_id)
    if env_id in ERROR_IDS:
        kwargs.pop("frame_stack", None)
        probe = gym.make(ERROR_IDS[env_id], **kwargs)
        features = TrackingErrorFeatures.from_env(probe)
    elif env_id in FILTERED_IDS:
        observer_filter = kwargs.pop("filter", "set")
        probe = gym.make(FILTERED_IDS[env_id], **kwargs)
        features = FilterObserver(probe.unwrapped.nominal_model, ObserverLayout.from_env(probe),
                                  observer_filter)
    else:
        return None
    probe.close()
    return features


def _features(run: AgentRun):
    """The training env's observation transform (None for a raw-observation id)."""
    try:
        return observation_features(run.env_id, run.env_kwargs)
    except Exception as exc:  # any failure means the fields are bad
        raise ValueError(f"agent metadata {run.metadata_path}: fields 'env_id'/'env_kwargs' "
                         f"({run.env_id!r}, {run.env_kwargs!r}) do not make an environment: "
                         f"{exc}") from exc


def _checked_stats(path: Path, size: int, mean, var, clip_obs, epsilon):
    """The normalisation statistics if they can normalise an observation, else a
    ``ValueError`` naming the file and the field."""
    if mean.shape != (size,) or var.shape != (size,):
        raise ValueError(f"agent normalisation {path} has statistics of shape {mean.shape}, "
                         f"the model observes {size} values")
    for field, bad in (("mean", not np.isfinite(mean).all()),
                       ("var", not (np.isfinite(var).all() and (var >= 0).all())),
                       ("clip_obs", not (math.isfinite(clip_obs) and clip_obs > 0)),
                       ("epsilon", not (math.isfinite(epsilon) and epsilon > 0))):
        if bad:
            raise ValueError(f"agent normalisation {path}: field {field!r} must be finite"
                             + (" and non-negative" if field == "var" else "")
                             + (" and positive" if field in ("clip_obs", "epsilon") else ""))
    return mean, var, clip_obs, epsilon


def _vecnormalize_stats(path: Path, size: int):
    """``(mean, var, clip_obs, epsilon)`` of an SB3 ``vecnormalize.pkl``."""
    import pickle

    if not path.is_file():
        raise ValueError(f"agent checkpoint incomplete: {path} is missing")
    try:
        with path.open("rb") as fh:
            norm = pickle.load(fh)  # noqa: S301 - SB3's own format, a file of this run
        mean = np.asarray(norm.obs_rms.mean, dtype=np.float64)
        var = np.asarray(norm.obs_rms.var, dtype=np.float64)
        clip_obs, epsilon = float(norm.clip_obs), float(norm.epsilon)
        if not norm.norm_obs:
            raise ValueError("it does not normalise observations")
    except Exception as exc:  # unpickling errors of every kind mean corrupt
        raise ValueError(f"agent normalisation {path} is corrupt: {exc!r}") from exc
    return _checked_stats(path, size, mean, var, clip_obs, epsilon)


def _raw_observation_size(run: AgentRun, env) -> int:
    """Size of one observation of ``env``, else of the env the run was trained on."""
    if env is not None:
        return int(np.prod(env.observation_space.shape))
    try:
        probe = gym.make(evaluated_id(run.env_id), **run.env_kwargs)
    except Exception as exc:  # any failure means the fields are bad
        raise ValueError(f"agent metadata {run.metadata_path}: fields 'env_id'/'env_kwargs' "
                         f"({run.env_id!r}, {run.env_kwargs!r}) do not make an environment: "
                         f"{exc}") from exc
    size = int(np.prod(probe.observation_space.shape))
    probe.close()
    return size
