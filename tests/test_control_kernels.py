"""The compiled control step (controllers/kernels.py) against the numpy/scipy reference path
and against a 60-digit mpmath solution of the stacked least squares (eq. 33/35)."""

import gymnasium as gym
import mpmath
import numba
import numpy as np
import pytest
from _systems import C0, NU, NX, NY, double_integrator, workspace_poses
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

import pkm_env  # noqa: F401
from controllers import kernels
from controllers.bvls import bvls
from controllers.mpc import MPCWeights, SquareRootMPC
from controllers.policies import MPCPolicy
from controllers.set_filter import UniformSetFilter
from pkm_env.lsu import OUTPUT_MATRIX, discretize
from pkm_env.robot import PKMRobot, RobotParams

MODES = {
    "positional": ("positional", "model", kernels.POSITIONAL),
    "model": ("incremental", "model", kernels.MODEL),
    "printed": ("incremental", "printed", kernels.PRINTED),
}
STRATEGY = {"center": kernels.CENTER, "vertices": kernels.VERTICES, "optimal": kernels.OPTIMAL}


def machine_problem(seed):
    """LSU matrices of the machine at a random workspace state, references and a box."""
    rng = np.random.default_rng(seed)
    robot = PKMRobot(RobotParams())
    pose = workspace_poses(robot, rng, 1)[0]
    x = np.concatenate([pose, rng.uniform(-0.2, 0.2, 3)])
    A, B = discretize(robot, x, 0.01)
    W = pose + np.cumsum(rng.standard_normal((10, NY)) * 1e-3, axis=0)
    rad = np.concatenate([rng.uniform(0, 1e-3, NY), rng.uniform(0, 2e-2, NX - NY)])
    return dict(A=A, B=B, W=W, x=x, y=pose + rng.uniform(-1e-3, 1e-3, NY),
                x_prev=x + rng.standard_normal(NX) * 1e-4, u_prev=rng.uniform(-1, 1, NU),
                lo=x - rad, hi=x + rad)


def weights_for(rng):
    """Paper weights or random diagonal ones."""
    if rng is None:
        return MPCWeights.paper()
    return MPCWeights(np.diag(rng.uniform(0.2, 2, NY)), np.diag(rng.uniform(1e-3, 1e-1, NU)),
                      np.diag(rng.uniform(1e-5, 1e-3, NU)))


def lam_of(weights, algorithm):
    return np.diag(weights.q_u if algorithm == "positional" else weights.q_du).copy()


def run_kernel(p, mode_name, weights, strategy):
    algorithm, _, mode = MODES[mode_name]
    q_in = weights.q_u if algorithm == "positional" else weights.q_du
    return kernels.mpc_step(
        p["A"], p["B"], np.ascontiguousarray(OUTPUT_MATRIX), p["W"], p["y"], p["x_prev"],
        p["u_prev"], mode, np.diag(weights.q_yw).copy(), np.diag(q_in).copy(), p["lo"],
        p["hi"], STRATEGY[strategy])


def numpy_step(p, mode_name, weights):
    algorithm, form, _ = MODES[mode_name]
    return SquareRootMPC(10, weights, algorithm, form).setup(
        p["A"], p["B"], OUTPUT_MATRIX, p["W"], y=p["y"], x_prev=p["x_prev"], u_prev=p["u_prev"])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), mode_name=st.sampled_from(sorted(MODES)),
       strategy=st.sampled_from(sorted(STRATEGY)), paper_weights=st.booleans())
