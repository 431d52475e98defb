"""State estimators as objects a policy is given (do-mpc's ``estimator.make_step`` shape).

A model-based policy of :mod:`controllers` (``MPCPolicy``, ``ComputedTorquePolicy``, the
estimator-fed observation of :mod:`controllers.observer`) runs one estimate loop per
observation row::

    est = estimator.start(y0)            # prior box of eq. (14) from the first measurement
    x = est.point                        # linearise there: A, B = model.discretize(x)
    ...                                  # act; the machine receives u
    est.update(A, B, u, y)               # time update (eq. 15-16), data update (eq. 17)
    x = est.point                        # ... and so on, every step

The object handed to the policy is a *prototype*: :meth:`Estimator.start` returns a fresh,
started estimator for one episode and leaves the prototype as it was, so one prototype
serves every row and every episode (the policy calls ``start`` at each ``episode_start``).
A started estimator is itself an :class:`Estimator` (its ``start`` begins another episode).

:class:`Estimator` is the protocol (what a policy may rely on); :class:`SetEstimator`,
:class:`SoundEstimator`, :class:`ZonotopeEstimator` and :class:`KalmanEstimator` implement it
around :mod:`controllers.set_filter`, :mod:`controllers.zonotope` and
:mod:`controllers.kalman` (their maths is not repeated here); :func:`from_name` builds them
from the names ``MPCPolicy(filter=...)`` takes (:data:`FILTERS`).
"""

from __future__ import annotations

import copy
from typing import Protocol, runtime_checkable

import numpy as np

from controllers import kernels as _kernels
from controllers.kalman import TUNED_PROCESS_SCALE, KalmanFilter, process_scale_pair
from controllers.model_error import model_error_bound
from controllers.set_filter import ROUNDING_GUARD, SoundSetFilter, UniformSetFilter
from controllers.zonotope import FLOAT32_ROUNDING, ConstrainedZonotopeFilter
from pkm_env.nominal import NominalModel
from pkm_env.validation import finite_array, real_array

__all__ = ["Estimator", "SetEstimator", "SoundEstimator", "ZonotopeEstimator",
           "KalmanEstimator", "FILTERS", "INITIAL_VELOCITY_BOUND", "BOX_SELECTIONS",
           "ZONOTOPE_SELECTIONS", "from_name", "check_estimator", "prior_box",
           "prior_velocity_bound", "check_started"]

#: Half-width of the prior velocity box of eq. (14) [m/s, m/s, rad/s]: the policies' assumption
#: about how fast the machine may move when they take over (the machine starts at rest).
INITIAL_VELOCITY_BOUND = 1e-3
#: The names of :func:`from_name` (``MPCPolicy(filter=...)``): the paper's set filter, the set
#: filter with rho widened by the model-error bound, the Kalman filter with the textbook
#: ``Q = diag(rho^2 / 3)`` and with ``Q`` inflated by ``TUNED_PROCESS_SCALE``, and the
#: constrained-zonotope filter with the widened rho.
FILTERS = ("set", "sound", "kalman", "kalman-tuned", "zonotope")
#: Selection kinds in a box (``controllers.mpc.parse_strategy``; ``grid:k``, ``random:m``); the
#: first, the paper's "properly selected points", is the default.
BOX_SELECTIONS = ("vertices", "center", "optimal", "grid", "random")
#: Selections in a constrained zonotope: points of the set itself (a hull's vertices, grid or
#: random points need not be); the first is the default.
ZONOTOPE_SELECTIONS = ("optimal", "center")
#: Members every estimator has (before and after ``start``) and those of a started one.
_PROTOTYPE_MEMBERS = ("name", "start", "update")
_STARTED_MEMBERS = ("point", "lower", "upper")
_POSE = 3
_STATE = 6


