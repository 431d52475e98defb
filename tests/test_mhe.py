"""The minimax moving-horizon estimator (controllers/mhe.py): its LP against an independent
formulation solved by HiGHS, the true state inside the window's constraints, argument
checks, and its registry entries."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import linprog

import pkm_env  # noqa: F401
from controllers import registry
from controllers.estimators import check_estimator, check_started
from controllers.mhe import (
    LP_OPTIMAL,
    MovingHorizonEstimator,
    highs_minimax,
    minimax_lp,
)
from controllers.policies import MPCPolicy
from experiments.evaluation import run_episode


def _true_state(info) -> np.ndarray:
    return np.concatenate([info["true_pose"], info["true_velocity"]])


def _drive(window: int, steps: int, seed: int = 20000, **kwargs):
    """Run the reference MPC on ``paper`` and feed its data to a MHE beside it; yields
    ``(mhe, true state, record)`` after every update, ``record`` the list of ``(linearisation
    point, u, y)`` of the updates so far."""
    env = gym.make("PKMTrack-v1")
    model = env.unwrapped.nominal_model
    policy = MPCPolicy.from_env(env)
    obs, info = env.reset(seed=seed)
    mhe = MovingHorizonEstimator(model, window, **kwargs).start(model.split(obs)[0])
    record = []
    for k in range(steps):
        action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
        obs, _, terminated, truncated, info = env.step(action)
        assert not (terminated or truncated)
        y, _, prev = model.split(obs)
        u = prev * model.torque_limit
        x_lin = mhe.point.copy()
        A, B = model.discretize(x_lin)
        mhe.update(A, B, u, y)
        record.append((x_lin, u, y.copy()))
        yield mhe, _true_state(info), record


def _rk4_linearisation(robot, Ts, x, u, h=1e-6):
    """``(f(x, u), df/dx)`` by central differences of the RK4 step (the test's own)."""
    f = robot.step(x, u, Ts)
    J = np.empty((6, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = h * max(1.0, abs(x[i]))
        J[:, i] = (robot.step(x + e, u, Ts) - robot.step(x - e, u, Ts)) / (2 * e[i])
    return f, J


def _trajectory_lp(model, mhe, record, y0):
    """The window's minimax fit with the whole trajectory as variables: ``X_k = xlin_k + D
    e_k`` for every step of the window, ``X_{k+1} = f_k + J_k (X_k - xlin_k)`` as equality
    constraints, ``|y_k - C X_k| <= (r + 2^-24 |y_k|) s`` and, while the window holds the
    first measurement, the prior box of eq. (14) on ``X_0`` scaled by its half-widths.
    Returns ``(X_t, s*)``."""
    robot = model.robot()
    W = mhe.window
    times = list(range(len(record) + 1))[-W:]  # time indices in the window
    lin = [None] + [rec[0] for rec in record]  # the point each step was linearised at
    ys = [y0] + [rec[2] for rec in record]
    us = [None] + [rec[1] for rec in record]
    n = len(times)
    # Linearisation points of the window's states: the estimate at each time (x_t for the
    # last).  The MHE linearised step k -> k+1 at its estimate at time k.
    points = [lin[k + 1] for k in times[:-1]] + [mhe.point]
    D = np.concatenate([model.r, model.r])
    nv = 6 * n + 1
    A_eq, b_eq = [], []
    for j in range(n - 1):
        k = times[j]
        f, J = _rk4_linearisation(robot, model.Ts, points[j], us[k + 1])
        row = np.zeros((6, nv))
        row[:, 6 * (j + 1):6 * (j + 2)] = np.diag(D)
        row[:, 6 * j:6 * (j + 1)] = -J * D
        A_eq.append(row)
        b_eq.append(f - points[j + 1])  # J (X_k - xlin_k) with X_k = points[j] + D e_j
    A_ub, b_ub = [], []
    for j, k in enumerate(times):
        bound = model.r + 2.0 ** -24 * np.abs(ys[k])
        for i in range(3):
            for sign in (1.0, -1.0):
                row = np.zeros(nv)
                row[6 * j + i] = sign * D[i] / bound[i]
                row[-1] = -1.0
                A_ub.append(row)
                b_ub.append(sign * (ys[k][i] - points[j][i]) / bound[i])
    if times[0] == 0:
        center = np.concatenate([y0, np.zeros(3)])
        half = np.concatenate([model.r + 2.0 ** -24 * np.abs(y0), np.full(3, 1e-3)])
        for i in range(6):
            for sign in (1.0, -1.0):
                row = np.zeros(nv)
                row[i] = sign * D[i] / half[i]
                row[-1] = -1.0
                A_ub.append(row)
                b_ub.append(sign * (center[i] - points[0][i]) / half[i])
    c = np.zeros(nv)
    c[-1] = 1.0
    res = linprog(c, A_ub=np.array(A_ub), b_ub=np.array(b_ub),
                  A_eq=np.vstack(A_eq) if A_eq else None,
                  b_eq=np.concatenate(b_eq) if b_eq else None,
                  bounds=[(None, None)] * nv, method="highs")
    assert res.status == 0, res.message
    return points[-1] + D * res.x[6 * (n - 1):6 * n], float(res.x[-1])


def test_lp_equals_an_independent_trajectory_lp_on_recorded_windows():
    """At steps inside the first window (prior rows present) and after it slid past the
    first measurement, the MHE's point and s* equal those of the whole-trajectory LP (its
    own RK4 linearisation, equality-constrained, by scipy's HiGHS)."""
    env = gym.make("PKMTrack-v1")
    model = env.unwrapped.nominal_model
    y0 = model.split(env.reset(seed=20000)[0])[0]
    checked = 0
    for step, (mhe, _, record) in enumerate(_drive(window=20, steps=45), start=1):
        if step in (3, 12, 20, 21, 45):
            x, s = _trajectory_lp(model, mhe, record, y0)
            assert mhe.diagnostics.objective == pytest.approx(s, rel=1e-6, abs=1e-9)
            # HiGHS's point is optimal in the MHE's rows too (the optimum may be a face).
            assert mhe.objective_at(x) == pytest.approx(s, rel=1e-5, abs=1e-8)
            # HiGHS's tolerances (1e-7 in the scaled rows) leave a few nm: 1e-4 of the
            # estimation error.
            np.testing.assert_allclose(mhe.point[:3], x[:3], rtol=0, atol=1e-8)  # m, rad
            np.testing.assert_allclose(mhe.point[3:], x[3:], rtol=0, atol=1e-7)  # m/s
            checked += 1
    assert checked == 5


def test_compiled_lp_equals_highs_cold_and_warm():
    """:func:`minimax_lp` from a cold start and from the previous optimum's active set on a
    perturbed problem reaches HiGHS's optimum."""
    rng = np.random.default_rng(0)
    for trial in range(20):
        m = int(rng.integers(8, 200))
        a = rng.normal(size=(m, 6))
        b = rng.uniform(-1, 1, m)
        q = rng.uniform(0, 0.1, m) * (trial % 2)
        z = np.zeros(7)
        work = np.zeros(7, dtype=np.int64)
        status, _, k = minimax_lp(a, b, q, z, work, 0, 200)
        xi, s = highs_minimax(a, b, q)
        assert status == LP_OPTIMAL
        assert z[6] == pytest.approx(s, abs=1e-9)
        b2 = b + rng.normal(scale=1e-3, size=m)
        z2 = np.zeros(7)
        status, iterations, _ = minimax_lp(a, b2, q, z2, work, k, 200)
        assert status == LP_OPTIMAL
        assert z2[6] == pytest.approx(highs_minimax(a, b2, q)[1], abs=1e-9)


def test_true_state_satisfies_the_windows_worst_case_rows():
    """With ``process_bound="worst-case"`` the true state of a simulated episode satisfies
    every row of every window with ``s <= 1`` (plus 1e-6 for the linearisation, second order
    in the estimation error), and the point is the LP's optimum (no state does better)."""
    worst = []
    for mhe, x_true, _ in _drive(window=100, steps=300, process_bound="worst-case"):
        s_true = mhe.objective_at(x_true)
        worst.append(s_true)
        assert mhe.objective_at(mhe.point) == pytest.approx(mhe.diagnostics.objective,
                                                            abs=1e-9)
        assert s_true >= mhe.diagnostics.objective - 1e-9
    assert max(worst) <= 1.0 + 1e-6
    assert max(worst) > 0.5  # the rows are not vacuous


def test_default_rows_are_tight():
    """Without the process-noise widening the truth may exceed ``s = 1`` only slightly (the
    process noise's random walk), and the default point is closer to the truth than the
    worst-case variant's after the first window (the reason for the default)."""
    errors = {}
    for bound in ("none", "worst-case"):
        e = [np.abs(mhe.point - x)[:3] for mhe, x, _ in
             _drive(window=100, steps=250, process_bound=bound)]
        errors[bound] = np.sqrt(np.mean(np.square(e[100:]), axis=0))
    assert np.all(errors["none"] < errors["worst-case"])


@pytest.mark.parametrize("window", [0, 1, -3, 2.5, True, "300", np.nan, None])
def test_bad_window_refused(window):
    env = gym.make("PKMTrack-v1")
    with pytest.raises(ValueError, match="window"):
        MovingHorizonEstimator(env.unwrapped.nominal_model, window)


@pytest.mark.parametrize("name, value", [
    ("rho", np.nan), ("rho", [1e-6] * 5 + [np.nan]), ("rho", -1.0), ("r", np.nan),
    ("r", [1e-3, np.inf, 1e-3]), ("r", 0.0), ("initial_velocity_bound", np.nan),
    ("process_bound", "sometimes"),
])
def test_bad_bounds_refused(name, value):
    env = gym.make("PKMTrack-v1")
    with pytest.raises(ValueError, match=name):
        MovingHorizonEstimator(env.unwrapped.nominal_model, **{name: value})


def test_bad_update_refused_and_state_kept():
    env = gym.make("PKMTrack-v1")
    model = env.unwrapped.nominal_model
    proto = MovingHorizonEstimator(model, 10)
    with pytest.raises(RuntimeError, match="start"):
        proto.point  # noqa: B018
    est = proto.start(np.zeros(3))
    A, B = model.discretize(est.point)
    before = est.point.copy()
    for args, name in (((A, B, np.zeros(4), [np.nan, 0, 0]), "y"),
                       ((A, B, np.full(4, np.inf), np.zeros(3)), "u"),
                       ((A[:5], B, np.zeros(4), np.zeros(3)), "A")):
        with pytest.raises(ValueError, match=name):
            est.update(*args)
    np.testing.assert_array_equal(est.point, before)
    est.update(A, B, np.zeros(4), np.zeros(3))  # still usable


def test_protocol_and_prototype_untouched():
    env = gym.make("PKMTrack-v1")
    proto = MovingHorizonEstimator(env.unwrapped.nominal_model)
    check_estimator(proto)
    started = proto.start(np.array([0.01, 0.0, 0.0]))
    check_started(started)
    assert proto._point is None and started is not proto
    np.testing.assert_array_equal(started.lower, started.point)
    assert proto.name == "mhe" and MovingHorizonEstimator(env.unwrapped.nominal_model,
                                                         50).name == "mhe50"


@pytest.mark.parametrize("name", ["mpc-incremental-mhe-point",
                                  "mpc-incremental-mhe-point-constrained"])
def test_registry_entry_episode_is_deterministic(name):
    env = gym.make("PKMTrack-v1")
    runs = []
    for _ in range(2):
        policy = registry.make(name, env, seed=20001)
        assert policy.name == name
        rec = run_episode(env, policy, 20001)
        assert rec.termination == ""
        runs.append(rec)
    np.testing.assert_array_equal(runs[0].action, runs[1].action)
    np.testing.assert_array_equal(runs[0].true_error, runs[1].true_error)
    # Better than the measurement noise alone: the estimate tracks to well under r.
    assert np.sqrt(np.mean(runs[0].true_error[50:, :2] ** 2)) < 2e-4


def test_rows_of_a_batch_are_independent_episodes():
    """The board's batched path: two observation rows through one policy act as two single
    episodes (each row its own started estimator)."""
    envs = [gym.make("PKMTrack-v1") for _ in range(2)]
    batch = registry.make("mpc-incremental-mhe-point", envs[0])
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, (20000, 20001), strict=True)]
    singles = [registry.make("mpc-incremental-mhe-point", envs[0]) for _ in range(2)]
    for k in range(30):
        start = np.array([k == 0, k == 0])
        actions, _ = batch.predict(np.stack(obs), episode_start=start)
        for i, env in enumerate(envs):
            single, _ = singles[i].predict(obs[i], episode_start=start[:1])
            np.testing.assert_array_equal(actions[i], single)
            obs[i] = env.step(actions[i])[0]
