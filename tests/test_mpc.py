"""Tests of controllers.mpc (paper eq. 20-39) on synthetic LTI models."""

import numpy as np
import pytest
from _systems import C0, NU, NX, NY, double_integrator
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from controllers.mpc import (
    MPCWeights,
    SquareRootMPC,
    block_penalty,
    bvls,
    incremental_predictions,
    positional_predictions,
)


def random_weights(rng):
    def spd_root(k, scale):
        q = rng.standard_normal((k, k)) * 0.3 + np.eye(k)
        return scale * q

    return MPCWeights(spd_root(NY, 1.0), spd_root(NU, 1e-2), spd_root(NU, 1e-3))


def simulate_outputs(A, B, C, x, inputs):
    """C x_{t+j}, j = 1..N, by stepping x_{t+j} = A x_{t+j-1} + B u_{t+j-1}."""
    ys = []
    for u in inputs:
        x = A @ x + B @ u
        ys.append(C @ x)
    return np.array(ys)


def simulate_incremental(A, B, C, y, dx, dus):
    """Eq. (21) and (24) taken literally: dx <- A dx + B du, y_hat = y + sum C dx."""
    ys = []
    y_hat = np.array(y, dtype=float)
    for du in dus:
        dx = A @ dx + B @ du
        y_hat = y_hat + C @ dx
        ys.append(y_hat)
    return np.array(ys)


def cost_positional(A, B, C, W, weights, x_hat, U):
    """Cost (26) evaluated directly."""
    Y = simulate_outputs(A, B, C, x_hat, U)
    return sum(
        np.sum((weights.q_yw @ (Y[j] - W[j])) ** 2) + np.sum((weights.q_u @ U[j]) ** 2)
        for j in range(len(W))
    )


def cost_incremental(A, B, C, W, weights, y, dx, dU):
    """Cost (27) evaluated directly."""
    Y = simulate_incremental(A, B, C, y, dx, dU)
    return sum(
        np.sum((weights.q_yw @ (Y[j] - W[j])) ** 2) + np.sum((weights.q_du @ dU[j]) ** 2)
        for j in range(len(W))
    )


def square_root_by_simulation(residual, n):
    """Affine residual r(U) = r0 + J U: J column by column from unit inputs."""
    r0 = residual(np.zeros(n))
    J = np.column_stack([residual(e) - r0 for e in np.eye(n)])
    return J, r0


