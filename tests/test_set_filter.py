"""Tests of controllers.set_filter (paper eq. 12-19) on synthetic LSU models."""

import itertools

import numpy as np
import pytest
from _systems import C0, NU, NX, NY, TS, double_integrator
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from controllers.set_filter import UniformSetFilter, polytope_bounding_box


def random_box(rng, scale=1.0):
    c = rng.uniform(-1, 1, NX) * scale
    rad = rng.uniform(0.1, 1.0, NX) * scale
    return c - rad, c + rad


def test_sound_on_the_linear_model_10000_steps():
    rng = np.random.default_rng(20240601)
    A, B = double_integrator(rng)
    rho = np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4])
    r = np.full(NY, 1e-3)
    x = rng.uniform(-0.1, 0.1, NX)
    filt = UniformSetFilter(rho, r, x - 0.05, x + 0.05, velocity_recovery=1.0 / TS)
    widths = []
    for _ in range(10_000):
        u = rng.uniform(-1.0, 1.0, NU)
        x = A @ x + B @ u + rng.uniform(-rho, rho)
        filt.time_update(A, B, u)
        assert filt.contains(x)
        filt.data_update(C0 @ x + rng.uniform(-r, r))
        assert filt.contains(x)
        widths.append(filt.upper - filt.lower)
    assert filt.inconsistencies == 0
    widths = np.array(widths)
    # The measured components are pinned to the strip; the velocities stay bounded (damping).
    assert np.all(widths[:, :NY] <= 2 * r + 1e-12)
    assert np.all(np.isfinite(widths)) and widths[-1, NY:].max() < 1.0


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(1e-3, 1e3))
def test_time_update_equals_corner_brute_force(seed, scale):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((NX, NX))
    B = rng.standard_normal((NX, NU))
    u = rng.standard_normal(NU) * scale
    lo, hi = random_box(rng, scale)
    rho = rng.uniform(0, 0.1, NX) * scale
    filt = UniformSetFilter(rho, np.ones(NY), lo, hi)
    filt.time_update(A, B, u)
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))  # all 2^6 corners
    images = corners @ A.T + B @ u
    bf_lo = images.min(axis=0) - rho
    bf_hi = images.max(axis=0) + rho
    mag = np.abs(images).max(axis=0) + rho
    np.testing.assert_allclose(filt.lower, bf_lo, rtol=0, atol=1e-12 * mag.max())
    np.testing.assert_allclose(filt.upper, bf_hi, rtol=0, atol=1e-12 * mag.max())
    # Sound: never tighter than the exact image.
    assert np.all(filt.lower <= bf_lo) and np.all(filt.upper >= bf_hi)


def test_data_update_closed_form_is_interval_intersection():
    lo = np.array([0.0, 0.0, 0.0, -1.0, -1.0, -1.0])
    hi = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    filt = UniformSetFilter(np.zeros(NX), np.full(NY, 0.1), lo, hi)
    filt.data_update([0.95, 0.5, 0.05])
    np.testing.assert_allclose(filt.lower, [0.85, 0.4, 0.0, -1, -1, -1])
    np.testing.assert_allclose(filt.upper, [1.0, 0.6, 0.15, 1, 1, 1])
    np.testing.assert_allclose(filt.center, 0.5 * (filt.lower + filt.upper))
    assert filt.inconsistencies == 0


def test_dense_identity_output_matrix_uses_closed_form():
    lo, hi = -np.ones(NX), np.ones(NX)
    assert UniformSetFilter(np.zeros(NX), np.ones(NY), lo, hi, C=C0.copy()).uses_closed_form
    C = C0.copy()
    C[0, 4] = 1e-3
    assert not UniformSetFilter(np.zeros(NX), np.ones(NY), lo, hi, C=C).uses_closed_form


@pytest.mark.parametrize("seed", range(5))
def test_lp_path_matches_closed_form_for_identity(seed):
    rng = np.random.default_rng(seed)
    lo, hi = random_box(rng)
    r = rng.uniform(0.05, 0.5, NY)
    x = rng.uniform(lo, hi)
    y = C0 @ x + rng.uniform(-r, r)
    box = polytope_bounding_box(lo, hi, C0, y, r)
    assert box is not None
    filt = UniformSetFilter(np.zeros(NX), r, lo, hi)
    filt.data_update(y)
    tol = 1e-9 * (hi - lo).max()
    np.testing.assert_allclose(box[0], filt.lower, rtol=0, atol=tol)
    np.testing.assert_allclose(box[1], filt.upper, rtol=0, atol=tol)


def _feasible(C, y, r, lo, hi, pts, tol=1e-9):
    cx = pts @ C.T
    return (np.all(cx >= y - r - tol, axis=-1) & np.all(cx <= y + r + tol, axis=-1)
            & np.all(pts >= lo - tol, axis=-1) & np.all(pts <= hi + tol, axis=-1))


