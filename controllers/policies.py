"""Policies with stable-baselines3's ``predict`` signature, built from the observation alone.

Every policy here maps an observation of ``PKMTrack-v1`` (measured pose, reference preview,
previous action) to a normalised action, keeps whatever internal estimate it needs, and
resets it when ``episode_start`` says a new episode began::

    action, state = policy.predict(observation, state=None, episode_start=None,
                                   deterministic=True)

Observations may be one vector ``(obs_dim,)`` or a batch ``(n_envs, obs_dim)`` (as
stable-baselines3's ``evaluate_policy`` passes); each row keeps its own estimator.  A row
seen for the first time starts a new episode, so a plain loop that never passes
``episode_start`` works for one episode; pass ``episode_start`` (or call :meth:`reset`)
between episodes.

The protocol (:class:`Policy`) and the row bookkeeping every model-based policy shares
(:class:`BasePolicy`, :func:`nominal_model_of`, :func:`workspace_state`) live in
:mod:`controllers.policy_base` and are re-exported here; this module holds the MPC policy.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controllers import kernels as _kernels
from controllers.bvls import bvls_unchecked
from controllers.constrained import (
    CONSTRAINTS,
    PLAN_INACTIVE,
    constrained_plan,
    constrained_plan_reference,
)
from controllers.delay import compensate
from controllers.estimators import (
    FILTERS,
    INITIAL_VELOCITY_BOUND,
    ZONOTOPE_SELECTIONS,
    Estimator,
    check_estimator,
    check_started,
    from_name,
    prior_box,
)
from controllers.mpc import MPCStep, MPCWeights, SquareRootMPC, horizon, parse_strategy
from controllers.policy_base import (
    BasePolicy,
    Policy,
    nominal_model_of,
    workspace_state,
)
from pkm_env.lsu import OUTPUT_MATRIX, discretize
from pkm_env.nominal import NominalModel
from pkm_env.robot import N_DRIVES, PKMRobot, UnassemblableError
from pkm_env.validation import choice

_C = np.ascontiguousarray(OUTPUT_MATRIX, dtype=np.float64)


def _compiled_problem(algorithm, N, z0, Z, KT, beta, top, lam, u_prev) -> MPCStep:
    """The :class:`MPCStep` of a compiled step (plan from the stored Householder factor)."""
    U0, KU = _kernels.decision(KT, beta, top, z0, Z, lam)
    return MPCStep(algorithm, N, z0, Z, U0, KU, u_prev)


def _check_arguments(model, algorithm, estimate, selection, N, weights, estimator,
                     incremental_form, backend, seed) -> None:
    """Types of MPCPolicy's arguments (values are checked where they are used)."""
    if not isinstance(model, NominalModel):
        raise ValueError(f"model must be a NominalModel (use MPCPolicy.from_env(env)), got "
                         f"{type(model).__name__}")
    for name, value in (("algorithm", algorithm), ("estimate", estimate), ("filter", estimator),
                        ("incremental_form", incremental_form), ("backend", backend)):
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r:.80}")
    if selection is not None and not isinstance(selection, str):
        raise ValueError(f"selection must be a string or None, got {selection!r:.80}")
    horizon(N)
    if weights is not None and not isinstance(weights, MPCWeights):
        raise ValueError(f"weights must be an MPCWeights instance, got {type(weights).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r:.80}")


def _kernel_args(mpc: SquareRootMPC, selection: str):
    """(mode, qy, lam, strategy) for :func:`controllers.kernels.mpc_step`, or None if the
    compiled path does not cover this configuration."""
    strategies = {"center": _kernels.CENTER, "vertices": _kernels.VERTICES,
                  "optimal": _kernels.OPTIMAL}
    w = mpc.weights
    q_in = w.q_u if mpc.algorithm == "positional" else w.q_du
    diagonal = all(np.array_equal(q, np.diag(np.diag(q))) for q in (w.q_yw, q_in))
    if selection not in strategies or not diagonal or not np.all(np.diag(q_in) != 0):
        return None
    if mpc.algorithm == "positional":
        mode = _kernels.POSITIONAL
    else:
        mode = _kernels.MODEL if mpc.incremental_form == "model" else _kernels.PRINTED
    return (mode, np.ascontiguousarray(np.diag(w.q_yw), dtype=np.float64),
            np.ascontiguousarray(np.diag(q_in), dtype=np.float64), strategies[selection])


