"""``PKMTrack-v0``: track a platform-pose reference on a noisy parallel robot."""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pkm_env.render import render_machine
from pkm_env.robot import N_DRIVES, POSE_DIM, STATE_DIM, PKMRobot, RobotParams, UnassemblableError
from pkm_env.trajectories import paper_reference, random_reference, validate_reference

__all__ = ["PKMTrackEnv", "NominalModel", "TrackingTask", "TERMINATIONS"]

#: Reasons an episode can end early, as reported in ``info["termination"]``.
TERMINATIONS = ("workspace", "singularity", "tracking_error")
_REASONS = np.array(("",) + TERMINATIONS, dtype=object)


@dataclass(frozen=True)
class NominalModel:
    """What a model-based policy may know about the task — never the state.

    Attributes
    ----------
    robot_params : the *nominal* machine (the simulated one may differ by ``mass_mismatch``).
    Ts : sample period [s].
    rho : (6,) process-noise bound [m, m, rad, m/s, m/s, rad/s] (paper eq. 7).
    r : (3,) measurement-noise bound [m, m, rad] (paper eq. 8).
    preview : number of future reference samples ``H`` in the observation.
    """

    robot_params: RobotParams
    Ts: float
    rho: np.ndarray
    r: np.ndarray
    preview: int

    @property
    def torque_limit(self) -> float:
        """Drive torque of a unit action [N·m]."""
        return self.robot_params.torque_limit

    @property
    def obs_dim(self) -> int:
        return POSE_DIM * (1 + self.preview) + N_DRIVES

    @property
    def slices(self) -> dict[str, slice]:
        """Named slices of the observation vector."""
        h = self.preview
        return {
            "measured_pose": slice(0, POSE_DIM),
            "reference_preview": slice(POSE_DIM, POSE_DIM * (1 + h)),
            "previous_action": slice(POSE_DIM * (1 + h), POSE_DIM * (1 + h) + N_DRIVES),
        }

    def split(self, observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(measured pose (..., 3), preview (..., H, 3), previous action (..., 4)) as float64."""
        obs = np.asarray(observation, dtype=float)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must have length {self.obs_dim}, got {obs.shape}")
        s = self.slices
        preview = obs[..., s["reference_preview"]].reshape(obs.shape[:-1] + (self.preview, 3))
        return obs[..., s["measured_pose"]], preview, obs[..., s["previous_action"]]

    def robot(self) -> PKMRobot:
        return PKMRobot(self.robot_params)


@dataclass
class TaskConfig:
    """Validated constructor arguments shared by the single and the vector environment."""

    reference: str | np.ndarray = "paper"
    preview: int = 10
    Ts: float = 0.01
    rho: float | np.ndarray = 1e-6
    r: float | np.ndarray = 1e-3
    robot_params: RobotParams = field(default_factory=RobotParams)
    mass_mismatch: float = 1.0
    initial_offset: float | np.ndarray = (2e-3, 2e-3, 5e-3)
    max_tracking_error: float | np.ndarray = (0.03, 0.03, 0.15)
    error_scale: float | np.ndarray = (5e-3, 5e-3, 1e-2)
    action_cost: float = 0.1
    substeps: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.robot_params, RobotParams):
            raise ValueError("robot_params must be a RobotParams")
        if not np.isfinite(self.Ts) or self.Ts <= 0:
            raise ValueError(f"Ts must be a positive finite number, got {self.Ts}")
        if int(self.preview) != self.preview or self.preview < 1:
            raise ValueError(f"preview must be a positive integer, got {self.preview}")
        self.preview = int(self.preview)
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps}")
        self.rho = _bound(self.rho, STATE_DIM, "rho")
        self.r = _bound(self.r, POSE_DIM, "r")
        self.initial_offset = _bound(self.initial_offset, POSE_DIM, "initial_offset")
        self.max_tracking_error = _bound(self.max_tracking_error, POSE_DIM, "max_tracking_error")
        self.error_scale = _bound(self.error_scale, POSE_DIM, "error_scale")
        if np.any(self.max_tracking_error <= 0) or np.any(self.error_scale <= 0):
            raise ValueError("max_tracking_error and error_scale must be positive")
        if not np.isfinite(self.action_cost) or self.action_cost < 0:
            raise ValueError(f"action_cost must be non-negative, got {self.action_cost}")
        if not np.isfinite(self.mass_mismatch) or self.mass_mismatch <= 0:
            raise ValueError(f"mass_mismatch must be positive, got {self.mass_mismatch}")
        if isinstance(self.reference, str):
            if self.reference not in ("paper", "random"):
                raise ValueError(
                    f"reference must be 'paper', 'random' or an array, got {self.reference!r}"
                )
        else:
            self.reference = validate_reference(
                PKMRobot(self.robot_params), self.reference, self.preview
            )


def _bound(value, size: int, name: str) -> np.ndarray:
    """A scalar or a (size,) vector of finite non-negative numbers, as a (size,) array."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise ValueError(f"{name} must be a scalar or have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name} must be finite and non-negative, got {arr}")
    return np.array(arr)


