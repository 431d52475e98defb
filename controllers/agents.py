"""Learned policies: stable-baselines3 agents and the residual agent on top of the MPC.

* :class:`ResidualMPCEnv` — a Gymnasium wrapper for *training* the residual agent: the
  agent's action ``a_res`` in [-1, 1]^4 is added, scaled by ``residual_scale``, to the action
  of an :class:`~controllers.policies.MPCPolicy` that runs inside the wrapper on the same
  observations; the agent observes the environment's observation followed by the MPC action.
* :class:`AgentPolicy` — a trained agent (SB3 model + observation normalisation) behind the
  common ``predict`` signature, taking raw ``PKMTrack`` observations; for a residual agent it
  runs its MPC itself.
* :func:`load_agent` — load a run directory written by ``experiments.train``
  (``model.zip``, ``normalization.json``, ``metadata.json``).

stable-baselines3 and torch are imported lazily: they are the ``rl`` extra.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from controllers.policies import MPCPolicy, nominal_model_of
from pkm_env.validation import rows

__all__ = ["ResidualMPCEnv", "AgentPolicy", "load_agent", "RESIDUAL_MPC"]

#: The MPC under the residual agent: the paper's positional algorithm with the point
#: estimate (Exp. 1), the cheapest variant that tracks the default machine well.
RESIDUAL_MPC = {"algorithm": "positional", "estimate": "point"}


class ResidualMPCEnv(gym.Wrapper):
    """Training wrapper: action = clip(MPC action + ``residual_scale`` × agent action).

    Observation: the wrapped observation followed by the MPC's (clipped, normalised) action,
    so the agent sees what it corrects.  ``info["mpc_action"]`` records it too.
    """

    def __init__(self, env: gym.Env, residual_scale: float = 0.05, mpc_kwargs=None) -> None:
        super().__init__(env)
        if not 0 < residual_scale <= 1:
            raise ValueError(f"residual_scale must be in (0, 1], got {residual_scale}")
        self.residual_scale = float(residual_scale)
        self.mpc = MPCPolicy(nominal_model_of(env), **(mpc_kwargs or RESIDUAL_MPC))
        low = np.concatenate([env.observation_space.low, -np.ones(4, np.float32)])
        high = np.concatenate([env.observation_space.high, np.ones(4, np.float32)])
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self._mpc_action = np.zeros(4, np.float32)

    def _augment(self, obs, start: bool) -> np.ndarray:
        self._mpc_action, _ = self.mpc.predict(obs, episode_start=np.array([start]))
        return np.concatenate([obs, self._mpc_action]).astype(np.float32)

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
    frame_stack : number of consecutive observations the agent sees, as stable-baselines3's
        ``VecFrameStack`` (a single observation holds no velocity); the normalisation
        statistics are those of the stacked observation.
    name : label used by the leaderboard.

    ``predict`` takes one observation ``(obs_dim,)`` or a batch ``(n, obs_dim)`` of finite
    values, where ``obs_dim`` = the model's observation size / ``frame_stack`` (minus the 4
    MPC actions of a residual agent); anything else raises ``ValueError`` naming
    ``observation`` and leaves the frame stack (and the residual agent's MPC) untouched.
    """

    def __init__(self, model, obs_mean=None, obs_var=None, clip_obs: float = 10.0,
                 epsilon: float = 1e-8, residual=None, frame_stack: int = 1,
                 name: str = "agent") -> None:
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, int | np.integer) \
                or frame_stack < 1:
            raise ValueError(f"frame_stack must be a positive integer, got {frame_stack!r}")
        space = getattr(model, "observation_space", None)
        shape = getattr(space, "shape", None)
        if shape is None or len(shape) != 1:
            raise ValueError(f"model must observe a flat vector, its observation space is "
                             f"{space!r}")
        if shape[0] % frame_stack:
            raise ValueError(f"frame_stack {frame_stack} does not divide the model's "
                             f"observation size {shape[0]}")
        #: Size of one raw observation this agent accepts.
        self.obs_dim = shape[0] // int(frame_stack) - (4 if residual is not None else 0)
        if self.obs_dim < 1:
            raise ValueError(f"frame_stack {frame_stack} leaves no room for an observation in "
                             f"the model's {shape[0]} inputs")
        self.model = model
        self.obs_mean = None if obs_mean is None else np.asarray(obs_mean, dtype=np.float64)
        self.obs_var = None if obs_var is None else np.asarray(obs_var, dtype=np.float64)
        self.clip_obs, self.epsilon = clip_obs, epsilon
        self.residual = residual
        self.frame_stack = int(frame_stack)
        self.name = name
        self._stack: np.ndarray | None = None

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
        if self.residual is not None:
            mpc, scale = self.residual
            base, _ = mpc.predict(batch, episode_start=episode_start)
            agent_obs = np.concatenate([batch, base], axis=1)
        else:
            agent_obs = batch
        stacked = self._stacked(agent_obs.astype(np.float32), episode_start)
        action, _ = self.model.predict(self._normalize(stacked), deterministic=deterministic)
        action = np.clip(action, -1.0, 1.0)
        if self.residual is not None:
            action = np.clip(base + scale * action, -1.0, 1.0)
        action = action.astype(np.float32)
        return (action[0] if single else action), state


    def _stacked(self, obs: np.ndarray, episode_start) -> np.ndarray:
        """Append ``obs`` (n, d) to each row's history; a new episode starts from zeros, as
        SB3's ``VecFrameStack``.  Rows are new episodes when the batch size changes."""
        if self.frame_stack == 1:
            return obs
        n, d = obs.shape
        if self._stack is None or self._stack.shape[0] != n:
            self._stack = np.zeros((n, d * self.frame_stack), dtype=np.float32)
        elif episode_start is not None:
            self._stack[np.broadcast_to(np.asarray(episode_start, dtype=bool), (n,))] = 0.0
        self._stack = np.roll(self._stack, -d, axis=1)
        self._stack[:, -d:] = obs
        return self._stack.copy()


