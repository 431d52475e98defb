"""Policies with stable-baselines3's ``predict`` signature, built from the observation alone.

Every policy here maps an observation of ``PKMTrack-v0`` (measured pose, reference preview,
previous action) to a normalised action, keeps whatever internal estimate it needs, and
resets it when ``episode_start`` says a new episode began::

    action, state = policy.predict(observation, state=None, episode_start=None,
                                   deterministic=True)

Observations may be one vector ``(obs_dim,)`` or a batch ``(n_envs, obs_dim)`` (as
stable-baselines3's ``evaluate_policy`` passes); each row keeps its own estimator.  A row
seen for the first time starts a new episode, so a plain loop that never passes
``episode_start`` works for one episode; pass ``episode_start`` (or call :meth:`reset`)
between episodes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from controllers.kalman import TUNED_PROCESS_SCALE, KalmanFilter
from controllers.model_error import SoundSetFilter, model_error_bound
from controllers.mpc import MPCStep, MPCWeights, SquareRootMPC
from controllers.set_filter import UniformSetFilter
from pkm_env.env import NominalModel
from pkm_env.lsu import OUTPUT_MATRIX, discretize
from pkm_env.robot import N_DRIVES, PKMRobot

__all__ = ["BasePolicy", "MPCPolicy", "MPCDiagnostics", "FILTERS", "nominal_model_of",
           "prior_box"]

#: State estimators of ``MPCPolicy``: the paper's set filter, the set filter with rho widened
#: by the model-error bound (``controllers.model_error``), the Kalman filter with the textbook
#: ``Q = diag(rho^2 / 3)`` and with ``Q`` inflated by ``controllers.kalman.TUNED_PROCESS_SCALE``.
FILTERS = ("set", "sound", "kalman", "kalman-tuned")


def prior_box(y, r, velocity_bound) -> tuple[np.ndarray, np.ndarray]:
    """Prior state box of the filters (eq. 14): pose ``y ± r``, velocity ``± velocity_bound``.

    The first measurement proves the pose lies within ``y ± r``; the velocity bound is the
    policy's assumption about how fast the machine may move when it takes over.
    """
    y = np.asarray(y, dtype=float)
    half = np.concatenate([np.asarray(r, dtype=float), velocity_bound])
    center = np.concatenate([y, np.zeros(3)])
    return center - half, center + half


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
        self.model = model
        self._rows: dict[int, object] = {}

    @classmethod
    def from_env(cls, env, **kwargs):
        """Build from a ``PKMTrack`` environment's nominal model (never its state)."""
        return cls(nominal_model_of(env), **kwargs)

    def reset(self) -> None:
        """Forget every episode in progress."""
        self._rows.clear()

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(observation, dtype=float)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        if batch.ndim != 2 or batch.shape[1] != self.model.obs_dim:
            raise ValueError(
                f"observation must have shape ({self.model.obs_dim},) or (n, "
                f"{self.model.obs_dim}), got {obs.shape}"
            )
        if not np.all(np.isfinite(batch)):
            raise ValueError("observation must be finite")
        starts = (
            np.zeros(len(batch), dtype=bool)
            if episode_start is None
            else np.broadcast_to(np.asarray(episode_start, dtype=bool), (len(batch),))
        )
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


