"""The set filter as an observer: what the MPC knows, as an observation for learners.

A learner that sees only noisy poses must re-learn the filtering that the MPC gets from its
set filter.  :class:`FilterObserver` runs the MPC's own estimator — the paper's uniform set
filter (eq. 15-17) or the sound one (``controllers.model_error``) — on the raw ``PKMTrack``
observation, with the model update of :class:`controllers.policies.MPCPolicy` (the nominal
model discretised at the estimate, the previous action as the input), and emits the
estimate in scaled units.  It uses nothing privileged: the observation and the public
nominal model.

* :class:`FilterObserver` — batched and stateful (one filter per row), plain arrays in and
  out; the same object serves a trained agent at evaluation (``controllers.agents``).
* :class:`FilteredObservation` / :class:`FilteredObservationVector` — the Gymnasium
  wrappers of ``PKMTrackFiltered-v1`` / ``PKMTrackRandomFiltered-v1`` (registered by
  ``pkm_env`` through a string entry point, so ``pkm_env`` never imports ``controllers``).

Every row runs the same compiled kernel (:func:`_observe_rows`), so the vector wrapper is
bit-identical to single wrapped environments.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space
from numba import njit

from controllers import kernels as _kernels
from controllers.estimators import INITIAL_VELOCITY_BOUND, check_estimator, from_name
from controllers.set_filter import ROUNDING_GUARD
from controllers.zonotope import FLOAT32_ROUNDING
from pkm_env import kernels_lsu, kernels_machine
from pkm_env.nominal import NominalModel
from pkm_env.params import N_DRIVES, POSE_DIM
from pkm_env.task import check_observation, observation_limits, round_up_float32
from pkm_env.validation import choice, rows
from pkm_env.wrappers import reset_mask_of

__all__ = ["ObserverLayout", "FilterObserver", "FilteredObservation",
           "FilteredObservationVector", "make_filtered_env", "make_filtered_vector_env",
           "FILTERED_IDS", "OBSERVER_FILTERS", "VELOCITY_SCALE", "FEATURE_LIMIT"]

#: The registered estimator-fed ids and the raw-observation id each wraps.
FILTERED_IDS = {"PKMTrackFiltered-v1": "PKMTrack-v1",
                "PKMTrackRandomFiltered-v1": "PKMTrackRandom-v1"}
#: Estimator names the observer takes as a shorthand (those of ``MPCPolicy(filter=...)`` with
#: a box); any :class:`~controllers.estimators.Estimator` object is taken too.
OBSERVER_FILTERS = ("set", "sound")
#: Scale of the velocity features [m/s, m/s, rad/s]: about the peak platform speed of the
#: paper and random references (0.10-0.19 m/s, 0.23-0.46 rad/s), so they are O(1).
VELOCITY_SCALE = (0.1, 0.1, 0.3)
#: The velocity, velocity half-width and innovation features have no bound the filter can
#: guarantee (a wrong model can carry them anywhere); beyond this many scale units they are
#: clipped, and every clip is counted (``FilterObserver.clip_count``, ``info``).
FEATURE_LIMIT = 100.0
_STATE = 2 * POSE_DIM


@dataclass(frozen=True)
class ObserverLayout:
    """Layout and bounds of one row of the observer's output (length ``3 H + 19``, 49 for
    ``H = 10``; all values dimensionless, float32).

    | slice            | content                                                   | bound      |
    |------------------|-----------------------------------------------------------|------------|
    | ``[0:3H]``       | ``(w_{t+k} - p_t) / error_scale``, k = 1..H, (H, 3)        | exact      |
    | ``[3H:3H+3]``    | ``p_t / workspace_box``: the estimated pose                | exact      |
    | ``[3H+3:3H+6]``  | ``v_t / velocity_scale``: the estimated velocity          | clipped    |
    | ``[3H+6:3H+9]``  | pose half-widths of the filter box / ``r``, in [0, 1]     | exact      |
    | ``[3H+9:3H+12]`` | velocity half-widths / ``velocity_scale``                 | clipped    |
    | ``[3H+12:3H+15]``| innovation ``(y_t - p_t^-) / error_scale``                | clipped    |
    | ``[3H+15:]``     | the previous action                                       | [-1, 1]    |

    ``(p_t, v_t)`` is the point estimate (the box centre, eq. 19; with the sound filter the
    paper filter's centre clipped into the sound box, as ``MPCPolicy(filter="sound")``),
    ``p_t^-`` the predicted pose before the data update (``y_t`` itself at a reset) and
    ``y_t`` the measured pose.  The boxes' velocity intervals are kept within ``± FEATURE_LIMIT
    velocity_scale`` (10 m/s, 10 m/s, 30 rad/s): no speed of this machine comes near it, but
    resets on measurement outliers far outside the noise bound can carry them there, and a
    linearisation at such a speed would blow them up to overflow.  *Exact* bounds follow from
    the wrapped observation's bounds: the posterior pose interval lies in the measurement
    strip ``y_t ± r``, so ``|w - p| <= |w|max + |y|max + r`` and a pose half-width is at most
    ``r``.  *Clipped* features are limited to ``± FEATURE_LIMIT``.
    """

    preview: int
    error_scale: np.ndarray  # (3,) [m, m, rad]
    workspace_box: np.ndarray  # (3,) [m, m, rad]
    r: np.ndarray  # (3,) [m, m, rad]
    velocity_scale: np.ndarray  # (3,) [m/s, m/s, rad/s]
    source_high: np.ndarray  # (3 (1 + H) + 4,) float32: the wrapped observation's bound

    @classmethod
    def from_env(cls, env) -> ObserverLayout:
        """The layout for a ``PKMTrack`` environment (single or vector, wrapped or not)."""
        base = env.unwrapped
        nominal = getattr(base, "nominal_model", None)
        scale = getattr(base, "error_scale", None)
        if not isinstance(nominal, NominalModel) or scale is None:
            raise ValueError(f"env must be a PKMTrack environment, got {base!r}")
        space = getattr(base, "single_observation_space", None) or base.observation_space
        return cls(nominal.preview, np.array(scale, dtype=np.float64),
                   np.array(nominal.workspace_box, dtype=np.float64),
                   np.array(nominal.r, dtype=np.float64),
                   np.array(VELOCITY_SCALE, dtype=np.float64),
                   np.array(space.high, dtype=np.float32))

    @property
    def source_dim(self) -> int:
        return POSE_DIM * (1 + self.preview) + N_DRIVES

    @property
    def dim(self) -> int:
        return POSE_DIM * self.preview + 5 * POSE_DIM + N_DRIVES

    @property
    def slices(self) -> dict[str, slice]:
        """Named slices of an output row."""
        e = POSE_DIM * self.preview
        names = ("pose", "velocity", "pose_half_width", "velocity_half_width", "innovation")
        out = {"preview_error": slice(0, e)}
        for k, name in enumerate(names):
            out[name] = slice(e + POSE_DIM * k, e + POSE_DIM * (k + 1))
        out["previous_action"] = slice(e + 5 * POSE_DIM, self.dim)
        return out

    @property
    def clipped(self) -> np.ndarray:
        """Boolean mask (dim,) of the features limited to ``± FEATURE_LIMIT``."""
        mask = np.zeros(self.dim, dtype=bool)
        s = self.slices
        for name in ("velocity", "velocity_half_width", "innovation"):
            mask[s[name]] = True
        return mask

    @property
    def high(self) -> np.ndarray:
        """Upper bound of every feature (lower = minus this, except the half-widths, whose
        lower bound is 0), float32 (dim,)."""
        src = self.source_high.astype(np.float64)
        h = self.preview
        pose_max = src[:POSE_DIM] + self.r
        preview_max = src[POSE_DIM:POSE_DIM * (1 + h)].reshape(h, POSE_DIM)
        high = np.empty(self.dim)
        s = self.slices
        high[s["preview_error"]] = ((preview_max + pose_max) / self.error_scale).ravel()
        high[s["pose"]] = pose_max / self.workspace_box
        # At most r after a data update; the prior's r + FLOAT32_ROUNDING |y| (prior_box).
        r = np.asarray(self.r, dtype=np.float64)
        high[s["pose_half_width"]] = 1.0 + FLOAT32_ROUNDING * np.divide(
            src[:POSE_DIM], r, out=np.zeros(POSE_DIM), where=r > 0)
        high[self.clipped] = FEATURE_LIMIT
        high[s["previous_action"]] = 1.0
        # 1e-6 relative margin: the features are float64 arithmetic on the bounded inputs.
        return round_up_float32(high * (1.0 + 1e-6))

    @property
    def space(self) -> spaces.Box:
        high = self.high
        low = -high
        s = self.slices
        low[s["pose_half_width"]] = 0.0
        low[s["velocity_half_width"]] = 0.0
        return spaces.Box(low, high, dtype=np.float32)


@njit(cache=True)
def _discretize_or_hold(consts, point, Ts, A, B):  # pragma: no cover - compiled
    """``(A, B)`` at ``point``; at the measured pose at rest if ``point`` cannot be
    assembled; else the identity (hold) and zero input.  Returns 0, 1 or 2 accordingly."""
    if kernels_lsu.discretize_into(consts, point, Ts, A, B) == kernels_machine.OK:
        return 0
    rest = point.copy()
    rest[3:] = 0.0
    if kernels_lsu.discretize_into(consts, rest, Ts, A, B) == kernels_machine.OK:
        return 1
    A[:] = 0.0
    for k in range(A.shape[0]):
        A[k, k] = 1.0
    B[:] = 0.0
    return 2


@njit(cache=True)
def _observe_rows(consts, Ts, torque_limit, obs, starts, lo, hi, slo, shi, A, B, r, rho_g,  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
                  srho_g, vrec, velocity_bound, sound, error_scale, workspace_box,
                  velocity_scale, out, events):  # pragma: no cover - compiled
    """One observer step for every row of ``obs`` (n, 3 (1 + H) + 4), in place.

    ``lo``/``hi`` (n, 6): the paper filter's box; ``slo``/``shi``: the sound box (used when
    ``sound``); ``A``/``B`` (n, 6, 6)/(n, 6, 4): the model of the last step.  ``out`` (n, dim)
    receives the features (unclipped); ``events`` (n, 2) counts empty intersections and
    model updates at a fallback point.  The filter arithmetic is
    :func:`controllers.kernels.filter_update`'s, as in ``MPCPolicy``.
    """
    n = obs.shape[0]
    h = (obs.shape[1] - POSE_DIM - N_DRIVES) // POSE_DIM
    a0 = POSE_DIM * (1 + h)
    e = POSE_DIM * h
    y = np.empty(POSE_DIM)
    u = np.empty(N_DRIVES)
    prior = np.empty(POSE_DIM)
    point = np.empty(_STATE)
    for i in range(n):
        for k in range(POSE_DIM):
            y[k] = obs[i, k]
        for k in range(N_DRIVES):
            u[k] = obs[i, a0 + k] * torque_limit
        if starts[i]:
            for k in range(POSE_DIM):  # prior box, eq. (14): the first measurement ± r,
                half = r[k] + FLOAT32_ROUNDING * abs(y[k])  # widened as prior_box widens it
                lo[i, k] = y[k] - half
                hi[i, k] = y[k] + half
                lo[i, POSE_DIM + k] = -velocity_bound[k]
                hi[i, POSE_DIM + k] = velocity_bound[k]
                prior[k] = y[k]
            slo[i] = lo[i]
            shi[i] = hi[i]
        else:
            for k in range(POSE_DIM):  # predicted pose: C (A x_c + B u)
                acc = 0.0
                for j in range(_STATE):
                    acc += A[i, k, j] * (0.5 * (lo[i, j] + hi[i, j]))
                for j in range(N_DRIVES):
                    acc += B[i, k, j] * u[j]
                prior[k] = acc
            status = _kernels.filter_update(lo[i], hi[i], A[i], B[i], u, y, r, rho_g,
                                            ROUNDING_GUARD, vrec)
            if sound:
                s2 = _kernels.filter_update(slo[i], shi[i], A[i], B[i], u, y, r, srho_g,
                                            ROUNDING_GUARD, vrec)
                status = s2 if s2 != _kernels.FILTER_OK else status
            if status != _kernels.FILTER_OK:
                events[i, 0] += 1
            # Beyond FEATURE_LIMIT scale units a velocity is no state of this machine (the
            # references peak at ~1 unit), only the trace of resets on measurements far outside
            # the noise bound (outliers): left alone, those velocity intervals feed a
            # linearisation at an absurd speed, which widens them further, to overflow.
            for k in range(POSE_DIM):
                limit = FEATURE_LIMIT * velocity_scale[k]
                for box_lo, box_hi in ((lo, hi), (slo, shi)):
                    vlo = max(box_lo[i, POSE_DIM + k], -limit)
                    vhi = min(box_hi[i, POSE_DIM + k], limit)
                    if vlo > vhi:  # wholly beyond the limit: all of it
                        vlo, vhi = -limit, limit
                    box_lo[i, POSE_DIM + k] = vlo
                    box_hi[i, POSE_DIM + k] = vhi
        for k in range(_STATE):
            point[k] = 0.5 * (lo[i, k] + hi[i, k])
            if sound:
                point[k] = min(max(point[k], slo[i, k]), shi[i, k])
        if _discretize_or_hold(consts, point, Ts, A[i], B[i]) != 0:
            events[i, 1] += 1
        blo = slo[i] if sound else lo[i]
        bhi = shi[i] if sound else hi[i]
        for k in range(h):
            for j in range(POSE_DIM):
                out[i, POSE_DIM * k + j] = (obs[i, POSE_DIM * (1 + k) + j] - point[j]) \
                    / error_scale[j]
        for j in range(POSE_DIM):
            half_pose = 0.5 * (bhi[j] - blo[j])
            half_vel = 0.5 * (bhi[POSE_DIM + j] - blo[POSE_DIM + j])
            out[i, e + j] = point[j] / workspace_box[j]
            out[i, e + 3 + j] = point[POSE_DIM + j] / velocity_scale[j]
            out[i, e + 6 + j] = half_pose / r[j] if r[j] > 0 else 0.0
            out[i, e + 9 + j] = half_vel / velocity_scale[j]
            out[i, e + 12 + j] = (y[j] - prior[j]) / error_scale[j]
        for k in range(N_DRIVES):
            out[i, e + 15 + k] = obs[i, a0 + k]


class FilterObserver:
    """One set filter per observation row, run on raw ``PKMTrack`` observations.

    Parameters
    ----------
    model : NominalModel
        The environment's public nominal model (``env.unwrapped.nominal_model``).
    layout : ObserverLayout
        Scales and bounds (``ObserverLayout.from_env(env)``).
    filter : ``"set"`` (the paper's filter, eq. 15-17), ``"sound"`` (``rho`` widened by
        :func:`controllers.model_error.model_error_bound`, as ``MPCPolicy(filter="sound")``)
        or any :class:`~controllers.estimators.Estimator` prototype (one started per row).
        The box filters' (``compiled_boxes``) run in one compiled call for every row; any
        other estimator in a loop over rows through the protocol (its box's velocity
        intervals are not limited to ``FEATURE_LIMIT``, only the features are; the
        innovation is ``y_t`` less the pose of ``A x + B u`` at its last point).
    initial_velocity_bound : float or (3,), half-width of the prior velocity box [m/s, m/s,
        rad/s] of the named filters (an object has its own).

    Calling the observer with raw observations ``(n, obs_dim)`` (or one ``(obs_dim,)``) and
    ``starts`` (n,) booleans — the rows whose episode begins with this observation — returns
    the features ``(n, dim)`` float32 (layout in :class:`ObserverLayout`).  A change of ``n``
    restarts every row.  ``inconsistencies`` (n,) counts each row's empty intersections (the
    filter's recovery, ``UniformSetFilter``'s notes), ``fallbacks`` (n,) its model updates at
    a fallback point, ``clip_count`` (n,) its clipped features; all three restart with the row.
    An observation that no ``PKMTrack`` environment gives (not finite, a pose beyond
    ``pkm_env.task.MEASUREMENT_LIMIT``, a preview beyond the workspace's bounds, a previous
    action outside [-1, 1]) raises ``ValueError`` before any row changes.
    """

    #: The observer keeps per-row state: callers pass ``starts``.
    stateful = True

    def __init__(self, model: NominalModel, layout: ObserverLayout, filter: str = "set",  # noqa: A002 - public name
                 initial_velocity_bound=INITIAL_VELOCITY_BOUND) -> None:
        if not isinstance(model, NominalModel):
            raise ValueError(f"model must be a NominalModel, got {type(model).__name__}")
        if not isinstance(layout, ObserverLayout):
            raise ValueError(f"layout must be an ObserverLayout, got {type(layout).__name__}")
        if layout.source_dim != model.obs_dim:
            raise ValueError(f"layout is for observations of length {layout.source_dim}, the "
                             f"model's are {model.obs_dim}")
        if isinstance(filter, str):
            self.filter = choice(filter, OBSERVER_FILTERS, "filter")
            self.estimator = from_name(filter, model,
                                       initial_velocity_bound=initial_velocity_bound)
        else:
            if initial_velocity_bound is not INITIAL_VELOCITY_BOUND:
                raise ValueError("initial_velocity_bound builds a named filter; with an "
                                 "estimator object give it to the object")
            check_estimator(filter, "filter")
            self.estimator = filter
            self.filter = filter.name + getattr(filter, "name_suffix", "")
        self.velocity_bound = getattr(self.estimator, "velocity_bound", None)
        self.model, self.layout = model, layout
        compiled = getattr(self.estimator, "compiled_boxes", None)
        boxes = compiled() if callable(compiled) else None
        #: Whether every row runs in the compiled kernel (else the protocol loop).
        self.compiled = boxes is not None
        if self.compiled:
            self._rho_g = boxes[0]
            self._sound = boxes[1] is not None
            self._srho_g = boxes[1] if self._sound else self._rho_g
        self._r = np.asarray(model.r, dtype=np.float64)
        self._consts = np.ascontiguousarray(model.kernel_constants, dtype=np.float64)
        self._clipped = layout.clipped
        self._high = observation_limits(model)
        self._allocate(0)

    def _allocate(self, n: int) -> None:
        self.n = n
        self._lo = np.zeros((n, _STATE))
        self._hi = np.zeros((n, _STATE))
        self._slo = np.zeros((n, _STATE))
        self._shi = np.zeros((n, _STATE))
        self._A = np.zeros((n, _STATE, _STATE))
        self._B = np.zeros((n, _STATE, N_DRIVES))
        self._events = np.zeros((n, 2), dtype=np.int64)
        self.clip_count = np.zeros(n, dtype=np.int64)
        self._rows: list = [None] * n  # the protocol loop's started estimators

    @property
    def dim(self) -> int:
        """Length of one output row."""
        return self.layout.dim

    @property
    def source_dim(self) -> int:
        """Length of one raw observation."""
        return self.layout.source_dim

    @property
    def inconsistencies(self) -> np.ndarray:
        return self._events[:, 0].copy()

    @property
    def fallbacks(self) -> np.ndarray:
        return self._events[:, 1].copy()

    @property
    def lower(self) -> np.ndarray:
        """The box each row's point lies in (the sound box with ``filter="sound"``), (n, 6)."""
        if not self.compiled:
            return np.array([est.lower for est in self._rows]).reshape(self.n, _STATE)
        return (self._slo if self._sound else self._lo).copy()

    @property
    def upper(self) -> np.ndarray:
        if not self.compiled:
            return np.array([est.upper for est in self._rows]).reshape(self.n, _STATE)
        return (self._shi if self._sound else self._hi).copy()

    def __call__(self, observation, starts=None) -> np.ndarray:
        obs = rows(observation, "observation", self.layout.source_dim)
        single = obs.ndim == 1
        batch = np.ascontiguousarray(obs[None] if single else obs, dtype=np.float64)
        check_observation(self.model, batch, self._high)  # before any row changes
        n = batch.shape[0]
        if starts is None:
            starts = np.zeros(n, dtype=bool)
        starts = np.asarray(starts)
        if starts.dtype != np.bool_ or starts.shape != (n,):
            raise ValueError(f"starts must be {n} booleans, got {starts!r:.80}")
        if n != self.n:
            self._allocate(n)
            starts = np.ones(n, dtype=bool)
        features = self._run(batch, starts, slice(None))
        return features[0] if single else features

    def restart(self, observation, index) -> np.ndarray:
        """Start new episodes in the rows ``index`` only (the other rows' filters are not
        stepped); returns their features (len(index), dim)."""
        obs = rows(observation, "observation", self.layout.source_dim)
        index = np.asarray(index, dtype=np.int64)
        if obs.ndim != 2 or obs.shape[0] != self.n or index.ndim != 1 \
                or ((index < 0) | (index >= self.n)).any():
            raise ValueError(f"restart needs {self.n} observation rows and row indices below "
                             f"{self.n}, got shapes {obs.shape} and {index.shape}")
        batch = np.ascontiguousarray(obs[index], dtype=np.float64)
        check_observation(self.model, batch, self._high)
        return self._run(batch, np.ones(index.size, dtype=bool), index)

    def _run(self, batch, starts, rows_) -> np.ndarray:
        """Step the rows ``rows_`` (``slice(None)``: all, in place; else an index array, on
        copies written back)."""
        arrays = (self._lo, self._hi, self._slo, self._shi, self._A, self._B, self._events)
        every = isinstance(rows_, slice)
        state = arrays if every else [np.ascontiguousarray(a[rows_]) for a in arrays]
        state[6][starts] = 0
        clips = self.clip_count[rows_].copy()
        clips[starts] = 0
        out = np.empty((batch.shape[0], self.layout.dim))
        lay = self.layout
        if self.compiled:
            _observe_rows(self._consts, float(self.model.Ts), float(self.model.torque_limit),
                          batch, starts, *state[:6], self._r, self._rho_g, self._srho_g,
                          1.0 / self.model.Ts, self.velocity_bound, self._sound,
                          lay.error_scale, lay.workspace_box, lay.velocity_scale, out, state[6])
        else:
            index = np.arange(self.n)[rows_]
            for k, i in enumerate(index):
                self._observe_row(i, batch[k], starts[k], state[4][k], state[5][k], out[k],
                                  state[6][k])
        if not every:
            for target, value in zip(arrays, state, strict=True):
                target[rows_] = value
        # Only the features without a guaranteed bound can leave it (the others are bounded
        # by the filter's construction; the space adds a float32 margin to those).
        unbounded = out[:, self._clipped]
        beyond = np.abs(unbounded) > FEATURE_LIMIT
        if beyond.any():
            clips += beyond.sum(axis=1)
            out[:, self._clipped] = np.clip(unbounded, -FEATURE_LIMIT, FEATURE_LIMIT)
        self.clip_count[rows_] = clips
        return out.astype(np.float32)


    def _observe_row(self, i, obs, start, A, B, out, events) -> None:
        """One row's step through the :class:`~controllers.estimators.Estimator` protocol
        (the features of :func:`_observe_rows`; ``A``/``B``: the row's last model)."""
        y = obs[:POSE_DIM].copy()
        u = obs[self.layout.source_dim - N_DRIVES:] * self.model.torque_limit
        if start:
            self._rows[i] = est = self.estimator.start(y)
            prior = y
        else:
            est = self._rows[i]
            prior = (A @ est.point + B @ u)[:POSE_DIM]
            est.update(A, B, u, y)
        events[0] = getattr(est, "inconsistencies", 0)
        point = np.array(est.point, dtype=np.float64)
        if _discretize_or_hold(self._consts, point, float(self.model.Ts), A, B) != 0:
            events[1] += 1
        lay, e = self.layout, POSE_DIM * self.layout.preview
        preview = obs[POSE_DIM:POSE_DIM * (1 + lay.preview)].reshape(-1, POSE_DIM)
        half = 0.5 * (np.asarray(est.upper, dtype=float) - np.asarray(est.lower, dtype=float))
        out[:e] = ((preview - point[:POSE_DIM]) / lay.error_scale).ravel()
        out[e:e + 3] = point[:POSE_DIM] / lay.workspace_box
        out[e + 3:e + 6] = point[POSE_DIM:] / lay.velocity_scale
        out[e + 6:e + 9] = np.divide(half[:POSE_DIM], self._r, out=np.zeros(POSE_DIM),
                                     where=self._r > 0)
        out[e + 9:e + 12] = half[POSE_DIM:] / lay.velocity_scale
        out[e + 12:e + 15] = (y - prior) / lay.error_scale
        out[e + 15:] = obs[self.layout.source_dim - N_DRIVES:]