@pytest.mark.parametrize("seed", range(4))
def test_lp_path_random_output_matrix(seed):
    rng = np.random.default_rng(100 + seed)
    lo, hi = random_box(rng)
    C = rng.standard_normal((NY, NX))
    r = rng.uniform(0.3, 1.0, NY)
    x = rng.uniform(lo, hi)
    y = C @ x + rng.uniform(-r, r)
    box = polytope_bounding_box(lo, hi, C, y, r)
    assert box is not None
    blo, bhi = box
    assert np.all(blo >= lo) and np.all(bhi <= hi) and np.all(blo <= bhi)
    # Every face is attained by a feasible point (an independent LP's argmin).
    a_ub = np.vstack([C, -C])
    b_ub = np.concatenate([y + r, -(y - r)])
    faces = []
    for j in range(NX):
        for sign, bound in ((1.0, blo[j]), (-1.0, bhi[j])):
            cost = np.zeros(NX)
            cost[j] = sign
            res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=list(zip(lo, hi, strict=True)),
                          method="highs")
            assert res.status == 0
            assert _feasible(C, y, r, lo, hi, res.x[None], tol=1e-7)[0]
            assert abs(res.x[j] - bound) <= 1e-6 * (hi[j] - lo[j])
            faces.append(res.x)
    # Many feasible points (rejection samples and convex combinations of face points) lie in
    # the box.
    samples = rng.uniform(lo, hi, size=(200_000, NX))
    samples = samples[_feasible(C, y, r, lo, hi, samples, tol=0.0)]
    weights = rng.dirichlet(np.ones(len(faces)), size=2000)
    samples = np.vstack([samples, weights @ np.array(faces), x[None]])
    assert len(samples) > 2000
    slack = 1e-9 * (hi - lo)
    assert np.all(samples >= blo - slack) and np.all(samples <= bhi + slack)


def test_lp_path_filter_keeps_true_state():
    rng = np.random.default_rng(7)
    A, B = double_integrator(rng)
    C = np.hstack([np.eye(NY), 0.1 * rng.standard_normal((NY, NY))])
    rho = np.full(NX, 1e-4)
    r = np.full(NY, 1e-2)
    x = rng.uniform(-0.1, 0.1, NX)
    filt = UniformSetFilter(rho, r, x - 0.05, x + 0.05, C=C)
    assert not filt.uses_closed_form
    for _ in range(30):
        u = rng.uniform(-1, 1, NU)
        x = A @ x + B @ u + rng.uniform(-rho, rho)
        filt.time_update(A, B, u)
        filt.data_update(C @ x + rng.uniform(-r, r))
        slack = 1e-8 * (filt.upper - filt.lower)
        assert np.all(x >= filt.lower - slack) and np.all(x <= filt.upper + slack)
    assert filt.inconsistencies == 0


def test_empty_intersection_recovery_closed_form():
    rng = np.random.default_rng(3)
    A, B = double_integrator(rng)
    rho = np.full(NX, 1e-5)
    r = np.full(NY, 1e-3)
    lo = np.array([0.0, 0.0, 0.0, -0.01, -0.01, -0.01])
    hi = np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.01])
    filt = UniformSetFilter(rho, r, lo, hi, velocity_recovery=1.0 / TS)
    # Component 0 far above its interval, component 1 far below, component 2 consistent.
    y = np.array([0.5, -0.3, 0.005])
    filt.data_update(y)
    assert filt.inconsistencies == 1
    new_lo, new_hi = filt.lower, filt.upper
    assert np.all(np.isfinite(new_lo)) and np.all(np.isfinite(new_hi))
    # Inconsistent components become the measurement strip; the consistent one intersects.
    np.testing.assert_allclose(new_lo[:2], y[:2] - r[:2])
    np.testing.assert_allclose(new_hi[:2], y[:2] + r[:2])
    np.testing.assert_allclose([new_lo[2], new_hi[2]], [0.004, 0.006])
    # Velocities extended toward the measurement by gap / Ts.
    gap0 = (y[0] - r[0]) - hi[0]
    gap1 = lo[1] - (y[1] + r[1])
    np.testing.assert_allclose(new_hi[3], hi[3] + gap0 / TS)
    np.testing.assert_allclose(new_lo[3], lo[3])
    np.testing.assert_allclose(new_lo[4], lo[4] - gap1 / TS)
    np.testing.assert_allclose(new_hi[4], hi[4])
    np.testing.assert_allclose([new_lo[5], new_hi[5]], [lo[5], hi[5]])
    # The filter keeps working: a plant consistent with the new box stays inside.
    x = np.clip(np.array([0.5, -0.3, 0.005, 0.0, 0.0, 0.0]), new_lo, new_hi)
    for _ in range(200):
        u = rng.uniform(-1, 1, NU)
        x = A @ x + B @ u + rng.uniform(-rho, rho)
        filt.time_update(A, B, u)
        filt.data_update(C0 @ x + rng.uniform(-r, r))
        assert filt.contains(x)
    assert filt.inconsistencies == 1