@dataclass
class _MPCRow:
    estimator: object
    x_prev: np.ndarray
    model: tuple[np.ndarray, np.ndarray] | None = None  # (A, B) used for the next time update
    first: bool = True
    diagnostics: MPCDiagnostics | None = field(default=None)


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
    algorithm : ``"positional"`` (eq. 20, 26) or ``"incremental"`` (eq. 21–25, 27).
    estimate : ``"point"`` or ``"set"``.
    selection : point-selection strategy for ``estimate="set"`` (default ``"vertices"``, the
        paper's "properly selected points"; ``"optimal"`` is the exact BVLS minimiser).
    N : prediction horizon (at most the observation's preview length).
    weights : ``MPCWeights`` (default: the paper's ``Q_yw = I``, ``Q_u = 1e-2 I``,
        ``Q_du = 2.5e-5 I``).
    filter : one of :data:`FILTERS`: ``"set"`` (the paper's uniform filter, eq. 15–17),
        ``"sound"`` (``SoundSetFilter``: the box of the set filter with ``rho`` widened by
        ``model_error_bound(model)``, so that it holds the true state of the nonlinear
        machine, and the paper filter's centre clipped into it as the point), ``"kalman"``
        (Gaussian, ``Q = diag(rho^2/3)``) or ``"kalman-tuned"`` (``Q`` inflated per block by
        ``TUNED_PROCESS_SCALE``, chosen by ``experiments/kalman_tuning.py``).
    initial_velocity_bound : half-width of the prior velocity box [m/s, m/s, rad/s]; the
        prior pose box is the first measurement ``± r`` (what that measurement proves).
    seed : seed of the generator used by ``random:m`` selection.
    """

    def __init__(
        self,
        model: NominalModel,
        algorithm: str = "positional",
        estimate: str = "point",
        selection: str | None = None,
        N: int = 10,
        weights: MPCWeights | None = None,
        filter: str = "set",
        initial_velocity_bound: float | np.ndarray = 1e-3,
        seed: int = 0,
    ) -> None:
        super().__init__(model)
        if algorithm not in ("positional", "incremental"):
            raise ValueError(f"algorithm must be 'positional' or 'incremental', got {algorithm!r}")
        if estimate not in ("point", "set"):
            raise ValueError(f"estimate must be 'point' or 'set', got {estimate!r}")
        if filter not in FILTERS:
            raise ValueError(f"filter must be one of {FILTERS}, got {filter!r}")
        if int(N) != N or not 1 <= N <= model.preview:
            raise ValueError(f"N must be an integer in [1, preview={model.preview}], got {N}")
        if estimate == "point":
            if selection not in (None, "center"):
                raise ValueError("selection applies to estimate='set' only")
            selection = "center"
        elif selection is None:
            selection = "vertices"
        if filter == "sound" and estimate == "set":
            raise ValueError(
                "filter='sound' takes estimate='point': the sound box's velocity intervals "
                "carry no information (docs/model.md, section 10), so a point chosen in it by "
                "cost is a wishful estimate (episodes fail)"
            )
        if filter.startswith("kalman") and estimate == "set":
            raise ValueError("the Kalman filter gives a point estimate; use estimate='point'")
        self.algorithm, self.estimate, self.selection, self.filter = (
            algorithm, estimate, selection, filter
        )
        self.N = int(N)
        self.weights = MPCWeights.paper() if weights is None else weights
        self.mpc = SquareRootMPC(self.N, self.weights, algorithm)
        self.robot = PKMRobot(model.robot_params)
        self.velocity_bound = np.broadcast_to(
            np.asarray(initial_velocity_bound, dtype=float), (3,)
        ).copy()
        if not np.all(np.isfinite(self.velocity_bound)) or np.any(self.velocity_bound < 0):
            raise ValueError("initial_velocity_bound must be finite and non-negative")
        self.rng = np.random.default_rng(seed)
        self._seed = seed
        # Validate the strategy name now rather than at the first step.
        self.mpc.setup(
            np.eye(6), np.zeros((6, 4)), OUTPUT_MATRIX, np.zeros((self.N, 3)),
            y=np.zeros(3), x_prev=np.zeros(6), u_prev=np.zeros(4),
        ).select(np.zeros(6), np.zeros(6), self.selection, self.rng)

    @property
    def name(self) -> str:
        est = {"set": self.estimate, "sound": f"sound-{self.estimate}"}.get(
            self.filter, self.filter)
        sel = f"/{self.selection}" if self.estimate == "set" else ""
        return f"mpc-{self.algorithm}-{est}{sel}"

    def reset(self) -> None:
        super().reset()
        self.rng = np.random.default_rng(self._seed)

    def diagnostics(self, row: int = 0) -> MPCDiagnostics | None:
        """Diagnostics of the last step of observation row ``row``."""
        entry = self._rows.get(row)
        return None if entry is None else entry.diagnostics

    def _new_row(self, obs: np.ndarray) -> _MPCRow:
        y, _, _ = self.model.split(obs)
        lower, upper = prior_box(y, self.model.r, self.velocity_bound)
        if self.filter == "set":
            estimator = UniformSetFilter(
                self.model.rho, self.model.r, lower, upper,
                velocity_recovery=1.0 / self.model.Ts,
            )
        elif self.filter == "sound":
            estimator = SoundSetFilter(
                self.model.rho, self.model.r, lower, upper, model_error_bound(self.model),
                velocity_recovery=1.0 / self.model.Ts,
            )
        else:
            estimator = KalmanFilter.from_box(
                self.model.rho, self.model.r, lower, upper,
                process_scale=TUNED_PROCESS_SCALE if self.filter == "kalman-tuned" else (1, 1),
            )
        return _MPCRow(estimator=estimator, x_prev=0.5 * (lower + upper))

    def _act(self, row: _MPCRow, obs: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        y, preview, prev_action = self.model.split(obs)
        limit = self.model.torque_limit
        u_prev = prev_action * limit
        est = row.estimator
        if not row.first:
            est.time_update(row.model[0], row.model[1], u_prev)
            est.data_update(y)
        center = est.center
        A, B = discretize(self.robot, center, self.model.Ts)
        step = self.mpc.setup(
            A, B, OUTPUT_MATRIX, preview[: self.N], y=y, x_prev=row.x_prev, u_prev=u_prev
        )
        if self.estimate == "point":
            point, cost = center, float(step.cost(center))
        else:
            point, cost = step.select(est.lower, est.upper, self.selection, self.rng)
        torque = step.control(point)
        action = np.clip(torque / limit, -1.0, 1.0)
        row.model = (A, B)
        row.x_prev = np.asarray(point, dtype=float)
        row.first = False
        row.diagnostics = MPCDiagnostics(
            point=row.x_prev, cost=float(cost), lower=est.lower, upper=est.upper,
            torque=torque, saturated=bool(np.any(np.abs(torque) > limit)),
            solve_time=time.perf_counter() - start,
            inconsistencies=getattr(est, "inconsistencies", 0),
            problem=step,
        )
        return action
