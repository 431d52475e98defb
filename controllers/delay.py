"""Compensation of a declared measurement delay: any estimator, run ``d`` steps behind and
predicted to the current time (``docs/model.md`` section 17).

With a declared sensor latency of ``d`` periods (``NominalModel.delay``) the observation at
step ``t`` carries the measured pose of step ``t - d`` (of step 0 while ``t <= d``) beside the
current previous action ``u_{t-1}``.  :class:`DelayCompensated` wraps any
:class:`~controllers.estimators.Estimator` prototype so that the policy still receives an
estimate of the *current* state:

1. **The filter runs d steps behind.**  The wrapper keeps the last ``d`` triples
   ``(A_k, B_k, u_k)`` the policy passed to ``update``.  When the measurement of step
   ``t - d`` arrives it updates the wrapped (lagged) estimator with the oldest triple,
   ``(A_{t-d-1}, B_{t-d-1}, u_{t-d-1})``, and that measurement: the lagged estimator sees
   the input, model and measurement of one and the same step, as an undelayed filter does.
   The measurements of steps ``1 … d`` (the episode's first, repeated) are not used.
2. **Prediction to the current time.**  From the lagged estimate at ``t - d`` (its point
   and its box) it propagates through the last ``d`` triples: the point by
   ``p' = A p + B u``, the box as the set filter's time update does (eq. 15-16: centre
   ``A c + B u``, radius ``|A| rad`` plus the process-noise bound, with its rounding guard).

The linearisation the lagged estimator uses is the policy's own of that step: ``(A_k, B_k)``
was taken at the policy's point at step ``k``, which was the *predicted* estimate of then,
not the lagged estimator's later (filtered) point of step ``k``.  Both are estimates of the
same state, millimetres apart; the policy's keeps the wrapper free of the model (any
estimator of the protocol, no second ``discretize`` per step) and gives the prediction the
models it was planned with.  On a linear plant both are the same matrices, and the wrapper
reproduces the undelayed estimator exactly, ``d`` steps late (``tests/test_delay.py``).

The process-noise bound of the prediction is the model's ``rho`` widened by the wrapped
estimator's ``model_error`` where it has one (the sound and zonotope estimators), so that
a sound estimator's box stays sound when predicted.
"""

from __future__ import annotations

import copy
import math
from collections import deque

import numpy as np

from controllers import kernels as _kernels
from controllers.estimators import BOX_SELECTIONS, FilterCounts, check_estimator
from controllers.set_filter import ROUNDING_GUARD
from pkm_env.knobs import delay_periods
from pkm_env.nominal import NominalModel
from pkm_env.validation import finite_array

__all__ = ["DelayCompensated", "compensate"]

_POSE = 3
_STATE = 6
_KERNEL_STRATEGIES = {"center": _kernels.CENTER, "vertices": _kernels.VERTICES,
                      "optimal": _kernels.OPTIMAL}


