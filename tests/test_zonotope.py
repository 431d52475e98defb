"""Tests of controllers.zonotope: the sound constrained-zonotope filter and its use by MPCPolicy.

Privileged checks throughout: membership of the true state is the exact LP test
``ConstrainedZonotopeFilter.contains`` (scipy HiGHS), never the filter's own hull.
"""

import copy

import gymnasium as gym
import numpy as np
import pytest
from _systems import NU, NX, NY, double_integrator
from scipy.optimize import Bounds, LinearConstraint, linprog, minimize

import pkm_env  # noqa: F401  (registers the environments)
from controllers import registry
from controllers.model_error import model_error_bound
from controllers.policies import MPCPolicy
from controllers.set_filter import SoundSetFilter
from controllers.zonotope import (
    ConstrainedZonotopeFilter,
    intersect_strip,
    interval_hull,
    lp_contains,
    reduce_order,
)

TRACKS = {
    "paper": ("PKMTrack-v1", {}),
    "random": ("PKMTrackRandom-v1", {}),
    "mismatch": ("PKMTrack-v1", {"mass_mismatch": 1.2}),
}


HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


# ----------------------------------------------------------------------------- helpers
def lp_hull(c, G, A, b):
    """Interval hull by HiGHS (None if empty)."""
    n = G.shape[0]
    lo, hi = np.empty(n), np.empty(n)
    eq = {"A_eq": A, "b_eq": b} if len(A) else {}
    for i in range(n):
        for sign in (1.0, -1.0):
            res = linprog(sign * G[i], bounds=(-1, 1), method="highs", options=HIGHS, **eq)
            if res.status == 2:
                return None
            assert res.status == 0
            if sign > 0:
                lo[i] = c[i] + res.fun
            else:
                hi[i] = c[i] - res.fun
    return lo, hi


def random_set(rng, n, m, p, feasible=True):
    c = rng.standard_normal(n)
    G = rng.standard_normal((n, m))
    A = rng.standard_normal((p, m))
    xi = rng.uniform(-1, 1, m) if feasible else rng.uniform(-3, 3, m)
    return c, G, A, A @ xi