# ---------------------------------------------------------------------------- predictions
@pytest.mark.parametrize("N", [1, 2, 7, 10])
def test_positional_predictions_match_simulation(N):
    rng = np.random.default_rng(N)
    A, B = double_integrator(rng)
    A = A + 0.05 * rng.standard_normal(A.shape)  # generic, non-structured A
    C = rng.standard_normal((NY, NX))
    F, G = positional_predictions(A, B, C, N)
    assert F.shape == (N * NY, NX) and G.shape == (N * NY, N * NU)
    for _ in range(5):
        x = rng.standard_normal(NX)
        U = rng.standard_normal((N, NU))
        expected = simulate_outputs(A, B, C, x, U).ravel()
        np.testing.assert_allclose(F @ x + G @ U.ravel(), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("N", [1, 3, 10])
def test_incremental_predictions_match_eq21(N):
    rng = np.random.default_rng(10 + N)
    A, B = double_integrator(rng)
    A = A + 0.05 * rng.standard_normal(A.shape)
    C = rng.standard_normal((NY, NX))
    F1, F2, G2 = incremental_predictions(A, B, C, N)
    assert F1.shape == (N * NY, NY) and F2.shape == (N * NY, NX) and G2.shape == (N * NY, N * NU)
    np.testing.assert_array_equal(F1, np.tile(np.eye(NY), (N, 1)))
    for _ in range(5):
        y = rng.standard_normal(NY)
        dx = rng.standard_normal(NX)
        dU = rng.standard_normal((N, NU))
        expected = simulate_incremental(A, B, C, y, dx, dU).ravel()
        got = F1 @ y + F2 @ dx + G2 @ dU.ravel()
        np.testing.assert_allclose(got, expected, rtol=1e-11, atol=1e-11)


def test_incremental_and_positional_predictions_agree_on_the_lti_model():
    rng = np.random.default_rng(5)
    A, B = double_integrator(rng)
    N = 8
    x_prev = rng.standard_normal(NX)
    u_prev = rng.standard_normal(NU)
    x = A @ x_prev + B @ u_prev
    dU = rng.standard_normal((N, NU))
    U = u_prev + np.cumsum(dU, axis=0)
    F, G = positional_predictions(A, B, C0, N)
    F1, F2, G2 = incremental_predictions(A, B, C0, N)
    np.testing.assert_allclose(
        F1 @ (C0 @ x) + F2 @ (x - x_prev) + G2 @ dU.ravel(), F @ x + G @ U.ravel(), atol=1e-12
    )


def test_block_penalty():
    rng = np.random.default_rng(0)
    Q = rng.standard_normal((3, 3))
    P = block_penalty(Q, 4)
    assert P.shape == (12, 12)
    np.testing.assert_array_equal(P[3:6, 3:6], Q)
    np.testing.assert_array_equal(P[:3, 3:], 0.0)
    np.testing.assert_allclose(P.T @ P, np.kron(np.eye(4), Q.T @ Q))
    with pytest.raises(ValueError, match="^Q "):
        block_penalty(np.ones((2, 3)), 2)
    with pytest.raises(ValueError, match="^N "):
        block_penalty(Q, 0)


def test_weights():
    w = MPCWeights.paper()
    np.testing.assert_array_equal(w.q_yw, np.eye(3))
    np.testing.assert_array_equal(w.q_u, 1e-2 * np.eye(4))
    np.testing.assert_array_equal(w.q_du, 2.5e-5 * np.eye(4))
    assert (w.ny, w.nu) == (3, 4)
    with pytest.raises(ValueError, match="read-only"):
        w.q_u[0, 0] = 1.0
    with pytest.raises(ValueError, match="^q_yw "):
        MPCWeights(np.ones((3, 2)), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="^q_u "):
        MPCWeights(np.eye(3), np.full((4, 4), np.nan), np.eye(4))
    with pytest.raises(ValueError, match="q_du"):
        MPCWeights(np.eye(3), np.eye(4), np.eye(3))


# ---------------------------------------------------------------------------- solution
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("N", [1, 10])
def test_positional_solution_matches_independent_least_squares(seed, N):
    rng = np.random.default_rng(seed)
    A, B = double_integrator(rng)
    weights = MPCWeights.paper() if seed % 2 == 0 else random_weights(rng)
    W = rng.standard_normal((N, NY)) * 0.1
    x_hat = rng.standard_normal(NX) * 0.1
    step = SquareRootMPC(N, weights, "positional").setup(A, B, C0, W)

    def residual(u_flat):
        U = u_flat.reshape(N, NU)
        Y = simulate_outputs(A, B, C0, x_hat, U)
        return np.concatenate(
            [((Y - W) @ weights.q_yw.T).ravel(), (U @ weights.q_u.T).ravel()]
        )

    J, r0 = square_root_by_simulation(residual, N * NU)
    U_ref = np.linalg.lstsq(J, -r0, rcond=None)[0]
    U = step.sequence(x_hat)
    assert U.shape == (N, NU)
    np.testing.assert_allclose(U.ravel(), U_ref, rtol=1e-8, atol=1e-8 * np.abs(U_ref).max())
    np.testing.assert_allclose(step.control(x_hat), U_ref[:NU], rtol=1e-8,
                               atol=1e-8 * np.abs(U_ref).max())
    J_direct = cost_positional(A, B, C0, W, weights, x_hat, U)
    assert step.cost(x_hat) == pytest.approx(J_direct, rel=1e-9)
    assert step.cost(x_hat) == pytest.approx(np.sum((J @ U_ref + r0) ** 2), rel=1e-9)
    cz = step.loss_vector(x_hat)
    assert cz.shape == (N * NY,)
    assert float(cz @ cz) == pytest.approx(step.cost(x_hat), rel=1e-12)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("N", [1, 10])
def test_printed_incremental_solution_matches_independent_least_squares(seed, N):
    rng = np.random.default_rng(50 + seed)
    A, B = double_integrator(rng)
    weights = MPCWeights.paper() if seed % 2 == 0 else random_weights(rng)
    W = rng.standard_normal((N, NY)) * 0.1
    y = rng.standard_normal(NY) * 0.1
    x_prev = rng.standard_normal(NX) * 0.1
    x_hat = x_prev + rng.standard_normal(NX) * 0.01
    u_prev = rng.standard_normal(NU)
    step = SquareRootMPC(N, weights, "incremental", "printed").setup(
        A, B, C0, W, y=y, x_prev=x_prev, u_prev=u_prev
    )

    def residual(du_flat):
        dU = du_flat.reshape(N, NU)
        Y = simulate_incremental(A, B, C0, y, x_hat - x_prev, dU)
        return np.concatenate(
            [((Y - W) @ weights.q_yw.T).ravel(), (dU @ weights.q_du.T).ravel()]
        )

    J, r0 = square_root_by_simulation(residual, N * NU)
    dU_ref = np.linalg.lstsq(J, -r0, rcond=None)[0]
    dU = step.U0 - step.KU @ x_hat
    scale = np.abs(dU_ref).max()
    np.testing.assert_allclose(dU, dU_ref, rtol=1e-8, atol=1e-8 * scale)
    np.testing.assert_allclose(step.control(x_hat), u_prev + dU_ref[:NU], rtol=1e-8,
                               atol=1e-8 * scale)
    planned = step.sequence(x_hat)
    np.testing.assert_allclose(planned, u_prev + np.cumsum(dU_ref.reshape(N, NU), axis=0),
                               rtol=1e-8, atol=1e-8 * scale)
    J_direct = cost_incremental(A, B, C0, W, weights, y, x_hat - x_prev, dU.reshape(N, NU))
    assert step.cost(x_hat) == pytest.approx(J_direct, rel=1e-9)


def test_cost_is_vectorised_and_consistent():
    rng = np.random.default_rng(1)
    A, B = double_integrator(rng)
    step = SquareRootMPC(10, MPCWeights.paper()).setup(A, B, C0, rng.standard_normal((10, NY)))
    pts = rng.standard_normal((50, NX))
    J = step.cost(pts)
    assert J.shape == (50,)
    np.testing.assert_allclose(J, [step.cost(p) for p in pts], rtol=1e-12)
    np.testing.assert_allclose(J, [np.sum(step.loss_vector(p) ** 2) for p in pts], rtol=1e-12)
    big = rng.standard_normal((70_000, NX))  # larger than one internal block
    np.testing.assert_allclose(step.cost(big)[-5:], [step.cost(p) for p in big[-5:]], rtol=1e-12)


# ---------------------------------------------------------------------------- selection
def _step_and_box(seed, algorithm, scale):
    """A step of ``algorithm`` (``"incremental-printed"`` for the printed form) and a box."""
    rng = np.random.default_rng(seed)
    A, B = double_integrator(rng)
    N = 10
    x_true = rng.standard_normal(NX) * 0.1
    W = C0 @ x_true + np.cumsum(rng.standard_normal((N, NY)) * 0.01, axis=0)
    algorithm, _, form = algorithm.partition("-")
    step = SquareRootMPC(N, MPCWeights.paper(), algorithm, form or "model").setup(
        A, B, C0, W, y=C0 @ x_true, x_prev=x_true + rng.standard_normal(NX) * 1e-3,
        u_prev=rng.standard_normal(NU),
    )
    rad = np.concatenate([rng.uniform(0, 2e-3, NY), rng.uniform(0, 0.05, NX - NY)]) * scale
    return step, x_true - rad, x_true + rad, rng


def _lsq_cost(step, lo, hi):
    res = lsq_linear(step.Z, step.z0, bounds=(lo, hi), method="bvls", tol=1e-14)
    return step.cost(np.clip(res.x, lo, hi))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    algorithm=st.sampled_from(["positional", "incremental", "incremental-printed"]),
    scale=st.floats(1e-2, 1e2),
)
def test_optimal_is_never_worse_and_matches_lsq_linear(seed, algorithm, scale):
    step, lo, hi, rng = _step_and_box(seed, algorithm, scale)
    x_opt, J_opt = step.select(lo, hi, "optimal")
    assert np.all(x_opt >= lo) and np.all(x_opt <= hi)
    assert J_opt == pytest.approx(step.cost(x_opt), rel=1e-12)
    slack = 1e-12 * J_opt + 1e-15
    for strategy in ("center", "vertices", "grid:3", "random:200"):
        x, J = step.select(lo, hi, strategy, rng=rng)
        assert np.all(x >= lo) and np.all(x <= hi)
        assert J == pytest.approx(step.cost(x), rel=1e-12)
        assert J_opt <= J + slack, strategy
    J_ref = _lsq_cost(step, lo, hi)
    assert abs(J_opt - J_ref) <= 1e-12 * J_ref + 1e-15
    np.testing.assert_array_equal(step.optimal_point(lo, hi), x_opt)


