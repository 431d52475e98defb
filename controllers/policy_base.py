"""The policy protocol and what every model-based policy shares.

:class:`Policy` is the contract (stable-baselines3's ``predict``) every caller keeps;
:class:`BasePolicy` the row-wise bookkeeping of the model-based policies (one estimator per
observation row, every row checked before any changes); :func:`episode_starts` the checked
reset signal, :func:`nominal_model_of` the model an environment exposes and
:func:`workspace_state` the usable state nearest an estimate.  :mod:`controllers.policies`
re-exports them beside :class:`~controllers.policies.MPCPolicy`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from pkm_env.nominal import NominalModel
from pkm_env.robot import N_DRIVES
from pkm_env.task import check_observation, observation_limits
from pkm_env.validation import real_array, rows

__all__ = ["Policy", "BasePolicy", "episode_starts", "nominal_model_of", "workspace_state"]


def episode_starts(episode_start, n: int) -> np.ndarray:
    """``episode_start`` of :meth:`Policy.predict` as ``n`` booleans (None: no row starts);
    anything else is a ``ValueError`` naming the argument."""
    if episode_start is None:
        return np.zeros(n, dtype=bool)
    if type(episode_start) is np.ndarray and episode_start.dtype == np.bool_ \
            and episode_start.shape == (n,):
        return episode_start  # what stable-baselines3 passes: nothing to check
    if type(episode_start) is bool:
        return np.full(n, episode_start)
    try:
        arr = np.asarray(episode_start)
    except (TypeError, ValueError):
        arr = np.asarray(None)
    if arr.dtype.kind not in "biuf" or arr.shape not in ((), (1,), (n,)):
        raise ValueError(f"episode_start must be a boolean or {n} booleans, got "
                         f"{episode_start!r:.80}")
    if not ((arr == 0) | (arr == 1)).all():
        raise ValueError(f"episode_start must hold booleans (0/1), got {episode_start!r:.80}")
    return np.full(n, arr.astype(bool)) if arr.ndim == 0 else np.resize(arr.astype(bool), n)


@runtime_checkable
class Policy(Protocol):
    """Anything that acts on ``PKMTrack`` observations: stable-baselines3's ``predict``.

    The MPC and classical policies of :mod:`controllers`, the trained agents of
    :mod:`controllers.agents` and an SB3 model itself all satisfy it, so evaluation code takes
    a ``Policy`` and never asks which kind it got (``isinstance(obj, Policy)`` checks that the
    method exists, not its signature).

    The contract every caller in this project keeps (``experiments.evaluation.run_episode``,
    the leaderboard, ``experiments.leaderboard.evaluate``, SB3's ``evaluate_policy``):

    * **The reset signal is ``episode_start``**, nothing else: it is ``np.array([True])`` with
      the first observation of every episode (the one ``reset`` returned) and
      ``np.array([False])`` with every later one.  A policy with memory (a filter, a frame
      stack, a velocity estimate) clears it there; it is never told that an episode ended.
    * **``state`` is always None** from the project's callers (``run_episode``, the
      leaderboard, ``evaluate``): a policy keeps its memory in the object and returns None
      as its state (SB3's ``evaluate_policy`` passes back whatever ``predict`` returned:
      None again).
    * **One object serves many episodes**: evaluation builds a policy once and reuses it, so
      only ``episode_start`` may reset it — never the constructor alone, never the number of
      calls.  ``deterministic`` is True throughout evaluation.
    * ``run_episode`` and the leaderboard pass one env's observation, shape ``(obs_dim,)``,
      float32; SB3's ``evaluate_policy`` and a vector env pass ``(n_envs, obs_dim)`` with one
      ``episode_start`` per row.  The action returned has the matching shape ``(4,)`` or
      ``(n_envs, 4)``, finite, in ``[-1, 1]`` (the env clips and counts saturation).

    What the leaderboard's worker does with a ``--policy`` factory (``module:factory`` or
    ``path/to/file.py:factory``): in a worker process (never the driver), it calls
    ``factory(env, **kwargs)`` with the track's environment (``env.unwrapped.nominal_model``
    holds the model a model-based policy may use; nothing privileged), steps it once on that
    track's first seed to check it, then for every episode builds a fresh object, calls
    ``predict(obs, state=None, episode_start=np.array([start]), deterministic=True)`` each
    step and applies ``np.asarray(action, np.float32)``; an exception, a crash or an episode
    past ``--episode-timeout`` fails that episode only.  The worker passes the observation
    only: no ``info``, no true state.  ``examples/pd_policy.py`` is a complete example.
    """

    def predict(
        self,
        observation: np.ndarray,
        state: tuple | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple | None]:
        """Get the action for an observation (and optional hidden state).

        Parameters
        ----------
        observation : ndarray, shape (obs_dim,) or (n_envs, obs_dim)
            Observation of ``PKMTrack-v1`` (one env) or of a vector env (one row per env).
        state : tuple, optional
            The last hidden state (recurrent policies); policies without one return it
            unchanged (``None``).
        episode_start : ndarray of bool, shape (n_envs,), optional
            True for the rows whose episode begins with this observation: their internal
            estimate (filter box, frame stack, hidden state) is reset.
        deterministic : bool
            Whether to return deterministic actions (model-based policies always are).

        Returns
        -------
        action : ndarray, float32, shape (4,) or (n_envs, 4)
            Normalised drive torques in ``[-1, 1]``.
        state : tuple or None
            The next hidden state.
        """
        ...


def workspace_state(model: NominalModel, state) -> np.ndarray:
    """The machine at rest at the usable pose nearest ``state`` (6,): its pose clipped into
    ``model.workspace_box``, then, if that pose is still not usable (an elbow near its
    singularity), pulled along the line to the home pose ``(0, 0, 0)`` to the last usable
    pose (bisection); velocity zero.  Where a model-based policy linearises when its estimate
    is a state the model cannot take (a pose the machine cannot assemble, an absurd velocity:
    the box of a measurement far outside the noise bound)."""
    out = np.zeros(6)
    box = model.workspace_box
    pose = np.minimum(np.maximum(np.asarray(state, dtype=float)[:3], -box), box)
    if not model.in_workspace(pose):
        inside, outside = 0.0, 1.0  # fractions of the way from home to the clipped pose
        for _ in range(_PROJECTION_BISECTIONS):
            middle = 0.5 * (inside + outside)
            if model.in_workspace(middle * pose):
                inside = middle
            else:
                outside = middle
        pose = inside * pose
    out[:3] = pose
    return out


#: Halvings of the segment from home to a pose of :func:`workspace_state` (to 1e-12 of it).
_PROJECTION_BISECTIONS = 40


def nominal_model_of(env) -> NominalModel:
    """The nominal model of a (possibly wrapped or vectorised) ``PKMTrack`` environment."""
    for candidate in (env, getattr(env, "unwrapped", None)):
        model = getattr(candidate, "nominal_model", None)
        if isinstance(model, NominalModel):
            return model
    if hasattr(env, "get_attr"):  # stable-baselines3 VecEnv
        return env.get_attr("nominal_model", indices=[0])[0]
    if hasattr(env, "get_wrapper_attr"):
        return env.get_wrapper_attr("nominal_model")
    raise ValueError(f"{env!r} does not expose a PKMTrack nominal_model")


class BasePolicy:
    """Row-wise bookkeeping shared by the model-based policies.

    Subclasses implement ``_new_row(obs) -> row state`` and ``_act(row, obs) -> action``.
    """

    def __init__(self, model: NominalModel) -> None:
        if not isinstance(model, NominalModel):
            hint = (" (an environment: use from_env(env), or env.unwrapped.nominal_model)"
                    if hasattr(model, "step") else "")
            raise ValueError(f"model must be a NominalModel{hint}, got "
                             f"{type(model).__name__}")
        self.model = model
        self._rows: dict[int, object] = {}
        self._high = observation_limits(model)
        #: Control steps since construction or :meth:`reset` whose model was taken at a pose
        #: moved into the workspace (:func:`workspace_state`): the estimate was a pose the
        #: machine cannot take.
        self.projections = 0

    @classmethod
    def from_env(cls, env, **kwargs):
        """Build from a ``PKMTrack`` environment's nominal model (never its state)."""
        return cls(nominal_model_of(env), **kwargs)

    def reset(self) -> None:
        """Forget every episode in progress."""
        self._rows.clear()
        self.projections = 0

    def predict(self, observation: np.ndarray, state: tuple | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, tuple | None]:
        """The :class:`Policy` protocol; each observation row keeps its own estimator.

        Every row is checked before any estimator changes: a ``ValueError`` naming the part
        if it is not finite, a measured pose beyond ``MEASUREMENT_LIMIT``, a preview beyond
        the workspace's bounds or a previous action outside [-1, 1] (no ``PKMTrack``
        observation is); a refused observation leaves the policy as it was."""
        obs = real_array(observation, "observation")
        # One test of the bounds also proves every entry finite (NaN fails it).
        if not (obs.ndim in (1, 2) and obs.shape[-1] == self._high.shape[0]
                and (np.abs(obs) <= self._high).all()):
            obs = rows(observation, "observation", self.model.obs_dim)  # shape, finite
            check_observation(self.model, np.atleast_2d(obs), self._high)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        starts = episode_starts(episode_start, len(batch))
        actions = np.empty((len(batch), N_DRIVES), dtype=np.float32)
        for i, row_obs in enumerate(batch):
            if starts[i] or i not in self._rows:
                self._rows[i] = self._new_row(row_obs)
            actions[i] = self._act(self._rows[i], row_obs)
        return (actions[0] if single else actions), state

    def _new_row(self, obs: np.ndarray):  # pragma: no cover - abstract
        raise NotImplementedError

    def _act(self, row, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError
