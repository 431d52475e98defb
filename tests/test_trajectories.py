"""Tests of the reference trajectories (``pkm_env.trajectories``).

The properties checked are those a tracking benchmark relies on -- duration, rest at both
ends, continuous acceleration, motion on every axis, feasibility on the machine, and for the
random references determinism and the documented speed/acceleration limits -- measured with
finite differences of the sampled arrays, never by re-evaluating the generating formula.
"""

from __future__ import annotations

import numpy as np
import pytest

from pkm_env.robot import PKMRobot
from pkm_env.trajectories import (
    RandomReference,
    paper_reference,
    quintic,
    random_reference,
    validate_reference,
)

TS = 0.01
ROBOT = PKMRobot()


def _acceleration_jump_ratio(ref: np.ndarray, ts: float) -> float:
    """Largest change of the finite-difference acceleration between neighbouring samples,
    relative to the largest acceleration.  Small for C2 trajectories (the change is about
    jerk * Ts), of order one where the acceleration jumps."""
    acc = np.diff(ref, n=2, axis=0) / ts**2
    return float(np.max(np.abs(np.diff(acc, axis=0))) / np.max(np.abs(acc)))


# ----------------------------------------------------------------------------- paper


def test_paper_reference_duration_and_shape():
    ref = paper_reference(TS)
    assert ref.shape == (701, 3)
    assert ref.dtype == np.float64
    assert np.all(np.isfinite(ref))
    # Sampling more finely gives the same trajectory at the shared instants.
    fine = paper_reference(TS / 2)
    assert fine.shape == (1401, 3)
    np.testing.assert_allclose(fine[::2], ref, atol=1e-12)


def test_paper_reference_starts_and_ends_at_rest():
    ref = paper_reference(TS)
    vel = np.diff(ref, axis=0) / TS
    peak = np.max(np.abs(vel), axis=0)
    assert np.all(peak > 0.05)  # it does move ...
    # ... but not at the ends: the first and last few velocities vanish.
    assert np.max(np.abs(vel[:5])) < 1e-9
    assert np.max(np.abs(vel[-5:])) < 1e-9
    acc = np.diff(ref, n=2, axis=0) / TS**2
    assert np.max(np.abs(acc[:5])) < 1e-6
    assert np.max(np.abs(acc[-5:])) < 1e-6
    # A closed figure: it ends where it started.
    np.testing.assert_allclose(ref[-1], ref[0], atol=1e-12)


def test_paper_reference_has_continuous_acceleration():
    ref = paper_reference(TS)
    acc = np.diff(ref, n=2, axis=0) / TS**2
    jerk = np.diff(ref, n=3, axis=0) / TS**3
    assert np.all(np.isfinite(acc)) and np.max(np.abs(acc)) < 5.0  # m/s^2, rad/s^2
    assert np.max(np.abs(jerk)) < 50.0
    ratio = _acceleration_jump_ratio(ref, TS)
    assert ratio < 0.08

    # Negative control: the same path with a cubic time scaling (acceleration jumps from 0
    # at the start and end of the motion) must be caught by the same measure.
    t = np.arange(701) * TS
    s = np.clip((t - 0.5) / 6.0, 0.0, 1.0)
    cubic = 3 * s**2 - 2 * s**3
    bad = np.stack([0.05 * np.sin(2 * np.pi * cubic)] * 3, axis=-1)
    assert _acceleration_jump_ratio(bad, TS) > 2.5 * ratio
    assert _acceleration_jump_ratio(bad, TS) > 0.15


def test_paper_reference_moves_every_axis_inside_workspace():
    ref = paper_reference(TS)
    span = np.ptp(ref, axis=0)
    assert span[0] >= 0.04 and span[1] >= 0.04  # several cm in x and y
    assert span[2] >= 0.1  # about 0.1 rad or more in phi
    assert np.all(ROBOT.in_workspace(ref))
    # Well clear of the singularity threshold, so tracking it is feasible.
    assert np.min(ROBOT.singularity_measure(ref)) > ROBOT.params.singularity_threshold + 0.1


def test_paper_reference_rejects_bad_period():
    for ts in (0.0, -0.01, np.nan, np.inf):
        with pytest.raises(ValueError, match="Ts"):
            paper_reference(ts)


def test_quintic_rest_to_rest():
    s = np.linspace(-0.5, 1.5, 401)
    pos, vel, acc = quintic(s)
    assert pos[0] == 0.0 and pos[-1] == 1.0
    assert np.all(np.diff(pos) >= 0)  # monotone
    # Derivatives returned agree with finite differences of the position.
    inner = (s > 0.01) & (s < 0.99)
    h = s[1] - s[0]
    np.testing.assert_allclose(np.gradient(pos, h)[inner], vel[inner], atol=1e-3)
    np.testing.assert_allclose(np.gradient(vel, h)[inner], acc[inner], atol=1e-2)
    assert vel[0] == vel[-1] == acc[0] == acc[-1] == 0.0