def test_compiled_step_matches_the_numpy_path(seed, mode_name, strategy, paper_weights):
    p = machine_problem(seed)
    weights = weights_for(None if paper_weights else np.random.default_rng(seed))
    status, cost, point, torque, z0, Z, KT, beta, top, plan = run_kernel(p, mode_name,
                                                                         weights, strategy)
    assert status == kernels.STATUS_OK
    algorithm = MODES[mode_name][0]
    U0, KU = kernels.decision(KT, beta, top, z0, Z, lam_of(weights, algorithm))
    step = numpy_step(p, mode_name, weights)
    x_ref, J_ref = step.select(p["lo"], p["hi"], strategy)
    assert cost == pytest.approx(J_ref, rel=1e-12, abs=1e-14 * float(step.z0 @ step.z0))
    width = p["hi"] - p["lo"]
    if strategy != "optimal":
        np.testing.assert_array_equal(point, x_ref)
    else:  # the exact minimiser is unique here (Z has full column rank)
        np.testing.assert_allclose(point, x_ref, rtol=0, atol=1e-9 * width.max())
    u_ref = step.control(x_ref)
    np.testing.assert_allclose(torque, u_ref, rtol=1e-11, atol=1e-11 * np.abs(u_ref).max())
    seq = step.sequence(x_ref)  # the whole planned torque sequence, eq. (38)/(39) per step
    np.testing.assert_allclose(plan, seq, rtol=1e-10, atol=1e-10 * np.abs(seq).max())
    np.testing.assert_array_equal(plan[0], torque)
    np.testing.assert_allclose(U0, step.U0, rtol=1e-11, atol=1e-11 * np.abs(step.U0).max())
    np.testing.assert_allclose(KU, step.KU, rtol=1e-11, atol=1e-11 * np.abs(step.KU).max())
    # Loss vectors differ by an orthogonal map: their Gram data agree.
    G = np.column_stack([z0, Z])
    G_ref = np.column_stack([step.z0, step.Z])
    np.testing.assert_allclose(G.T @ G, G_ref.T @ G_ref, rtol=1e-11,
                               atol=1e-11 * np.abs(G_ref.T @ G_ref).max())


def mp_reference(stacked, rhs, point):
    """Stacked least squares solved by the normal equations in 60-digit arithmetic."""
    with mpmath.workdps(60):
        K = mpmath.matrix(stacked.tolist())
        b = mpmath.matrix((rhs[:, 0] - rhs[:, 1:] @ point).tolist())
        U = mpmath.lu_solve(K.T * K, K.T * b)
        r = K * U - b
        return np.array([float(v) for v in U]), float(sum(v ** 2 for v in r))


@pytest.mark.parametrize("mode_name", sorted(MODES))
@pytest.mark.parametrize("seed", range(8))
def test_qr_and_compiled_solutions_match_a_60_digit_reference(mode_name, seed):
    """Both solvers keep an error of a few cond(K) eps (~1e-12 on the incremental problem,
    whose stacked matrix has condition ~1e4 here with Q_du = 2.5e-5); plain normal equations
    square the condition and lose about four more digits."""
    p = machine_problem(100 + seed)
    weights = MPCWeights.paper()
    algorithm, form, _ = MODES[mode_name]
    mpc = SquareRootMPC(10, weights, algorithm, form)
    stacked, rhs, _, _ = mpc.stack(p["A"], p["B"], OUTPUT_MATRIX, p["W"], y=p["y"],
                                   x_prev=p["x_prev"], u_prev=p["u_prev"])
    cond = np.linalg.cond(stacked)
    x = p["x"]
    U_ref, J_ref = mp_reference(stacked, rhs, x)
    step = numpy_step(p, mode_name, weights)
    out = run_kernel(p, mode_name, weights, "center")
    U0, KU = kernels.decision(*out[6:9], out[4], out[5], lam_of(weights, algorithm))
    scale = np.abs(U_ref).max()
    tol = max(8.0 * cond, 500.0) * np.finfo(float).eps
    for U, J in ((step.U0 - step.KU @ x, step.cost(x)), (U0 - KU @ x, out[1])):
        assert np.abs(U - U_ref).max() <= tol * scale
        assert abs(J - J_ref) <= tol * J_ref
    if algorithm == "incremental":
        assert cond > 1e3  # the accuracy claim is about an ill-conditioned problem
        # Normal equations in double precision lose digits on it: the reference can fail.
        NE = np.linalg.solve(stacked.T @ stacked, stacked.T @ (rhs[:, 0] - rhs[:, 1:] @ x))
        assert np.abs(NE - U_ref).max() > 10 * tol * scale


def _scipy_bvls(Z, z0, lo, hi):
    """``scipy.optimize.lsq_linear(method="bvls")``, the independent reference; it takes no
    fixed axis (``lo == hi``), so those are substituted out first."""
    fixed = lo == hi
    x = lo.copy()
    if not fixed.all():
        keep = ~fixed
        res = lsq_linear(Z[:, keep], z0 - Z[:, fixed] @ lo[fixed], bounds=(lo[keep], hi[keep]),
                         method="bvls", tol=1e-14, lsq_solver="exact")
        x[keep] = np.clip(res.x, lo[keep], hi[keep])
    return x


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_fixed=st.integers(0, 3),
       m=st.sampled_from([7, 30]), spread=st.floats(1e-3, 1e3))