def test_strategies_pick_the_right_candidates():
    step, lo, hi, rng = _step_and_box(3, "positional", 1.0)
    x_c, J_c = step.select(lo, hi, "center")
    np.testing.assert_allclose(x_c, 0.5 * (lo + hi))
    x_v, J_v = step.select(lo, hi, "vertices")
    on_bound = (x_v == lo) | (x_v == hi)
    assert on_bound.all() or np.allclose(x_v, x_c)
    corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(NX, -1).T
    assert J_v == pytest.approx(min(step.cost(corners).min(), J_c), rel=1e-12)
    x_g, J_g = step.select(lo, hi, "grid:2")  # grid:2 is exactly the corners
    assert J_g == pytest.approx(step.cost(corners).min(), rel=1e-12)
    assert J_v <= J_c
    assert np.all((x_g == lo) | (x_g == hi))


def test_strategy_errors():
    step, lo, hi, rng = _step_and_box(0, "positional", 1.0)
    with pytest.raises(ValueError, match="rng"):
        step.select(lo, hi, "random:10")
    with pytest.raises(ValueError, match="grid"):
        step.select(lo, hi, "grid:11")  # 11^6 > 1e6
    with pytest.raises(ValueError, match="k >= 2"):
        step.select(lo, hi, "grid:1")
    for bad in ("centre", "grid", "grid:x", "random:", "optimal:3", "", 3):
        with pytest.raises(ValueError, match="center, vertices"):
            step.select(lo, hi, bad)
    with pytest.raises(ValueError, match="^lower "):
        step.select(hi, lo, "center")
    with pytest.raises(ValueError, match="^upper "):
        step.select(lo, hi[:3], "center")
    with pytest.raises(ValueError, match="^point "):
        step.control(np.zeros(NX + 1))