def test_empty_intersection_without_velocity_recovery():
    filt = UniformSetFilter(np.zeros(NX), np.full(NY, 0.1), np.zeros(NX), np.ones(NX))
    filt.data_update([5.0, 0.5, -3.0])
    assert filt.inconsistencies == 1
    np.testing.assert_allclose(filt.lower[:3], [4.9, 0.4, -3.1])
    np.testing.assert_allclose(filt.upper[:3], [5.1, 0.6, -2.9])
    np.testing.assert_allclose(filt.lower[3:], 0.0)
    np.testing.assert_allclose(filt.upper[3:], 1.0)


def _outlier_run(gate: bool, update: str, outliers=(150,), steps=300, seed=5):
    """A linear plant measured with one 10 r outlier at each step of ``outliers``: the
    filter's containment of the true state per step, and the filter."""
    rng = np.random.default_rng(seed)
    A, B = double_integrator(rng)
    rho = np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4])
    r = np.full(NY, 1e-3)
    x = rng.uniform(-0.1, 0.1, NX)
    filt = UniformSetFilter(rho, r, x - 0.05, x + 0.05, velocity_recovery=1.0 / TS,
                            outlier_gate=gate)
    inside = []
    for t in range(steps):
        u = rng.uniform(-1.0, 1.0, NU)
        x = A @ x + B @ u + rng.uniform(-rho, rho)
        y = C0 @ x + rng.uniform(-r, r) + (10 * r * np.array([1, -1, 1]) if t in outliers else 0)
        if update == "update":
            filt.update(A, B, u, y)
        else:
            filt.time_update(A, B, u)
            filt.data_update(y)
        inside.append(filt.contains(x))
    return np.array(inside), filt


@pytest.mark.parametrize("update", ["update", "separate"])
def test_outlier_gate_keeps_the_true_state_through_an_outlier(update):
    # The paper's filter trusts the outlier: the box jumps to the outlier's strip and loses
    # the true state, which the next measurement (inconsistent with that box) brings back;
    # the gated filter sets the outlier aside and never loses the state.
    plain, f_plain = _outlier_run(False, update)
    gated, f_gated = _outlier_run(True, update)
    assert not plain[150] and plain[:150].all() and plain[151:].all()
    assert gated.all()
    assert (f_plain.inconsistencies, f_plain.rejections) == (2, 0)
    assert (f_gated.inconsistencies, f_gated.rejections) == (1, 1)


def test_outlier_gate_rejects_one_measurement_then_resets_on_the_second():
    rho, r = np.full(NX, 1e-5), np.full(NY, 1e-3)
    lo = np.array([0.0, 0.0, 0.0, -0.01, -0.01, -0.01])
    hi = np.full(NX, 0.01)
    A, B, u = np.eye(NX), np.zeros((NX, NU)), np.zeros(NU)
    gated = UniformSetFilter(rho, r, lo, hi, velocity_recovery=1.0 / TS, outlier_gate=True)
    plain = UniformSetFilter(rho, r, lo, hi, velocity_recovery=1.0 / TS)
    y = np.array([0.5, 0.005, 0.005])  # component 0 far above its interval
    prior = UniformSetFilter(rho, r, lo, hi)
    prior.time_update(A, B, u)
    gated.update(A, B, u, y)
    # Set aside: exactly the time update, nothing of y.
    np.testing.assert_array_equal(gated.lower, prior.lower)
    np.testing.assert_array_equal(gated.upper, prior.upper)
    assert (gated.inconsistencies, gated.rejections) == (1, 1)
    # The second inconsistent measurement in a row is the model's fault: reset as the
    # paper's filter does from the same prior.
    plain_prior = gated.lower.copy(), gated.upper.copy()
    plain = UniformSetFilter(rho, r, *plain_prior, velocity_recovery=1.0 / TS)
    gated.update(A, B, u, y)
    plain.update(A, B, u, y)
    np.testing.assert_array_equal(gated.lower, plain.lower)
    np.testing.assert_array_equal(gated.upper, plain.upper)
    assert (gated.inconsistencies, gated.rejections) == (2, 1)
    # After a consistent step the gate is armed again.
    gated.update(A, B, u, gated.center[:NY])
    gated.update(A, B, u, y + 1.0)
    assert gated.rejections == 2


def test_empty_intersection_recovery_lp_path():
    rng = np.random.default_rng(11)
    C = rng.standard_normal((NY, NX))
    r = np.full(NY, 0.05)
    lo, hi = -0.1 * np.ones(NX), 0.1 * np.ones(NX)
    filt = UniformSetFilter(np.zeros(NX), r, lo, hi, C=C)
    x_far = np.full(NX, 0.7)
    y = C @ x_far
    assert polytope_bounding_box(lo, hi, C, y, r) is None
    filt.data_update(y)
    assert filt.inconsistencies == 1
    assert np.all(np.isfinite(filt.lower)) and np.all(np.isfinite(filt.upper))
    # The new box is compatible with the measurement: its polytope is non-empty.
    assert polytope_bounding_box(filt.lower, filt.upper, C, y, r) is not None
    filt.data_update(y)
    assert filt.inconsistencies == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(rho=-np.ones(NX)), "^rho "),
        (dict(rho=np.ones(NX - 1)[None]), "^rho "),
        (dict(r=np.array([1.0, np.nan, 1.0])), "^r "),
        (dict(r=-np.ones(NY)), "^r "),
        (dict(lower=np.ones(NX), upper=np.zeros(NX)), "^lower "),
        (dict(lower=np.zeros(NX - 1)), "^lower "),
        (dict(upper=np.full(NX, np.inf)), "^upper "),
        (dict(C=np.ones((NY, NX + 1))), "^C "),
        (dict(velocity_recovery=-1.0), "^velocity_recovery "),
        (dict(C=np.ones((NY, NX)), velocity_recovery=1.0), "^velocity_recovery "),
        (dict(outlier_gate="yes"), "^outlier_gate "),
        (dict(outlier_gate=1), "^outlier_gate "),
    ],
)
def test_constructor_rejects_bad_inputs(kwargs, match):
    args = dict(rho=np.ones(NX), r=np.ones(NY), lower=np.zeros(NX), upper=np.ones(NX))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        UniformSetFilter(**args)


def test_updates_reject_bad_inputs_and_leave_state_unchanged():
    rng = np.random.default_rng(0)
    A, B = double_integrator(rng)
    filt = UniformSetFilter(np.ones(NX), np.ones(NY), np.zeros(NX), np.ones(NX))
    bad_a = A.copy()
    bad_a[2, 3] = np.nan
    bad_u = np.zeros(NU)
    bad_u[1] = np.inf
    cases = [
        ((A[:5], B, np.zeros(NU)), "^A "),
        ((bad_a, B, np.zeros(NU)), "^A "),
        ((A, B[:, :3], np.zeros(NU)), "^u "),
        ((A, B[:5], np.zeros(NU)), "^B "),
        ((A, B, np.zeros(NU + 1)), "^u "),
        ((A, B, bad_u), "^u "),
    ]
    for args, match in cases:
        with pytest.raises(ValueError, match=match):
            filt.time_update(*args)
    for y, match in (([0.0, np.nan, 0.0], "^y "), (np.zeros(NY + 1), "^y "), ([[0.0] * 3], "^y ")):
        with pytest.raises(ValueError, match=match):
            filt.data_update(y)
    with pytest.raises(ValueError, match="^lower "):
        filt.reset(np.ones(NX), np.zeros(NX))
    with pytest.raises(ValueError, match="^x "):
        filt.contains(np.zeros(NX + 1))
    np.testing.assert_array_equal(filt.lower, np.zeros(NX))
    np.testing.assert_array_equal(filt.upper, np.ones(NX))
    assert filt.inconsistencies == 0


def test_properties_are_copies_and_reset():
    filt = UniformSetFilter(np.ones(NX), np.ones(NY), np.zeros(NX), np.ones(NX))
    filt.lower[0] = 99.0
    filt.upper[0] = -99.0
    assert filt.lower[0] == 0.0 and filt.upper[0] == 1.0
    filt.reset(-np.ones(NX), np.ones(NX))
    np.testing.assert_array_equal(filt.center, np.zeros(NX))
    assert filt.contains(np.zeros(NX)) and not filt.contains(np.full(NX, 1.5))


def test_polytope_bounding_box_validation():
    lo, hi = np.zeros(NX), np.ones(NX)
    with pytest.raises(ValueError, match="^C "):
        polytope_bounding_box(lo, hi, np.ones((NY, NX + 1)), np.zeros(NY), np.ones(NY))
    with pytest.raises(ValueError, match="^y "):
        polytope_bounding_box(lo, hi, C0, np.zeros(NY + 1), np.ones(NY))
    with pytest.raises(ValueError, match="^r "):
        polytope_bounding_box(lo, hi, C0, np.zeros(NY), -np.ones(NY))
    with pytest.raises(ValueError, match="^lower "):
        polytope_bounding_box(hi, lo, C0, np.zeros(NY), np.ones(NY))
