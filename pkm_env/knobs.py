"""Robustness knobs: how the *simulated* machine and measurement may differ from the nominal.

Each knob is an argument of :class:`pkm_env.task.TaskConfig` (so of ``PKMTrack-v1``, its
vector environment and every wrapper id that forwards keyword arguments); the nominal model
a policy sees (``env.unwrapped.nominal_model``) never changes.  Their equations are in
``docs/model.md`` ("Robustness knobs").  At their defaults every knob is inactive and the
environment computes, bit for bit, what it computed before the knobs existed.

Where each lives, so that an inactive knob costs nothing:

* ``friction_mismatch``: the simulated machine's parameters (:func:`plant_params`).
* ``payload_*`` and ``wrench*``: the compiled step (:mod:`pkm_env.kernels_task`), from
  constants in its task vector; the random wrench's frequencies and phases are drawn here at
  reset (:meth:`KnobState.after_reset`).
* ``noise_scale``: the noise bounds of the task vector.
* ``outlier_*`` and ``delay``: here, in Python, after the compiled step, and only when active.
* ``speed``: the sampling of the built-in references (:func:`reference_period`).

This module validates them (:func:`check`) and keeps the per-copy state of the Python-side
ones (:class:`KnobState`).
"""

from __future__ import annotations

import math

import numpy as np

from pkm_env import kernels_task as kt
from pkm_env import validation
from pkm_env.params import POSE_DIM, RobotParams

__all__ = ["KNOBS", "WRENCH_PROFILES", "MAX_SPEED", "MAX_DELAY", "check", "delay_periods",
           "plant_params", "reference_period", "wrench_mode", "pack", "array_speed_error",
           "KnobState"]

#: The knob arguments of ``TaskConfig``, in the order of its fields.
KNOBS = ("friction_mismatch", "payload_mass", "payload_inertia", "payload_time", "wrench",
         "wrench_profile", "wrench_time", "wrench_bandwidth", "noise_scale",
         "outlier_probability", "outlier_size", "speed", "delay")
#: Time courses of the external wrench.
WRENCH_PROFILES = ("step", "random")
#: Fastest traversal of a built-in reference (10x: 0.7 s for the 7 s path, whose peak
#: accelerations then need ~100x the torque of the default).
MAX_SPEED = 10.0
#: Longest measurement delay [periods] (1 s at the default Ts).
MAX_DELAY = 100


def check(config) -> None:
    """Validate the knobs of a ``TaskConfig`` in place (``ValueError`` naming the argument).

    Needs ``config.robot_params``, ``mass_mismatch`` and ``reference`` already validated (the
    payload must leave a positive platform mass; an array reference cannot be sped up).
    """
    c = config
    c.friction_mismatch = validation.non_negative(c.friction_mismatch, "friction_mismatch")
    c.payload_mass = validation.real(c.payload_mass, "payload_mass")
    c.payload_inertia = validation.real(c.payload_inertia, "payload_inertia")
    c.payload_time = validation.non_negative(c.payload_time, "payload_time")
    p = c.robot_params
    for name, base in (("payload_mass", p.platform_mass), ("payload_inertia",
                                                            p.platform_inertia)):
        loaded = base * c.mass_mismatch + getattr(c, name)
        if not loaded > 0:
            what = name.replace("payload_", "platform_")
            raise ValueError(f"{name} = {getattr(c, name)} leaves the simulated {what} "
                             f"{base} * mass_mismatch + {name} = {loaded}, not positive")
    c.wrench_profile = validation.choice(c.wrench_profile, WRENCH_PROFILES, "wrench_profile")
    c.wrench = _wrench(c.wrench, c.wrench_profile)
    c.wrench_time = validation.non_negative(c.wrench_time, "wrench_time")
    c.wrench_bandwidth = validation.positive(c.wrench_bandwidth, "wrench_bandwidth")
    c.noise_scale = validation.non_negative(c.noise_scale, "noise_scale")
    c.outlier_probability = validation.real(c.outlier_probability, "outlier_probability")
    if not 0.0 <= c.outlier_probability <= 1.0:
        raise ValueError(f"outlier_probability must lie in [0, 1], got {c.outlier_probability}")
    c.outlier_size = validation.positive(c.outlier_size, "outlier_size")
    c.speed = validation.positive(c.speed, "speed")
    if c.speed > MAX_SPEED:
        raise ValueError(f"speed must be at most {MAX_SPEED:g}, got {c.speed}")
    if c.speed != 1.0 and not isinstance(c.reference, str):
        raise ValueError(array_speed_error(c.speed))
    c.delay = delay_periods(c.delay)
    if not isinstance(c.declare_delay, bool | np.bool_):
        raise ValueError(f"declare_delay must be a bool, got {c.declare_delay!r:.80}")
    c.declare_delay = bool(c.declare_delay)