def test_degenerate_box_for_every_strategy():
    step, lo, hi, rng = _step_and_box(4, "incremental", 1.0)
    point = 0.5 * (lo + hi)
    for strategy in ("center", "vertices", "grid:2", "random:5", "optimal"):
        x, J = step.select(point, point, strategy, rng=rng)
        np.testing.assert_array_equal(x, point)
        assert J == pytest.approx(step.cost(point), rel=1e-12)


# ---------------------------------------------------------------------------- bvls
def _kkt_ok(Z, z0, x, lo, hi):
    """Independent optimality certificate of a box-constrained least-squares point."""
    g = Z.T @ (Z @ x - z0)  # gradient of ||Z x - z0||^2 / 2
    tol = 1e-9 * (np.linalg.norm(Z, axis=0) * (np.linalg.norm(z0) + np.linalg.norm(Z @ x)))
    at_lo = x <= lo
    at_hi = x >= hi
    inner = ~(at_lo | at_hi)
    return (np.all(np.abs(g[inner]) <= tol[inner] + 1e-300)
            and np.all(g[at_lo & ~at_hi] >= -tol[at_lo & ~at_hi])
            and np.all(g[at_hi & ~at_lo] <= tol[at_hi & ~at_lo]))


def _reference_cost(Z, z0, lo, hi):
    fixed = lo == hi
    keep = ~fixed
    rhs = z0 - Z[:, fixed] @ lo[fixed]
    if not keep.any():
        return float(np.sum(rhs**2))
    res = lsq_linear(Z[:, keep], rhs, bounds=(lo[keep], hi[keep]), method="bvls", tol=1e-14)
    x = np.clip(res.x, lo[keep], hi[keep])
    return float(np.sum((Z[:, keep] @ x - rhs) ** 2))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    rank=st.integers(1, 6),
    n_fixed=st.integers(0, 6),
    m=st.sampled_from([4, 7, 30]),
)
def test_bvls_degenerate_boxes_and_rank_deficiency(seed, rank, n_fixed, m):
    rng = np.random.default_rng(seed)
    n = 6
    rank = min(rank, m)
    Z = rng.standard_normal((m, rank)) @ rng.standard_normal((rank, n))
    Z *= np.logspace(-2, 2, n)[rng.permutation(n)]  # columns of different units
    z0 = rng.standard_normal(m) * 3
    lo = rng.uniform(-1, 0, n)
    hi = lo + rng.uniform(0.01, 1, n)
    fixed = rng.permutation(n)[:n_fixed]
    hi[fixed] = lo[fixed]
    x = bvls(Z, z0, lo, hi)
    assert np.all(x >= lo) and np.all(x <= hi)
    np.testing.assert_array_equal(x[fixed], lo[fixed])
    J = float(np.sum((Z @ x - z0) ** 2))
    J_ref = _reference_cost(Z, z0, lo, hi)
    assert J <= J_ref * (1 + 1e-12) + 1e-12 * np.sum(z0**2)
    assert J_ref <= J * (1 + 1e-9) + 1e-12 * np.sum(z0**2)
    assert _kkt_ok(Z, z0, x, lo, hi)