def _kernel_box(estimator, selection: str):
    """The estimator's compiled fast path for ``selection`` (``Estimator.kernel_box``), or
    None if it has none."""
    kernel_box = getattr(estimator, "kernel_box", None)
    return None if kernel_box is None else kernel_box(selection)


# FILTERS, ZONOTOPE_SELECTIONS and prior_box live in controllers.estimators, Policy,
# BasePolicy, nominal_model_of and workspace_state in controllers.policy_base (kept here for
# the callers that import them from this module).
__all__ = ["Policy", "BasePolicy", "MPCPolicy", "MPCDiagnostics", "FILTERS", "INCREMENT_BASES",
           "ZONOTOPE_SELECTIONS", "nominal_model_of", "prior_box", "workspace_state"]


#: What the incremental MPC increments (eq. 39): ``"applied"``, the previous action in the
#: observation (what the machine received), or ``"planned"``, the policy's own last output.
INCREMENT_BASES = ("applied", "planned")


@dataclass
class MPCDiagnostics:
    """What the MPC did at its last step (one per observation row)."""

    point: np.ndarray  # chosen point estimate x̂_t (6,)
    cost: float  # J_t = ||c_z||^2 at the chosen point
    lower: np.ndarray  # filter box (6,)
    upper: np.ndarray
    torque: np.ndarray  # unsaturated MPC torque u_t (4,) [N·m]
    saturated: bool  # |u_t| exceeded the torque limit and was clipped
    solve_time: float  # wall time of the whole control step [s]
    inconsistencies: int  # filter data updates with an empty intersection so far
    problem: MPCStep  # the step's factorised problem: cost of any other candidate point
    constraint_active: bool = False  # constraints="torque": a planned torque is at the limit
    #: Exact membership of a state (6,) in the filter's set now (the constrained zonotope by
    #: its LP test, a box by its bounds); None for the Kalman filters.  Privileged evaluation.
    contains: Callable[[np.ndarray], bool] | None = field(default=None, repr=False)
    #: Model updates so far taken at the estimate's pose moved into the workspace
    #: (:func:`workspace_state`), the estimate being a pose the machine cannot take.
    projections: int = 0


@dataclass
class _MPCRow:
    estimator: object
    x_prev: np.ndarray
    model: tuple[np.ndarray, np.ndarray] | None = None  # (A, B) used for the next time update
    first: bool = True
    own_action: np.ndarray | None = None  # the policy's last (clipped, normalised) output
    # (point, cost, torque, solve_time, step) of the last step; MPCDiagnostics is built from it
    # (and the estimator's box) only when asked for, off the control path.
    last: tuple | None = None
    projections: int = 0  # model updates at a pose moved into the workspace
    #: Whether the estimator has ``prediction_model`` (asked once a row: absent is the rule).
    adapts: bool = False
    _diagnostics: MPCDiagnostics | None = None

    def diagnostics(self, torque_limit: float) -> MPCDiagnostics | None:
        if self._diagnostics is None and self.last is not None:
            point, cost, torque, solve_time, step, active = self.last
            if not isinstance(step, MPCStep):
                step = step()
                self.last = (point, cost, torque, solve_time, step, active)
            est = self.estimator
            self._diagnostics = MPCDiagnostics(
                point=point, cost=float(cost), lower=est.lower, upper=est.upper,
                torque=torque, saturated=bool(np.any(np.abs(torque) > torque_limit)),
                solve_time=solve_time, inconsistencies=getattr(est, "inconsistencies", 0),
                problem=step, constraint_active=active,
                contains=getattr(est, "contains", None), projections=self.projections,
            )
        return self._diagnostics


