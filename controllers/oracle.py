"""The privileged oracle: the reference's own MPC fed the simulator's true state.

No real controller has the true state: the oracle rows of the leaderboard (family
``oracle``) show what a perfect estimator would leave of each track's error — its *floor*.
They are kept out of the rank.  The state reaches the oracle only through the evaluation
loop (:func:`experiments.evaluation.run_episode` with ``true_state=True``, which the
leaderboard passes for the registry's ``oracle`` entries and for nothing else), never
through the observation: :meth:`OracleMPCPolicy.predict` refuses to act on a row whose state
it was not handed for that step.

With the true state the MPC needs no filter: the point estimate is the state itself, an
:class:`~controllers.estimators.Estimator` (:class:`TrueState`) like any other (the numpy
path of :class:`~controllers.policies.MPCPolicy`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from controllers.policies import MPCPolicy, nominal_model_of
from pkm_env.nominal import NominalModel
from pkm_env.robot import STATE_DIM

__all__ = ["TrueState", "OracleMPCPolicy", "true_model_of"]


class TrueState:
    """The :class:`~controllers.estimators.Estimator` whose estimate is the one true state it
    is handed: its set is that point (``lower = upper = point``), its updates do nothing.

    :meth:`set` hands the state for the next step, :meth:`take` makes it the estimate (once:
    one state serves one step).  ``start`` returns the object itself: the state reaches it
    from the evaluation loop, so there is one, for one observation row.
    """

    name = "true-state"
    inconsistencies = 0

    def __init__(self) -> None:
        self._x: np.ndarray | None = None
        self._point = np.zeros(STATE_DIM)

    def set(self, state: np.ndarray) -> None:
        self._x = state

    def take(self) -> np.ndarray:
        """The state handed for this step, now the estimate (then forgotten)."""
        if self._x is None:
            raise RuntimeError("the oracle was not handed the true state for this step: it "
                               "runs only in experiments.evaluation.run_episode(..., "
                               "true_state=True)")
        self._point, self._x = self._x, None
        return self._point

    def start(self, y) -> TrueState:
        return self

    def update(self, A, B, u, y) -> None:
        pass

    point = property(lambda self: self._point)
    lower = property(lambda self: self._point)
    upper = property(lambda self: self._point)


class OracleMPCPolicy(MPCPolicy):
    """``MPCPolicy(model, estimator=TrueState(), constraints="torque", backend="numpy")``:
    the MPC (incremental, torque-constrained by default) whose state estimate is the
    simulator's true state, handed by the evaluation loop with :meth:`set_true_state` before
    each :meth:`predict` of a single observation.

    Parameters
    ----------
    model : the nominal model the MPC predicts with (:func:`true_model_of` gives the
        simulated machine's own).
    kwargs : :class:`~controllers.policies.MPCPolicy`'s; the estimator (``estimator``,
        ``filter`` and its options, ``estimate``, ``selection``) is fixed.
    """

    def __init__(self, model: NominalModel, **kwargs) -> None:
        for name in ("filter", "estimator", "estimate", "selection", "outlier_gate",
                     "process_scale", "initial_velocity_bound"):
            if name in kwargs:
                raise ValueError(f"{name} does not apply to the oracle: its estimate is the "
                                 "true state")
        kwargs.setdefault("constraints", "torque")
        # The numpy reference path (its torque-constrained plan by scipy's BVLS), as the
        # oracle's committed rows were computed.
        kwargs["backend"] = "numpy"
        super().__init__(model, estimator=TrueState(), **kwargs)

    @property
    def name(self) -> str:
        return "oracle-" + super().name.replace("-true-state-point", "")

    def set_true_state(self, state) -> None:
        """The simulator's state (6,) [m, m, rad, m/s, m/s, rad/s] at the next observation."""
        x = np.array(state, dtype=np.float64).reshape(-1)
        if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state must be {STATE_DIM} finite values, got {state!r:.80}")
        self.estimator.set(x)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        if obs.ndim != 1:
            raise ValueError("the oracle acts on one observation at a time (its true state "
                             f"is one state), got shape {obs.shape}")
        handed = self.estimator.take()
        try:
            return super().predict(observation, state, episode_start, deterministic)
        except ValueError:  # a refused observation leaves the handed state for the retry
            self.estimator.set(handed)
            raise


def true_model_of(env) -> NominalModel:
    """The nominal model of ``env`` with its masses scaled by the ``mass_mismatch`` it was
    made with (``env.spec.kwargs``): the simulated machine's own model (privileged)."""
    model = nominal_model_of(env)
    spec = getattr(env, "spec", None)
    factor = float((getattr(spec, "kwargs", None) or {}).get("mass_mismatch", 1.0))
    if factor == 1.0:
        return model
    return dataclasses.replace(model, robot_params=model.robot_params.scaled_masses(factor))
