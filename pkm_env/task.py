"""The tracking task: the noisy machine, its reference and its score, for ``n`` copies.

:class:`TaskConfig` validates the constructor arguments shared by the single and the vector
environment; :class:`TrackingTask` holds the state of ``n`` independent copies and advances
them with the one compiled step kernel (:func:`pkm_env.kernels_task.task_step`), so a copy of the
vector environment computes bit for bit what a single environment computes.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from gymnasium import spaces
from numba import typed

from pkm_env import DEFAULT_ERROR_SCALE, knobs, validation
from pkm_env import kernels_task as kt
from pkm_env.kernels_machine import LANES, in_workspace_one
from pkm_env.nominal import NominalModel
from pkm_env.params import N_DRIVES, POSE_DIM, STATE_DIM, RobotParams
from pkm_env.render import render_frame
from pkm_env.robot import PKMRobot
from pkm_env.trajectories import paper_reference, random_reference, validate_reference

__all__ = ["TaskConfig", "TrackingTask", "TaskAttributes", "TERMINATIONS", "RESET_OPTIONS",
           "DEFAULT_ERROR_SCALE", "observation_bounds", "observation_limits", "check_observation",
           "round_up_float32", "copy_generator", "MEASUREMENT_LIMIT"]

#: Reasons an episode can end early, as reported in ``info["termination"]``.
TERMINATIONS = ("workspace", "singularity", "tracking_error")
_REASONS = np.array(("",) + TERMINATIONS, dtype=object)

#: Longest built-in reference the task will allocate (a tiny Ts would exhaust memory).
MAX_REFERENCE_SAMPLES = 10_000_000

#: Most RK4 steps per period (beyond this a step takes seconds: surely a mistake).
MAX_SUBSTEPS = 10_000

_NO_NOISE = np.zeros((1, STATE_DIM + POSE_DIM))

#: Largest measured pose [m, m, rad] a configuration may produce: ``TaskConfig`` refuses noise
#: bounds (``r``, ``rho``, ``noise_scale``, ``outlier_size``) that would let
#: ``observation_space`` reach beyond it, and a policy may refuse an observation beyond it
#: (:func:`observation_limits`).  A measurement 100 m off on a 1 m machine says nothing; far
#: beyond, float32 observations overflow to infinity (``noise_scale=1e300``).
MEASUREMENT_LIMIT = 100.0

#: ``reset(options=...)`` keys of both environments (the vector one adds ``reset_mask``),
#: validated in one place: :meth:`TrackingTask.check_reset`.
RESET_OPTIONS = ("reference", "initial_offset")


@dataclass
class TaskConfig:
    """Validated constructor arguments shared by the single and the vector environment.

    The fields after ``substeps`` are the robustness knobs (:mod:`pkm_env.knobs`, units in
    ``PKMTrackEnv``'s docstring): they change the simulated machine and measurement only.
    The last, ``declare_delay``, is no knob: it writes ``delay`` into the nominal model.
    """

    reference: str | np.ndarray = "paper"
    preview: int = 10
    Ts: float = 0.01
    rho: float | np.ndarray = 1e-6
    r: float | np.ndarray = 1e-3
    robot_params: RobotParams = field(default_factory=RobotParams)
    mass_mismatch: float = 1.0
    initial_offset: float | np.ndarray = (2e-3, 2e-3, 5e-3)
    max_tracking_error: float | np.ndarray = (0.03, 0.03, 0.15)
    error_scale: float | np.ndarray = DEFAULT_ERROR_SCALE
    action_cost: float = 0.1
    substeps: int = 1
    friction_mismatch: float = 1.0
    payload_mass: float = 0.0
    payload_inertia: float = 0.0
    payload_time: float = 3.5
    wrench: float | np.ndarray = 0.0
    wrench_profile: str = "step"
    wrench_time: float = 1.0
    wrench_bandwidth: float = 2.0
    noise_scale: float = 1.0
    outlier_probability: float = 0.0
    outlier_size: float = 10.0
    speed: float = 1.0
    delay: int = 0
    declare_delay: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.robot_params, RobotParams):
            raise ValueError(
                f"robot_params must be a RobotParams, got {type(self.robot_params).__name__}"
            )
        self.Ts = validation.period(self.Ts)
        self.preview = validation.positive_int(self.preview, "preview")
        self.substeps = validation.positive_int(self.substeps, "substeps", MAX_SUBSTEPS)
        self.rho = _frozen(validation.bound(self.rho, STATE_DIM, "rho"))
        self.r = _frozen(validation.bound(self.r, POSE_DIM, "r"))
        self.initial_offset = _frozen(
            validation.bound(self.initial_offset, POSE_DIM, "initial_offset")
        )
        self.max_tracking_error = _frozen(
            validation.bound(self.max_tracking_error, POSE_DIM, "max_tracking_error")
        )
        self.error_scale = _frozen(validation.bound(self.error_scale, POSE_DIM, "error_scale"))
        if np.any(self.max_tracking_error <= 0):
            raise ValueError(f"max_tracking_error must be positive, got {self.max_tracking_error}")
        if np.any(self.error_scale <= 0):
            raise ValueError(f"error_scale must be positive, got {self.error_scale}")
        self.action_cost = validation.non_negative(self.action_cost, "action_cost")
        self.mass_mismatch = validation.positive(self.mass_mismatch, "mass_mismatch")
        knobs.check(self)
        reach = float(_pose_bound(self).max())
        if not reach <= MEASUREMENT_LIMIT:
            raise ValueError(
                f"noise_scale = {self.noise_scale:g}, outlier_size = {self.outlier_size:g} "
                f"(with r and rho) let measured poses reach {reach:.3g} m or rad, beyond "
                f"MEASUREMENT_LIMIT = {MEASUREMENT_LIMIT:g}")
        if isinstance(self.reference, str):
            if self.reference not in ("paper", "random"):
                raise ValueError(
                    f"reference must be 'paper', 'random' or an array, got {self.reference!r}"
                )
            samples = self.episode_steps + 1
            if samples > MAX_REFERENCE_SAMPLES:
                raise ValueError(f"Ts = {self.Ts} s and speed = {self.speed} give {samples} "
                                 f"reference samples, more than {MAX_REFERENCE_SAMPLES}")
            if samples < self.preview + 2:
                raise ValueError(
                    f"preview = {self.preview} needs preview + 2 reference samples; the "
                    f"{self.reference!r} reference at Ts = {self.Ts} s and speed = "
                    f"{self.speed} has {samples}"
                )
        else:
            self.reference = validate_reference(
                PKMRobot(self.robot_params), self.reference, self.preview
            )

    @property
    def episode_steps(self) -> int:
        """Steps of an episode that is not terminated: the configured reference's samples
        minus one (a built-in reference lasts 7 s of path, ``7 / speed`` s of time)."""
        if isinstance(self.reference, str):
            # Both built-in references last 7 s (PaperReference, RandomReference), sampled
            # as paper_reference samples them.
            return int(round(7.0 / knobs.reference_period(self)))
        return self.reference.shape[0] - 1


def copy_generator(rng: np.random.Generator) -> np.random.Generator:
    """An independent generator in the same state as ``rng`` (to validate a reset on)."""
    bit = type(rng.bit_generator)()
    bit.state = rng.bit_generator.state
    return np.random.Generator(bit)


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def observation_bounds(config: TaskConfig) -> np.ndarray:
    """Upper bounds of the observation (lower = minus this), float32 (3 (1 + H) + 4,).

    * Measured pose: an assemblable pose has every platform joint within ``l1 + l2`` of its
      drive at ``(±a, ±a)`` and the TCP within ``sqrt(2) b`` of each joint, so
      ``|x|, |y| <= l1 + l2 + sqrt(2) b - a``; ``|phi|`` is at most ``workspace_max_rotation``
      before the step that ends an episode, and one period adds less than ``pi / 2``; plus
      the process noise of that step and the measurement noise (the simulated bounds,
      ``noise_scale`` times the nominal ones, plus an outlier's offset when outliers are on;
      a delayed pose is an earlier measurement, inside the same bound).  Never below the
      frame half-size ``a`` (x, y) and ``pi`` (phi), the bounds of version 0.
    * Reference preview: every reference lies in the usable workspace, inside ``(a, a, pi)``.
    * Previous action: [-1, 1].
    """
    pose = _pose_bound(config)
    preview = _preview_bound(config.robot_params)
    return round_up_float32(
        np.concatenate([pose, np.tile(preview, config.preview), np.ones(N_DRIVES)]))


def _pose_bound(config: TaskConfig) -> np.ndarray:
    """The measured pose's bound of :func:`observation_bounds`, float64 (3,)."""
    p = config.robot_params
    reach = p.proximal_length + p.distal_length + math.sqrt(2.0) * p.platform_half_size
    noise = config.noise_scale * (config.rho[:POSE_DIM] + config.r)
    if config.outlier_probability > 0:
        noise = noise + config.outlier_size * config.r
    return np.array([
        max(p.frame_half_size, reach - p.frame_half_size + noise[0]),
        max(p.frame_half_size, reach - p.frame_half_size + noise[1]),
        max(math.pi, p.workspace_max_rotation + math.pi / 2 + noise[2]),
    ])


def _preview_bound(params: RobotParams) -> np.ndarray:
    """Every reference lies in the usable workspace, inside ``(a, a, pi)``."""
    return np.array([params.frame_half_size, params.frame_half_size, math.pi])


def observation_limits(nominal: NominalModel) -> np.ndarray:
    """Bounds (float64 (obs_dim,), lower = minus this) of every observation of every
    configuration whose nominal model is ``nominal``, whatever its knobs: the measured pose
    within :data:`MEASUREMENT_LIMIT`, preview and previous action as
    :func:`observation_bounds` gives them (what a policy may refuse beyond)."""
    pose = np.full(POSE_DIM, MEASUREMENT_LIMIT)
    preview = np.tile(_preview_bound(nominal.robot_params), nominal.preview)
    high = round_up_float32(np.concatenate([pose, preview, np.ones(N_DRIVES)]))
    return high.astype(np.float64)


def check_observation(nominal: NominalModel, batch: np.ndarray, high: np.ndarray) -> None:
    """``ValueError`` naming the part unless every row of the finite ``batch`` (n, obs_dim)
    lies within ``high`` = :func:`observation_limits` ``(nominal)`` (a few µs: what a
    stateful policy checks before any of its estimators changes)."""
    if (np.abs(batch) <= high).all():
        return
    s = nominal.slices
    where = {"measured_pose": f"beyond ±MEASUREMENT_LIMIT = {MEASUREMENT_LIMIT:g} m or rad",
             "reference_preview": "beyond the workspace's bounds (a, a, pi)",
             "previous_action": "outside [-1, 1]"}
    for name, why in where.items():
        beyond = ~(np.abs(batch[:, s[name]]) <= high[s[name]])
        if beyond.any():
            row = int(np.argmax(beyond.any(axis=1)))
            raise ValueError(f"observation: {name.replace('_', ' ')} {why} (row {row}: "
                             f"{batch[row, s[name]]}); no PKMTrack observation is")


def round_up_float32(high) -> np.ndarray:
    """``high`` (float64) rounded up to float32, so that a float32 value below the float64
    bound stays inside the float32 one."""
    high = np.asarray(high, dtype=np.float64)
    high32 = high.astype(np.float32)
    low_side = high32.astype(np.float64) < high
    high32[low_side] = np.nextafter(high32[low_side], np.float32(np.inf))
    return high32


class TaskAttributes:
    """What a ``PKMTrack`` environment, single or vector, tells about its task (read-only;
    never the state): the attributes both read from their :class:`TrackingTask`
    ``self._task``."""

    _task: TrackingTask

    @property
    def episode_steps(self) -> int:
        """Steps of a complete episode: the configured reference's (700 by default,
        ``round(7 / (Ts speed))`` for a built-in reference), where the episode truncates.
        The registrations add no ``TimeLimit``; ``spec.max_episode_steps`` is ``None``."""
        return self._task.config.episode_steps

    @property
    def nominal_model(self):
        """The nominal model (parameters, Ts, rho, r, preview), shared by every copy — never
        the state."""
        return self._task.nominal

    @property
    def error_scale(self) -> np.ndarray:
        """Per-axis scale of the reward's tracking error, (3,) [m, m, rad]."""
        return self._task.config.error_scale

    @property
    def max_tracking_error(self) -> np.ndarray:
        """Per-axis true error beyond which an episode terminates, (3,) [m, m, rad]: the
        largest error a step of an episode that goes on can have."""
        return self._task.config.max_tracking_error


class TrackingTask:
    """The noisy machine and the tracking task for ``n`` independent copies (batched).

    The single environment is ``n = 1``; the native vector environment steps all copies in
    one kernel call, split between ``threads`` threads when more than one block of lanes
    (:data:`~pkm_env.kernels_machine.LANES` copies) steps.  Randomness is never drawn here
    from a private generator: ``reset`` takes the generator of the copy, ``step`` the list
    of all copies' generators, so the owner decides seeding.
    """

    def __init__(self, config: TaskConfig, n: int, threads: int = 1) -> None:
        self.config = config
        self.n = n
        self.threads = threads  # for steps of more copies than a block of lanes
        self.nominal = NominalModel(
            config.robot_params, float(config.Ts), config.rho.copy(), config.r.copy(),
            config.preview, config.delay if config.declare_delay else 0,
        )
        self.plant = PKMRobot(knobs.plant_params(config))
        self._consts = self.plant.kernel_constants
        self._period = knobs.reference_period(config)  # of the built-in references [s]
        self._paper = (paper_reference(self._period) if isinstance(config.reference, str)
                       else None)
        if self._paper is not None:
            self._paper.setflags(write=False)
        self._stored: list = [None] * n  # the read-only reference each copy holds in refs
        # The kernel takes packed arrays (few arguments: each costs dispatch time); the named
        # attributes are views into them.
        random_wrench = knobs.wrench_mode(config) == kt.WRENCH_RANDOM
        self._fstate = np.zeros((n, kt.F_COLUMNS if random_wrench else kt.F_BASE_COLUMNS))
        self._istate = np.zeros((n, kt.I_COLUMNS), dtype=np.int64)
        self.state = self._fstate[:, kt.F_STATE : kt.F_STATE + STATE_DIM]
        self.meas_noise = self._fstate[:, kt.F_NOISE : kt.F_NOISE + POSE_DIM]
        self.prev_action = self._fstate[:, kt.F_ACTION : kt.F_ACTION + N_DRIVES]
        self.t = self._istate[:, kt.I_T]
        self.length = self._istate[:, kt.I_LENGTH]
        self.clip_count = self._istate[:, kt.I_CLIPS]
        self.refs = np.zeros((n, 0, POSE_DIM))
        packed = np.zeros(kt.P_COLUMNS)  # the task vector of the kernels (layout kt.P_*)
        packed[kt.P_TS] = config.Ts
        packed[kt.P_ACTION_COST] = config.action_cost
        packed[kt.P_MAX_ERROR : kt.P_MAX_ERROR + POSE_DIM] = config.max_tracking_error
        packed[kt.P_ERROR_SCALE : kt.P_ERROR_SCALE + POSE_DIM] = config.error_scale
        knobs.pack(config, packed)  # the simulated noise bounds, payload and wrench
        packed.setflags(write=False)
        self._sim_r = packed[kt.P_R : kt.P_R + POSE_DIM].copy()  # simulated bound of n_t
        self.knobs = knobs.KnobState(config, n)
        self._packed = packed
        high = observation_bounds(config)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (N_DRIVES,), dtype=np.float32)
        self._all = np.arange(n, dtype=np.int64)
        self._out = np.zeros((n, kt.O_COLUMNS))  # per-step outputs, reused
        self._rngs = None
        self._rng_refs: list = []
        self._pool: ThreadPoolExecutor | None = None

    def __getstate__(self) -> dict:
        # A numba typed list cannot be pickled; it is a cache, rebuilt on the next step.  So
        # are the threads.
        state = self.__dict__.copy()
        state["_rngs"], state["_rng_refs"], state["_pool"] = None, [], None
        return state

    @property
    def ended(self) -> np.ndarray:
        """Copies whose episode has ended (terminated or reference over) since their reset."""
        return self._istate[:, kt.I_ENDED] != 0

    # -------------------------------------------------------------- episodes
    def _reference(self, rng: np.random.Generator, choice) -> np.ndarray:
        if choice is self.config.reference and not isinstance(choice, str):
            return choice  # validated (and frozen) once, by TaskConfig
        if isinstance(choice, str):
            if choice == "paper":
                return self._paper if self._paper is not None else paper_reference(
                    self._period
                )
            if choice == "random":
                return random_reference(rng, self._period)
            raise ValueError(f"reference must be 'paper', 'random' or an array, got {choice!r}")
        if self.config.speed != 1.0:
            raise ValueError("options['reference']: " + knobs.array_speed_error(
                self.config.speed))
        return validate_reference(self.plant, choice, self.config.preview)

    def check_reset(self, rng: np.random.Generator, options) -> tuple:
        """Validate reset ``options``; returns what :meth:`apply_reset` needs.

        Draws the random reference and offset from ``rng`` (as a reset does), so call it on
        the generator of the copy, once per reset, and apply the result.
        """
        options = validation.options(options, RESET_OPTIONS)
        if "initial_offset" in options:
            offset = validation.fixed_array(options["initial_offset"], "initial_offset",
                                            (POSE_DIM,))
        else:
            offset = None
        ref = self._reference(rng, options.get("reference", self.config.reference))
        if offset is None:
            offset = rng.uniform(-1.0, 1.0, POSE_DIM) * self.config.initial_offset
        pose = ref[0] + offset
        if not in_workspace_one(self._consts, pose[0], pose[1], pose[2]):
            raise ValueError(
                f"initial_offset: the initial pose {pose} lies outside the usable workspace"
            )
        return ref, pose

    def reset(self, i: int, rng: np.random.Generator, options: dict | None) -> None:
        """Start a new episode in copy ``i``."""
        ref, pose = self.check_reset(rng, options)
        self.apply_reset(i, rng, ref, pose)

    def apply_reset(self, i: int, rng: np.random.Generator, ref: np.ndarray, pose) -> None:
        self._store_reference(i, ref)
        self.state[i, :POSE_DIM] = pose
        self.state[i, POSE_DIM:] = 0.0
        self.meas_noise[i] = rng.uniform(-1.0, 1.0, POSE_DIM) * self._sim_r
        self.prev_action[i] = 0.0
        self.t[i] = 0
        self.clip_count[i] = 0
        self._istate[i, kt.I_ENDED] = 0
        if self.knobs.active:
            self.knobs.after_reset(i, rng, self._fstate)

    def autoreset(self, idx: np.ndarray, rngs, typed_rngs=None) -> None:
        """Reset the copies ``idx`` (int64 array) without options, as :meth:`reset` does.

        ``rngs`` is the list of all copies' generators, ``typed_rngs`` optionally the same as a
        ``numba.typed.List``.

        With a fixed reference (``"paper"`` or an array, already stored in every copy since
        its first reset) the whole batch is reset in one compiled call
        (:func:`pkm_env.kernels_task.task_reset`, the same draws in the same order); a random
        reference is drawn in Python per copy.
        """
        ref = self._paper if self._paper is not None else self.config.reference
        if isinstance(ref, str) or any(self._stored[i] is not ref for i in idx):
            for i in idx:
                self.reset(int(i), rngs[int(i)], None)
            return
        bad = kt.task_reset(self._consts, self._packed, self.config.initial_offset, idx,
                                 self.generators(rngs if typed_rngs is None else typed_rngs),
                                 ref[0], self._fstate, self._istate)
        if bad >= 0:
            raise ValueError(
                f"initial_offset: the initial pose of copy {idx[bad]} lies outside the usable "
                "workspace"
            )
        if self.knobs.active:
            for i in idx:
                self.knobs.after_reset(int(i), rngs[int(i)], self._fstate)

    def _store_reference(self, i: int, ref: np.ndarray) -> None:
        if self._stored[i] is ref:
            return  # the same read-only array (the paper reference, a configured array)
        # Pad with the final pose so the preview past the end shows the machine at rest.
        need = ref.shape[0] + self.config.preview + 1
        if self.refs.shape[1] < need:
            grown = np.zeros((self.n, need, POSE_DIM))
            grown[:, : self.refs.shape[1]] = self.refs
            if self.refs.shape[1]:
                grown[:, self.refs.shape[1] :] = self.refs[:, -1:]
            self.refs = grown
        self.refs[i, : ref.shape[0]] = ref
        self.refs[i, ref.shape[0] :] = ref[-1]
        self.length[i] = ref.shape[0]
        self._stored[i] = ref if not ref.flags.writeable else None

    # -------------------------------------------------------------- observation
    def observe(self, idx=None) -> np.ndarray:
        """Observations (k, obs_dim) float32 of the copies ``idx`` (default: all)."""
        idx = self._all if idx is None else np.ascontiguousarray(idx, dtype=np.int64)
        out = np.empty((len(idx), self.nominal.obs_dim), dtype=np.float32)
        kt.task_observe(idx, self._fstate, self._istate, self.refs, self.config.preview,
                             out)
        if self.knobs.delay:
            self.knobs.observe(idx, self._fstate, self._istate, out)
        return out

    def shown_outlier(self, idx=None) -> np.ndarray:
        """Whether the measured pose each copy ``idx`` (default all) observes is an outlier
        (always False with ``outlier_probability = 0``)."""
        return self.knobs.shown_outlier(self._all if idx is None else idx, self._istate)

    def render(self, i: int) -> np.ndarray:
        """RGB frame of copy ``i`` (:func:`pkm_env.render.render_frame`): the machine, the
        current reference point and the path, beside the zoom on the platform with the time
        and the current error.  It reads the state only: rendering never changes an episode."""
        return render_frame(self.plant, self.state[i, :POSE_DIM], self.refs[i, self.t[i]],
                            self.refs[i, : self.length[i]], time=float(self.t[i] * self.config.Ts))

    # -------------------------------------------------------------- dynamics
    def check_action(self, action, shape) -> np.ndarray:
        """``action`` as a finite float64 array of ``shape`` (a ``ValueError`` otherwise)."""
        if type(action) is np.ndarray and action.shape == shape and action.dtype.kind == "f":
            act = action.astype(np.float64)  # the fast path of every policy
            if not np.isfinite(act).all():
                raise ValueError(f"action must be finite, got {action}")
            return act
        return validation.fixed_array(action, "action", shape)

    def generators(self, rngs) -> typed.List:
        """The copies' generators as a ``numba.typed.List`` (a typed list is used as is).

        Passing one ``Generator`` to compiled code costs ~8 µs of unboxing per call; a typed
        list is unboxed once.  The kernel draws from the same generator objects, so the
        numbers are those ``rng.uniform`` would give.  For a plain sequence the list is cached
        and rebuilt when a generator is replaced.
        """
        if isinstance(rngs, typed.List):
            return rngs
        if self._rngs is None or len(rngs) != len(self._rng_refs) or any(
            a is not b for a, b in zip(rngs, self._rng_refs, strict=True)
        ):
            self._rngs = typed.List(rngs)
            self._rng_refs = list(rngs)
        return self._rngs

    def step(self, action: np.ndarray, rngs, idx: np.ndarray) -> np.ndarray:
        """Advance the copies ``idx`` (int64 array, k) by one period under ``action`` (k, 4).

        ``rngs`` holds the generators of *all* copies (a list or a ``numba.typed.List``).
        Returns the observations (k, obs_dim) float32.  :attr:`last` holds the per-step
        outputs (k, ...) until the next step, columns ``kernels_task.O_*``: reward, termination
        code, clipped, truncated, torque, tracking error.  Raises ``RuntimeError``, changing
        nothing, if an episode has ended.
        """
        obs = np.empty((len(idx), self.nominal.obs_dim), dtype=np.float32)
        if len(idx) == 1 and not isinstance(rngs, typed.List):
            # One copy (the single env): drawing in Python (the same numbers) avoids a typed
            # list, whose numba code compiles at first use in every process.
            n = idx[0]
            istate = self._istate
            if istate[n, kt.I_ENDED] or istate[n, kt.I_T] >= istate[
                    n, kt.I_LENGTH] - 1:
                status = kt.task_step_drawn(  # refuses, naming why
                    self._consts, self._packed, self.config.substeps, idx, _NO_NOISE, action,
                    self._fstate, istate, self.refs, self._out, obs)
            else:
                noise = rngs[n].uniform(-1.0, 1.0, (1, STATE_DIM + POSE_DIM))
                status = kt.task_step_drawn(
                    self._consts, self._packed, self.config.substeps, idx, noise, action,
                    self._fstate, istate, self.refs, self._out, obs)
        elif self.threads > 1 and len(idx) > LANES:
            status = self._step_threads(action, self.generators(rngs), idx, obs)
        else:
            status = kt.task_step(
                self._consts, self._packed, self.config.substeps, idx, self.generators(rngs),
                action, self._fstate, self._istate, self.refs, self._out, obs,
            )
        if status == kt.EPISODE_ENDED:
            raise RuntimeError(
                "the episode has ended (terminated or reference over): call reset() before "
                "step()"
            )
        if status == kt.REFERENCE_OVER:
            raise RuntimeError("the reference has ended: call reset() before step()")
        if self.knobs.measures:
            self.knobs.after_step(idx, rngs, self._fstate, self._istate, obs)
        self.last = self._out[: len(idx)]
        return obs

    def _step_threads(self, action, rngs, idx, obs) -> int:
        """:meth:`step` split between ``threads`` threads, whole blocks of lanes each.

        The noise is drawn first, in this thread (a generator is never shared); then every
        thread steps its own copies with the kernel of one thread, which releases the GIL.
        Python threads sleep while idle, where the spinning workers of an OpenMP ``prange``
        took the CPU from the caller (2 threads were 15x slower on a loaded machine)."""
        k = len(idx)
        noise = np.empty((k, STATE_DIM + POSE_DIM))
        status = kt.task_draw(idx, self._istate, rngs, noise)
        if status != kt.STEP_DONE:
            return status
        blocks = -(-k // LANES)
        cuts = [min(k, LANES * (blocks * p // self.threads)) for p in range(self.threads + 1)]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="pkm-step")

        def part(a: int, b: int) -> int:
            return kt.task_step_drawn(
                self._consts, self._packed, self.config.substeps, idx[a:b], noise[a:b],
                action[a:b], self._fstate, self._istate, self.refs, self._out[a:b], obs[a:b])

        others = [self._pool.submit(part, a, b)
                  for a, b in zip(cuts[1:-1], cuts[2:], strict=True) if a < b]
        part(cuts[0], cuts[1])
        for future in others:
            future.result()
        return kt.STEP_DONE

    def close(self) -> None:
        """Stop the threads of :meth:`step` (started at the first threaded step)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    @staticmethod
    def reasons(code: np.ndarray) -> np.ndarray:
        """``info["termination"]`` strings ("" while running) for termination codes."""
        return _REASONS[code]