class TrackingTask:
    """The noisy machine and the tracking task for ``n`` independent copies (batched).

    The single environment is ``n = 1``; the native vector environment steps all copies in one
    numpy call.  Randomness is never drawn here from a private generator: every call takes
    the generators of the copies it touches, so the owner decides seeding.
    """

    def __init__(self, config: TaskConfig, n: int) -> None:
        self.config = config
        self.n = n
        self.nominal = NominalModel(
            config.robot_params, float(config.Ts), config.rho.copy(), config.r.copy(),
            config.preview,
        )
        self.plant = PKMRobot(config.robot_params.scaled_masses(config.mass_mismatch))
        self._paper = (
            paper_reference(config.Ts) if isinstance(config.reference, str) else None
        )
        self.state = np.zeros((n, STATE_DIM))
        self.meas_noise = np.zeros((n, POSE_DIM))
        self.prev_action = np.zeros((n, N_DRIVES))
        self.t = np.zeros(n, dtype=np.int64)
        self.length = np.zeros(n, dtype=np.int64)
        self.clip_count = np.zeros(n, dtype=np.int64)
        self.refs = np.zeros((n, 0, POSE_DIM))
        limit = np.array([config.robot_params.frame_half_size] * 2 + [np.pi])
        low = np.concatenate([np.tile(-limit, 1 + config.preview), -np.ones(N_DRIVES)])
        self.observation_space = spaces.Box(
            low.astype(np.float32), -low.astype(np.float32), dtype=np.float32
        )
        self.action_space = spaces.Box(-1.0, 1.0, (N_DRIVES,), dtype=np.float32)
        p = self.plant.params
        self._box = np.array(
            [p.workspace_half_width, p.workspace_half_width, p.workspace_max_rotation]
        )

    # -------------------------------------------------------------- episodes
    def _reference(self, rng: np.random.Generator, choice) -> np.ndarray:
        if choice is self.config.reference and not isinstance(choice, str):
            return choice  # validated once, by TaskConfig
        if isinstance(choice, str):
            if choice == "paper":
                return self._paper if self._paper is not None else paper_reference(
                    self.config.Ts
                )
            if choice == "random":
                return random_reference(rng, self.config.Ts)
            raise ValueError(f"reference must be 'paper', 'random' or an array, got {choice!r}")
        return validate_reference(self.plant, choice, self.config.preview)

    def reset(self, i: int, rng: np.random.Generator, options: dict | None) -> None:
        """Start a new episode in copy ``i``."""
        options = {} if options is None else dict(options)
        unknown = set(options) - {"reference", "initial_offset"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}")
        ref = self._reference(rng, options.get("reference", self.config.reference))
        if "initial_offset" in options:
            offset = np.asarray(options["initial_offset"], dtype=float)
            if offset.shape != (POSE_DIM,) or not np.all(np.isfinite(offset)):
                raise ValueError(f"initial_offset must be a finite (3,) array, got {offset}")
        else:
            offset = rng.uniform(-1.0, 1.0, POSE_DIM) * self.config.initial_offset
        pose = ref[0] + offset
        if not self.plant.in_workspace(pose):
            raise ValueError(f"initial pose {pose} lies outside the usable workspace")
        self._store_reference(i, ref)
        self.state[i] = np.concatenate([pose, np.zeros(POSE_DIM)])
        self.meas_noise[i] = rng.uniform(-1.0, 1.0, POSE_DIM) * self.config.r
        self.prev_action[i] = 0.0
        self.t[i] = 0
        self.clip_count[i] = 0

    def _store_reference(self, i: int, ref: np.ndarray) -> None:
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

    # -------------------------------------------------------------- observation
    def observe(self, idx=slice(None)) -> np.ndarray:
        """Observations of the copies ``idx``: measured pose, preview, previous action."""
        h = self.config.preview
        t = self.t[idx]
        rows = np.arange(self.n)[idx]
        window = t[:, None] + 1 + np.arange(h)
        preview = self.refs[rows[:, None], window].reshape(len(rows), POSE_DIM * h)
        measured = self.state[idx, :POSE_DIM] + self.meas_noise[idx]
        return np.concatenate([measured, preview, self.prev_action[idx]], axis=1).astype(
            np.float32
        )

    # -------------------------------------------------------------- dynamics
    def check_action(self, action, shape) -> np.ndarray:
        act = np.asarray(action, dtype=float)
        if act.shape != shape:
            raise ValueError(f"action must have shape {shape}, got {act.shape}")
        if not np.all(np.isfinite(act)):
            raise ValueError(f"action must be finite, got {act}")
        return act

    def step(self, action: np.ndarray, rngs, idx: np.ndarray) -> dict:
        """Advance the copies ``idx`` (int array) by one period under ``action`` (len(idx), 4).

        Returns a dict of arrays over ``idx``: reward, terminated, truncated, and the
        privileged info fields.  ``rngs[k]`` is the generator of copy ``idx[k]``.
        """
        cfg = self.config
        # All copies at once (the single env, a vector env without resets): views, not copies.
        sel = slice(None) if len(idx) == self.n else idx
        if np.any(self.t[sel] >= self.length[sel] - 1):
            raise RuntimeError("the reference has ended: call reset() before step()")
        clipped_action = np.clip(action, -1.0, 1.0)
        clipped = np.any(clipped_action != action, axis=1)
        torque = clipped_action * cfg.robot_params.torque_limit
        state = self.state[sel]
        failed = np.zeros(len(idx), dtype=bool)
        try:
            new_state = self.plant._rk4(state, torque, cfg.Ts, cfg.substeps)
        except UnassemblableError:
            # Rare: some copy left the reachable region inside the period; step one by one.
            new_state = state.copy()
            for k in range(len(idx)):
                try:
                    new_state[k] = self.plant._rk4(state[k], torque[k], cfg.Ts, cfg.substeps)
                except UnassemblableError:
                    failed[k] = True
        noise = np.array([rng.uniform(-1.0, 1.0, STATE_DIM + POSE_DIM) for rng in rngs])
        new_state[~failed] += noise[~failed, :STATE_DIM] * cfg.rho
        self.state[sel] = new_state
        self.meas_noise[sel] = noise[:, STATE_DIM:] * cfg.r
        self.t[sel] += 1
        self.prev_action[sel] = clipped_action
        self.clip_count[sel] += clipped

        t = self.t[idx]
        pose = new_state[:, :POSE_DIM]
        reference = self.refs[idx, t]
        error = pose - reference
        # Termination codes index TERMINATIONS (0: none); later assignments take precedence.
        code = np.zeros(len(idx), dtype=np.int64)
        code[~self.plant.in_workspace(pose[0] if len(idx) == 1 else pose)] = 2  # singular arm
        code[np.any(np.abs(pose) > self._box, axis=1) | failed] = 1  # left the workspace
        code[(code == 0) & np.any(np.abs(error) > cfg.max_tracking_error, axis=1)] = 3
        terminated = code > 0
        cost = ((error / cfg.error_scale) ** 2).sum(axis=1) + (
            cfg.action_cost / N_DRIVES
        ) * (clipped_action**2).sum(axis=1)
        reward = np.where(terminated, 0.0, 1.0 / (1.0 + cost))
        truncated = ~terminated & (t >= self.length[idx] - 1)
        termination = _REASONS[code]
        return {
            "reward": reward,
            "terminated": terminated,
            "truncated": truncated,
            "termination": termination,
            "true_pose": pose.copy(),
            "true_velocity": new_state[:, POSE_DIM:].copy(),
            "tracking_error": error,
            "reference": reference.copy(),
            "torque": torque,
            "clipped": clipped,
            "clip_count": self.clip_count[idx].copy(),
            "step": t.copy(),
        }


