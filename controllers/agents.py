"""Learned policies: stable-baselines3 agents and the residual agent on top of the MPC.

* :class:`ResidualMPCEnv` — a Gymnasium wrapper for *training* the residual agent: the
  agent's action ``a_res`` in [-1, 1]^4 is added, scaled by ``residual_scale``, to the action
  of an :class:`~controllers.policies.MPCPolicy` that runs inside the wrapper on the same
  observations; the agent observes the environment's observation followed by the MPC action.
* :class:`AgentPolicy` — a trained agent (SB3 model + observation normalisation) behind the
  common ``predict`` signature, taking raw ``PKMTrack`` observations; for a residual agent it
  runs its MPC itself.
* :func:`load_agent` — load a run directory written by ``experiments.train`` (RL Zoo's
  format; and the earlier ``model.zip`` + ``normalization.json`` one).

stable-baselines3 and torch are imported lazily: they are the ``rl`` extra.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from controllers.policies import MPCPolicy
from controllers.policy_base import episode_starts, nominal_model_of
from pkm_env.validation import rows

__all__ = ["ResidualMPCEnv", "AgentPolicy", "load_agent", "RESIDUAL_MPC", "ALGORITHMS",
           "RESIDUAL_BASES", "REFERENCE_RESIDUAL_MPC", "algorithm_class",
           "observation_features"]

#: Algorithms by their RL Zoo names -> (module, class).  ``residual`` is SAC learning a
#: correction of the MPC; ``ppo_lstm``, ``tqc`` and ``crossq`` come from sb3-contrib.
ALGORITHMS = {
    "ppo": ("stable_baselines3", "PPO"),
    "sac": ("stable_baselines3", "SAC"),
    "td3": ("stable_baselines3", "TD3"),
    "residual": ("stable_baselines3", "SAC"),
    "residual_ref": ("stable_baselines3", "SAC"),
    "ppo_lstm": ("sb3_contrib", "RecurrentPPO"),
    "tqc": ("sb3_contrib", "TQC"),
    "crossq": ("sb3_contrib", "CrossQ"),
}


#: The same algorithms in sbx (JAX; the optional ``jax`` extra): several times faster for
#: the off-policy learners on a CPU (measured here, 64x64 networks, one thread: SAC ~400
#: against ~70 steps/s, TQC ~200 against ~27).  Runs record their framework.
JAX_ALGORITHMS = {"ppo": "PPO", "sac": "SAC", "td3": "TD3", "tqc": "TQC", "crossq": "CrossQ",
                  "residual": "SAC", "residual_ref": "SAC"}
#: Frameworks of :func:`algorithm_class`.
FRAMEWORKS = ("torch", "jax")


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

#: The MPC under the residual agent: the paper's positional algorithm with the point
#: estimate (Exp. 1), the cheapest variant that tracks the default machine well.
RESIDUAL_MPC = {"algorithm": "positional", "estimate": "point"}
#: The MPC under ``residual_ref``: the reference policy (incremental, point estimate) with its
#: increment taken from its own last output, so that the correction added after it is not
#: integrated away as a disturbance (``MPCPolicy(increment_from="planned")``).
REFERENCE_RESIDUAL_MPC = {"algorithm": "incremental", "estimate": "point",
                          "increment_from": "planned"}
#: Residual algorithms and the MPC each corrects.
RESIDUAL_BASES = {"residual": RESIDUAL_MPC, "residual_ref": REFERENCE_RESIDUAL_MPC}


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


def load_agent(run_dir: str | Path, env=None) -> AgentPolicy:  # noqa: C901 - exception: one reader per run format is issue 28 "Agents"
    """Load a run written by ``experiments.train`` as a policy on the raw observation.

    Two formats:

    * RL Zoo's (``metadata.json`` says ``"format": "rl-zoo"``): ``<env_id>.zip``,
      ``<env_id>/vecnormalize.pkl`` (SB3's ``VecNormalize``), ``<env_id>/config.yml``; a
      ``*Error-v1`` env id means the agent sees :class:`pkm_env.wrappers.TrackingErrorFeatures`
      of the raw observation, ``frame_stack`` frames as Gymnasium's ``FrameStackObservation``.
      The features are those of the training environment (``env_id``, ``env_kwargs``).
      A run of ``rl_zoo3.train`` itself (no ``metadata.json``) is read from its
      ``args.yml`` / ``config.yml``; one with a ``frame_stack`` entry (Zoo's
      ``VecFrameStack``) is refused with a ``ValueError``.
    * the earlier one (the agents committed before it): ``model.zip``,
      ``normalization.json``, raw observations stacked as SB3's ``VecFrameStack``.

    ``env`` (a ``PKMTrack`` environment) is needed for residual agents, whose MPC is rebuilt
    from its nominal model.

    Raises ``ValueError`` naming the file if one is missing or cannot be read, and naming
    the file and the field for every bad metadata field: ``algo`` not one of ppo/sac/td3/
    residual, ``frame_stack`` not a positive integer or not matching the model's input size,
    ``normalize`` not a boolean, and for a residual agent ``residual_scale`` missing or
    outside (0, 1] and ``mpc`` not an object of valid ``MPCPolicy`` arguments.
    """
    if env is not None and not isinstance(getattr(env, "observation_space", None), spaces.Box):
        raise ValueError(f"env must be a PKMTrack environment (a Gymnasium env with a Box "
                         f"observation space) or None, got {type(env).__name__}")
    run_dir = Path(run_dir)
    meta_path = run_dir / "metadata.json"
    if not meta_path.is_file():
        zoo_run = _zoo_metadata(run_dir)  # a run of rl_zoo3.train itself
        if zoo_run is None:
            raise ValueError(f"agent checkpoint incomplete: {meta_path} is missing")
        meta_path, meta = zoo_run
    else:
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"agent metadata {meta_path} is corrupt: {exc!r}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"agent metadata {meta_path} is corrupt: not a JSON object")

    def bad(field: str, why: str) -> ValueError:
        return ValueError(f"agent metadata {meta_path}: field {field!r} {why}, "
                          f"got {meta.get(field, '<missing>')!r}")

    zoo = meta.get("format") == "rl-zoo"
    env_id = meta.get("env_id", "PKMTrack-v1")
    if zoo:
        if not isinstance(env_id, str) or meta.get("model") != f"{env_id}.zip":
            raise bad("model", "must be '<env_id>.zip' in the rl-zoo format")
        model_path = run_dir / meta["model"]
    else:
        model_path = run_dir / "model.zip"
    if not model_path.is_file():
        raise ValueError(f"agent checkpoint incomplete: {model_path} is missing")

    algo = meta.get("algo")
    if not isinstance(algo, str) or algo not in ALGORITHMS:
        raise bad("algo", f"must be one of {sorted(ALGORITHMS)}")
    frame_stack = meta.get("frame_stack", 1)
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
        raise bad("frame_stack", "must be a positive integer")
    if not isinstance(meta.get("normalize", False), bool):
        raise bad("normalize", "must be true or false")
    framework = _framework(meta, algo, model_path, bad)
    residual_scale = mpc_kwargs = None
    if algo in RESIDUAL_BASES:
        residual_scale = meta.get("residual_scale")
        if (isinstance(residual_scale, bool) or not isinstance(residual_scale, int | float)
                or not 0 < residual_scale <= 1):
            raise bad("residual_scale", "must be a number in (0, 1] for a residual agent")
        mpc_kwargs = meta.get("mpc", RESIDUAL_BASES[algo])
        if not isinstance(mpc_kwargs, dict):
            raise bad("mpc", "must be an object of MPCPolicy arguments")
        if env is None:
            raise ValueError("a residual agent needs env= to rebuild its MPC")
    try:
        model = algorithm_class(algo, framework).load(model_path, device="cpu")
    except Exception as exc:  # zip, pickle, torch and SB3 errors all mean corrupt
        raise ValueError(f"agent model {model_path} is corrupt: {exc!r}") from exc
    size = int(np.prod(getattr(model.observation_space, "shape", None) or (0,)))
    features = _features(meta, meta_path) if zoo else None
    raw = features.dim if features is not None else _raw_observation_size(meta, env, meta_path)
    extra = 4 if algo in RESIDUAL_BASES else 0
    expected = (raw + extra) * frame_stack
    if size != expected:
        raise bad("frame_stack", f"does not match the model: it observes {size} values, "
                  f"{frame_stack} frames of {raw + extra} would be {expected}")
    if features is not None and env is not None and \
            int(np.prod(env.observation_space.shape)) != features.source_dim:
        raise ValueError(f"agent {run_dir}: env observes {env.observation_space.shape}, the "
                         f"agent was trained on observations of length {features.source_dim}")
    mean = var = None
    clip_obs, epsilon = 10.0, 1e-8
    if zoo and not meta.get("normalize") and (run_dir / env_id / "vecnormalize.pkl").exists():
        raise bad("normalize", f"is false but {run_dir / env_id / 'vecnormalize.pkl'} exists "
                  "(an agent trained with normalisation would be fed raw observations)")
    if meta.get("normalize"):
        if zoo:
            mean, var, clip_obs, epsilon = _vecnormalize_stats(
                run_dir / env_id / "vecnormalize.pkl", size)
        else:
            mean, var, clip_obs, epsilon = _json_stats(run_dir / "normalization.json", size)
    residual = None
    if algo in RESIDUAL_BASES:
        try:
            mpc = MPCPolicy.from_env(env, **mpc_kwargs)
        except (TypeError, ValueError) as exc:
            raise bad("mpc", f"is not a valid set of MPCPolicy arguments ({exc})") from exc
        residual = (mpc, float(residual_scale))
    name = f"{algo}-seed{meta.get('seed', '?')}"
    return AgentPolicy(model, mean, var, clip_obs, epsilon, residual,
                       frame_stack=frame_stack, name=name, features=features,
                       padding="reset" if zoo else "zero")


#: The policy modules' algorithm part (``stable_baselines3.<part>.policies``) of the classes
#: whose policy module does not carry their name (the others: the class name lower-cased).
_POLICY_MODULE_PARTS = {"PPO": "common", "RecurrentPPO": "common.recurrent"}


def _saved_policy(model_path: Path) -> tuple[str, str] | None:
    """``(package, algorithm part)`` of the policy module a saved model's ``data`` names
    (``sbx.sac.policies`` -> ``("sbx", "sac")``); None if it does not say (the loader itself
    reports a corrupt zip)."""
    import zipfile

    try:
        with zipfile.ZipFile(model_path) as archive:
            module = json.loads(archive.read("data"))["policy_class"]["__module__"]
        package, part = module.removesuffix(".policies").split(".", 1)
    except Exception:  # noqa: BLE001 - any unreadable entry: no evidence either way
        return None
    return package, part


def _framework(meta: dict, algo: str, model_path: Path, bad) -> str:
    """The run's framework: the metadata's (``torch`` if absent and the model does not say),
    checked against the policy class the saved model holds, as its ``algo``."""
    saved = _saved_policy(model_path)
    default = "jax" if saved is not None and saved[0] == "sbx" else "torch"
    framework = meta.get("framework", default)
    if framework not in FRAMEWORKS:
        raise bad("framework", f"must be one of {FRAMEWORKS}")
    if saved is None:
        return framework
    if framework == "jax":
        expected = ("sbx", JAX_ALGORITHMS.get(algo, algo).lower())
    else:
        package, name = ALGORITHMS[algo]
        expected = (package, _POLICY_MODULE_PARTS.get(name, name.lower()))
    if (saved[0] == "sbx") != (expected[0] == "sbx"):
        raise bad("framework", f"does not match the model {model_path.name}, an "
                  f"{'sbx (jax)' if saved[0] == 'sbx' else 'SB3 (torch)'} model")
    if saved != expected:
        raise bad("algo", f"does not match the model {model_path.name}, whose policy is "
                  f"{saved[0]}.{saved[1]}'s")
    return framework


def _zoo_loader():
    """A YAML loader for RL Zoo's files, which hold ``OrderedDict``s
    (``!!python/object/apply``): it builds those and nothing else (``yaml.UnsafeLoader``, what
    RL Zoo uses, would run arbitrary code).  pyyaml is imported lazily (the ``rl`` extra)."""
    import yaml

    class ZooLoader(yaml.SafeLoader):
        pass

    def ordered_dict(loader, node):
        (pairs,) = loader.construct_sequence(node, deep=True)
        return {k: v for k, v in pairs}

    ZooLoader.add_constructor(
        "tag:yaml.org,2002:python/object/apply:collections.OrderedDict", ordered_dict)
    return ZooLoader


def _zoo_metadata(run_dir: Path):
    """``(args.yml path, metadata)`` of a run directory written by ``rl_zoo3.train``
    (``<env>.zip``, ``<env>/args.yml``, ``<env>/config.yml``), or None if it is not one."""
    import yaml

    candidates = [p for p in run_dir.glob("*/args.yml")
                  if (run_dir / f"{p.parent.name}.zip").is_file()]
    if len(candidates) != 1:
        return None
    args_path = candidates[0]
    env_id = args_path.parent.name
    loader = _zoo_loader()
    try:
        args = yaml.load(args_path.read_text(), Loader=loader)  # noqa: S506 - safe subclass
        config = yaml.load((args_path.parent / "config.yml").read_text(), Loader=loader)  # noqa: S506
    except (OSError, ValueError, TypeError, yaml.YAMLError) as exc:
        raise ValueError(f"RL Zoo run {args_path.parent}: cannot read args.yml/config.yml: "
                         f"{exc}") from exc
    if not isinstance(args, dict) or not isinstance(config, dict):
        raise ValueError(f"RL Zoo run {args_path.parent}: args.yml/config.yml are not mappings")
    if "frame_stack" in config:
        raise ValueError(f"RL Zoo run {args_path.parent}: config.yml has frame_stack "
                         "(VecFrameStack outside VecNormalize), which load_agent does not "
                         "rebuild; train on a *Error-v1 id, which stacks inside the env")
    from pkm_env.wrappers import DEFAULT_FRAME_STACK, ERROR_IDS

    env_kwargs = args.get("env_kwargs") or {}
    stack = int(env_kwargs.get("frame_stack", DEFAULT_FRAME_STACK)) \
        if _evaluated_id(env_id) in ERROR_IDS else 1
    return args_path, {
        "format": "rl-zoo", "model": f"{env_id}.zip", "algo": args.get("algo"),
        "env_id": env_id, "env_kwargs": env_kwargs, "seed": args.get("seed"),
        "normalize": bool(config.get("normalize", False)), "frame_stack": stack}


def observation_features(env_id: str, env_kwargs: dict | None = None):
    """What an agent trained on ``env_id`` sees, as a transform of the raw observation:
    ``None`` (a raw-observation id), :class:`pkm_env.wrappers.TrackingErrorFeatures`
    (``*Error-v1``) or a fresh :class:`controllers.observer.FilterObserver` (``*Filtered-v1``,
    stateful: it takes ``episode_start``).  ``env_kwargs`` are the training env's; the
    wrapper's own (``frame_stack``, ``filter``) are not passed to the raw environment."""
    from controllers.observer import FILTERED_IDS, FilterObserver, ObserverLayout
    from pkm_env.wrappers import ERROR_IDS, TrackingErrorFeatures

    kwargs = dict(env_kwargs or {})
    env_id = _evaluated_id(env_id)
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


def _evaluated_id(env_id):
    """The id an agent trained on ``env_id`` is evaluated on: a deprecated pkm-track ``-v0``
    id becomes its ``-v1`` (the same environment, :func:`pkm_env.current_id`); others stay."""
    from pkm_env import current_id

    try:
        return current_id(env_id)
    except ValueError:
        return env_id


def _features(meta: dict, meta_path: Path):
    """The training env's observation transform (None for a raw-observation id)."""
    env_id = meta.get("env_id")
    kwargs = meta.get("env_kwargs") or {}
    try:
        return observation_features(env_id, kwargs)
    except Exception as exc:  # any failure means the fields are bad
        raise ValueError(f"agent metadata {meta_path}: fields 'env_id'/'env_kwargs' "
                         f"({env_id!r}, {kwargs!r}) do not make an environment: {exc}") from exc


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


def _json_stats(path: Path, size: int):
    """``(mean, var, clip_obs, epsilon)`` of the earlier format's ``normalization.json``."""
    if not path.is_file():
        raise ValueError(f"agent checkpoint incomplete: {path} is missing")
    try:
        stats = json.loads(path.read_text())
        mean, var = np.asarray(stats["obs_mean"]), np.asarray(stats["obs_var"])
        clip_obs, epsilon = float(stats["clip_obs"]), float(stats["epsilon"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"agent normalisation {path} is corrupt: {exc!r}") from exc
    return _checked_stats(path, size, mean, var, clip_obs, epsilon)


def _raw_observation_size(meta: dict, env, meta_path: Path) -> int:
    """Size of one observation of ``env``, else of the env the metadata names."""
    if env is None:
        env_id, kwargs = meta.get("env_id", "PKMTrack-v1"), meta.get("env_kwargs") or {}
        try:
            probe = gym.make(_evaluated_id(env_id), **kwargs)
        except Exception as exc:  # any failure means the fields are bad
            raise ValueError(f"agent metadata {meta_path}: fields 'env_id'/'env_kwargs' "
                             f"({env_id!r}, {kwargs!r}) do not make an environment: "
                             f"{exc}") from exc
        space = probe.observation_space
        probe.close()
    else:
        space = env.observation_space
    return int(np.prod(space.shape))
