"""The privileged oracle: the reference's own MPC fed the simulator's true state.

No real controller has the true state: the oracle rows of the leaderboard (family
``oracle``) show what a perfect estimator would leave of each track's error — its *floor*.
They are kept out of the rank.  The state reaches the oracle only through the evaluation
loop (:func:`experiments.evaluation.run_episode` with ``true_state=True``, which the
leaderboard passes for the registry's ``oracle`` entries and for nothing else), never
through the observation: :meth:`OracleMPCPolicy.predict` refuses to act on a row whose state
it was not handed for that step.

With the true state the MPC needs no filter: the point estimate is the state itself (the
numpy path of :class:`~controllers.policies.MPCPolicy`, then the compiled torque-constrained
plan).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from controllers.policies import MPCPolicy, nominal_model_of
from pkm_env.nominal import NominalModel
from pkm_env.robot import STATE_DIM

__all__ = ["TrueState", "OracleMPCPolicy", "true_model_of"]


class TrueState:
    """A stand-in for a state estimator whose set is the one true state it is handed.

    It has the estimator interface :class:`~controllers.policies.MPCPolicy` drives
    (``time_update``, ``data_update``, ``center``, ``lower``, ``upper``): the updates do
    nothing, the state comes from :meth:`set`.
    """

    inconsistencies = 0

    def __init__(self) -> None:
        self._x: np.ndarray | None = None

    def set(self, state: np.ndarray) -> None:
        self._x = state

    def take(self) -> np.ndarray:
        """The state handed for this step (then forgotten: one state serves one step)."""
        if self._x is None:
            raise RuntimeError("the oracle was not handed the true state for this step: it "
                               "runs only in experiments.evaluation.run_episode(..., "
                               "true_state=True)")
        x, self._x = self._x, None
        return x

    def time_update(self, A, B, u) -> None:
        pass

    def data_update(self, y) -> None:
        pass

    center = property(lambda self: self._point)
    lower = property(lambda self: self._point)
    upper = property(lambda self: self._point)


class OracleMPCPolicy(MPCPolicy):
    """:class:`~controllers.policies.MPCPolicy` (incremental, torque-constrained by default)
    whose state estimate is the simulator's true state, handed by the evaluation loop with
    :meth:`set_true_state` before each :meth:`predict` of a single observation.

    Parameters
    ----------
    model : the nominal model the MPC predicts with (:func:`true_model_of` gives the
        simulated machine's own).
    kwargs : :class:`~controllers.policies.MPCPolicy`'s; ``filter``/``estimate`` are fixed.
    """

    def __init__(self, model: NominalModel, **kwargs) -> None:
        for name in ("filter", "estimate", "selection"):
            if name in kwargs:
                raise ValueError(f"{name} does not apply to the oracle: its estimate is the "
                                 "true state")
        kwargs.setdefault("constraints", "torque")
        # The numpy reference path: the compiled step fuses the set filter's update into it.
        kwargs["backend"] = "numpy"
        super().__init__(model, **kwargs)
        self._state = TrueState()
        self._state._point = np.zeros(STATE_DIM)

    @property
    def name(self) -> str:
        return "oracle-" + super().name.replace("-set-point", "")

    def set_true_state(self, state) -> None:
        """The simulator's state (6,) [m, m, rad, m/s, m/s, rad/s] at the next observation."""
        x = np.array(state, dtype=np.float64).reshape(-1)
        if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state must be {STATE_DIM} finite values, got {state!r:.80}")
        self._state.set(x)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        if obs.ndim != 1:
            raise ValueError("the oracle acts on one observation at a time (its true state "
                             f"is one state), got shape {obs.shape}")
        self._state._point = self._state.take()
        return super().predict(observation, state, episode_start, deterministic)

    def _new_row(self, obs: np.ndarray):
        row = super()._new_row(obs)
        row.estimator = self._state
        row.x_prev = self._state.center.copy()
        return row


def true_model_of(env) -> NominalModel:
    """The nominal model of ``env`` with its masses scaled by the ``mass_mismatch`` it was
    made with (``env.spec.kwargs``): the simulated machine's own model (privileged)."""
    model = nominal_model_of(env)
    spec = getattr(env, "spec", None)
    factor = float((getattr(spec, "kwargs", None) or {}).get("mass_mismatch", 1.0))
    if factor == 1.0:
        return model
    return dataclasses.replace(model, robot_params=model.robot_params.scaled_masses(factor))
