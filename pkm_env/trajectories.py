"""Reference trajectories of the platform pose, sampled at the sample period ``Ts``.

Three sources, all returning an array of poses ``(T, 3)`` = ``(x [m], y [m], phi [rad])``:

* :func:`paper_reference` — the deterministic test trajectory used by Table 1 and the
  ``paper`` leaderboard track, in the spirit of the paper's Figure 2 (which is not
  available): one closed loop in the plane with a synchronous rotation, about 7 s,
  starting and ending at rest, with continuous acceleration.
* :func:`random_reference` — smooth random point-to-point references from a seeded
  ``numpy.random.Generator`` for training and held-out evaluation.
* :func:`validate_reference` — checks a user-supplied array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pkm_env.robot import PKMRobot
from pkm_env.validation import numbers_array, period

__all__ = [
    "PaperReference",
    "RandomReference",
    "paper_reference",
    "random_reference",
    "validate_reference",
    "quintic",
]


def quintic(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic time scaling ``10 s^3 - 15 s^4 + 6 s^5`` and its first two derivatives.

    Zero velocity and acceleration at both ends, so a path scaled by it starts and ends at rest
    with continuous acceleration.  ``s`` is clipped to [0, 1].
    """
    s = np.clip(s, 0.0, 1.0)
    return (
        s**3 * (10 - 15 * s + 6 * s**2),
        30 * s**2 * (1 - s) ** 2,
        60 * s * (1 - s) * (1 - 2 * s),
    )


@dataclass(frozen=True)
class PaperReference:
    """Parameters of the ``paper`` test trajectory.

    ``w(t) = (a_x sin(2 pi s), a_y (1 - cos(2 pi s)), a_phi sin(2 pi s))`` with ``s(t)`` the
    quintic time scaling of :func:`quintic` over ``[hold, duration - hold]``: an ellipse of
    ``2 a_x`` by ``2 a_y`` through the home pose, traversed once counter-clockwise, the
    platform turning to ``+a_phi`` on the way out and to ``-a_phi`` on the way back.  Every
    axis starts and ends at rest with continuous acceleration.  (A figure-eight, with twice
    the frequency in y, doubles the peak acceleration in y; see ``docs/model.md``.)
    """

    amplitude_x: float = 0.05
    """Half-width of the ellipse [m]."""
    amplitude_y: float = 0.03
    """Half-height of the ellipse [m]."""
    amplitude_phi: float = 0.1
    """Largest platform rotation [rad]."""
    duration: float = 7.0
    """Length of the trajectory [s]."""
    hold: float = 0.5
    """Time at rest at the start and at the end [s]."""


def paper_reference(Ts: float, spec: PaperReference | None = None) -> np.ndarray:
    """The deterministic ``paper`` trajectory sampled at ``Ts``: ``(round(duration/Ts)+1, 3)``."""
    spec = PaperReference() if spec is None else spec
    _check_period(Ts)
    steps = int(round(spec.duration / Ts))
    t = np.arange(steps + 1) * Ts
    s, _, _ = quintic((t - spec.hold) / (spec.duration - 2 * spec.hold))
    angle = 2 * np.pi * s
    return np.stack(
        [
            spec.amplitude_x * np.sin(angle),
            spec.amplitude_y * (1.0 - np.cos(angle)),
            spec.amplitude_phi * np.sin(angle),
        ],
        axis=-1,
    )


@dataclass(frozen=True)
class RandomReference:
    """Limits of :func:`random_reference`.

    Waypoints are drawn uniformly in the box ``±extent``; consecutive waypoints are joined by
    quintic segments whose duration is the shortest that keeps every axis within ``max_speed``
    and ``max_acceleration`` (quintic peaks: speed ``15/8 D/T``, acceleration
    ``10/sqrt(3) D/T^2`` for a displacement ``D`` in time ``T``).
    """

    extent: tuple[float, float, float] = (0.06, 0.06, 0.15)
    """Half-widths of the waypoint box (x [m], y [m], phi [rad])."""
    max_speed: tuple[float, float, float] = (0.15, 0.15, 0.3)
    """Largest speed per axis [m/s, m/s, rad/s]."""
    max_acceleration: tuple[float, float, float] = (0.6, 0.6, 1.2)
    """Largest acceleration per axis [m/s², m/s², rad/s²]."""
    min_segment: float = 0.5
    """Shortest segment [s]."""
    duration: float = 7.0
    """Length of the trajectory [s]."""
    hold: float = 0.5
    """Time at rest at the start and at the end [s]."""


def random_reference(
    rng: np.random.Generator, Ts: float, spec: RandomReference | None = None
) -> np.ndarray:
    """A smooth random reference ``(round(duration/Ts)+1, 3)`` drawn from ``rng``.

    Starts at a random waypoint, rests ``hold`` seconds, visits random waypoints, and rests at
    the last one until ``duration``.  Same generator state, same trajectory.
    """
    spec = RandomReference() if spec is None else spec
    _check_period(Ts)
    extent = np.asarray(spec.extent, dtype=float)
    vmax = np.asarray(spec.max_speed, dtype=float)
    amax = np.asarray(spec.max_acceleration, dtype=float)
    steps = int(round(spec.duration / Ts))
    t = np.arange(steps + 1) * Ts
    ref = np.empty((steps + 1, 3))
    start = rng.uniform(-extent, extent)
    ref[:] = start
    clock, here = spec.hold, start
    budget = spec.duration - spec.hold
    while True:
        target = rng.uniform(-extent, extent)
        dist = np.abs(target - here)
        length = max(
            spec.min_segment,
            float(np.max(15 / 8 * dist / vmax)),
            float(np.max(np.sqrt(10 / np.sqrt(3) * dist / amax))),
        )
        if clock + length > budget:
            break
        inside = (t >= clock) & (t <= clock + length)
        s, _, _ = quintic((t[inside] - clock) / length)
        ref[inside] = here + s[:, None] * (target - here)
        ref[t > clock + length] = target
        clock, here = clock + length, target
    return ref


def validate_reference(robot: PKMRobot, reference, preview: int) -> np.ndarray:
    """Check a user-supplied reference and return a read-only float64 copy ``(T, 3)``.

    Raises ``ValueError`` if it is not ``(T, 3)``, not finite, shorter than ``preview + 2``
    samples, or leaves the machine's usable workspace.
    """
    if isinstance(reference, (str, bytes, dict)) or reference is None:
        raise ValueError(f"reference must be an array of shape (T, 3), got {reference!r}")
    # Strings, Decimals, complex numbers and bools refused, not converted; a copy: the caller
    # may change theirs later.
    ref = np.array(numbers_array(reference, "reference"))
    if ref.ndim != 2 or ref.shape[1] != 3:
        raise ValueError(f"reference must have shape (T, 3), got {ref.shape}")
    if not np.all(np.isfinite(ref)):
        raise ValueError("reference must be finite (no NaN or inf)")
    if ref.shape[0] < preview + 2:
        raise ValueError(
            f"reference has {ref.shape[0]} samples; at least preview + 2 = {preview + 2} needed"
        )
    outside = ~robot.in_workspace(ref)
    if np.any(outside):
        k = int(np.argmax(outside))
        raise ValueError(f"reference sample {k} {ref[k]} lies outside the usable workspace")
    ref.setflags(write=False)
    return ref


def _check_period(Ts: float) -> None:
    period(Ts)
