"""A bound on the one-step error of the LSU model on the real (nonlinear) machine.

The set filter (eq. 15–17) is guaranteed only for the LSU model (eq. 7): its box holds the
state if ``x_t - (A_t x_{t-1} + B_t u_{t-1})`` lies in ``[-rho, rho]``.  On the simulated
machine that difference is the process noise *plus* the linearisation error of one period,

    e(x, u) = step(x, u, Ts) - (A(x) x + B(x) u),     (A(x), B(x)) = discretize(x, Ts)

(``PKMRobot.step``: RK4 of eq. 1; ``discretize``: eq. 3–8 at the true state), which is many
orders of magnitude above the paper's ``rho = 1e-6``.  :func:`model_error_bound` estimates
``sup |e|`` per state component over a documented operating envelope
(:class:`ModelErrorEnvelope`) by dense seeded sampling, times a written-down safety factor;
``UniformSetFilter(..., model_error=bound)`` adds it to ``rho``;
:class:`controllers.set_filter.SoundSetFilter` (``MPCPolicy(filter="sound")``) reports that
sound box and takes its point estimate from the paper's filter, kept inside the sound box.
The derivation and the measured containment are in ``docs/model.md`` (section 10).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import astuple, dataclass

import numpy as np
from scipy.optimize import minimize

from controllers.set_filter import SoundSetFilter  # noqa: F401  (it lived here before)
from pkm_env.lsu import discretize
from pkm_env.nominal import NominalModel
from pkm_env.robot import N_DRIVES, POSE_DIM, STATE_DIM, PKMRobot, RobotParams
from pkm_env.validation import finite_array, non_negative, positive_int, real

__all__ = ["ModelErrorEnvelope", "model_error_bound", "one_step_error", "sample_envelope"]


@dataclass(frozen=True)
class ModelErrorEnvelope:
    """The operating region over which the one-step model error is bounded.

    The bound holds for states and torques inside this envelope only; outside it (a machine
    moving faster, or far from the references) the box is again not guaranteed.
    """

    pose_extent: tuple[float, float, float] = (0.08, 0.08, 0.2)
    """Half-widths of the pose box ``|x|, |y| [m], |phi| [rad]``, intersected with the usable
    workspace.  Both references stay within ±0.06 m and ±0.15 rad (``paper``: ±0.05 m,
    0…0.06 m, ±0.1 rad; ``random``: ``RandomReference.extent``); the margin of 20 mm and
    50 mrad covers the initial offset (2 mm, 5 mrad) and tracking errors ten times the
    worst seen on the leaderboard."""
    max_speed: tuple[float, float, float] = (0.3, 0.3, 0.6)
    """Largest platform speed per axis [m/s, m/s, rad/s]: twice the speed limits of the
    random references (0.15, 0.15, 0.3); the ``paper`` reference peaks near 0.1 m/s."""
    torque_fraction: float = 1.0
    """Largest drive torque as a fraction of the model's ``torque_limit`` (the env clips
    every action there, so 1 covers every torque the machine can apply)."""
    samples: int = 20000
    """Number of random (pose, velocity, torque) samples; the 2^10 corners of the envelope
    box (those in the workspace) are always added."""
    vertex_fraction: float = 0.5
    """Share of the samples whose velocity and torque sit at random vertices of their boxes
    (the error grows with speed and torque, so the largest values lie there)."""
    refine_starts: int = 2
    """Local maximisations (L-BFGS-B inside the envelope box) per state component, started
    from the worst samples."""
    safety_factor: float = 2.0
    """Multiplies the maximum found; ``docs/model.md`` says what it covers."""
    seed: int = 0
    """Seed of the sampling generator: same envelope, same bound."""

    def __post_init__(self) -> None:
        # Checked, not converted: the fields as given key the cache of model_error_bound.
        for name in ("pose_extent", "max_speed"):
            value = finite_array(getattr(self, name), name, (POSE_DIM,))
            if np.any(value <= 0):
                raise ValueError(f"{name} must be three positive finite numbers, got {value}")
        non_negative(self.torque_fraction, "torque_fraction")
        positive_int(self.samples, "samples")
        if not 0.0 <= real(self.vertex_fraction, "vertex_fraction") <= 1.0:
            raise ValueError(f"vertex_fraction must lie in [0, 1], got {self.vertex_fraction}")
        if int(self.refine_starts) != self.refine_starts or self.refine_starts < 0:
            raise ValueError(f"refine_starts must be a non-negative integer, got "
                             f"{self.refine_starts}")
        if real(self.safety_factor, "safety_factor") < 1.0:
            raise ValueError(f"safety_factor must be at least 1, got {self.safety_factor}")


def sample_envelope(
    robot: PKMRobot, envelope: ModelErrorEnvelope, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """States ``(samples, 6)`` and torques ``(samples, 4)`` [N·m] drawn from ``envelope``.

    Poses are uniform on the envelope's pose box restricted to the usable workspace
    (rejection sampling); velocities and torques are uniform on their boxes, except a
    ``vertex_fraction`` of the samples whose components are all at ``±max``.  The corners of
    the whole 10-dimensional envelope box that lie in the workspace are appended (the error
    is largest at corners: fastest motion, full torque, farthest pose).
    """
    n = int(envelope.samples)
    extent = np.asarray(envelope.pose_extent, dtype=float)
    poses = np.empty((0, POSE_DIM))
    while len(poses) < n:
        candidates = rng.uniform(-1.0, 1.0, (n, POSE_DIM)) * extent
        poses = np.vstack([poses, candidates[robot.in_workspace(candidates)]])
        if len(poses) == 0:
            raise ValueError("the envelope's pose box does not meet the usable workspace")
    poses = poses[:n]
    vmax = np.asarray(envelope.max_speed, dtype=float)
    umax = envelope.torque_fraction * robot.params.torque_limit
    vel = rng.uniform(-1.0, 1.0, (n, POSE_DIM))
    torque = rng.uniform(-1.0, 1.0, (n, N_DRIVES))
    vertex = rng.random(n) < envelope.vertex_fraction
    vel[vertex] = np.sign(vel[vertex])
    torque[vertex] = np.sign(torque[vertex])
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=STATE_DIM + N_DRIVES)))
    corners = corners[robot.in_workspace(corners[:, :POSE_DIM] * extent)]
    states = np.vstack([np.hstack([poses, vel * vmax]),
                        corners[:, :STATE_DIM] * np.concatenate([extent, vmax])])
    return states, np.vstack([torque, corners[:, STATE_DIM:]]) * umax


def one_step_error(robot: PKMRobot, states, torques, Ts: float) -> np.ndarray:
    """``step(x, u, Ts) - (A(x) x + B(x) u)`` for ``states (..., 6)``, ``torques (..., 4)``.

    The LSU model (eq. 7 without noise) linearised and discretised at the state itself,
    against the RK4 machine.  Shape ``(..., 6)``.
    """
    states = np.asarray(states, dtype=float)
    torques = np.asarray(torques, dtype=float)
    A, B = discretize(robot, states, Ts)
    predicted = np.einsum("...ij,...j->...i", A, states) + np.einsum(
        "...ij,...j->...i", B, torques
    )
    return robot.step(states, torques, Ts) - predicted


def model_error_bound(
    model: NominalModel, envelope: ModelErrorEnvelope | None = None
) -> np.ndarray:
    """Bound ``(6,)`` on ``|e|`` of one period over ``envelope`` [m, m, rad, m/s, m/s, rad/s].

    ``safety_factor * max |one_step_error|`` over the samples of :func:`sample_envelope`
    (seeded), each component's maximum then refined by ``refine_starts`` local maximisations
    (L-BFGS-B on the envelope box, poses outside the workspace scored 0), for the nominal
    machine ``model.robot_params`` at ``model.Ts``.  Computed once per
    (robot parameters, Ts, envelope) and cached; the returned array is a read-only view of the
    cached one.  Adding it to ``rho`` makes the set filter's box contain the true state of
    the nominal machine for as long as the motion stays inside the envelope.
    """
    if not isinstance(model, NominalModel):
        raise ValueError(f"model must be a NominalModel, got {type(model).__name__}")
    envelope = ModelErrorEnvelope() if envelope is None else envelope
    if not isinstance(envelope, ModelErrorEnvelope):
        raise ValueError(f"envelope must be a ModelErrorEnvelope, got {type(envelope).__name__}")
    return _cached_bound(model.robot_params, float(model.Ts), astuple(envelope))


@functools.lru_cache(maxsize=32)
def _cached_bound(params: RobotParams, Ts: float, envelope: tuple) -> np.ndarray:
    env = ModelErrorEnvelope(*envelope)
    robot = PKMRobot(params)
    states, torques = sample_envelope(robot, env, np.random.default_rng(env.seed))
    errors = np.abs(one_step_error(robot, states, torques, Ts))
    worst = errors.max(axis=0)
    scale = np.concatenate([env.pose_extent, env.max_speed,
                            np.full(N_DRIVES, env.torque_fraction * params.torque_limit)])

    def negative_error(z, k):
        x = np.clip(z, -1.0, 1.0) * scale
        if not robot.in_workspace(x[:POSE_DIM]):
            return 0.0
        return -abs(one_step_error(robot, x[:STATE_DIM], x[STATE_DIM:], Ts)[k])

    for k in range(STATE_DIM):
        for i in np.argsort(-errors[:, k])[: env.refine_starts]:
            start = np.concatenate([states[i], torques[i]]) / np.where(scale > 0, scale, 1.0)
            res = minimize(negative_error, start, args=(k,), method="L-BFGS-B",
                           bounds=[(-1.0, 1.0)] * len(scale), options={"maxiter": 50})
            worst[k] = max(worst[k], -float(res.fun))
    bound = env.safety_factor * worst
    bound.setflags(write=False)
    return bound