# ----------------------------------------------------------------------------- random


def _random(seed: int, spec: RandomReference | None = None) -> np.ndarray:
    return random_reference(np.random.default_rng(seed), TS, spec)


def test_random_reference_deterministic_per_seed():
    a, b = _random(3), _random(3)
    np.testing.assert_array_equal(a, b)
    c = _random(4)
    assert a.shape == c.shape == (701, 3)
    assert np.max(np.abs(a - c)) > 1e-3


@pytest.mark.parametrize(
    "spec",
    [
        RandomReference(),
        RandomReference(
            extent=(0.03, 0.02, 0.1), max_speed=(0.05, 0.08, 0.1),
            max_acceleration=(0.2, 0.5, 0.3), min_segment=0.3, duration=4.0, hold=0.2,
        ),
    ],
    ids=["default", "tight"],
)
def test_random_reference_respects_limits(spec):
    vmax = np.asarray(spec.max_speed)
    amax = np.asarray(spec.max_acceleration)
    extent = np.asarray(spec.extent)
    n = int(round(spec.duration / TS)) + 1
    hold = int(round(spec.hold / TS))
    moved = 0
    for seed in range(25):
        ref = _random(seed, spec)
        assert ref.shape == (n, 3)
        assert np.all(np.isfinite(ref))
        # For a C2 trajectory the first / second differences equal the velocity /
        # acceleration at some intermediate instant, so the limits hold for them exactly.
        vel = np.diff(ref, axis=0) / TS
        acc = np.diff(ref, n=2, axis=0) / TS**2
        assert np.all(np.abs(vel) <= vmax * (1 + 1e-9)), np.max(np.abs(vel), axis=0)
        assert np.all(np.abs(acc) <= amax * (1 + 1e-6) + 1e-9), np.max(np.abs(acc), axis=0)
        assert np.all(np.abs(ref) <= extent + 1e-12)
        # Rests at the start for `hold` seconds and at the end.
        assert np.all(ref[: hold + 1] == ref[0])
        assert np.max(np.abs(vel[-3:])) < 1e-12
        assert np.all(ROBOT.in_workspace(ref))
        moved += np.ptp(ref[:, 0]) > 1e-3
    assert moved >= 20  # almost every reference actually goes somewhere


def test_random_reference_uses_the_generator_state():
    rng = np.random.default_rng(0)
    first = random_reference(rng, TS)
    second = random_reference(rng, TS)  # the generator advanced: a new reference
    assert np.max(np.abs(first - second)) > 1e-3
    with pytest.raises(ValueError, match="Ts"):
        random_reference(np.random.default_rng(0), 0.0)


# ----------------------------------------------------------------------------- validate


def test_validate_reference_accepts_and_converts():
    ref = [[0, 0, 0]] * 12  # ints, list: converted to a float array
    out = validate_reference(ROBOT, ref, preview=10)
    assert out.shape == (12, 3) and out.dtype == np.float64
    np.testing.assert_array_equal(validate_reference(ROBOT, paper_reference(TS), 10),
                                  paper_reference(TS))


@pytest.mark.parametrize(
    ("reference", "preview", "message"),
    [
        (np.zeros((20, 2)), 10, "shape"),
        (np.zeros(20), 10, "shape"),
        (np.zeros((20, 3, 1)), 10, "shape"),
        (np.where(np.arange(60).reshape(20, 3) == 31, np.nan, 0.0), 10, "finite"),
        (np.where(np.arange(60).reshape(20, 3) == 31, np.inf, 0.0), 10, "finite"),
        (np.zeros((11, 3)), 10, "preview"),
        (np.zeros((5, 3)), 4, "preview"),
        (np.vstack([np.zeros((15, 3)), [[0.2, 0.0, 0.0]]]), 10, "workspace"),  # |x| > 0.15
        (np.vstack([np.zeros((15, 3)), [[0.0, 0.0, 0.6]]]), 10, "workspace"),  # |phi| > 0.5
        # Inside the box but near-singular (elbow sine below the threshold).
        (np.vstack([np.zeros((15, 3)), [[0.093, 0.093, 0.0]]]), 10, "workspace"),
    ],
    ids=["2-cols", "1-d", "3-d", "nan", "inf", "short", "short-h4", "x-out", "phi-out",
         "singular"],
)
def test_validate_reference_rejects(reference, preview, message):
    with pytest.raises(ValueError, match=message):
        validate_reference(ROBOT, reference, preview)


def test_validate_reference_names_offending_sample():
    ref = np.zeros((20, 3))
    ref[13] = (0.0, -0.3, 0.0)
    with pytest.raises(ValueError, match="sample 13"):
        validate_reference(ROBOT, ref, 10)