def test_bvls_special_cases():
    rng = np.random.default_rng(2)
    Z = rng.standard_normal((10, 6))
    z0 = rng.standard_normal(10)
    # Interior optimum: equals unconstrained least squares.
    x_ls = np.linalg.lstsq(Z, z0, rcond=None)[0]
    np.testing.assert_allclose(bvls(Z, z0, x_ls - 1, x_ls + 1), x_ls, rtol=1e-10)
    # Zero column: any value is optimal; the centre is returned.
    Z0 = Z.copy()
    Z0[:, 2] = 0.0
    assert bvls(Z0, z0, -np.ones(6), np.ones(6))[2] == 0.0
    # All axes fixed.
    np.testing.assert_array_equal(bvls(Z, z0, np.ones(6), np.ones(6)), np.ones(6))
    # Duplicate columns (exactly rank deficient).
    Zd = Z.copy()
    Zd[:, 5] = Zd[:, 4]
    lo, hi = -0.1 * np.ones(6), 0.1 * np.ones(6)
    x = bvls(Zd, z0, lo, hi)
    assert np.sum((Zd @ x - z0) ** 2) <= _reference_cost(Zd, z0, lo, hi) * (1 + 1e-12)
    with pytest.raises(ValueError, match="^Z "):
        bvls(Z[0], z0, lo, hi)
    with pytest.raises(ValueError, match="^z0 "):
        bvls(Z, z0[:5], lo, hi)
    with pytest.raises(ValueError, match="^lower "):
        bvls(Z, z0, hi, lo)