def _observer_for(env, estimator: str) -> FilterObserver:
    return FilterObserver(env.unwrapped.nominal_model, ObserverLayout.from_env(env), estimator)


def _observer_info(observer: FilterObserver) -> dict[str, np.ndarray]:
    """The observer's per-row counters, by their ``info`` keys."""
    return {"observer_inconsistencies": observer.inconsistencies,
            "observer_fallbacks": observer.fallbacks,
            "observer_clip_count": observer.clip_count.copy()}


class FilteredObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """``PKMTrack`` observed through the MPC's set filter.

    ## Description
    The raw observation's noisy pose (±1 mm) holds no velocity; the MPC recovers both from the
    whole history with its set filter.  This wrapper runs that filter
    (:class:`FilterObserver`) and observes its estimate, its box and the innovation, in
    scaled units, so that a learner sees what the MPC sees.

    ## Observation Space
    ``Box(float32)`` of length ``3 H + 19`` (49 for ``H = 10``); layout and bounds in
    :class:`ObserverLayout`.  Every observation the wrapped environment can emit maps
    inside it.

    Action space, rewards, starting state and episode end are those of ``PKMTrack-v1``;
    ``info`` adds ``observer_inconsistencies`` (empty intersections this episode: the filter
    recovered from a measurement its model did not predict), ``observer_fallbacks`` and
    ``observer_clip_count``.

    ## Arguments
    ``env``: a ``PKMTrack`` environment with its raw observation; ``filter``: ``"set"``
    (default) or ``"sound"``.
    """

    def __init__(self, env: gym.Env, filter: str = "set") -> None:  # noqa: A002 - public name
        gym.utils.RecordConstructorArgs.__init__(self, filter=filter)
        gym.Wrapper.__init__(self, env)
        self.observer = _observer_for(env, filter)
        if env.observation_space.shape != (self.observer.layout.source_dim,):
            raise ValueError(f"env must give PKMTrack's raw observation of length "
                             f"{self.observer.layout.source_dim}, got {env.observation_space}")
        self.observation_space = self.observer.layout.space

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        features = self.observer(obs[None], np.ones(1, dtype=bool))[0]
        return features, {**info, **self._counters()}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        features = self.observer(obs[None], np.zeros(1, dtype=bool))[0]
        return features, reward, terminated, truncated, {**info, **self._counters()}

    def _counters(self) -> dict[str, int]:
        return {key: int(value[0]) for key, value in _observer_info(self.observer).items()}