def array_speed_error(speed: float) -> str:
    """Why an array reference refuses ``speed != 1``: it is a sequence of samples, not a
    function of time to resample."""
    return (f"speed = {speed} needs a built-in reference ('paper' or 'random'): an array "
            "reference is already sampled at Ts (resample it yourself and use speed=1)")


def _wrench(value, profile: str) -> np.ndarray:
    arr = np.array(validation.numbers_array(value, "wrench"))  # as every knob: no bools
    if arr.ndim == 0:
        arr = np.full(POSE_DIM, float(arr))
    if arr.shape != (POSE_DIM,):
        raise ValueError(f"wrench must be a scalar or have shape ({POSE_DIM},), got "
                         f"{arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"wrench must be finite, got {arr}")
    if profile == "random" and (arr < 0).any():
        raise ValueError(f"wrench is the amplitude of the 'random' profile: it must be "
                         f"non-negative, got {arr}")
    arr.setflags(write=False)
    return arr


def delay_periods(value, name: str = "delay") -> int:
    """A measurement delay [periods] as an int in ``[0, MAX_DELAY]``; ``ValueError`` naming
    ``name`` for a bool, a non-integer (``1.0`` too) or a value outside the range."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer number of periods, got {value!r:.80}")
    if not 0 <= value <= MAX_DELAY:
        raise ValueError(f"{name} must lie in [0, {MAX_DELAY}] periods, got {value}")
    return int(value)


def plant_params(config) -> RobotParams:
    """The simulated machine: the nominal one with ``mass_mismatch`` and
    ``friction_mismatch`` (the payload is added by the step kernel at ``payload_time``)."""
    params = config.robot_params.scaled_masses(config.mass_mismatch)
    return params.replace(drive_friction=params.drive_friction * config.friction_mismatch)


def reference_period(config) -> float:
    """The time between two samples of a built-in reference [s]: ``Ts * speed`` (the path is
    traversed ``speed`` times faster, one sample per period)."""
    return config.Ts * config.speed


def wrench_mode(config) -> float:
    """``packed[P_WRENCH_MODE]`` of the config: none for a zero amplitude, else its profile."""
    if not config.wrench.any():
        return kt.WRENCH_NONE
    return kt.WRENCH_STEP if config.wrench_profile == "step" else kt.WRENCH_RANDOM


def pack(config, packed: np.ndarray) -> None:
    """Write the knobs into the task vector ``packed`` of the kernels (layout ``P_*``)."""
    params = plant_params(config)
    packed[kt.P_RHO : kt.P_RHO + 6] = config.rho * config.noise_scale
    packed[kt.P_R : kt.P_R + POSE_DIM] = config.r * config.noise_scale
    packed[kt.P_PAYLOAD_TIME] = config.payload_time
    packed[kt.P_LOADED_MASS] = params.platform_mass + config.payload_mass
    packed[kt.P_LOADED_INERTIA] = params.platform_inertia + config.payload_inertia
    packed[kt.P_WRENCH_MODE] = wrench_mode(config)
    packed[kt.P_WRENCH_TIME] = config.wrench_time
    packed[kt.P_WRENCH : kt.P_WRENCH + POSE_DIM] = config.wrench


class KnobState:
    """The Python side of the knobs for ``n`` copies: outliers, delay, random-wrench draws.

    Every draw comes from the copy's own generator, after the draws of the reset or the step
    it follows, so that a copy of the vector environment draws what a single one draws.
    Nothing is drawn for an inactive knob.

    * Random wrench: at every reset, the frequencies ``U(0, wrench_bandwidth)`` (3, K) and
      then the phases ``U(0, 2 pi)`` (3, K) of its sinusoids, into the copy's ``fstate``.
    * Outliers (``outlier_probability`` p > 0): every measurement (the reset's and each
      step's) draws four uniforms ``u`` in [0, 1): an outlier if ``u0 < p``, its offset
      ``-outlier_size r_i`` on axis i if ``u_i < 1/2``, else ``+outlier_size r_i``, added to
      the measurement noise (``fstate`` ``F_NOISE``), so it is what the observation shows.
    * Delay d > 0: a ring of the last d + 1 measured poses per copy; the observation shows
      the one of ``d`` periods earlier (the first of the episode until then).
    """

    def __init__(self, config, n: int) -> None:
        self.probability = config.outlier_probability
        self.offset = config.outlier_size * config.r  # (3,) [m, m, rad]
        self.delay = config.delay
        self.bandwidth = config.wrench_bandwidth
        self.draws_wrench = wrench_mode(config) == kt.WRENCH_RANDOM
        #: Whether ``info["outlier"]`` is reported (only with outliers on).
        self.reports_outliers = self.probability > 0.0
        #: Whether a step needs :meth:`after_step` (otherwise it is skipped altogether).
        self.measures = self.reports_outliers or self.delay > 0
        #: Whether a reset needs :meth:`after_reset`.
        self.active = self.measures or self.draws_wrench
        self.outlier = np.zeros(n, dtype=bool)  # the newest measurement of each copy
        slots = self.delay + 1
        self.history = np.zeros((n, slots, POSE_DIM))  # measured poses, slot t % (d + 1)
        self.history_outlier = np.zeros((n, slots), dtype=bool)

    def after_reset(self, i: int, rng: np.random.Generator, fstate: np.ndarray) -> None:
        """Draw what copy ``i``'s new episode needs, after the reset's own draws."""
        if self.draws_wrench:
            sines = POSE_DIM * kt.WRENCH_SINES
            fstate[i, kt.F_WRENCH_FREQUENCY : kt.F_WRENCH_FREQUENCY + sines] = rng.uniform(
                0.0, self.bandwidth, sines)
            fstate[i, kt.F_WRENCH_PHASE : kt.F_WRENCH_PHASE + sines] = rng.uniform(
                0.0, 2.0 * math.pi, sines)
        self._measure(i, rng, fstate)
        if self.delay:
            self.history[i] = self._pose(i, fstate)
            self.history_outlier[i] = self.outlier[i]

    def after_step(self, idx: np.ndarray, rngs, fstate: np.ndarray, istate: np.ndarray,
                   obs: np.ndarray) -> None:
        """Measure the copies ``idx`` after their step and rewrite the measured pose of their
        observations ``obs`` (k, obs_dim)."""
        for n in idx:
            self._measure(n, rngs[n], fstate)
        if self.delay:
            slot = istate[idx, kt.I_T] % (self.delay + 1)
            self.history[idx, slot] = self._pose(idx, fstate)
            self.history_outlier[idx, slot] = self.outlier[idx]
        self.observe(idx, fstate, istate, obs)

    def observe(self, idx: np.ndarray, fstate: np.ndarray, istate: np.ndarray,
                obs: np.ndarray) -> None:
        """Write the measured pose the observations ``obs`` (k, obs_dim) of ``idx`` show."""
        if self.delay:
            obs[:, :POSE_DIM] = self.history[idx, self._shown(idx, istate)]
        else:  # the same float64 sum the kernel rounds to float32
            obs[:, :POSE_DIM] = self._pose(idx, fstate)

    def shown_outlier(self, idx, istate: np.ndarray) -> np.ndarray:
        """Whether the measured pose in the observation of each copy ``idx`` is an outlier."""
        if self.delay:
            return self.history_outlier[idx, self._shown(idx, istate)]
        return self.outlier[idx]

    def _shown(self, idx, istate: np.ndarray) -> np.ndarray:
        """Ring slot of the measurement of ``d`` periods ago (of step 0 before that)."""
        return np.maximum(istate[idx, kt.I_T] - self.delay, 0) % (self.delay + 1)

    def _measure(self, n: int, rng: np.random.Generator, fstate: np.ndarray) -> None:
        """Turn the new measurement of copy ``n`` into an outlier with probability p."""
        if not self.reports_outliers:
            return
        u = rng.random(1 + POSE_DIM)
        hit = bool(u[0] < self.probability)
        if hit:
            fstate[n, kt.F_NOISE : kt.F_NOISE + POSE_DIM] += np.where(
                u[1:] < 0.5, -self.offset, self.offset)
        self.outlier[n] = hit

    @staticmethod
    def _pose(idx, fstate: np.ndarray) -> np.ndarray:
        """Measured pose ``y + n`` of the copies ``idx`` (float64)."""
        return (fstate[idx, kt.F_STATE : kt.F_STATE + POSE_DIM]
                + fstate[idx, kt.F_NOISE : kt.F_NOISE + POSE_DIM])