def load_agent(run_dir: str | Path, env=None) -> AgentPolicy:
    """Load a run written by ``experiments.train`` (``model.zip``, ``normalization.json``,
    ``metadata.json``).  ``env`` (a ``PKMTrack`` environment) is needed for residual agents,
    whose MPC is rebuilt from its nominal model.

    Raises ``ValueError`` naming the file if one is missing or cannot be read, and naming
    the file and the field for every bad metadata field: ``algo`` not one of ppo/sac/td3/
    residual, ``frame_stack`` not a positive integer or not matching the model's input size,
    ``normalize`` not a boolean, and for a residual agent ``residual_scale`` missing or
    outside (0, 1] and ``mpc`` not an object of valid ``MPCPolicy`` arguments.
    """
    run_dir = Path(run_dir)
    meta_path = run_dir / "metadata.json"
    model_path = run_dir / "model.zip"
    for path in (meta_path, model_path):
        if not path.is_file():
            raise ValueError(f"agent checkpoint incomplete: {path} is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"agent metadata {meta_path} is corrupt: {exc!r}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"agent metadata {meta_path} is corrupt: not a JSON object")

    def bad(field: str, why: str) -> ValueError:
        return ValueError(f"agent metadata {meta_path}: field {field!r} {why}, "
                          f"got {meta.get(field, '<missing>')!r}")

    import stable_baselines3 as sb3

    classes = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3, "residual": sb3.SAC}
    algo = meta.get("algo")
    if not isinstance(algo, str) or algo not in classes:
        raise bad("algo", f"must be one of {sorted(classes)}")
    frame_stack = meta.get("frame_stack", 1)
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
        raise bad("frame_stack", "must be a positive integer")
    if not isinstance(meta.get("normalize", False), bool):
        raise bad("normalize", "must be true or false")
    residual_scale = mpc_kwargs = None
    if algo == "residual":
        residual_scale = meta.get("residual_scale")
        if (isinstance(residual_scale, bool) or not isinstance(residual_scale, int | float)
                or not 0 < residual_scale <= 1):
            raise bad("residual_scale", "must be a number in (0, 1] for a residual agent")
        mpc_kwargs = meta.get("mpc", RESIDUAL_MPC)
        if not isinstance(mpc_kwargs, dict):
            raise bad("mpc", "must be an object of MPCPolicy arguments")
        if env is None:
            raise ValueError("a residual agent needs env= to rebuild its MPC")
    try:
        model = classes[algo].load(model_path, device="cpu")
    except Exception as exc:  # noqa: BLE001 - zip, pickle, torch and SB3 errors all mean corrupt
        raise ValueError(f"agent model {model_path} is corrupt: {exc!r}") from exc
    size = int(np.prod(getattr(model.observation_space, "shape", None) or (0,)))
    raw = _raw_observation_size(meta, env, meta_path)
    expected = (raw + (4 if algo == "residual" else 0)) * frame_stack
    if size != expected:
        raise bad("frame_stack", f"does not match the model: it observes {size} values, "
                  f"{frame_stack} frames of {raw + (4 if algo == 'residual' else 0)} "
                  f"would be {expected}")
    mean = var = None
    clip_obs, epsilon = 10.0, 1e-8
    norm_path = run_dir / "normalization.json"
    if meta.get("normalize"):
        if not norm_path.is_file():
            raise ValueError(f"agent checkpoint incomplete: {norm_path} is missing")
        try:
            stats = json.loads(norm_path.read_text())
            mean, var = np.asarray(stats["obs_mean"]), np.asarray(stats["obs_var"])
            clip_obs, epsilon = float(stats["clip_obs"]), float(stats["epsilon"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"agent normalisation {norm_path} is corrupt: {exc!r}") from exc
        if mean.shape != (size,) or var.shape != (size,):
            raise ValueError(f"agent normalisation {norm_path} has statistics of shape "
                             f"{mean.shape}, the model observes {size} values")
    residual = None
    if algo == "residual":
        try:
            mpc = MPCPolicy.from_env(env, **mpc_kwargs)
        except (TypeError, ValueError) as exc:
            raise bad("mpc", f"is not a valid set of MPCPolicy arguments ({exc})") from exc
        residual = (mpc, float(residual_scale))
    name = f"{algo}-seed{meta.get('seed', '?')}"
    return AgentPolicy(model, mean, var, clip_obs, epsilon, residual,
                       frame_stack=frame_stack, name=name)


def _raw_observation_size(meta: dict, env, meta_path: Path) -> int:
    """Size of one observation of ``env``, else of the env the metadata names."""
    if env is None:
        env_id, kwargs = meta.get("env_id", "PKMTrack-v0"), meta.get("env_kwargs") or {}
        try:
            probe = gym.make(env_id, **kwargs)
        except Exception as exc:  # noqa: BLE001 - any failure means the fields are bad
            raise ValueError(f"agent metadata {meta_path}: fields 'env_id'/'env_kwargs' "
                             f"({env_id!r}, {kwargs!r}) do not make an environment: "
                             f"{exc}") from exc
        space = probe.observation_space
        probe.close()
    else:
        space = env.observation_space
    return int(np.prod(space.shape))