class DelayCompensated(FilterCounts):
    """An :class:`~controllers.estimators.Estimator` for measurements ``delay`` periods old:
    ``estimator`` run ``delay`` steps behind, its point and box predicted to the current
    time through the last ``delay`` inputs (the module's docstring has the method).

    Parameters
    ----------
    estimator : the wrapped estimator prototype (any of the protocol).
    model : the nominal model: ``rho`` of the prediction and, by default, the delay (not
        kept: ``model`` is read from the wrapped estimator, as every attribute the wrapper
        lacks).
    delay : the latency in periods (default ``model.delay``), an int in
        ``[0, MAX_DELAY]``; 0 passes every update straight through (the wrapped
        estimator's numbers).

    Members: ``name`` and ``name_suffix`` are the wrapped estimator's (the policy is the same
    configuration on a task that declares its latency); ``point``, ``lower``, ``upper`` the
    prediction; ``lagged`` the wrapped started estimator (the estimate of step ``t - delay``);
    ``inconsistencies``/``rejections`` its counts.  With a box estimator inside (its
    ``selections`` the box selections) ``select`` chooses in the predicted box; the compiled
    MPC step (``kernel_box``) runs on the predicted box or point where the wrapped estimator
    has a compiled path.  Other attributes are read from the wrapped estimator
    (e.g. ``velocity_bound``).
    """

    #: No batched compiled filter (``controllers.observer``): it would run the wrapped
    #: estimator's boxes without the delay; the protocol loop runs this wrapper instead.
    compiled_boxes = None

    def __init__(self, estimator, model: NominalModel, delay: int | None = None) -> None:
        check_estimator(estimator)
        if isinstance(estimator, DelayCompensated):
            raise ValueError("estimator is already DelayCompensated: wrap the estimator once, "
                             "with the whole delay")
        if not isinstance(model, NominalModel):
            raise ValueError(f"model must be a NominalModel, got {type(model).__name__}")
        self.estimator = estimator
        self.delay = delay_periods(model.delay if delay is None else delay)
        rho = np.asarray(model.rho, dtype=np.float64)
        widened = getattr(estimator, "model_error", None)
        if widened is not None:
            rho = rho + np.asarray(widened, dtype=np.float64)
        # The set filter's guard on rho (set_filter.UniformSetFilter), for the same box.
        self._rho_g = rho * (1.0 + ROUNDING_GUARD)
        self.name = estimator.name
        self.name_suffix = getattr(estimator, "name_suffix", "")
        self.box_sets = tuple(getattr(estimator, "selections", ())) == BOX_SELECTIONS
        self.lagged = None

    # ------------------------------------------------------------------ protocol
    def start(self, y) -> DelayCompensated:
        """A started copy: the wrapped estimator started on ``y`` (3,), no input yet."""
        started = copy.copy(self)
        started.lagged = self.estimator.start(y)
        started._history = deque()
        started._predict()
        return started

    def update(self, A, B, u, y) -> None:
        """Keep ``(A, B, u)``; with ``delay`` of them kept, update the lagged estimator with
        the oldest and ``y`` (the measurement of its step); then predict.  ``ValueError`` on
        a bad argument, leaving the estimate as it was."""
        self._started()
        if self.delay == 0:
            self.lagged.update(A, B, u, y)
            self._predict()
            return
        A = finite_array(A, "A", (_STATE, _STATE))
        B = finite_array(B, "B")
        if B.ndim != 2 or B.shape[0] != _STATE:
            raise ValueError(f"B must have shape ({_STATE}, nu), got {B.shape}")
        u = finite_array(u, "u", (B.shape[1],))
        y = finite_array(y, "y", (_POSE,))
        if len(self._history) == self.delay:
            self.lagged.update(*self._history[0], y)  # raises before anything changed
            self._history.popleft()
        self._history.append((A.copy(), B.copy(), u.copy()))
        self._predict()

    @property
    def point(self) -> np.ndarray:
        return self._started()[0]

    @property
    def lower(self) -> np.ndarray:
        return self._started()[1]

    @property
    def upper(self) -> np.ndarray:
        return self._started()[2]

    @property
    def inner(self):
        return self.lagged

    @property
    def selections(self) -> tuple[str, ...]:
        """The box selections if the wrapped estimator's set is its box, else none."""
        return BOX_SELECTIONS if self.box_sets else ()

    def select(self, step, selection, rng):
        """A point of the predicted box chosen by the cost of ``step`` (box estimators)."""
        if not self.box_sets:
            raise ValueError(f"the delay-compensated {self.name!r} estimator has no box to "
                             "select a point in: use estimate='point'")
        return step.select(self.lower, self.upper, selection, rng)

    def contains(self, x) -> bool:
        """Whether ``x`` (6,) lies in the predicted box."""
        x = finite_array(x, "x", (_STATE,))
        return bool(np.all((self.lower <= x) & (x <= self.upper)))

    def kernel_box(self, selection: str):
        """The compiled step on the predicted box (box estimators) or point, where the
        wrapped estimator has a compiled path; else None (the numpy step)."""
        own = getattr(self._started_lagged(), "kernel_box", None)
        if own is None or own(selection) is None:
            return None
        if self.box_sets and selection in _KERNEL_STRATEGIES:
            return self.lower, self.upper, _KERNEL_STRATEGIES[selection], False
        if selection == "center":
            return self.point, self.point, _kernels.CENTER, False
        return None

    # ------------------------------------------------------------------ internals
    def _started(self):
        if self.lagged is None:
            raise RuntimeError("the delay-compensated estimator has not been started: call "
                               "start(y) and use the estimator it returns")
        return self._prediction

    def _started_lagged(self):
        self._started()
        return self.lagged

    def _predict(self) -> None:
        """Point and box of the lagged estimate propagated through the kept triples."""
        point = np.array(self.lagged.point, dtype=np.float64)
        lo = np.array(self.lagged.lower, dtype=np.float64)
        hi = np.array(self.lagged.upper, dtype=np.float64)
        for A, B, u in self._history:
            point, lo, hi = _propagate(A, B, u, point, lo, hi, self._rho_g)
        self._prediction = (point, lo, hi)

    def _forwarded(self):
        return self.__dict__.get("lagged") or self.__dict__.get("estimator")

    def __repr__(self) -> str:
        state = "prototype" if self.lagged is None else "started"
        return f"DelayCompensated({self.estimator!r}, delay={self.delay}, {state})"


def _propagate(A, B, u, point, lo, hi, rho_g):
    """One prediction step: the point ``A p + B u`` and the box by the set filter's time
    update (centre ``A c + B u``, radius ``|A| rad`` + round-off guard + ``rho_g``)."""
    new_point = A @ point + B @ u
    center = 0.5 * (lo + hi)
    rad = 0.5 * (hi - lo)
    new_center = A @ center + B @ u
    guard = ROUNDING_GUARD * (np.abs(A) @ np.abs(center) + np.abs(B) @ np.abs(u))
    new_rad = (np.abs(A) @ rad + guard) * (1.0 + ROUNDING_GUARD) + rho_g
    if not math.isfinite(new_rad.sum() + new_point.sum()):
        raise ValueError("delay prediction overflowed (A, B, u too large for the box)")
    return new_point, new_center - new_rad, new_center + new_rad


def compensate(estimator, model: NominalModel):
    """``estimator`` wrapped in :class:`DelayCompensated` if ``model`` declares a delay
    (``model.delay > 0``) and it is not wrapped yet (a user's own wrapper is kept), else
    ``estimator`` itself (the numbers of no delay, bit for bit): what ``MPCPolicy`` and
    ``ComputedTorquePolicy`` do with their estimator."""
    if getattr(model, "delay", 0) > 0 and not isinstance(estimator, DelayCompensated):
        return DelayCompensated(estimator, model)
    return estimator
