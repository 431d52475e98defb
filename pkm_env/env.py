"""``PKMTrack-v1``: track a platform-pose reference on a noisy parallel robot."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from pkm_env import kernels_task as kt
from pkm_env import validation
from pkm_env.nominal import NominalModel
from pkm_env.params import N_DRIVES, POSE_DIM
from pkm_env.task import TERMINATIONS, TaskAttributes, TaskConfig, TrackingTask
from pkm_env.task import copy_generator as _copy_generator

__all__ = ["PKMTrackEnv", "NominalModel", "TrackingTask", "TaskConfig", "TERMINATIONS"]

#: The index array ``[0]``: the one copy of the task this environment steps.
_COPY_0 = np.zeros(1, dtype=np.int64)


class PKMTrackEnv(TaskAttributes, gym.Env):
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
    | ``[0:3]`` ``measured_pose``      | ``y_t + n_t``: measured x, y, phi          | m, m, rad |
    | ``[3:3+3H]`` ``reference_preview``| ``w_{t+1} ... w_{t+H}``, row-major (H, 3) | m, m, rad |
    | ``[3+3H:]`` ``previous_action``  | the action applied at ``t - 1`` (clipped)  | -         |

    Past the end of the reference the preview repeats its last pose (the machine at rest).
    With ``delay = d`` the measured pose is ``y_{t-d} + n_{t-d}`` (see Arguments).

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
    * ``truncated``: the reference has ended (700 steps for the 7 s ``paper`` reference,
      ``round(7 / (Ts speed))`` with ``speed``): ``env.unwrapped.episode_steps``.  The
      registered ids add no ``TimeLimit`` (``spec.max_episode_steps`` is ``None``); the
      environment ends the episode itself and refuses a further step.
      ``gymnasium.make(..., max_episode_steps=N)`` adds Gymnasium's ``TimeLimit``, which
      truncates at ``N`` but, as every Gymnasium ``TimeLimit``, does not refuse a step after.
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
    episode ended early.  ``reset``'s info holds ``step`` (0), ``true_pose`` and
    ``true_velocity`` (the initial state).  With ``outlier_probability > 0`` (only then),
    ``outlier`` (bool): whether the measured pose of the observation is an outlier — also in
    ``reset``'s info.

    ## Arguments
    ``gymnasium.make("PKMTrack-v1", reference="paper", preview=10, Ts=0.01, rho=1e-6,
    r=1e-3, robot_params=RobotParams(), mass_mismatch=1.0, initial_offset=(2e-3, 2e-3, 5e-3),
    max_tracking_error=(0.03, 0.03, 0.15), error_scale=(5e-3, 5e-3, 1e-2), action_cost=0.1,
    substeps=1, render_mode=None)`` and the robustness knobs below.  ``reference`` is
    ``"paper"``, ``"random"`` (a new reference from ``self.np_random`` at every reset) or an
    array ``(T, 3)`` sampled at ``Ts``; ``reset(options={"reference": ...})`` overrides it
    for one episode.
    ``mass_mismatch`` scales every mass and inertia of the *simulated* machine while
    ``nominal_model`` keeps the nominal ones (robustness tests).  ``substeps`` is the number
    of RK4 steps per period.  ``PKMTrackRandom-v1`` is ``reference="random"``.

    Robustness knobs (``docs/model.md`` section 13 has the equations): like
    ``mass_mismatch`` they change only the simulated machine and measurement, never
    ``nominal_model``; at their defaults (below) they are inactive and draw nothing.

    * ``friction_mismatch=1.0`` (>= 0): factor on the simulated ``drive_friction``
      [N·m·s/rad]; 0 is frictionless.
    * ``payload_mass=0.0`` [kg], ``payload_inertia=0.0`` [kg·m²], ``payload_time=3.5`` [s]
      (>= 0): from the first step whose start time ``t Ts >= payload_time`` on, the platform's
      mass and inertia are ``platform_mass * mass_mismatch + payload_mass`` and
      ``platform_inertia * mass_mismatch + payload_inertia`` (negative: a payload dropped;
      both must stay positive).
    * ``wrench=0.0``: scalar or (3,) amplitude of an external force and moment on the platform
      [N, N, N·m], a generalised force on (x, y, phi) beside ``J_theta^T u``, held over each
      period at its value at the period's start; ``wrench_profile="step"`` (``wrench`` from
      ``wrench_time=1.0`` [s] on, any sign) or ``"random"`` (per axis the amplitude (>= 0)
      times the mean of 8 sinusoids ``sin(2 pi f t + theta)``, ``f ~ U(0,
      wrench_bandwidth)``, ``wrench_bandwidth=2.0`` [Hz], ``theta ~ U(0, 2 pi)``, drawn at
      each reset: never beyond the amplitude).
    * ``noise_scale=1.0`` (>= 0): the simulated noise bounds are ``noise_scale * rho`` and
      ``noise_scale * r``.
    * ``outlier_probability=0.0`` (in [0, 1]), ``outlier_size=10.0`` (> 0, multiples of
      ``r``): each measurement (the reset's too) is, with that probability, offset by
      ``±outlier_size * r_i`` per axis (independent signs), outside the bound the filters
      assume.
    * ``speed=1.0`` (> 0, <= 10): a built-in reference is the same path sampled at
      ``k Ts speed``, the episode ``7 / speed`` s long; an array reference needs ``speed=1``.
    * ``delay=0`` (an integer in [0, 100] periods): the observed pose is the measurement of
      ``delay`` periods earlier (the episode's first until then); preview, previous action,
      reward and termination are not delayed.  Undeclared by default: ``nominal_model``
      does not know it (``nominal_model.delay == 0``), a robustness knob like the others.
    * ``declare_delay=False`` (bool; no knob, since it changes ``nominal_model``): True
      declares the sensor latency, ``nominal_model.delay == delay``, as a real sensor's
      datasheet would; the model-based policies of ``controllers`` then compensate it
      (``docs/model.md`` section 17).  The simulation is the same either way.

    The nominal model for model-based policies is ``env.unwrapped.nominal_model``.
    Invalid arguments of the constructor, ``reset`` and ``step`` raise ``ValueError`` naming
    the argument, before any state changes.  Stepping an episode that has ended (terminated,
    or the reference is over) without ``reset()`` raises ``RuntimeError``.

    ## Example
    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import pkm_env  # registers the environments
    >>> env = gym.make("PKMTrack-v1")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["step"], sorted(info)
    ((37,), 0, ['step', 'true_pose', 'true_velocity'])
    >>> obs, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
    >>> info["step"], terminated, truncated, 0.0 < reward <= 1.0
    (1, False, False, True)

    ## Version History
    * v1 (pkm-track 0.4): the changes below, filed as ``-v0`` in 0.2 and 0.3, under a new id;
      and ``spec.max_episode_steps`` is ``None`` (no ``TimeLimit`` is registered; the
      episode length is ``episode_steps``).  Simulation, observations and rewards of the
      default task are those of v0 0.1, number for number.  ``-v0`` still resolves, with a
      ``DeprecationWarning`` (``pkm_env.legacy``), and keeps its ``spec``.
    * v1: the simulation runs in compiled kernels, one step kernel shared with the vector
      environment (same numbers).
    * v1: the observation bounds widen with large noise bounds ``r``/``rho``, so that every
      observation lies in ``observation_space`` (unchanged for the defaults).
    * v1: a user-supplied reference is copied and frozen.
    * v1: stepping after the episode ended raises ``RuntimeError``.
    * v1: an arm exactly at a singular pose (zero elbow cross product) ends the episode as
      ``"workspace"`` instead of raising ``ZeroDivisionError``.
    * v1: the robustness knobs ``friction_mismatch``, ``payload_*``, ``wrench*``,
      ``noise_scale``, ``outlier_*``, ``speed``, ``delay`` (defaults: the same numbers); no
      ``TimeLimit`` in the registration: every episode truncates at the end of its reference,
      step 700 by default as before (a non-default ``Ts`` runs its reference to the end
      instead of being cut at step 700).
    * v1: ``reset``'s info carries the initial ``true_pose`` and ``true_velocity``
      (privileged, as every step's info already did); the property ``max_tracking_error``.
    * v1: ``declare_delay`` and ``nominal_model.delay`` (the declared sensor latency; default
      undeclared, 0).
    * v0 (pkm-track 0.1): initial release.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, render_mode: str | None = None, **kwargs) -> None:
        self.render_mode = validation.render_mode(render_mode, self.metadata["render_modes"])
        self._task = TrackingTask(TaskConfig(**kwargs), 1)
        self.observation_space = self._task.observation_space
        self.action_space = self._task.action_space
        self.metadata = {**self.metadata, "render_fps": round(1 / self._task.config.Ts)}
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = validation.seed(seed)
        # check_reset validates the options, on a copy of the generator: a rejected reset
        # leaves everything untouched.
        previous = self._np_random, self._np_random_seed
        super().reset(seed=seed)
        trial = _copy_generator(self.np_random)
        try:
            ref, pose = self._task.check_reset(trial, options)
        except ValueError:
            self._np_random, self._np_random_seed = previous
            raise
        self._np_random = trial
        self._task.apply_reset(0, trial, ref, pose)
        self._started = True
        state = self._task.state[0]
        info = {"step": 0, "true_pose": state[:POSE_DIM].copy(),
                "true_velocity": state[POSE_DIM:].copy()}
        if self._task.knobs.reports_outliers:
            info["outlier"] = bool(self._task.shown_outlier(_COPY_0)[0])
        return self._task.observe(_COPY_0)[0], info

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        task = self._task
        obs = task.step(task.check_action(action, (N_DRIVES,))[None], (self.np_random,), _COPY_0)
        out = task.last[0]
        state = task.state[0]
        t = int(task.t[0])
        code = int(out[kt.O_CODE])
        info = {
            "true_pose": state[:POSE_DIM].copy(),
            "true_velocity": state[POSE_DIM:].copy(),
            "tracking_error": out[kt.O_ERROR : kt.O_ERROR + POSE_DIM].copy(),
            "reference": task.refs[0, t].copy(),
            "torque": out[kt.O_TORQUE : kt.O_TORQUE + N_DRIVES].copy(),
            "clipped": bool(out[kt.O_CLIPPED]),
            "clip_count": int(task.clip_count[0]),
            "step": t,
        }
        if code:
            info["termination"] = TERMINATIONS[code - 1]
        if task.knobs.reports_outliers:
            info["outlier"] = bool(task.shown_outlier(_COPY_0)[0])
        return obs[0], float(out[kt.O_REWARD]), code > 0, bool(out[kt.O_TRUNCATED]), info

    def _observation(self) -> np.ndarray:
        """The observation of the current state (used by tests of what it contains)."""
        return self._task.observe(_COPY_0)[0]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if not self._started:
            raise RuntimeError("call reset() before render()")
        return self._task.render(0)