def test_compiled_bvls_matches_scipy_bvls(seed, n_fixed, m, spread):
    """The compiled BVLS (what the MPC step and ``controllers.bvls.bvls`` run) reaches
    scipy's BVLS cost on random boxes, wide and narrow, with fixed axes."""
    rng = np.random.default_rng(seed)
    n = 6
    Z = rng.standard_normal((m, n)) * np.logspace(-2, 2, n)[rng.permutation(n)]
    z0 = rng.standard_normal(m) * 3
    lo = rng.uniform(-1, 0, n) / spread
    hi = lo + rng.uniform(0.01, 1, n) / spread
    hi[rng.permutation(n)[:n_fixed]] = lo[rng.permutation(n)[:n_fixed]]
    hi = np.maximum(hi, lo)
    x, ok = kernels.bvls_box(Z, z0, lo, hi)
    assert ok
    assert np.all(x >= lo) and np.all(x <= hi)
    x_ref = _scipy_bvls(Z, z0, lo, hi)
    J = float(np.sum((Z @ x - z0) ** 2))
    J_ref = float(np.sum((Z @ x_ref - z0) ** 2))
    # Both are exact active-set methods: equal optima, to rounding (never worse than scipy).
    assert J == pytest.approx(J_ref, rel=1e-10, abs=1e-13 * float(z0 @ z0))
    # Z has full column rank: the minimiser is unique, so the points agree too.
    width = np.maximum(hi - lo, 1e-300)
    np.testing.assert_allclose((x - x_ref) / width, 0.0, atol=1e-6)
    # The validated entry point runs the same kernel.
    np.testing.assert_array_equal(bvls(Z, z0, lo, hi), kernels.bvls_box(Z, z0, lo, hi, True)[0])


def test_compiled_bvls_reports_rank_deficiency():
    rng = np.random.default_rng(0)
    Z = rng.standard_normal((10, 6))
    Z[:, 5] = Z[:, 4]
    x, ok = kernels.bvls_box(Z, rng.standard_normal(10), -np.ones(6) * 10, np.ones(6) * 10)
    assert not ok


@pytest.mark.parametrize("recovery", [None, 100.0])
def test_compiled_filter_update_matches_the_numpy_updates(recovery):
    """Random steps including empty intersections, counted and resolved alike."""
    rng = np.random.default_rng(5)
    A, B = double_integrator(rng)
    rho = np.full(NX, 1e-6)
    r = np.full(NY, 1e-3)
    x = rng.standard_normal(NX) * 0.01
    lo, hi = x - 1e-3, x + 1e-3
    f_np = UniformSetFilter(rho, r, lo, hi, velocity_recovery=recovery)
    f_nb = UniformSetFilter(rho, r, lo, hi, velocity_recovery=recovery)
    for _ in range(300):
        u = rng.standard_normal(NU)
        x = A @ x + B @ u
        # Every tenth measurement jumps: the strip misses the box.
        y = C0 @ x + rng.uniform(-1e-3, 1e-3, NY) + (5e-3 if rng.random() < 0.1 else 0.0)
        f_np.time_update(A, B, u)
        f_np.data_update(y)
        f_nb.update(A, B, u, y)
        # Summation order differs from BLAS: agreement to rounding of the box's magnitude.
        scale = 1e-14 * np.abs(np.concatenate([f_np.lower, f_np.upper])).max()
        np.testing.assert_allclose(f_nb.lower, f_np.lower, rtol=0, atol=scale)
        np.testing.assert_allclose(f_nb.upper, f_np.upper, rtol=0, atol=scale)
    assert f_nb.inconsistencies == f_np.inconsistencies > 10


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_compiled_filter_update_rejects_bad_input_and_keeps_the_box():
    rng = np.random.default_rng(1)
    A, B = double_integrator(rng)
    f = UniformSetFilter(np.full(NX, 1e-6), np.full(NY, 1e-3), -np.ones(NX), np.ones(NX))
    before = (f.lower, f.upper)
    for args, match in (((A * np.nan, B, np.zeros(NU), np.zeros(NY)), "^A "),
                        ((A, B, np.full(NU, np.inf), np.zeros(NY)), "^u "),
                        ((A, B, np.zeros(NU), np.full(NY, np.nan)), "^y "),
                        ((A, B, np.zeros(NU), np.zeros(NY + 1)), "^y "),
                        ((A[:5], B, np.zeros(NU), np.zeros(NY)), "^A ")):
        with pytest.raises(ValueError, match=match):
            f.update(*args)
        np.testing.assert_array_equal(f.lower, before[0])
        np.testing.assert_array_equal(f.upper, before[1])