class MPCPolicy(BasePolicy):
    """The paper's output-feedback MPC (sections 3–4) as a policy.

    Each step: (paper summary step 8) filter update with the previous model and input —
    the uniform set filter (eq. 15–17) or, for comparison, a Kalman filter; (step 1) model
    update ``A_t, B_t`` by the linear-like decomposition and exact discretisation at the
    filter centre (eq. 3–8); (steps 2–4) square-root MPC (eq. 33/35–37) with the point
    estimate the box centre (``estimate="point"``, eq. 19) or chosen in the box by minimal
    ``||c_z||`` (``estimate="set"``, eq. 18, 28) with ``selection`` one of ``center``,
    ``vertices``, ``grid:k``, ``random:m``, ``optimal``; the first input block is applied
    (eq. 38/39) and saturated at the torque limit.

    Parameters
    ----------
    model : the environment's nominal model (``MPCPolicy.from_env``).
    algorithm : ``"incremental"`` (eq. 21–25, 27; the default) or ``"positional"`` (eq. 20,
        26).  The defaults — incremental in model form, point estimate, the paper's set filter
        and weights (Table 1's Exp. 3) — are the reference policy: the best of the paper's
        four configurations on the leaderboard's ``paper`` track (README, "Leaderboard").
    estimate : ``"point"`` or ``"set"``.
    selection : point-selection strategy for ``estimate="set"`` (default ``"vertices"``, the
        paper's "properly selected points"; ``"optimal"`` is the exact BVLS minimiser).
    N : prediction horizon (at most the observation's preview length).
    weights : ``MPCWeights`` (default: the paper's ``Q_yw = I``, ``Q_u = 1e-2 I``,
        ``Q_du = 2.5e-5 I``).
    estimator : the state estimator, any :class:`controllers.estimators.Estimator` prototype
        (one ``start``-ed per observation row and episode): the loop is ``start(y)`` at an
        episode's first observation, then each step ``update(A, B, u, y)`` with the model of
        the last step, ``point`` (linearisation and prediction), the MPC.  ``estimate="set"``
        needs one with ``select`` (and a ``selection`` of its ``selections``, the first the
        default); its ``kernel_box`` lets the compiled step run.  None (default): the one
        ``filter`` names.
    filter : the shorthand for ``estimator`` (:func:`controllers.estimators.from_name`, with
        ``initial_velocity_bound``, ``process_scale``, ``outlier_gate``; refused beside an
        ``estimator``), one of :data:`FILTERS`: ``"set"`` (the paper's uniform filter, eq. 15–17),
        ``"sound"`` (``SoundSetFilter``: the box of the set filter with ``rho`` widened by
        ``model_error_bound(model)``, so that it holds the true state of the nonlinear
        machine, and the paper filter's centre clipped into it as the point), ``"kalman"``
        (Gaussian, ``Q = diag(rho^2/3)``) or ``"kalman-tuned"`` (``Q`` inflated per block by
        ``TUNED_PROCESS_SCALE``, chosen by ``experiments/kalman_tuning.py``) or ``"zonotope"``
        (:class:`controllers.zonotope.ConstrainedZonotopeFilter` with ``rho`` widened by the
        same bound: a sound set that keeps the pose-velocity correlation, so its velocity
        intervals shrink; the point is the paper filter's centre clipped into its
        interval hull, and ``estimate="set"`` takes ``selection="optimal"`` (the default
        for it: the cheapest point of the set) or ``"center"``).
    initial_velocity_bound : half-width of the prior velocity box [m/s, m/s, rad/s] (default
        :data:`controllers.estimators.INITIAL_VELOCITY_BOUND`); the prior pose box is the first
        measurement ``± r`` (what that measurement proves).
    seed : seed of the generator used by ``random:m`` selection.
    incremental_form : ``"model"`` (default) or ``"printed"``: how the incremental algorithm
        forms its free response (see :class:`controllers.mpc.SquareRootMPC`); ``"printed"``
        is eq. (25) read literally (measured ``y_t``, difference of chosen points).
    constraints : ``None`` (default: the paper's unconstrained MPC, its torque clipped) or
        ``"torque"``: every planned torque of the horizon within ``±torque_limit``, solved
        exactly (:mod:`controllers.constrained`; for the incremental algorithm a constraint
        on ``u_{t-1} + cumsum(dU)``), so the applied torque is the planned one.  The point
        estimate is chosen on the unconstrained cost (``estimate="set"``), then the
        constrained plan is solved at it.  When the unconstrained plan is within the limit
        the step is the unconstrained one, bit for bit.
    increment_from : ``"applied"`` (default) or ``"planned"``: the ``u_{t-1}`` the
        incremental algorithm adds its increment to (eq. 39) — the previous action of the
        observation, or the policy's own last output.  They differ only when something
        changes the action between the policy and the machine (a residual learner); the
        filter's input is always the applied action.
    backend : ``"auto"`` (default) runs the control step in compiled code
        (:mod:`controllers.kernels`) whenever it covers the configuration — the set filter with
        ``C = [I 0]``, diagonal weights with a nonsingular input weight, selection ``center``,
        ``vertices`` or ``optimal`` — and numpy/scipy otherwise; ``"numpy"`` always uses the
        numpy/scipy reference path (bit for bit the behaviour before the compiled path).  The
        two agree to ~1e-12 relative per step.
    process_scale : Kalman filters only: the ``(s_pose, s_vel)`` inflation of their
        ``Q = diag(rho^2 / 3)`` (``KalmanFilter.from_box``), overriding the filter's own —
        ``(1, 1)`` for ``"kalman"``, ``TUNED_PROCESS_SCALE`` for ``"kalman-tuned"`` (what
        ``experiments/kalman_tuning.py`` searches over).
    outlier_gate : set and sound filters only: set aside the first of a run of measurements
        inconsistent with the filter's box as a possible outlier (``UniformSetFilter``'s
        ``outlier_gate``; a second in a row resets the box as the paper's filter does).
        Default False: the paper's filter.  Adds the suffix ``-gated`` to ``name``; the
        weights of ``MPCWeights.smooth()`` add ``-smooth``.

    An observation no ``PKMTrack`` environment gives is refused before any estimator changes
    (``BasePolicy.predict``); every other one gives an action.  When the estimate is a pose
    the machine cannot take (the box of a measurement far outside the noise bound: an
    outlier), the model update is taken at that pose moved into the workspace
    (:func:`workspace_state`), counted in ``MPCDiagnostics.projections`` and
    :attr:`projections`.

    ``name`` is ``mpc-<algorithm>-<estimator name>-<estimate or selection>`` (e.g.
    ``mpc-incremental-set-point`` for the defaults), the name of the same configuration in
    :mod:`controllers.registry`.
    """

    def __init__(
        self,
        model: NominalModel,
        algorithm: str = "incremental",
        estimate: str = "point",
        selection: str | None = None,
        N: int = 10,
        weights: MPCWeights | None = None,
        filter: str = "set",  # noqa: A002 - the paper's word; a keyword argument only
        initial_velocity_bound: float | np.ndarray = INITIAL_VELOCITY_BOUND,
        seed: int = 0,
        incremental_form: str = "model",
        backend: str = "auto",
        increment_from: str = "applied",
        constraints: str | None = None,
        process_scale=None,
        outlier_gate: bool = False,
        estimator: Estimator | None = None,
    ) -> None:
        _check_arguments(model, algorithm, estimate, selection, N, weights, filter,
                         incremental_form, backend, seed)
        super().__init__(model)
        choice(algorithm, ("positional", "incremental"), "algorithm")
        choice(estimate, ("point", "set"), "estimate")
        if int(N) != N or not 1 <= N <= model.preview:
            raise ValueError(f"N must be an integer in [1, preview={model.preview}], got {N}")
        if estimate == "point":
            if selection not in (None, "center"):
                raise ValueError("selection applies to estimate='set' only")
            selection = "center"
        self.algorithm, self.estimate = algorithm, estimate
        self.N = int(N)
        self.weights = MPCWeights.paper() if weights is None else weights
        if (self.weights.ny, self.weights.nu) != (3, N_DRIVES):
            raise ValueError(f"weights must be for 3 outputs and {N_DRIVES} inputs, got "
                             f"{self.weights.ny} and {self.weights.nu}")
        self.mpc = SquareRootMPC(self.N, self.weights, algorithm, incremental_form)
        self.incremental_form = incremental_form
        self.increment_from = choice(increment_from, INCREMENT_BASES, "increment_from")
        if constraints not in CONSTRAINTS:
            raise ValueError(f"constraints must be one of {CONSTRAINTS}, got {constraints!r:.80}")
        self.constraints = constraints
        self.backend = choice(backend, ("auto", "numpy"), "backend")
        self.estimator = self._estimator(estimator, filter, selection, initial_velocity_bound,
                                         outlier_gate, process_scale)
        if estimate == "set":
            selection = self._set_selection(selection)
        self.selection = selection
        self._kernel_args = _kernel_args(self.mpc, selection) if backend == "auto" else None
        if estimator is None and filter == "set":  # the shorthand: compiled where the step is
            self.estimator.compiled = self._kernel_args is not None
        if model.delay:  # a declared sensor latency: estimate the current state (§17)
            self.estimator = compensate(self.estimator, model)
            if estimate == "set":  # the selections of the predicted set
                self._set_selection(selection)
        self.robot = PKMRobot(model.robot_params)
        # Model update (eq. 3-8): the nominal model's compiled one-state path where it exists
        # (pkm_env.nominal.NominalModel.discretize), else pkm_env.lsu.discretize.
        self._model_discretizes = callable(getattr(model, "discretize", None))
        self.rng = np.random.default_rng(seed)
        self._seed = seed

    def _estimator(self, estimator, filter, selection, velocity_bound, outlier_gate,  # noqa: A002
                   process_scale) -> Estimator:
        """The estimator prototype: ``estimator`` itself (checked), else the one the
        shorthand ``filter`` names (:func:`controllers.estimators.from_name`)."""
        if estimator is None:
            self.filter = choice(filter, FILTERS, "filter")
            return from_name(filter, self.model, initial_velocity_bound=velocity_bound,
                             outlier_gate=outlier_gate, process_scale=process_scale)
        given = {"filter": filter != "set", "outlier_gate": outlier_gate is not False,
                 "process_scale": process_scale is not None,
                 "initial_velocity_bound": velocity_bound is not INITIAL_VELOCITY_BOUND}
        for name, passed in given.items():
            if passed:
                raise ValueError(f"{name} builds the estimator from a filter name; with "
                                 f"estimator= give it to the estimator object")
        check_estimator(estimator)
        self.filter = None
        return estimator

    def _set_selection(self, selection: str | None) -> str:
        """``selection`` of ``estimate="set"`` (None: the estimator's first, its default),
        checked against the estimator's ``selections`` and the strategy grammar."""
        kinds = getattr(self.estimator, "selections", ())
        if not kinds or not callable(getattr(self.estimator, "select", None)):
            raise ValueError(f"estimate='set' needs an estimator with a set to select a point "
                             f"in (selections, select); {self.estimator.name!r} gives a point "
                             f"estimate only: use estimate='point'")
        if selection is None:
            selection = kinds[0]
        if not isinstance(selection, str) or selection.split(":")[0] not in kinds:
            raise ValueError(f"selection must be one of the {self.estimator.name!r} "
                             f"estimator's {', '.join(kinds)}, got {selection!r:.80}")
        # Validate the strategy's arguments now rather than at the first step, without
        # drawing from the generator (a fresh policy and a reset one must act alike).
        try:
            parse_strategy(selection, 6)
        except ValueError as exc:
            raise ValueError(f"selection: {exc}") from None
        return selection

    @property
    def velocity_bound(self) -> np.ndarray | None:
        """The estimator's prior velocity half-width (3,) [m/s, m/s, rad/s], if it has one."""
        return getattr(self.estimator, "velocity_bound", None)

    @property
    def name(self) -> str:
        """``mpc-<algorithm>-<estimator>-<estimate or selection>``, e.g.
        ``mpc-incremental-set-point`` or ``mpc-positional-set-vertices`` (``<estimator>`` is
        the estimator's ``name``; its ``name_suffix`` ends the name)."""
        printed = self.algorithm == "incremental" and self.incremental_form == "printed"
        algorithm = self.algorithm + ("-printed" if printed else "")
        estimate = self.selection if self.estimate == "set" else "point"
        limited = "-constrained" if self.constraints else ""
        smooth = "-smooth" if self.weights.is_preset("smooth") else ""
        suffix = getattr(self.estimator, "name_suffix", "")
        return f"mpc-{algorithm}-{self.estimator.name}-{estimate}{limited}{smooth}{suffix}"

    def reset(self) -> None:
        super().reset()
        self.rng = np.random.default_rng(self._seed)

    def diagnostics(self, row: int = 0) -> MPCDiagnostics | None:
        """Diagnostics of the last step of observation row ``row``."""
        if isinstance(row, bool) or not isinstance(row, (int, np.integer)):
            raise ValueError(f"row must be an integer, got {row!r:.80}")
        entry = self._rows.get(int(row))
        return None if entry is None else entry.diagnostics(self.model.torque_limit)

    def _new_row(self, obs: np.ndarray) -> _MPCRow:
        y, _, _ = self.model.split(obs)
        estimator = self.estimator.start(y)
        if self.filter is None:  # a given object: check what its start returned, once a row
            check_started(estimator)
        return _MPCRow(estimator=estimator, x_prev=np.array(estimator.point, dtype=float),
                       adapts=hasattr(estimator, "prediction_model"))

    def _act(self, row: _MPCRow, obs: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        y, preview, prev_action = self.model.split(obs)
        limit = self.model.torque_limit
        u_prev = prev_action * limit  # what the machine received: the estimator's input
        # The incremental MPC's u_{t-1} (eq. 39): the applied torque, or its own last output
        # (a correction added after it is then not integrated away as a disturbance).
        u_base = u_prev if self.increment_from == "applied" or row.first \
            else row.own_action * limit
        est = row.estimator
        if not row.first:
            est.update(row.model[0], row.model[1], u_prev, y)
        center = est.point
        # Offset-free estimation: the estimator's adapted model, if it has one, is what the
        # MPC predicts with and what the next time update uses (Estimator.prediction_model).
        model = self._prediction_model(est) if row.adapts else None
        A, B = self._discretize(center, model)
        projected = A is None  # e.g. the box of a measurement far outside the bound
        if projected:
            A, B = self._discretize(workspace_state(self.model, center), model)
        try:
            step, point, cost, torque, active = self._solve(row, A, B, preview, y, u_base,
                                                            center)
        except ValueError:  # the model at an absurd velocity: rank deficient or overflowed
            if projected:
                raise
            projected = True
            A, B = self._discretize(workspace_state(self.model, center), model)
            step, point, cost, torque, active = self._solve(row, A, B, preview, y, u_base,
                                                            center)
        if projected:
            row.projections += 1
            self.projections += 1
        action = np.minimum(np.maximum(torque / limit, -1.0), 1.0)  # np.clip: 2 µs of wrapper
        row.model = (A, B)
        # As the observation records it (float32), so that "planned" equals "applied" when
        # nothing changes the action on its way to the machine.
        row.own_action = action.astype(np.float32).astype(np.float64)
        row.x_prev = np.asarray(point, dtype=float)
        row.first = False
        row.last = (row.x_prev, cost, torque, time.perf_counter() - start, step, active)
        row._diagnostics = None
        return action

    def _solve(self, row, A, B, preview, y, u_base, center):
        """``(step, point, cost, torque, constraint active)`` of the MPC at the model
        ``(A, B)``: the compiled step where the policy's kernel and the estimator's
        ``kernel_box`` cover the configuration, else numpy's."""
        est = row.estimator
        solved = None
        fast = None if self._kernel_args is None else _kernel_box(est, self.selection)
        if fast is not None:
            solved = self._compiled_step(A, B, preview, y, row.x_prev, u_base, est, fast)
        if solved is None:
            step = self.mpc.setup(
                A, B, OUTPUT_MATRIX, preview[: self.N], y=y, x_prev=row.x_prev, u_prev=u_base
            )
            if self.estimate == "point":
                point, cost = center, float(step.cost(center))
            else:
                point, cost = est.select(step, self.selection, self.rng)
            torque = step.control(point)
            plan = step.sequence(point) if self.constraints else None
        else:
            step, point, cost, torque, plan = solved
        active = False
        if self.constraints == "torque":
            torque, active = self._constrained_torque(A, B, preview, y, row.x_prev, u_base,
                                                      point, torque, plan)
        return step, point, cost, torque, active

    @staticmethod
    def _prediction_model(est) -> NominalModel | None:
        """The started estimator's ``prediction_model`` (None: the policy's own model);
        ``ValueError`` if it is neither None nor a :class:`NominalModel`."""
        model = est.prediction_model
        if model is not None and not isinstance(model, NominalModel):
            raise ValueError(f"estimator.prediction_model must be a NominalModel or None, got "
                             f"{type(model).__name__}")
        return model

    def _discretize(self, state, model: NominalModel | None = None):
        """The model update ``(A, B)`` (eq. 3-8) at ``state`` of ``model`` (None: the
        policy's); ``(None, None)`` if its pose cannot be assembled."""
        try:
            if model is not None:
                A, B = model.discretize(state)
            elif self._model_discretizes:
                A, B = self.model.discretize(state)
            else:
                A, B = discretize(self.robot, state, self.model.Ts)
        except UnassemblableError:
            return None, None
        return A, B  # if not finite (an absurd velocity), the MPC step refuses it

    def _constrained_torque(self, A, B, preview, y, x_prev, u_base, point, torque, plan):
        """``(torque, active)``: the first torque of the plan within the torque limit
        (:mod:`controllers.constrained`); the unconstrained ``torque`` itself when its
        ``plan`` (N, nu) is within the limit."""
        limit = self.model.torque_limit
        if np.all(np.abs(plan) <= limit):
            return torque, False
        W = np.ascontiguousarray(preview[: self.N], dtype=np.float64)
        point = np.ascontiguousarray(point, dtype=np.float64)
        if self._kernel_args is None:  # the numpy path: scipy's BVLS on the stacked system
            plan = constrained_plan_reference(self.mpc, A, B, OUTPUT_MATRIX, W, point, limit,
                                              y=y, x_prev=x_prev, u_prev=u_base)
            return plan[0], True
        mode, qy, lam, _ = self._kernel_args
        f64 = np.float64
        status, plan = constrained_plan(
            np.ascontiguousarray(A, dtype=f64), np.ascontiguousarray(B, dtype=f64), _C, W,
            np.ascontiguousarray(y, f64), np.ascontiguousarray(x_prev, f64),
            np.ascontiguousarray(u_base, f64), mode, qy, lam, point, float(limit))
        if status == PLAN_INACTIVE:
            return torque, False
        return plan[0].copy(), True

    def _compiled_step(self, A, B, preview, y, x_prev, u_prev, est, fast):
        """MPC and selection in one compiled call on the estimator's ``kernel_box``
        ``fast = (lower, upper, strategy, refine)``; None if the numpy path must take over."""
        mode, qy, lam, _ = self._kernel_args
        lo, hi, strategy, refine = fast
        f64 = np.float64
        out = _kernels.MPCStepResult._make(_kernels.mpc_step(
            np.ascontiguousarray(A, dtype=f64), np.ascontiguousarray(B, dtype=f64), _C,
            np.ascontiguousarray(preview[: self.N], dtype=f64), np.ascontiguousarray(y, f64),
            np.ascontiguousarray(x_prev, f64), np.ascontiguousarray(u_prev, f64), mode, qy,
            lam, lo, hi, strategy,
        ))
        if out.status == _kernels.STATUS_NOT_FINITE:
            return None
        incremental = mode != _kernels.POSITIONAL
        # The MPCStep (the whole plan) is only built if diagnostics() or the fallback ask.
        step = functools.partial(_compiled_problem, self.mpc.algorithm, self.N, out.z0, out.Z,
                                 out.KT, out.beta, out.top, lam, u_prev if incremental else None)
        point, cost, torque, plan = out.point, out.cost, out.torque, out.plan
        if refine or out.status == _kernels.STATUS_BVLS_FALLBACK:
            step = step()
            if refine:  # the estimator's own point of its set (e.g. the zonotope's optimum)
                point, cost = est.select(step, self.selection, self.rng)
            else:  # the minimum-norm BVLS decides
                point = bvls_unchecked(out.Z, out.z0, lo, hi)
                cost = step.cost(point)
            torque = step.control(point)
            plan = step.sequence(point)
        return step, point, float(cost), torque, plan