def points_of(rng, c, G, A, b, k):
    """Points of the set: LP vertices for random directions and random convex combinations."""
    m = G.shape[1]
    eq = {"A_eq": A, "b_eq": b} if len(A) else {}
    verts = []
    for _ in range(max(4, k // 4)):
        res = linprog(rng.standard_normal(m), bounds=(-1, 1), method="highs", **eq)
        assert res.status == 0
        verts.append(res.x)
    verts = np.array(verts)
    w = rng.dirichlet(np.ones(len(verts)), size=k - len(verts))
    xis = np.vstack([verts, w @ verts])
    return c + xis @ G.T


def machine_filter(policy):
    return policy._rows[0].estimator


# ----------------------------------------------------------------------------- the hull
@pytest.mark.slow
def test_hull_equals_the_lp_hull_and_detects_emptiness():
    rng = np.random.default_rng(0)
    for trial in range(150):
        n = int(rng.integers(2, 7))
        m = int(rng.integers(n, 20))
        p = int(rng.integers(0, min(m, 8)))
        c, G, A, b = random_set(rng, n, m, p, feasible=trial % 5 != 0)
        ref = lp_hull(c, G, A, b)
        got = interval_hull(c, G, A, b)
        assert (ref is None) == (got is None), trial
        if ref is None:
            continue
        scale = np.abs(G).sum(axis=1)
        # Outer (sound) and tight to the dual simplex's perturbation.
        assert np.all(got[0] <= ref[0] + 1e-12 * scale) and np.all(got[1] >= ref[1] - 1e-12 * scale)
        np.testing.assert_allclose(got[0], ref[0], rtol=0, atol=1e-7 * scale.max())
        np.testing.assert_allclose(got[1], ref[1], rtol=0, atol=1e-7 * scale.max())


# ----------------------------------------------------------------------------- data update
@pytest.mark.slow
def test_intersection_with_the_strip_is_exact_on_random_2d_examples():
    """A point in the prior and in the strip is kept; one outside either is excluded."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        c, G, A, b = random_set(rng, 2, 5, 1)
        y = c[:1] + rng.uniform(-1, 1, 1)
        r = rng.uniform(0.2, 1.0, 1)
        post = intersect_strip(c, G, A, b, y, r)
        lo, hi = interval_hull(c, G, A, b)
        pts = rng.uniform(lo - 0.3, hi + 0.3, size=(60, 2))
        for x in pts:
            in_prior = lp_contains(c, G, A, b, x)
            gap = abs(y[0] - x[0]) - r[0]
            if abs(gap) < 1e-6:  # on the strip's edge: either answer is right to round-off
                continue
            assert lp_contains(*post, x) == (in_prior and gap < 0), (x, in_prior, gap)


def test_filter_data_update_is_the_exact_intersection_when_no_reduction_is_needed():
    rng = np.random.default_rng(2)
    A, B = double_integrator(rng)
    rho, r = np.full(NX, 1e-3), np.full(NY, 2e-3)
    f = ConstrainedZonotopeFilter(rho, r, -0.01 * np.ones(NX), 0.01 * np.ones(NX),
                                  np.zeros(NX), max_generators=200, max_constraints=60,
                                  relative_rounding=0.0)
    u = rng.uniform(-1, 1, NU)
    f.time_update(A, B, u)
    prior = f.sets
    y = rng.uniform(-0.01, 0.01, NY)
    f.data_update(y)
    lo, hi = interval_hull(*prior)
    for x in rng.uniform(lo, hi, size=(80, NX)):
        gap = np.abs(y - x[:NY]) - r
        if np.min(np.abs(gap)) < 1e-7:
            continue
        assert f.contains(x) == (lp_contains(*prior, x) and bool(np.all(gap < 0)))


# ----------------------------------------------------------------------------- reduction
@pytest.mark.slow
@pytest.mark.parametrize("budget", [(12, 3), (20, 6), (9, 0)])
def test_reduction_never_loses_a_point(budget):
    rng = np.random.default_rng(3)
    mg, mc = budget
    for _ in range(12):
        c, G, A, b = random_set(rng, 3, 30, 9)
        pts = points_of(rng, c, G, A, b, 40)
        out = reduce_order(c, G, A, b, mg + 3 if mc == 0 else mg, mc)
        assert out is not None
        rc, rG, rA, rb = out
        assert rG.shape[1] <= (mg + 3 if mc == 0 else mg) and rA.shape[0] <= mc
        for x in pts:
            assert lp_contains(rc, rG, rA, rb, x)


def test_reduction_of_a_filter_set_keeps_its_points():
    rng = np.random.default_rng(4)
    A, B = double_integrator(rng)
    rho, r = np.full(NX, 1e-4), np.full(NY, 1e-3)
    f = ConstrainedZonotopeFilter(rho, r, -0.01 * np.ones(NX), 0.01 * np.ones(NX),
                                  np.zeros(NX), max_generators=60, max_constraints=24)
    x = np.zeros(NX)
    for _ in range(30):
        u = rng.uniform(-1, 1, NU)
        x = A @ x + B @ u + rng.uniform(-rho, rho)
        f.update(A, B, u, x[:NY] + rng.uniform(-r, r))
    c, G, Ac, b = f.sets
    pts = points_of(rng, c, G, Ac, b, 60)
    out = reduce_order(c, G, Ac, b, 24, 6)
    for p in pts:
        assert lp_contains(*out, p)


# ----------------------------------------------------------------------------- linear plant
def test_sound_on_the_linear_model_with_reduction():
    """An LSU plant with noise at its bound: the true state never leaves the set, and the
    velocity intervals stay bounded (they shrink from the pose measurements)."""
    rng = np.random.default_rng(5)
    A, B = double_integrator(rng)
    rho = np.array([1e-6, 1e-6, 1e-6, 1e-3, 1e-3, 1e-3])
    r = np.full(NY, 1e-3)
    x = rng.uniform(-0.05, 0.05, NX)
    f, g = (ConstrainedZonotopeFilter(rho, r, x - 0.05, x + 0.05, np.zeros(NX),
                                      velocity_recovery=100.0, relative_rounding=0.0)
            for _ in range(2))
    widths = []
    for k in range(600):
        u = rng.uniform(-1.0, 1.0, NU)
        x = A @ x + B @ u + rho * rng.choice([-1.0, 1.0], NX)  # noise at the bound
        y = x[:NY] + r * rng.choice([-1.0, 1.0], NY)
        f.update(A, B, u, y)
        g.time_update(A, B, u)
        g.data_update(y)
        if k % 10 == 0:
            assert f.contains(x), k
        widths.append(f.upper - f.lower)
        assert np.all(f.lower <= x) and np.all(x <= f.upper)
    assert f.inconsistencies == 0
    assert f.n_generators <= 24 and f.n_constraints <= 6
    np.testing.assert_array_equal(f.lower, g.lower)  # update = time_update + data_update
    np.testing.assert_array_equal(f.upper, g.upper)
    widths = np.array(widths[100:])
    assert np.all(widths[:, :NY] <= 2 * r * (1 + 1e-8))  # the strip, outward-rounded
    assert widths[:, NY:].max() < 0.2  # the prior velocity interval was 0.1 wide


# ----------------------------------------------------------------------------- the machine
@pytest.fixture(scope="module")
def machine_runs():
    """Full episodes of the zonotope MPC (point estimate) on the three tracks, two seeds each,
    with the LP membership of the true state at every step; on `paper` also the hulls and the
    sound box of SoundSetFilter run on the same data."""
    out = {}
    for track, (env_id, kwargs) in TRACKS.items():
        for seed in (0, 1):
            env = gym.make(env_id, **kwargs)
            policy = MPCPolicy.from_env(env, filter="zonotope")
            model = policy.model
            obs, _ = env.reset(seed=seed)
            inside, hull_w, sound_w, hull_ok = [], [], [], True
            sound = x = AB = torque = None
            for k in range(2000):
                action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
                f = machine_filter(policy)
                y = np.asarray(obs[:3], dtype=float)
                if k == 0:
                    lo = np.concatenate([y - model.r, -policy.velocity_bound])
                    hi = np.concatenate([y + model.r, policy.velocity_bound])
                    sound = SoundSetFilter(model.rho, model.r, lo, hi,
                                           model_error_bound(model),
                                           velocity_recovery=1.0 / model.Ts)
                else:
                    inside.append(f.contains(x))
                    sound.time_update(*AB, torque)
                    sound.data_update(y)
                    hull_w.append(f.upper - f.lower)
                    sound_w.append(sound.upper - sound.lower)
                    if track == "paper" and seed == 0 and k % 100 == 50:
                        ref = lp_hull(*f.sets)
                        tol = 1e-9 * (f.upper - f.lower)  # HiGHS's feasibility tolerance
                        hull_ok &= bool(np.all(f.lower <= ref[0] + tol)
                                        and np.all(f.upper >= ref[1] - tol))
                AB = policy._rows[0].model
                obs, _, terminated, truncated, info = env.step(action)
                x = np.concatenate([info["true_pose"], info["true_velocity"]])
                torque = info["torque"]
                assert not terminated, (track, seed, k)
                if truncated:
                    break
            out[track, seed] = {"inside": np.array(inside), "hull": np.array(hull_w),
                                "sound": np.array(sound_w), "hull_ok": hull_ok,
                                "inconsistencies": f.inconsistencies}
    return out


@pytest.mark.slow
@pytest.mark.parametrize("track", list(TRACKS))
def test_the_true_state_of_the_machine_is_always_in_the_set(machine_runs, track):
    for seed in (0, 1):
        run = machine_runs[track, seed]
        assert len(run["inside"]) == 699
        assert run["inside"].all(), (track, seed, np.flatnonzero(~run["inside"]))
        assert run["inconsistencies"] == 0


@pytest.mark.slow
def test_hull_contains_the_set_in_closed_loop(machine_runs):
    assert machine_runs["paper", 0]["hull_ok"]


@pytest.mark.slow
def test_velocity_intervals_are_ten_times_narrower_than_the_sound_box(machine_runs):
    run = machine_runs["paper", 0]
    ratio = run["sound"].mean(axis=0) / run["hull"].mean(axis=0)
    assert np.all(ratio[3:] >= 10.0), ratio
    assert np.all(ratio[:3] >= 1.0 - 1e-6), ratio  # the pose is no wider than the strip


# ----------------------------------------------------------------------------- recovery
def test_an_outlier_measurement_reinitialises_the_set_from_the_strip():
    rng = np.random.default_rng(6)
    A, B = double_integrator(rng)
    rho, r = np.full(NX, 1e-5), np.full(NY, 1e-3)
    x = np.zeros(NX)
    f = ConstrainedZonotopeFilter(rho, r, x - 1e-3, x + 1e-3, np.zeros(NX),
                                  velocity_recovery=100.0, relative_rounding=0.0)
    for _ in range(20):
        u = rng.uniform(-1, 1, NU)
        x = A @ x + B @ u
        f.update(A, B, u, x[:NY] + rng.uniform(-r, r))
    u = rng.uniform(-1, 1, NU)
    predicted = copy.deepcopy(f)
    predicted.time_update(A, B, u)
    y = (A @ x + B @ u)[:NY] + np.array([0.05, -0.02, 0.0])  # 5 cm off in x, 2 cm in y
    f.update(A, B, u, y)
    assert f.inconsistencies == 1
    np.testing.assert_allclose(f.lower[:NY], y - r, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f.upper[:NY], y + r, rtol=0, atol=1e-12)
    # Every pose of the strip with the velocity at the centre is in the set ...
    v = f.center[NY:]
    for corner in np.array(np.meshgrid(*[[-1, 1]] * NY)).T.reshape(-1, NY):
        assert f.contains(np.concatenate([y + r * corner, v]))
    # ... and the velocity interval is the predicted one widened by 2 r / Ts on both sides
    # and by gap / Ts towards the measurement (x jumped forward, y backward).
    up = f.upper[NY:] - predicted.upper[NY:]
    down = predicted.lower[NY:] - f.lower[NY:]
    gap_x = (y[0] - r[0]) - predicted.upper[0]
    gap_y = predicted.lower[1] - (y[1] + r[1])
    np.testing.assert_allclose(down[[0, 2]], 2 * r[[0, 2]] * 100, rtol=1e-6)
    np.testing.assert_allclose(up[[1, 2]], 2 * r[[1, 2]] * 100, rtol=1e-6)
    np.testing.assert_allclose(up[0], (gap_x + 2 * r[0]) * 100, rtol=1e-6)
    np.testing.assert_allclose(down[1], (gap_y + 2 * r[1]) * 100, rtol=1e-6)
    # The filter carries on from there.
    f.update(A, B, u, y + 1e-4)
    assert np.all(np.isfinite(f.lower)) and f.inconsistencies == 1


# ----------------------------------------------------------------------------- arguments
def _args():
    return (np.full(NX, 1e-6), np.full(NY, 1e-3), -np.ones(NX), np.ones(NX), np.zeros(NX))


@pytest.mark.parametrize("index, value, match", [
    (0, -np.ones(NX), "rho"), (0, [np.nan] * NX, "rho"), (1, -np.ones(NY), "r"),
    (1, np.ones(NX + 1), r"len\(r\)"), (2, 2 * np.ones(NX), "lower"), (3, np.ones(NX - 1), "upper"),
    (4, -np.ones(NX), "model_error"), (4, np.ones(NX - 1), "model_error"),
])
def test_bad_constructor_arguments_raise(index, value, match):
    args = list(_args())
    args[index] = value
    with pytest.raises(ValueError, match=match):
        ConstrainedZonotopeFilter(*args)


@pytest.mark.parametrize("kwargs, match", [
    ({"max_generators": 0}, "max_generators"), ({"max_generators": 10}, "max_generators"),
    ({"max_constraints": 2}, "max_constraints"), ({"max_constraints": 1.5}, "max_constraints"),
    ({"velocity_recovery": -1.0}, "velocity_recovery"),
    ({"relative_rounding": np.nan}, "relative_rounding"),
])
def test_bad_budget_and_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ConstrainedZonotopeFilter(*_args(), **kwargs)


def test_bad_update_arguments_raise_and_leave_the_set_unchanged():
    rng = np.random.default_rng(7)
    A, B = double_integrator(rng)
    f = ConstrainedZonotopeFilter(*_args())
    u, y = np.zeros(NU), np.zeros(NY)
    f.update(A, B, u, y)
    before = f.sets
    bad = [((np.ones((NX, NX + 1)), B, u, y), "A"), ((A, B[:-1], u, y), "B"),
           ((A, B, np.zeros(NU + 1), y), "u"), ((A, B, u, np.zeros(NY + 1)), "y"),
           ((A * np.nan, B, u, y), "A"), ((A, B, u * np.nan, y), "u"),
           ((A, B, u, y * np.nan), "y"), ((A, B, u, "y"), "y")]
    for args, name in bad:
        with pytest.raises(ValueError, match=name):
            f.update(*args)
        for got, want in zip(f.sets, before, strict=True):
            np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="A"):
        f.time_update(A[:2], B, u)
    with pytest.raises(ValueError, match="y"):
        f.data_update([np.inf] * NY)
    with pytest.raises(ValueError, match="x"):
        f.contains(np.zeros(NX + 1))
    with pytest.raises(ValueError, match="Z"):
        f.optimal_point(np.ones((5, NX + 1)), np.ones(5))


def test_policy_arguments_with_the_zonotope_filter():
    env = gym.make("PKMTrack-v1")
    with pytest.raises(ValueError, match="selection"):
        MPCPolicy.from_env(env, filter="zonotope", estimate="set", selection="vertices")
    policy = MPCPolicy.from_env(env, filter="zonotope", estimate="set")
    assert policy.selection == "optimal" and policy.name == "mpc-incremental-zonotope-optimal"
    assert MPCPolicy.from_env(env, filter="zonotope").name == "mpc-incremental-zonotope-point"
    for name in ("mpc-incremental-zonotope-point", "mpc-incremental-zonotope-optimal"):
        spec = registry.spec(name)
        assert spec.family == "mpc" and registry.make(name, env).name == name


# ----------------------------------------------------------------------------- the policy
@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_optimal_point_lies_in_the_set_and_costs_least(backend):
    env = gym.make("PKMTrackRandom-v1")
    policy = MPCPolicy.from_env(env, filter="zonotope", estimate="set", backend=backend)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(8)
    for k in range(60):
        action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
        obs, *_ = env.step(action)
        if k % 20 == 19:
            d = policy.diagnostics(0)
            f = machine_filter(policy)
            c, G, A, b = f.sets
            slack = 1e-6 * (f.upper - f.lower)
            assert np.all(d.point >= f.lower - slack) and np.all(d.point <= f.upper + slack)
            # In the set to the penalty's accuracy (1e-8 of the set's extent per row).
            assert lp_contains(c, G, A, b, d.point, tol=1e-8)
            others = points_of(rng, c, G, A, b, 20)
            assert d.cost <= d.problem.cost(others).min() * (1 + 1e-9) + 1e-15
            # ... and that of an independent solver of the same QP over xi.
            Z, z0 = d.problem.Z, d.problem.z0
            m = G.shape[1]
            ZG, res0 = Z @ G, z0 - Z @ c
            exact = minimize(lambda xi, ZG=ZG, r=res0: np.sum((r - ZG @ xi) ** 2),
                             np.zeros(m), method="trust-constr",
                             jac=lambda xi, ZG=ZG, r=res0: -2 * ZG.T @ (r - ZG @ xi),
                             hess=lambda xi, ZG=ZG: 2 * ZG.T @ ZG,
                             bounds=Bounds(-np.ones(m), np.ones(m)),
                             constraints=[LinearConstraint(A, b, b)],
                             options={"maxiter": 3000, "gtol": 1e-14, "xtol": 1e-14})
            assert d.cost <= exact.fun * (1 + 1e-4)


def test_board_containment_is_exact_membership_in_the_set():
    """experiments.containment tests the true state against the filter's set itself: for a
    box the same as its bounds, for the constrained zonotope the LP (never more than the
    hull)."""
    from controllers import registry
    from experiments.evaluation import containment_episode
    from pkm_env.trajectories import paper_reference

    reference = paper_reference(0.01)[:120]
    for name in ("mpc-incremental-set-point", "mpc-incremental-zonotope-point"):
        env = gym.make("PKMTrack-v1", reference=reference, mass_mismatch=1.2)
        episode = containment_episode(env, registry.make(name, env, 0), seed=0)
        hull = episode["inside"].all(axis=1)
        assert episode["in_set"] is not None and len(episode["in_set"]) == len(hull)
        assert not np.any(episode["in_set"] & ~hull)  # inside the set => inside its hull
        if name.endswith("set-point"):
            np.testing.assert_array_equal(episode["in_set"], hull)
        else:
            assert episode["in_set"].all()