@runtime_checkable
class Estimator(Protocol):
    """A state estimator for the LSU model ``x_t = A x_{t-1} + B u_{t-1} + v_t``,
    ``y_t = [I 0] x_t + n_t`` (paper eq. 7-8) of ``PKMTrack``.

    Units: the state ``x = (x, y, phi, vx, vy, omega)`` is in [m, m, rad, m/s, m/s, rad/s], the
    measurement ``y`` (the measured pose) in [m, m, rad], the input ``u`` in [N m] (the torque
    the machine received: the observation's previous action times the torque limit).

    Required members:

    * ``name`` (str): the estimator's part of a policy name (``mpc-<algorithm>-<name>-...``),
      lower-case words joined by ``-``.
    * ``start(y) -> Estimator``: a new estimator for an episode whose first measurement is
      ``y`` (3,); the receiver is not changed (it is a prototype).  The started estimator's
      prior is its own: the box filters start from :func:`prior_box` (eq. 14).
    * ``update(A, B, u, y) -> None``: the time update with the model ``A`` (6, 6), ``B``
      (6, 4) and input ``u`` (4,) of the last step, then the data update with this step's
      measurement ``y`` (3,).  ``ValueError`` on a bad argument, leaving the estimate as it
      was.
    * ``point`` (6,): the point estimate (eq. 19 for the set filter), where the policy
      linearises and what the MPC predicts from.
    * ``lower``, ``upper`` (6,): a box of the estimate: the set itself or its interval hull;
      for a stochastic estimator the box of the uniform density with its variances; for an
      estimator with no set, ``point`` twice.

    Optional members (read with ``getattr``; absent means the default given):

    * ``inconsistencies``, ``rejections`` (int, default 0): data updates whose measurement
      contradicted the prediction, and measurements set aside as outliers, this episode.
    * ``contains(x) -> bool``: exact membership of a state in the set (absent: no exact set).
    * ``selections`` (tuple of str) and ``select(step, selection, rng) -> (point, cost)``:
      a point of the set chosen by the cost of the MPC problem ``step``
      (:class:`controllers.mpc.MPCStep`) — what ``MPCPolicy(estimate="set")`` uses;
      ``selections`` lists the selection kinds it takes (the part of ``selection`` before
      ``:``), the default first.  Absent: the estimator gives a point estimate only.
    * ``kernel_box(selection) -> (lower, upper, strategy, refine) | None``: the compiled fast
      path.  ``MPCPolicy`` runs its compiled step (:func:`controllers.kernels.mpc_step`) on
      the box ``lower``/``upper`` (6,) with the kernel strategy code (``kernels.CENTER``,
      ``VERTICES`` or ``OPTIMAL``); with ``refine`` it then asks ``select`` for the point.
      ``None`` (or absent): the numpy step.
    * ``name_suffix`` (str, default ""): appended to the end of a policy's name (the outlier
      gate's ``-gated``).
    * ``prediction_model`` (:class:`~pkm_env.nominal.NominalModel` or None, default None) of
      a started estimator: the model it estimates with, e.g. the nominal one with adapted
      masses (:class:`controllers.adaptive.MassScaleEstimator`, offset-free estimation).
      ``MPCPolicy`` re-linearises with its ``discretize`` instead of its own model's, read
      each step after ``update``, so that the MPC predicts with it and the next ``update``
      gets its ``A``, ``B``; None: the policy's model.  Asked once per row (``hasattr``).
    """

    name: str

    def start(self, y: np.ndarray) -> Estimator:
        """A fresh estimator for the episode whose first measured pose is ``y`` (3,)."""
        ...

    def update(self, A: np.ndarray, B: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
        """Time update with ``(A, B, u)`` of the last step, data update with ``y``."""
        ...

    @property
    def point(self) -> np.ndarray:
        """The point estimate (6,)."""
        ...

    @property
    def lower(self) -> np.ndarray:
        """Lower corner of the estimate's box (6,)."""
        ...

    @property
    def upper(self) -> np.ndarray:
        """Upper corner of the estimate's box (6,)."""
        ...


def check_estimator(estimator, name: str = "estimator") -> None:
    """``ValueError`` naming the first required member ``estimator`` lacks (an attribute
    ``name`` that is a non-empty string, callables ``start`` and ``update``), or an optional
    one of the wrong kind (``select``/``kernel_box``/``contains`` not callable)."""
    for member in _PROTOTYPE_MEMBERS:
        value = getattr(estimator, member, None)
        if value is None or (member != "name" and not callable(value)):
            raise ValueError(f"{name} must implement the Estimator protocol "
                             f"(controllers.estimators): {type(estimator).__name__} has no "
                             f"{'callable ' if member != 'name' else ''}{member!r}")
    if not isinstance(estimator.name, str) or not estimator.name:
        raise ValueError(f"{name}.name must be a non-empty string, got {estimator.name!r:.80}")
    for member in ("select", "kernel_box", "contains"):
        value = getattr(estimator, member, None)
        if value is not None and not callable(value):
            raise ValueError(f"{name}.{member} must be callable, got {value!r:.80}")


def check_started(estimator, name: str = "estimator") -> None:
    """``ValueError`` unless a started estimator has ``point``, ``lower``, ``upper`` of shape
    (6,) and a callable ``update`` (what ``start`` must return)."""
    if not callable(getattr(estimator, "update", None)):
        raise ValueError(f"{name}.start(y) must return an Estimator, got "
                         f"{type(estimator).__name__} (no callable 'update')")
    for member in _STARTED_MEMBERS:
        try:
            value = np.asarray(getattr(estimator, member), dtype=float)
        except (AttributeError, TypeError, ValueError):
            raise ValueError(f"{name}.start(y) returned an estimator without a usable "
                             f"{member!r} ((6,) floats)") from None
        if value.shape != (_STATE,):
            raise ValueError(f"{name}.start(y) returned an estimator whose {member!r} has "
                             f"shape {value.shape}, not ({_STATE},)")


def prior_velocity_bound(value) -> np.ndarray:
    """The prior velocity half-widths (3,) [m/s, m/s, rad/s] from a scalar or three values;
    ``ValueError`` naming ``initial_velocity_bound`` unless finite and non-negative."""
    bound = real_array(value, "initial_velocity_bound")
    if bound.shape not in ((), (1,), (_POSE,)):
        raise ValueError(f"initial_velocity_bound must be a scalar or have shape (3,), got "
                         f"{bound.shape}")
    bound = np.broadcast_to(bound, (_POSE,)).astype(np.float64)
    if not np.all(np.isfinite(bound)) or np.any(bound < 0):
        raise ValueError("initial_velocity_bound must be finite and non-negative")
    return bound


def prior_box(y, r, velocity_bound) -> tuple[np.ndarray, np.ndarray]:
    """Prior state box of the filters (eq. 14): pose ``y ± (r + 2^-24 |y|)``, velocity
    ``± velocity_bound``.

    The first measurement proves the pose lies within ``y ± r`` before PKMTrack rounds it to
    float32; the pose half-width adds half a float32 ulp (``FLOAT32_ROUNDING |y|``), as the
    zonotope filter's data update does, so that the box holds the true pose of the observed
    measurement.  The velocity bound is the policy's assumption about how fast the machine
    may move when it takes over.
    """
    y = np.asarray(y, dtype=float)
    pose = np.asarray(r, dtype=float) + FLOAT32_ROUNDING * np.abs(y)
    half = np.concatenate([pose, velocity_bound])
    center = np.concatenate([y, np.zeros(3)])
    return center - half, center + half


class FilterCounts:
    """``inconsistencies`` and ``rejections`` (the protocol's diagnostics) of the filter an
    estimator wraps, ``inner`` (0 before it started, or for a filter that counts none); and
    every other public attribute read from the object ``_forwarded()`` names, so that a
    started estimator can be looked into as what it wraps."""

    inner: object = None

    @property
    def inconsistencies(self) -> int:
        return getattr(self.inner, "inconsistencies", 0)

    @property
    def rejections(self) -> int:
        return getattr(self.inner, "rejections", 0)

    def _forwarded(self):  # pragma: no cover - each wrapper names its own
        return None

    def __getattr__(self, attr):
        # Only reached for names the wrapper lacks; never for the private ones (copy and
        # pickle probe those before __init__ ran).
        if attr.startswith("_"):
            raise AttributeError(attr)
        target = self._forwarded()
        if target is None:
            raise AttributeError(f"{type(self).__name__!r} has no attribute {attr!r}")
        return getattr(target, attr)


class _FilterEstimator(FilterCounts):
    """An :class:`Estimator` around one filter object of :mod:`controllers` (``filter``).

    The prototype holds the model and the prior's velocity bound (``filter`` is None); a
    started copy holds its filter.  Attributes the protocol does not name are read from the
    filter (e.g. ``process_scale``, ``optimal_point``), so a started estimator can be looked
    into as the filter itself.
    """

    name = "filter"

    def __init__(self, model: NominalModel,
                 initial_velocity_bound=INITIAL_VELOCITY_BOUND) -> None:
        if not isinstance(model, NominalModel):
            raise ValueError(f"model must be a NominalModel, got {type(model).__name__}")
        self.model = model
        self.velocity_bound = prior_velocity_bound(initial_velocity_bound)
        self.filter = None

    def _make(self, lower: np.ndarray, upper: np.ndarray):  # pragma: no cover - abstract
        raise NotImplementedError

    def start(self, y) -> _FilterEstimator:
        """A copy started from the prior box (eq. 14) of the first measured pose ``y`` (3,)."""
        y = finite_array(y, "y", (_POSE,))
        lower, upper = prior_box(y, self.model.r, self.velocity_bound)
        started = copy.copy(self)
        started.filter = self._make(lower, upper)
        return started

    def _started(self):
        if self.filter is None:
            raise RuntimeError(f"the {self.name} estimator has not been started: call "
                               f"start(y) and use the estimator it returns")
        return self.filter

    def update(self, A, B, u, y) -> None:
        """Time update (eq. 15-16) then data update (eq. 17), in numpy."""
        f = self._started()
        f.time_update(A, B, u)
        f.data_update(y)

    @property
    def point(self) -> np.ndarray:
        return self._started().center

    @property
    def lower(self) -> np.ndarray:
        return self._started().lower

    @property
    def upper(self) -> np.ndarray:
        return self._started().upper

    @property
    def inner(self):
        return self.filter

    def _forwarded(self):
        return self.__dict__.get("filter")

    def __repr__(self) -> str:
        state = "prototype" if self.filter is None else "started"
        return f"{type(self).__name__}({self.name!r}, {state})"


class _BoxSelection:
    """``select`` in the estimate's box (``MPCStep.select``: any selection of
    :func:`controllers.mpc.parse_strategy`)."""

    selections = BOX_SELECTIONS

    def select(self, step, selection, rng):
        return step.select(self.lower, self.upper, selection, rng)


class SetEstimator(_BoxSelection, _FilterEstimator):
    """The paper's uniform set filter (eq. 14-19, :class:`~controllers.set_filter.UniformSetFilter`
    with ``C = [I 0]`` and the velocity recovery ``1/Ts``).

    Parameters
    ----------
    model : the nominal model (``rho``, ``r``, ``Ts``).
    initial_velocity_bound : prior velocity half-width [m/s, m/s, rad/s] (scalar or (3,)).
    outlier_gate : set aside the first of a run of inconsistent measurements
        (``UniformSetFilter``'s ``outlier_gate``); names the policy ``...-gated``.
    compiled : run the time and data updates in one compiled call
        (:func:`controllers.kernels.filter_update`) and offer the compiled MPC step
        (``kernel_box``); False: numpy's updates (the same arithmetic to rounding) and the
        numpy step.  ``MPCPolicy(filter="set")`` sets it to whether its compiled step covers
        the configuration.
    """

    name = "set"

    def __init__(self, model: NominalModel, initial_velocity_bound=INITIAL_VELOCITY_BOUND, *,
                 outlier_gate: bool = False, compiled: bool = True) -> None:
        super().__init__(model, initial_velocity_bound)
        for flag, value in (("outlier_gate", outlier_gate), ("compiled", compiled)):
            if not isinstance(value, bool | np.bool_):
                raise ValueError(f"{flag} must be a bool, got {value!r:.80}")
        self.outlier_gate = bool(outlier_gate)
        self.compiled = bool(compiled)
        self.name_suffix = "-gated" if self.outlier_gate else ""

    def _make(self, lower, upper):
        return UniformSetFilter(self.model.rho, self.model.r, lower, upper,
                                velocity_recovery=1.0 / self.model.Ts,
                                outlier_gate=self.outlier_gate)

    def update(self, A, B, u, y) -> None:
        if self.compiled:
            self._started().update(A, B, u, y)
        else:
            super().update(A, B, u, y)

    def contains(self, x) -> bool:
        return self._started().contains(x)

    def kernel_box(self, selection: str):
        strategy = _KERNEL_STRATEGIES.get(selection)
        if not self.compiled or strategy is None:
            return None
        f = self._started()
        return f.lower, f.upper, strategy, False

    def compiled_boxes(self):
        """``(rho_g, sound_rho_g)`` of the batched compiled filter of
        :mod:`controllers.observer` (``rho`` times the rounding guard; the second None: no
        sound box), or None if that filter does not compute this estimator (outlier gate)."""
        if self.outlier_gate:
            return None
        return np.asarray(self.model.rho, dtype=np.float64) * (1.0 + ROUNDING_GUARD), None


class SoundEstimator(_FilterEstimator):
    """The sound set filter (:class:`~controllers.set_filter.SoundSetFilter`): the box of
    the set filter with ``rho`` widened by :func:`~controllers.model_error.model_error_bound`
    (it holds the nonlinear machine's state) and the paper filter's centre clipped into it
    as the point.

    It has no ``select``: the sound box's velocity intervals carry no information
    (``docs/model.md``, section 10), so a point chosen in it by cost is a wishful estimate
    (episodes fail); ``MPCPolicy`` takes it with ``estimate="point"`` only.  Parameters are
    :class:`SetEstimator`'s (no ``compiled``: its updates are numpy's).
    """

    name = "sound"

    def __init__(self, model: NominalModel, initial_velocity_bound=INITIAL_VELOCITY_BOUND, *,
                 outlier_gate: bool = False) -> None:
        super().__init__(model, initial_velocity_bound)
        if not isinstance(outlier_gate, bool | np.bool_):
            raise ValueError(f"outlier_gate must be a bool, got {outlier_gate!r:.80}")
        self.outlier_gate = bool(outlier_gate)
        self.name_suffix = "-gated" if self.outlier_gate else ""
        self.model_error = model_error_bound(model)

    def _make(self, lower, upper):
        return SoundSetFilter(self.model.rho, self.model.r, lower, upper, self.model_error,
                              velocity_recovery=1.0 / self.model.Ts,
                              outlier_gate=self.outlier_gate)

    def contains(self, x) -> bool:
        return self._started().contains(x)

    def compiled_boxes(self):
        """As :meth:`SetEstimator.compiled_boxes`, the second the sound box's widened rho."""
        if self.outlier_gate:
            return None
        rho = np.asarray(self.model.rho, dtype=np.float64)
        return rho * (1.0 + ROUNDING_GUARD), (rho + self.model_error) * (1.0 + ROUNDING_GUARD)


class ZonotopeEstimator(_FilterEstimator):
    """The sound constrained-zonotope filter
    (:class:`~controllers.zonotope.ConstrainedZonotopeFilter`, ``rho`` widened by the
    model-error bound, velocity recovery ``1/Ts``): its point is the paper filter's centre
    clipped into the interval hull, ``lower``/``upper`` the hull, ``contains`` the exact LP
    test; ``select`` takes ``"optimal"`` (the cheapest point of the set) or ``"center"``.
    Its updates are always compiled; the compiled MPC step runs on its point.
    """

    name = "zonotope"
    selections = ZONOTOPE_SELECTIONS

    def __init__(self, model: NominalModel,
                 initial_velocity_bound=INITIAL_VELOCITY_BOUND) -> None:
        super().__init__(model, initial_velocity_bound)
        self.model_error = model_error_bound(model)

    def _make(self, lower, upper):
        return ConstrainedZonotopeFilter(self.model.rho, self.model.r, lower, upper,
                                         self.model_error, velocity_recovery=1.0 / self.model.Ts)

    def update(self, A, B, u, y) -> None:
        self._started().update(A, B, u, y)

    def contains(self, x) -> bool:
        return self._started().contains(x)

    def select(self, step, selection, rng):
        if selection == "optimal":
            point = self._started().optimal_point(step.Z, step.z0)
        else:
            point = self.point
        return point, float(step.cost(point))

    def kernel_box(self, selection: str):
        # The compiled step at the point (a one-point box); the set's optimum refines it.
        center = self.point
        return center, center, _kernels.CENTER, selection == "optimal"


class KalmanEstimator(_FilterEstimator):
    """The Kalman filter of :mod:`controllers.kalman` (``Q = diag(rho^2 / 3)`` inflated by
    ``process_scale``, ``R = diag(r^2 / 3)``), started from the mean and variances of the
    uniform density on the prior box; ``lower``/``upper`` are ``mean ± sqrt(3 diag P)``.

    ``name`` defaults to ``"kalman"`` for the scale ``(1, 1)``, ``"kalman-tuned"`` for
    :data:`~controllers.kalman.TUNED_PROCESS_SCALE` and ``"kalman-q<s_pose>,<s_vel>"`` else.
    """

    def __init__(self, model: NominalModel, process_scale=(1.0, 1.0),
                 initial_velocity_bound=INITIAL_VELOCITY_BOUND, *,
                 name: str | None = None) -> None:
        super().__init__(model, initial_velocity_bound)
        self.process_scale = process_scale_pair(process_scale)
        if name is None:
            name = _kalman_name("kalman", (1.0, 1.0), self.process_scale)
            if self.process_scale == process_scale_pair(TUNED_PROCESS_SCALE):
                name = "kalman-tuned"
        elif not isinstance(name, str) or not name:
            raise ValueError(f"name must be a non-empty string, got {name!r:.80}")
        self.name = name

    def _make(self, lower, upper):
        return KalmanFilter.from_box(self.model.rho, self.model.r, lower, upper,
                                     process_scale=self.process_scale)


_KERNEL_STRATEGIES = {"center": _kernels.CENTER, "vertices": _kernels.VERTICES,
                      "optimal": _kernels.OPTIMAL}


def _kalman_name(base: str, default, scale) -> str:
    return base if scale == process_scale_pair(default) else base + "-q{:g},{:g}".format(*scale)


def from_name(name: str, model: NominalModel, *, initial_velocity_bound=INITIAL_VELOCITY_BOUND,
              outlier_gate: bool = False, process_scale=None, compiled: bool = True):
    """The estimator ``MPCPolicy(filter=name, ...)`` builds: one of :data:`FILTERS`.

    ``outlier_gate`` applies to ``"set"`` and ``"sound"``, ``process_scale`` (overriding the
    filter's own: ``(1, 1)`` for ``"kalman"``, ``TUNED_PROCESS_SCALE`` for
    ``"kalman-tuned"``; the name then gains ``-q<s_pose>,<s_vel>``) to the Kalman filters,
    ``compiled`` to ``"set"`` (:class:`SetEstimator`; the others ignore it); ``ValueError``
    naming the argument otherwise.
    """
    if not isinstance(name, str) or name not in FILTERS:
        raise ValueError(f"filter must be one of {', '.join(map(repr, FILTERS))}, got "
                         f"{name!r:.80}")
    if not isinstance(outlier_gate, bool | np.bool_):
        raise ValueError(f"outlier_gate must be a bool, got {outlier_gate!r:.80}")
    if outlier_gate and name not in ("set", "sound"):
        raise ValueError(f"outlier_gate applies to filter='set' or 'sound' only, got "
                         f"filter={name!r}")
    kalman = name.startswith("kalman")
    if process_scale is not None and not kalman:
        raise ValueError(f"process_scale applies to filter='kalman' or 'kalman-tuned' only, "
                         f"got filter={name!r}")
    if kalman:
        default = TUNED_PROCESS_SCALE if name == "kalman-tuned" else (1.0, 1.0)
        scale = process_scale_pair(default if process_scale is None else process_scale)
        return KalmanEstimator(model, scale, initial_velocity_bound,
                               name=_kalman_name(name, default, scale))
    if name == "set":
        return SetEstimator(model, initial_velocity_bound, outlier_gate=outlier_gate,
                            compiled=compiled)
    if name == "sound":
        return SoundEstimator(model, initial_velocity_bound, outlier_gate=outlier_gate)
    return ZonotopeEstimator(model, initial_velocity_bound)