# ---------------------------------------------------------------------------- validation
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_setup_and_constructor_validation():
    rng = np.random.default_rng(0)
    A, B = double_integrator(rng)
    W = np.zeros((10, NY))
    mpc = SquareRootMPC(10, MPCWeights.paper())
    inc = SquareRootMPC(10, MPCWeights.paper(), "incremental", "printed")
    model_form = SquareRootMPC(10, MPCWeights.paper(), "incremental")
    bad_w = W.copy()
    bad_w[3, 1] = np.nan
    bad_b = B.copy()
    bad_b[0, 0] = np.inf
    for args, match in (
        ((A[:5], B, C0, W), "^A "),
        ((A, B[:, :3], C0, W), "^B "),
        ((A, B, C0[:2], W), "^C "),
        ((A, B, C0, W[:9]), "^W "),
        ((A, B, C0, bad_w), "^W "),
        ((A, bad_b, C0, W), "^B "),
        ((A * np.nan, B, C0, W), "^A "),
    ):
        with pytest.raises(ValueError, match=match):
            mpc.setup(*args)
    with pytest.raises(ValueError, match="printed form.*missing y, x_prev, u_prev"):
        inc.setup(A, B, C0, W)
    with pytest.raises(ValueError, match="model form.*missing u_prev"):
        model_form.setup(A, B, C0, W, y=np.zeros(NY), x_prev=np.zeros(NX))
    with pytest.raises(ValueError, match="incremental_form"):
        SquareRootMPC(10, MPCWeights.paper(), "incremental", "literal")
    with pytest.raises(ValueError, match="^x_prev "):
        inc.setup(A, B, C0, W, y=np.zeros(NY), x_prev=np.zeros(NX - 1), u_prev=np.zeros(NU))
    with pytest.raises(ValueError, match="^u_prev "):
        inc.setup(A, B, C0, W, y=np.zeros(NY), x_prev=np.zeros(NX), u_prev=[np.nan] * NU)
    with pytest.raises(ValueError, match="^y "):
        inc.setup(A, B, C0, W, y=np.zeros(NY + 1), x_prev=np.zeros(NX), u_prev=np.zeros(NU))
    for N in (0, -1, 2.5, True, "3"):
        with pytest.raises(ValueError, match="^N "):
            SquareRootMPC(N, MPCWeights.paper())
    with pytest.raises(ValueError, match="algorithm"):
        SquareRootMPC(10, MPCWeights.paper(), "absolute")
    with pytest.raises(ValueError, match="weights"):
        SquareRootMPC(10, np.eye(3))
    singular = MPCWeights(np.eye(NY), np.zeros((NU, NU)), np.eye(NU))
    with pytest.raises(ValueError, match="rank deficient"):
        SquareRootMPC(10, singular).setup(A, B, C0, W)
    with pytest.raises(ValueError, match="^N "):
        positional_predictions(A, B, C0, 0)
    with pytest.raises(ValueError, match="^C "):
        incremental_predictions(A, B, np.ones((NY, NX + 1)), 3)


# ---------------------------------------------------------------------------- model form
def model_increment(A, B, x_hat, u_prev):
    """dx_hat(x_hat) = A^-1 [(A - I) x_hat + B u_{t-1}] (issue 8 §1), by a linear solve."""
    return np.linalg.solve(A, (A - np.eye(len(x_hat))) @ x_hat + B @ u_prev)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("N", [1, 10])
def test_model_form_solution_matches_independent_least_squares(seed, N):
    """Eq. (21) and (24) with y_t -> C x_hat and dx_hat from the model, solved by lstsq."""
    rng = np.random.default_rng(90 + seed)
    A, B = double_integrator(rng)
    A[NY:, :NY] += rng.standard_normal((NX - NY, NY)) * 0.05  # not block triangular
    weights = MPCWeights.paper() if seed % 2 == 0 else random_weights(rng)
    W = rng.standard_normal((N, NY)) * 0.1
    u_prev = rng.standard_normal(NU)
    step = SquareRootMPC(N, weights, "incremental").setup(A, B, C0, W, u_prev=u_prev)

    def reference(x_hat):
        dx = model_increment(A, B, x_hat, u_prev)

        def residual(du_flat):
            dU = du_flat.reshape(N, NU)
            Y = simulate_incremental(A, B, C0, C0 @ x_hat, dx, dU)
            return np.concatenate(
                [((Y - W) @ weights.q_yw.T).ravel(), (dU @ weights.q_du.T).ravel()]
            )

        J, r0 = square_root_by_simulation(residual, N * NU)
        dU_ref, *_ = np.linalg.lstsq(J, -r0, rcond=None)
        return dU_ref, float(np.sum((J @ dU_ref + r0) ** 2))

    x_hat = rng.standard_normal(NX) * 0.1
    # The second point checks that the loss is affine in x_hat with the step's (z0, Z).
    for point in (x_hat, x_hat + rng.standard_normal(NX) * 0.05):
        dU_ref, J_ref = reference(point)
        dU = step.U0 - step.KU @ point
        scale = np.abs(dU_ref).max()
        np.testing.assert_allclose(dU, dU_ref, rtol=1e-8, atol=1e-8 * scale)
        np.testing.assert_allclose(step.control(point), u_prev + dU_ref[:NU], rtol=1e-8,
                                   atol=1e-8 * scale)
        assert step.cost(point) == pytest.approx(J_ref, rel=1e-8)