class FilteredObservationVector(VectorWrapper):
    """:class:`FilteredObservation` for a ``PKMTrack`` vector environment, in one compiled
    call per step; row ``i`` equals the single wrapper on copy ``i``, bit for bit.  A copy's
    filter restarts on a reset, a ``reset_mask`` reset and Gymnasium's NEXT_STEP autoreset.
    Observer counters are in ``info`` with the vector convention (arrays and ``_key`` masks).
    """

    def __init__(self, env: VectorEnv, filter: str = "set") -> None:  # noqa: A002 - public name
        super().__init__(env)
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if mode != AutoresetMode.NEXT_STEP:
            raise ValueError(f"FilteredObservationVector needs a NEXT_STEP autoreset env, got "
                             f"{mode}")
        self.observer = _observer_for(env, filter)
        self.single_observation_space = self.observer.layout.space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._restart = np.ones(self.num_envs, dtype=bool)
        self._features: np.ndarray | None = None

    def _info(self, info: dict) -> dict:
        info = dict(info)
        for key, value in _observer_info(self.observer).items():
            info[key] = value
            info["_" + key] = np.ones(self.num_envs, dtype=bool)
        return info

    def reset(self, *, seed=None, options=None):
        mask, options = reset_mask_of(options)
        obs, info = self.env.reset(seed=seed, options=options)
        if mask is None or self._features is None:
            starts = np.ones(self.num_envs, dtype=bool)
            features = self.observer(obs, starts)
        else:  # the other rows keep their filters and their last features
            starts = mask
            features = self._features.copy()
            idx = np.flatnonzero(starts)
            if idx.size:
                features[idx] = self.observer.restart(obs, idx)
        self._features = features
        self._restart[starts] = False
        return features.copy(), self._info(info)

    def step(self, actions):
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        features = self.observer(obs, self._restart.copy())
        self._features = features
        self._restart = np.logical_or(terminated, truncated)
        return features.copy(), rewards, terminated, truncated, self._info(info)


def make_filtered_env(filter: str = "set", **kwargs) -> gym.Env:  # noqa: A002 - public name
    """``FilteredObservation(PKMTrackEnv(**kwargs), filter)``: the entry point of
    ``PKMTrackFiltered-v1`` / ``PKMTrackRandomFiltered-v1``."""
    from pkm_env.env import PKMTrackEnv

    return FilteredObservation(PKMTrackEnv(**kwargs), filter)


def make_filtered_vector_env(num_envs: int = 1, filter: str = "set", **kwargs) -> VectorEnv:  # noqa: A002 - public name
    """The native vector environment with the same observation as :func:`make_filtered_env`;
    ``gymnasium.make_vec`` calls it."""
    from pkm_env.vector_env import PKMTrackVectorEnv

    return FilteredObservationVector(PKMTrackVectorEnv(num_envs=num_envs, **kwargs), filter)


# As for the *Error-v1 ids (pkm_env.wrappers): gymnasium.make reads the entry point's render
# modes, so render_mode="human" is honoured as for PKMTrack-v1.
make_filtered_env.metadata = {"render_modes": ["rgb_array"]}