class PKMTrackEnv(gym.Env):
    r"""Output-feedback tracking on a redundantly actuated planar parallel robot.

    ## Description
    A 4-RRR parallel kinematic machine (four rotary drives at the corners of a 1 m square
    frame, a square platform carried by four two-link arms; see ``docs/model.md``) must make
    its platform pose ``y = (x, y, phi)`` follow a reference trajectory ``w_t``.  As in the
    paper *Output-feedback MPC for Robotic Systems under Bounded Noise*, the simulated machine
    is disturbed by bounded uniform process noise ``v_t ~ U(-rho, rho)`` on its state
    ``[y, y_dot]`` every period (eq. 7) and only the pose is measured, with bounded uniform
    noise ``n_t ~ U(-r, r)`` (eq. 8).  Velocities are never observed.

    ## Action Space
    ``Box(-1, 1, (4,), float32)``: the four drive torques divided by
    ``robot_params.torque_limit`` (default 1 N·m), held for one period ``Ts``.  Actions
    outside [-1, 1] are clipped; ``info["clipped"]`` and ``info["clip_count"]`` record it.  A
    non-finite action or one of the wrong shape raises ``ValueError`` and leaves the state
    untouched.

    ## Observation Space
    ``Box(float32)`` of length ``3 (1 + H) + 4`` (``H = preview``, default 10, length 37):

    | slice (``nominal_model.slices``) | content                                    | unit      |
    |----------------------------------|--------------------------------------------|-----------|
    | ``[0:3]`` ``measured_pose``      | ``y_t + n_t``: measured x, y, phi            | m, m, rad |
    | ``[3:3+3H]`` ``reference_preview``| ``w_{t+1} ... w_{t+H}``, row-major (H, 3) | m, m, rad |
    | ``[3+3H:]`` ``previous_action``  | the action applied at ``t - 1`` (clipped)  | -         |

    Past the end of the reference the preview repeats its last pose (the machine at rest).

    ## Rewards
    ``r_t = 1 / (1 + c_t)`` in [0, 1] with
    ``c_t = sum_i (e_i / s_i)^2 + action_cost * mean(a^2)``, where ``e = y_true - w`` is the
    *true* tracking error after the step, ``s = error_scale`` (default 5 mm, 5 mm, 10 mrad)
    and ``action_cost = 0.1``: the MPC's quadratic error-plus-effort cost (paper eq. 26)
    mapped to a bounded reward whose slow decay (1 mm: 0.96, 5 mm: 0.5, 2 cm: 0.06) still
    rewards a learner that is centimetres off.  The step that terminates an episode pays 0,
    and every other reward is positive, so ending early never pays more than staying alive.
    A perfect tracker earns one per step: the return of a full ``paper`` episode is at most
    700.

    ## Starting State
    At rest at the first reference pose plus a uniform offset in ``±initial_offset``
    (default 2 mm, 2 mm, 5 mrad); ``options["initial_offset"]`` sets it exactly.

    ## Episode End
    * ``truncated``: the reference has ended (700 steps for the 7 s ``paper`` reference).
    * ``terminated``: ``info["termination"]`` is ``"workspace"`` (the platform left
      ``|x|, |y| <= 0.15 m, |phi| <= 0.5 rad``, or the motion within the period reached a
      pose that cannot be assembled — then the state stays at the pose before the step),
      ``"singularity"``
      (an elbow sine fell below ``singularity_threshold`` = 0.2), or ``"tracking_error"``
      (``|e|`` beyond ``max_tracking_error``, default 30 mm, 30 mm, 0.15 rad).

    ## Info (privileged: for evaluation and logging, never for a policy)
    ``true_pose`` (3,), ``true_velocity`` (3,), ``tracking_error`` (3,) = true pose minus
    ``reference`` (3,) = ``w_t``, ``torque`` (4,) applied [N·m], ``clipped`` (bool),
    ``clip_count`` (int, this episode), ``step`` (int), and ``termination`` (str) when the
    episode ended early.

    ## Arguments
    ``gymnasium.make("PKMTrack-v0", reference="paper", preview=10, Ts=0.01, rho=1e-6,
    r=1e-3, robot_params=RobotParams(), mass_mismatch=1.0, initial_offset=(2e-3, 2e-3, 5e-3),
    max_tracking_error=(0.03, 0.03, 0.15), error_scale=(5e-3, 5e-3, 1e-2), action_cost=0.1,
    substeps=1, render_mode=None)``.  ``reference`` is ``"paper"``, ``"random"`` (a new
    reference from ``self.np_random`` at every reset) or an array ``(T, 3)`` sampled at
    ``Ts``; ``reset(options={"reference": ...})`` overrides it for one episode.
    ``mass_mismatch`` scales every mass and inertia of the *simulated* machine while
    ``nominal_model`` keeps the nominal ones (robustness tests).  ``substeps`` is the number
    of RK4 steps per period.  ``PKMTrackRandom-v0`` is ``reference="random"``.

    The nominal model for model-based policies is ``env.unwrapped.nominal_model``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, render_mode: str | None = None, **kwargs) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._task = TrackingTask(TaskConfig(**kwargs), 1)
        self.observation_space = self._task.observation_space
        self.action_space = self._task.action_space
        self.metadata = {**self.metadata, "render_fps": round(1 / self._task.config.Ts)}
        self._index = np.zeros(1, dtype=np.int64)
        self._started = False

    @property
    def nominal_model(self) -> NominalModel:
        """The nominal model (parameters, Ts, rho, r, preview) — never the state."""
        return self._task.nominal

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._task.reset(0, self.np_random, options)
        self._started = True
        return self._task.observe()[0], {"step": 0}

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        act = self._task.check_action(action, (N_DRIVES,))
        out = self._task.step(act[None], (self.np_random,), self._index)
        info = {k: v[0] for k, v in out.items() if k not in ("reward", "terminated", "truncated")}
        if not out["terminated"][0]:
            del info["termination"]
        info["step"] = int(info["step"])
        info["clipped"] = bool(info["clipped"])
        info["clip_count"] = int(info["clip_count"])
        return (
            self._task.observe()[0],
            float(out["reward"][0]),
            bool(out["terminated"][0]),
            bool(out["truncated"][0]),
            info,
        )

    def _observation(self) -> np.ndarray:
        """The observation of the current state (used by tests of what it contains)."""
        return self._task.observe()[0]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if not self._started:
            raise RuntimeError("call reset() before render()")
        task = self._task
        t = int(task.t[0])
        return render_machine(
            self._task.plant,
            task.state[0, :POSE_DIM],
            task.refs[0, t],
            task.refs[0, : task.length[0]],
        )