def test_model_form_equals_printed_form_when_estimates_follow_the_model():
    """Closed loop on an exact, noise-free LTI plant with x_hat = x: the two readings agree."""
    rng = np.random.default_rng(7)
    A, B = double_integrator(rng)
    N = 10
    weights = MPCWeights.paper()
    model = SquareRootMPC(N, weights, "incremental", "model")
    printed = SquareRootMPC(N, weights, "incremental", "printed")
    x_prev = rng.standard_normal(NX) * 0.01
    u_prev = rng.standard_normal(NU) * 0.1
    x = A @ x_prev + B @ u_prev
    ref = np.cumsum(rng.standard_normal((60 + N, NY)) * 1e-3, axis=0)
    steps = 0
    for t in range(60):
        W = ref[t:t + N]
        s_m = model.setup(A, B, C0, W, u_prev=u_prev)
        s_p = printed.setup(A, B, C0, W, y=C0 @ x, x_prev=x_prev, u_prev=u_prev)
        np.testing.assert_allclose(s_m.loss_vector(x), s_p.loss_vector(x), rtol=1e-9,
                                   atol=1e-12)
        u_m, u_p = s_m.control(x), s_p.control(x)
        np.testing.assert_allclose(u_m, u_p, rtol=1e-9, atol=1e-9 * np.abs(u_p).max())
        np.testing.assert_allclose(s_m.sequence(x), s_p.sequence(x), rtol=1e-9,
                                   atol=1e-9 * np.abs(u_p).max())
        x_prev, u_prev, x = x, u_m, A @ x + B @ u_m
        steps += 1
    assert steps == 60
    # Off the model the two readings differ: a measurement that is not C x_hat moves only the
    # printed form, and a point that is not A x_prev + B u_prev changes dx_hat differently.
    W = ref[:N]
    s_m = model.setup(A, B, C0, W, u_prev=u_prev)
    s_p = printed.setup(A, B, C0, W, y=C0 @ x + 1e-3, x_prev=x_prev, u_prev=u_prev)
    assert not np.allclose(s_m.control(x), s_p.control(x), rtol=1e-6)


def test_model_form_needs_no_inverse_on_the_machine():
    """On the machine's LSU matrices: cond(A) is small over the workspace, and the telescoped
    free response (rows C A^j, S u_{t-1}) equals the printed F1 C + F2 D with D solved."""
    from _systems import workspace_poses

    from pkm_env.lsu import discretize
    from pkm_env.robot import PKMRobot, RobotParams

    robot = PKMRobot(RobotParams())
    rng = np.random.default_rng(3)
    poses = workspace_poses(robot, rng, 40)
    vel_env = np.array([0.5, 0.5, 2.0])  # m/s, m/s, rad/s: far beyond the tracks' speeds
    N = 10
    conds = []
    for pose in poses:
        x_hat = np.concatenate([pose, rng.uniform(-1, 1, 3) * vel_env])
        A, B = discretize(robot, x_hat, 0.01)
        conds.append(np.linalg.cond(A))
        u_prev = rng.uniform(-1, 1, NU)
        F1, F2, G2 = incremental_predictions(A, B, C0, N)
        free_literal = F1 @ (C0 @ x_hat) + F2 @ model_increment(A, B, x_hat, u_prev)
        W = np.zeros((N, NY))
        mpc = SquareRootMPC(N, MPCWeights.paper(), "incremental")
        _, rhs, _, _ = mpc.stack(A, B, C0, W, u_prev=u_prev)
        # b(x_hat) = Q_YW (W - free response) with W = 0, Q_yw = I.
        free_code = -(rhs[: N * NY, 0] - rhs[: N * NY, 1:] @ x_hat)
        np.testing.assert_allclose(free_code, free_literal, rtol=1e-10,
                                   atol=1e-12 * np.abs(free_literal).max())
        step = mpc.setup(A, B, C0, W, u_prev=u_prev)
        assert np.isfinite(step.control(x_hat)).all()
    assert max(conds) < 10.0, max(conds)
