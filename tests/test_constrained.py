"""Torque limits inside the MPC (controllers.constrained, MPCPolicy(constraints="torque"))."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import lsq_linear

import pkm_env  # noqa: F401
from controllers import kernels
from controllers.constrained import (
    PLAN_ACTIVE,
    PLAN_INACTIVE,
    QP_OPTIMAL,
    box_qp,
    constrained_plan,
    constrained_plan_reference,
)
from controllers.mpc import MPCWeights, SquareRootMPC
from controllers.policies import MPCPolicy
from pkm_env.lsu import OUTPUT_MATRIX

C = np.ascontiguousarray(OUTPUT_MATRIX, dtype=np.float64)
MODES = {"positional": kernels.POSITIONAL, "model": kernels.MODEL, "printed": kernels.PRINTED}


def _kkt_violation(P, q, lo, hi, x):
    """Largest violation of the box-QP optimality conditions, relative to the gradient's
    scale: feasibility, zero gradient on free variables, multiplier signs on active ones."""
    g = P @ x - q
    scale = np.abs(P).max() * np.abs(hi - lo).max() + np.abs(q).max()
    free = (x > lo) & (x < hi)
    v = [np.abs(g[free]).max(initial=0.0),
         np.maximum(-g[x <= lo], 0).max(initial=0.0),  # at a lower bound g >= 0
         np.maximum(g[x >= hi], 0).max(initial=0.0)]
    infeasible = max(np.maximum(lo - x, 0).max(), np.maximum(x - hi, 0).max())
    return max(v) / scale, infeasible


@pytest.mark.parametrize("seed", range(40))
def test_box_qp_matches_scipy_bvls_and_satisfies_kkt(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 41))
    M = rng.normal(size=(n + int(rng.integers(0, 30)), n)) * rng.uniform(0.1, 10, n)
    d = rng.normal(size=M.shape[0]) * rng.uniform(0.5, 20)
    P, q = M.T @ M + 1e-3 * np.eye(n), M.T @ d
    half = rng.uniform(0.05, 2.0, n)
    lo, hi = -half, half
    lo[rng.random(n) < 0.1] = 0.0  # some one-sided boxes
    x, status = box_qp(P, q, lo, hi, np.zeros(n))
    assert status == QP_OPTIMAL
    stat, infeasible = _kkt_violation(P, q, lo, hi, x)
    assert infeasible == 0.0 and stat < 1e-9
    # An independent solver: scipy's BVLS on the equivalent least squares.
    R = np.linalg.cholesky(P).T
    ref = lsq_linear(R, np.linalg.solve(R.T, q), bounds=(lo, hi), method="bvls", tol=1e-15)
    np.testing.assert_allclose(x, ref.x, rtol=0, atol=1e-7 * half.max())


def _machine_problems(n_steps=60, seed=0):
    """Models, references and points along an MPC episode on the heavier machine."""
    env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
    policy = MPCPolicy.from_env(env)
    obs, _ = env.reset(seed=seed)
    model = env.unwrapped.nominal_model
    out = []
    for _ in range(n_steps):
        y, preview, prev = model.split(obs)
        action, _ = policy.predict(obs)
        d = policy.diagnostics()
        A, B = model.discretize(d.point)
        out.append((A, B, np.ascontiguousarray(preview, dtype=np.float64), y, d.point,
                    prev * model.torque_limit))
        obs, *_ = env.step(action)
    return out


def _stacked_cost(mpc, A, B, W, y, x_prev, u_prev, point, plan):
    """||A_s dU - b(point)||^2 of the plan (absolute torques (N, nu))."""
    stacked, rhs, _, _ = mpc.stack(A, B, C, W, y=y, x_prev=x_prev, u_prev=u_prev)
    decision = plan.ravel() if mpc.algorithm == "positional" else \
        np.diff(np.vstack([u_prev[None], plan]), axis=0).ravel()
    r = np.asarray(stacked) @ decision - (rhs[:, 0] - rhs[:, 1:] @ point)
    return float(r @ r)


@pytest.mark.parametrize("mode", sorted(MODES))
def test_compiled_plan_matches_the_scipy_reference(mode):
    """On real steps with a tight limit the compiled plan is scipy's BVLS plan, within the
    limit, and the unconstrained plan is returned as inactive when it fits."""
    weights = MPCWeights.paper()
    algorithm = "positional" if mode == "positional" else "incremental"
    form = "printed" if mode == "printed" else "model"
    mpc = SquareRootMPC(10, weights, algorithm, form)
    q_in = weights.q_u if algorithm == "positional" else weights.q_du
    qy, lam = np.diag(weights.q_yw).copy(), np.diag(q_in).copy()
    active = 0
    for A, B, W, y, point, u_prev in _machine_problems():
        x_prev = point * 0.999
        free = mpc.setup(A, B, C, W, y=y, x_prev=x_prev, u_prev=u_prev).sequence(point)
        limit = 0.6 * float(np.abs(free).max())  # binds somewhere on the horizon
        status, plan = constrained_plan(A, B, C, W, y, x_prev, u_prev, MODES[mode], qy, lam,
                                        point, limit)
        assert status == PLAN_ACTIVE
        active += 1
        assert np.abs(plan).max() <= limit
        ref = constrained_plan_reference(mpc, A, B, C, W, point, limit, y=y, x_prev=x_prev,
                                         u_prev=u_prev)
        # The cost is very flat along some plans (Q_du = 2.5e-5: eigenvalues ~1e-9 of the
        # largest), so two exact solvers may return different plans of the same cost: compare
        # the cost (27)/(26) of both in the stacked least squares of the numpy path.
        cost, cost_ref = (_stacked_cost(mpc, A, B, W, y, x_prev, u_prev, point, p)
                          for p in (plan, ref))
        assert cost <= cost_ref * (1 + 1e-9) + 1e-18
        big = 2.0 * float(np.abs(free).max())
        status, plan = constrained_plan(A, B, C, W, y, x_prev, u_prev, MODES[mode], qy, lam,
                                        point, big)
        assert status == PLAN_INACTIVE
        # Normal equations square the condition (~1e4 for the incremental problem).
        np.testing.assert_allclose(plan, free, rtol=0, atol=1e-7 * np.abs(free).max())
    assert active == 60


@pytest.mark.parametrize("algorithm", ["incremental", "positional"])
def test_identical_to_the_unconstrained_mpc_when_no_bound_is_active(algorithm):
    """With a limit the plan never reaches, every action is the unconstrained one, bit for
    bit (same machine, same noise)."""
    from pkm_env.params import RobotParams

    def actions(constraints):
        env = gym.make("PKMTrack-v1", robot_params=RobotParams(torque_limit=100.0))
        policy = MPCPolicy.from_env(env, algorithm=algorithm, constraints=constraints)
        obs, _ = env.reset(seed=2)
        out = []
        for _ in range(300):
            action, _ = policy.predict(obs)
            out.append(action)
            assert not policy.diagnostics().constraint_active
            obs, *_ = env.step(action)
        return np.array(out)

    np.testing.assert_array_equal(actions(None), actions("torque"))


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_applied_torque_is_the_planned_one(backend):
    """Where the unconstrained MPC clips (the heavier machine), the constrained one plans
    within the limit: no clip is left (on both paths; that they solve the same problem is
    the plan test above: the optimum is flat along some plans, so the plans may differ)."""
    env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
    limit = env.unwrapped.nominal_model.torque_limit
    policy = MPCPolicy.from_env(env, constraints="torque", backend=backend)
    obs, _ = env.reset(seed=0)
    active = 0
    for _ in range(200 if backend == "numpy" else 700):
        action, _ = policy.predict(obs)
        d = policy.diagnostics()
        assert np.abs(d.torque).max() <= limit * (1 + 1e-12)
        np.testing.assert_allclose(action, d.torque / limit, rtol=0, atol=1e-7)  # float32
        assert not d.saturated
        active += d.constraint_active
        obs, _, term, trunc, info = env.step(action)
        assert not info["clipped"]
        if term or trunc:
            break
    assert active > 10


def test_bad_constraints_argument_is_named():
    env = gym.make("PKMTrack-v1")
    with pytest.raises(ValueError, match="constraints"):
        MPCPolicy.from_env(env, constraints="rate")


def test_smooth_weights_are_the_paper_s_with_a_larger_increment_weight():
    paper, smooth = MPCWeights.paper(), MPCWeights.smooth()
    np.testing.assert_array_equal(smooth.q_yw, paper.q_yw)
    np.testing.assert_array_equal(smooth.q_u, paper.q_u)
    np.testing.assert_array_equal(smooth.q_du, 8.0 * paper.q_du)
    assert smooth.is_preset("smooth") and not smooth.is_preset("paper")
    assert paper.is_preset("paper")
    env = gym.make("PKMTrack-v1")
    assert MPCPolicy.from_env(env, constraints="torque", weights=smooth).name == \
        "mpc-incremental-set-point-constrained-smooth"


def test_smooth_constrained_mpc_varies_the_torque_less_under_mismatch():
    # What the entry is for: under a heavier machine the integral action and the filter's
    # resets make the torque chatter; the larger increment weight smooths it.
    tv = {}
    for name, weights in (("constrained", MPCWeights.paper()), ("smooth", MPCWeights.smooth())):
        env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
        policy = MPCPolicy.from_env(env, constraints="torque", weights=weights)
        obs, _ = env.reset(seed=30000)
        torques = []
        for t in range(300):
            action, _ = policy.predict(obs, episode_start=np.array([t == 0]))
            obs, _, terminated, _, info = env.step(action)
            assert not terminated
            torques.append(info["torque"])
        tv[name] = np.abs(np.diff(np.array(torques), axis=0)).sum()
    assert tv["smooth"] < 0.7 * tv["constrained"]