@pytest.mark.parametrize("algorithm, form", [("positional", "model"),
                                             ("incremental", "model"),
                                             ("incremental", "printed")])
@pytest.mark.parametrize("estimate, selection", [("point", None), ("set", "vertices"),
                                                 ("set", "optimal")])
def test_compiled_policy_tracks_the_numpy_policy(algorithm, form, estimate, selection):
    """Same observations to both backends.  Each keeps its own filter and linearisation, so
    rounding differences (~1e-15) accumulate along the episode; 1e-9 bounds them over 40
    steps (the per-step agreement is tested above)."""
    env = gym.make("PKMTrack-v1")
    kw = dict(algorithm=algorithm, estimate=estimate, selection=selection,
              incremental_form=form)
    fast = MPCPolicy.from_env(env, **kw)
    ref = MPCPolicy.from_env(env, backend="numpy", **kw)
    obs, _ = env.reset(seed=3)
    for _ in range(40):
        a_fast, _ = fast.predict(obs)
        a_ref, _ = ref.predict(obs)
        d_fast, d_ref = fast.diagnostics(), ref.diagnostics()
        scale = np.abs(d_ref.torque).max()
        np.testing.assert_allclose(d_fast.torque, d_ref.torque, rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_allclose(d_fast.cost, d_ref.cost, rtol=1e-9)
        box = np.abs(d_ref.lower).max()
        np.testing.assert_allclose(d_fast.lower, d_ref.lower, rtol=0, atol=1e-11 * box)
        assert d_fast.problem.cost(d_fast.point) == pytest.approx(d_fast.cost, rel=1e-12)
        obs, *_ = env.step(a_ref)
    assert fast._kernel_args is not None and ref._kernel_args is None


@pytest.mark.parametrize("status", [kernels.STATUS_BVLS_FALLBACK, kernels.STATUS_NOT_FINITE])
def test_policy_falls_back_when_the_kernel_asks(monkeypatch, status):
    """BVLS needs the numpy solver, or the numpy path takes over: same actions as numpy."""
    env = gym.make("PKMTrack-v1")
    kw = dict(algorithm="incremental", estimate="set", selection="optimal")
    ref = MPCPolicy.from_env(env, backend="numpy", **kw)
    obs, _ = env.reset(seed=4)
    observations = [obs]
    for _ in range(5):
        obs, *_ = env.step(ref.predict(obs)[0])
        observations.append(obs)
    ref.reset()
    expected = [ref.predict(o)[0] for o in observations]
    real = kernels.mpc_step
    calls = []

    def degraded(*args):
        out = real(*args)
        calls.append(1)
        return (status,) + out[1:]

    monkeypatch.setattr(kernels, "mpc_step", degraded)
    fast = MPCPolicy.from_env(env, **kw)
    for o, a in zip(observations, expected, strict=True):
        np.testing.assert_allclose(fast.predict(o)[0], a, rtol=1e-6, atol=1e-7)
        d = fast.diagnostics()
        assert d.problem.cost(d.point) == pytest.approx(d.cost, rel=1e-12)
    assert len(calls) == len(observations)


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="no dispatchers with NUMBA_DISABLE_JIT=1")
def test_warmup_compiles_the_signatures_the_policy_uses():
    kernels.warmup()
    before = {f: len(f.signatures) for f in (kernels.mpc_step, kernels.filter_update,
                                             kernels.decision, kernels.bvls_box)}
    assert all(n >= 1 for n in before.values())
    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=0)
    for kw in ({}, dict(algorithm="incremental", estimate="set", selection="optimal"),
               dict(algorithm="incremental", incremental_form="printed", estimate="set",
                    selection="vertices")):
        policy = MPCPolicy.from_env(env, **kw)
        for _ in range(3):
            obs, *_ = env.step(policy.predict(obs)[0])
        policy.diagnostics().problem.sequence(policy.diagnostics().point)
    # No new specialisation: a fresh process pays no compilation after warmup().
    assert {f: len(f.signatures) for f in before} == before
