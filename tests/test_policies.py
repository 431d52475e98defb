"""Tests of controllers.policies (MPCPolicy, the paper's output-feedback MPC as a policy) and of
the two state estimators it can run, the uniform set filter (paper eq. 15-19) and the Kalman
filter, on a plant that *is* the LSU model (eq. 7-8) and on the nonlinear machine.

Every test builds a case in which a wrong implementation gives a different number: actions
that read the true state, a box that loses the true state, a reset that keeps the old box, an
``optimal`` selection worse than the 65 paper candidates, and so on.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from controllers.kalman import KalmanFilter
from controllers.mpc import MPCWeights
from controllers.policies import MPCDiagnostics, MPCPolicy, nominal_model_of, prior_box
from controllers.set_filter import UniformSetFilter
from pkm_env.lsu import OUTPUT_MATRIX, discretize
from pkm_env.robot import PKMRobot, RobotParams

COMBOS = [
    ("positional", "point", None),
    ("positional", "set", "optimal"),
    ("incremental", "point", None),
    ("incremental", "set", "optimal"),
]
COMBO_IDS = [f"{a}-{e}" for a, e, _ in COMBOS]


def make_env(**kwargs):
    return gym.make("PKMTrack-v1", **kwargs)


def policy_for(env, algorithm, estimate, selection, **kwargs):
    return MPCPolicy.from_env(env, algorithm=algorithm, estimate=estimate, selection=selection,
                              **kwargs)


def true_state(env, info=None) -> np.ndarray:
    """Privileged state: the reset state, or the state after the step that produced ``info``."""
    if info is None:
        return env.unwrapped._task.state[0].copy()
    return np.concatenate([info["true_pose"], info["true_velocity"]])


# ----------------------------------------------------------------------------- predict API
@pytest.mark.parametrize(("algorithm", "estimate", "selection"), COMBOS, ids=COMBO_IDS)
def test_predict_single_and_batch_shapes_dtype_range(algorithm, estimate, selection):
    env = make_env()
    policy = policy_for(env, algorithm, estimate, selection)
    obs, _ = env.reset(seed=3)
    for k in range(15):
        action, state = policy.predict(obs, state=None, episode_start=np.array([k == 0]),
                                       deterministic=True)
        assert state is None
        assert action.shape == (4,)
        assert action.dtype == np.float32
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        obs, _, terminated, truncated, _ = env.step(action)
        assert not (terminated or truncated)

    env2 = make_env()
    obs2, _ = env2.reset(seed=4)
    batch_policy = policy_for(env, algorithm, estimate, selection)
    sentinel = object()
    actions, state = batch_policy.predict(np.stack([obs, obs2]), state=sentinel,
                                          episode_start=np.array([True, True]))
    assert state is sentinel
    assert actions.shape == (2, 4) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)


@pytest.mark.parametrize(("algorithm", "estimate", "selection"), COMBOS, ids=COMBO_IDS)
def test_batch_rows_are_independent_episodes(algorithm, estimate, selection):
    """Row i of a batch behaves exactly like a separate policy fed row i alone."""
    envs = [make_env(), make_env()]
    obs = [e.reset(seed=s)[0] for e, s in zip(envs, (11, 12), strict=True)]
    batch = policy_for(envs[0], algorithm, estimate, selection)
    singles = [policy_for(envs[0], algorithm, estimate, selection) for _ in envs]
    for k in range(12):
        start = np.array([k == 0, k == 0])
        acts, _ = batch.predict(np.stack(obs), episode_start=start)
        for i in range(2):
            single, _ = singles[i].predict(obs[i], episode_start=start[i])
            np.testing.assert_array_equal(acts[i], single)
        obs = [e.step(a)[0] for e, a in zip(envs, acts, strict=True)]


@pytest.mark.parametrize(("algorithm", "estimate", "selection"), COMBOS, ids=COMBO_IDS)
def test_episode_start_restarts_the_filter_box(algorithm, estimate, selection):
    env = make_env()
    policy = policy_for(env, algorithm, estimate, selection)
    model = nominal_model_of(env)
    obs, _ = env.reset(seed=0)
    for k in range(20):
        action, _ = policy.predict(obs, episode_start=k == 0)
        obs, *_ = env.step(action)
    # Mid-episode the box is the filter's posterior, not the prior of the last measurement.
    lo_now, hi_now = prior_box(obs[:3], model.r, policy.velocity_bound)
    policy.predict(obs)
    assert not np.allclose(policy.diagnostics().upper - policy.diagnostics().lower,
                           hi_now - lo_now)

    new_obs, _ = env.reset(seed=99)
    policy.predict(new_obs, episode_start=np.array([True]))
    diag = policy.diagnostics()
    lo, hi = prior_box(new_obs[:3], model.r, policy.velocity_bound)
    np.testing.assert_array_equal(diag.lower, lo)
    np.testing.assert_array_equal(diag.upper, hi)
    assert diag.inconsistencies == 0

    # Same action as a brand-new policy on that observation: nothing of the old episode left.
    fresh = policy_for(env, algorithm, estimate, selection)
    a_fresh, _ = fresh.predict(new_obs)
    a_again, _ = policy.predict(new_obs, episode_start=True)
    np.testing.assert_array_equal(a_again, a_fresh)

    # reset() forgets every row too.
    policy.reset()
    assert policy.diagnostics() is None


def test_episode_start_resets_only_the_flagged_row():
    envs = [make_env(), make_env()]
    obs = [e.reset(seed=s)[0] for e, s in zip(envs, (1, 2), strict=True)]
    policy = MPCPolicy.from_env(envs[0])
    reference = MPCPolicy.from_env(envs[0])  # follows row 1 alone, never restarted
    for k in range(10):
        acts, _ = policy.predict(np.stack(obs), episode_start=np.array([k == 0, k == 0]))
        reference.predict(obs[1], episode_start=k == 0)
        obs = [e.step(a)[0] for e, a in zip(envs, acts, strict=True)]
    obs[0], _ = envs[0].reset(seed=7)
    policy.predict(np.stack(obs), episode_start=np.array([True, False]))
    reference.predict(obs[1])
    lo, hi = prior_box(obs[0][:3], policy.model.r, policy.velocity_bound)
    np.testing.assert_array_equal(policy.diagnostics(0).lower, lo)
    np.testing.assert_array_equal(policy.diagnostics(0).upper, hi)
    np.testing.assert_array_equal(policy.diagnostics(1).lower, reference.diagnostics().lower)
    np.testing.assert_array_equal(policy.diagnostics(1).upper, reference.diagnostics().upper)


@pytest.mark.parametrize(
    "bad",
    [np.zeros(36), np.zeros(38), np.zeros((2, 36)), np.zeros((1, 2, 37)), np.zeros(()),
     "nan", "inf"],
    ids=["36", "38", "2x36", "1x2x37", "scalar", "nan", "inf"],
)
def test_bad_observation_raises(bad):
    env = make_env()
    policy = MPCPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    if isinstance(bad, str):
        obs = obs.copy()
        obs[5] = np.nan if bad == "nan" else np.inf
        bad = obs
    with pytest.raises(ValueError, match="observation"):
        policy.predict(bad)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"algorithm": "velocity"},
        {"estimate": "interval"},
        {"N": 11},  # preview is 10
        {"N": 0},
        {"N": 2.5},
        {"estimate": "point", "selection": "vertices"},
        {"estimate": "point", "selection": "optimal"},
        {"filter": "kalman", "estimate": "set"},
        {"filter": "particle"},
        {"estimate": "set", "selection": "corners"},
        {"estimate": "set", "selection": "grid:1"},
        {"initial_velocity_bound": -1.0},
        {"initial_velocity_bound": np.nan},
    ],
    ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()),
)
def test_bad_constructor_arguments(kwargs):
    env = make_env()
    with pytest.raises(ValueError, match="|".join(kwargs)):
        MPCPolicy.from_env(env, **kwargs)


def test_horizon_may_equal_the_preview_and_names_are_distinct():
    env = make_env(preview=6)
    MPCPolicy.from_env(env, N=6)
    with pytest.raises(ValueError, match="N must be"):
        MPCPolicy.from_env(env, N=7)
    names = {MPCPolicy.from_env(make_env(), algorithm=a, estimate=e, selection=s).name
             for a, e, s in COMBOS}
    names.add(MPCPolicy.from_env(make_env(), filter="kalman").name)
    assert len(names) == 5


# ----------------------------------------------------------------------------- information
def test_actions_depend_only_on_observations():
    """Changing the hidden true velocity (and pose, with the measurement kept) changes nothing."""
    env_a, env_b = make_env(), make_env()
    obs_a, _ = env_a.reset(seed=5)
    obs_b, _ = env_b.reset(seed=5)
    task = env_b.unwrapped._task
    task.state[0, 3:] = [0.05, -0.04, 0.3]
    shift = np.array([4e-4, -3e-4, 5e-4])
    task.state[0, :3] += shift
    task.meas_noise[0] -= shift  # the measured pose is unchanged
    np.testing.assert_array_equal(env_b.unwrapped._observation(), obs_b)
    for algorithm, estimate, selection in COMBOS:
        pa = policy_for(env_a, algorithm, estimate, selection)
        pb = policy_for(env_b, algorithm, estimate, selection)
        a, _ = pa.predict(obs_a)
        b, _ = pb.predict(env_b.unwrapped._observation())
        np.testing.assert_array_equal(a, b)


def test_policy_is_a_function_of_the_observation_sequence():
    """Replaying recorded observations into a policy built from the nominal model alone (no
    environment at all) reproduces the actions of the closed loop exactly."""
    env = make_env()
    live = MPCPolicy.from_env(env, algorithm="incremental", estimate="set")
    obs, _ = env.reset(seed=21)
    observations, actions = [], []
    for k in range(40):
        action, _ = live.predict(obs, episode_start=k == 0)
        observations.append(obs)
        actions.append(action)
        obs, *_ = env.step(action)
    replay = MPCPolicy(env.unwrapped.nominal_model, algorithm="incremental", estimate="set")
    for k, o in enumerate(observations):
        a, _ = replay.predict(o, episode_start=k == 0)
        np.testing.assert_array_equal(a, actions[k])


def test_policy_keeps_the_nominal_model_under_mass_mismatch():
    env = make_env(mass_mismatch=1.3)
    policy = MPCPolicy.from_env(env)
    assert policy.model.robot_params == RobotParams()
    assert policy.robot.params == RobotParams()


# ----------------------------------------------------------------------------- LSU plant
RHO = np.full(6, 1e-6)
R = np.full(3, 1e-3)
TS = 0.01
LIN_STEPS = 10_000


@pytest.fixture(scope="module")
def lsu_plant():
    """x_{t+1} = A x_t + B u_t + v_t, y_t = x_t[:3] + n_t with the robot's own LSU matrices."""
    x_lin = np.array([0.01, -0.02, 0.05, 0.02, -0.01, 0.03])
    A, B = discretize(PKMRobot(), x_lin, TS)
    rng = np.random.default_rng(2024)
    xs = np.empty((LIN_STEPS + 1, 6))
    us = rng.uniform(-5e-3, 5e-3, (LIN_STEPS, 4))  # small torques: the state stays small
    xs[0] = [0.01, -0.02, 0.05, 0.0, 0.0, 0.0]
    for t in range(LIN_STEPS):
        xs[t + 1] = A @ xs[t] + B @ us[t] + rng.uniform(-RHO, RHO)
    ys = xs[:, :3] + rng.uniform(-R, R, (LIN_STEPS + 1, 3))
    assert np.all(np.abs(xs[:, :2]) < 0.1) and np.all(np.abs(xs[:, 2]) < 0.4)
    return A, B, xs, us, ys


def test_set_filter_contains_the_true_state_of_the_lsu_plant(lsu_plant):
    A, B, xs, us, ys = lsu_plant
    lo, hi = prior_box(ys[0], R, np.full(3, 1e-3))
    filt = UniformSetFilter(RHO, R, lo, hi, velocity_recovery=1.0 / TS)
    assert filt.contains(xs[0])
    lost = []
    widths = np.empty((LIN_STEPS, 6))
    for t in range(LIN_STEPS):
        filt.time_update(A, B, us[t])
        filt.data_update(ys[t + 1])
        if not filt.contains(xs[t + 1]):
            lost.append(t + 1)
        widths[t] = filt.upper - filt.lower
    assert lost == []
    assert filt.inconsistencies == 0
    # ... and it is informative: the pose box is much narrower than the measurement strip.
    assert np.all(widths[-1000:, :3].mean(axis=0) < 0.5 * 2 * R)


def test_kalman_filter_on_the_lsu_plant(lsu_plant):
    A, B, xs, us, ys = lsu_plant
    lo, hi = prior_box(ys[0], R, np.full(3, 1e-3))
    kf = KalmanFilter.from_box(RHO, R, lo, hi)
    err = np.empty((LIN_STEPS, 6))
    nees = np.empty(LIN_STEPS)
    for t in range(LIN_STEPS):
        kf.time_update(A, B, us[t])
        kf.data_update(ys[t + 1])
        err[t] = kf.mean - xs[t + 1]
        nees[t] = err[t] @ np.linalg.solve(kf.cov, err[t])
    raw = np.mean(np.abs(ys[1:] - xs[1:, :3]), axis=0)  # ~ r/2 for uniform noise
    mean_abs = np.mean(np.abs(err[:, :3]), axis=0)
    assert np.all(mean_abs < R / 2)
    assert np.all(mean_abs < 0.2 * raw)
    assert np.all(np.isfinite(kf.cov))
    np.testing.assert_allclose(kf.cov, kf.cov.T, rtol=0, atol=1e-18)
    assert np.linalg.eigvalsh(kf.cov).min() > 0
    # Linear plant + matched variances: the covariance is the true error covariance, so the
    # normalised estimation error squared averages the state dimension (6).
    assert 4.5 < nees.mean() < 8.0


def test_kalman_prior_from_box_matches_the_uniform_moments():
    lower = np.array([-1e-3, 2e-3, -0.5, -1.0, 0.0, 3.0])
    upper = np.array([1e-3, 5e-3, 0.5, 2.0, 0.0, 7.0])
    kf = KalmanFilter.from_box(RHO, R, lower, upper)
    np.testing.assert_allclose(np.diag(kf.cov), (upper - lower) ** 2 / 12.0, rtol=1e-15)
    np.testing.assert_array_equal(kf.cov - np.diag(np.diag(kf.cov)), 0.0)
    np.testing.assert_allclose(kf.center, 0.5 * (lower + upper), rtol=1e-15)
    np.testing.assert_allclose(kf.lower, lower, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(kf.upper, upper, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.diag(kf.Q), RHO**2 / 3)
    np.testing.assert_allclose(np.diag(kf.R), R**2 / 3)


# ----------------------------------------------------------------------------- nonlinear plant
def oracle_box_update(lo, hi, A, B, u, y, rho, r, rate):
    """The interval filter written independently: time update as the extreme images of the
    2^6 box corners (eq. 15-16), data update as interval intersection (eq. 17) with the
    documented recovery of an empty intersection (strip taken, velocity widened by gap*rate)."""
    import itertools

    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    images = corners @ A.T + B @ u
    lo, hi = images.min(axis=0) - rho, images.max(axis=0) + rho
    for i in range(len(y)):
        y_lo, y_hi = y[i] - r[i], y[i] + r[i]
        if y_lo > hi[i]:
            hi[3 + i] += (y_lo - hi[i]) * rate
            lo[i], hi[i] = y_lo, y_hi
        elif y_hi < lo[i]:
            lo[3 + i] -= (lo[i] - y_hi) * rate
            lo[i], hi[i] = y_lo, y_hi
        else:
            lo[i], hi[i] = max(lo[i], y_lo), min(hi[i], y_hi)
    return lo, hi


def containment(policy, env, seed):
    """One episode: the fractions of steps whose true state lies in the policy's box, the same
    fractions for the boxes of :func:`oracle_box_update` replayed on the recorded models,
    inputs and measurements, and the largest box difference between the two."""
    model = policy.model
    obs, _ = env.reset(seed=seed)
    x = true_state(env)
    states, boxes, oracle, worst = [], [], [], 0.0
    info = None
    lo = hi = model_ab = None
    while True:
        action, _ = policy.predict(obs, episode_start=info is None)
        diag = policy.diagnostics()  # the box of the state at this step, x
        y, _, prev_action = model.split(obs)
        if lo is None:
            lo, hi = diag.lower.copy(), diag.upper.copy()  # the prior box (eq. 14)
        else:
            lo, hi = oracle_box_update(lo, hi, *model_ab, prev_action * model.torque_limit, y,
                                       model.rho, model.r, 1.0 / model.Ts)
        scale = np.maximum(np.abs(diag.upper - diag.lower), 1e-9)
        worst = max(worst, float(np.max(np.abs(np.concatenate(
            [(lo - diag.lower) / scale, (hi - diag.upper) / scale])))))
        model_ab = policy._rows[0].model  # the model of this step, used by the next time update
        states.append(x)
        boxes.append((diag.lower, diag.upper))
        oracle.append((lo.copy(), hi.copy()))
        obs, _, terminated, truncated, info = env.step(action)
        x = true_state(env, info)
        if terminated or truncated:
            break
    assert not terminated
    states = np.array(states)

    def fractions(bxs):
        inside = np.array([(s >= b[0]) & (s <= b[1]) for s, b in zip(states, bxs, strict=True)])
        return inside[:, :3].all(axis=1).mean(), inside.all(axis=1).mean()

    return len(states), fractions(boxes), fractions(oracle), worst, diag.inconsistencies


@pytest.mark.parametrize("algorithm", ["positional", "incremental"])
def test_filter_box_containment_on_the_nonlinear_machine(algorithm):
    """How often the true state of PKMTrack-v1 lies in MPCPolicy's box (point estimate),
    checked against the same figure from an independent interval filter.

    The filter's model is the LSU linearisation at the box centre, so on the nonlinear machine
    the box is not guaranteed (issue 8 §3); the figure is reported, the filter is checked.
    """
    env = make_env()
    steps, (pose_f, full_f), (pose_o, full_o), worst, bad = containment(
        MPCPolicy.from_env(env, algorithm=algorithm), env, seed=0)
    print(f"\n{algorithm} point: filter box containment over {steps} steps: pose "
          f"{pose_f:.4f} (oracle {pose_o:.4f}), full state {full_f:.4f} (oracle {full_o:.4f}), "
          f"inconsistencies {bad}, largest box difference {worst:.1e} of the width")
    assert steps == 700
    assert worst < 1e-6  # the two filters agree far below any box width
    assert abs(pose_f - pose_o) <= 1 / steps and abs(full_f - full_o) <= 1 / steps
    assert full_f <= pose_f


# ----------------------------------------------------------------------------- saturation
def test_tiny_torque_limit_saturates():
    env = make_env(robot_params=RobotParams(torque_limit=0.01))
    policy = MPCPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    saturated = []
    for k in range(10):
        action, _ = policy.predict(obs, episode_start=k == 0)
        diag = policy.diagnostics()
        assert diag.saturated == bool(np.any(np.abs(diag.torque) > 0.01))
        if diag.saturated:
            big = np.abs(diag.torque) > 0.01
            np.testing.assert_array_equal(np.abs(action[big]), 1.0)
            np.testing.assert_array_equal(action[big], np.sign(diag.torque[big]))
        saturated.append(diag.saturated)
        obs, _, terminated, _, _ = env.step(action)
        if terminated:
            break
    assert any(saturated)


def test_default_machine_does_not_saturate_the_positional_mpc():
    env = make_env()
    policy = MPCPolicy.from_env(env, algorithm="positional")
    obs, _ = env.reset(seed=0)
    for k in range(30):
        action, _ = policy.predict(obs, episode_start=k == 0)
        assert not policy.diagnostics().saturated
        assert np.all(np.abs(action) < 1.0)
        obs, *_ = env.step(action)


# ----------------------------------------------------------------------------- u_{t-1}
def test_incremental_mpc_uses_the_previous_applied_action():
    env = make_env()
    obs, _ = env.reset(seed=2)
    altered = obs.copy()
    sl = env.unwrapped.nominal_model.slices["previous_action"]
    altered[sl] = [0.02, -0.01, 0.03, 0.04]
    pos = [MPCPolicy.from_env(env, algorithm="positional").predict(o)[0] for o in (obs, altered)]
    np.testing.assert_array_equal(pos[0], pos[1])  # first positional step: u_{t-1} unused
    inc = [MPCPolicy.from_env(env, algorithm="incremental").predict(o)[0]
           for o in (obs, altered)]
    # (On the default machine the first incremental step saturates some drives; the others
    # move with u_{t-1}.)
    assert not np.array_equal(inc[0], inc[1])


def test_printed_incremental_action_shifts_by_the_previous_action():
    """Eq. (39): u_t = u_{t-1} + M dU_t, and in the printed form dU_t of the first step does
    not involve u_{t-1} (in the model form u_{t-1} also drives the free response)."""
    from experiments.table1 import env_kwargs

    env = make_env(**env_kwargs())  # torque limit lifted: nothing clips
    obs, _ = env.reset(seed=2)
    sl = env.unwrapped.nominal_model.slices["previous_action"]
    delta = np.array([0.02, -0.01, 0.03, 0.04], dtype=np.float32)
    altered = obs.copy()
    altered[sl] += delta
    kw = {"algorithm": "incremental", "incremental_form": "printed"}
    a0, _ = MPCPolicy.from_env(env, **kw).predict(obs)
    a1, _ = MPCPolicy.from_env(env, **kw).predict(altered)
    np.testing.assert_allclose(a1 - a0, delta, atol=1e-6)


# ----------------------------------------------------------------------------- diagnostics
@pytest.mark.parametrize(
    ("algorithm", "estimate", "selection"),
    COMBOS + [("positional", "set", "vertices"), ("incremental", "set", "vertices")],
    ids=COMBO_IDS + ["positional-vertices", "incremental-vertices"],
)
def test_diagnostics_are_consistent(algorithm, estimate, selection):
    """Every diagnostic against an oracle: the cost (26)/(27) and its minimiser rebuilt by
    simulating the step's model (A_t, B_t) from the chosen point and solving the least squares
    with numpy.linalg.lstsq, independently of controllers.mpc."""
    env = make_env()
    policy = policy_for(env, algorithm, estimate, selection)
    limit = policy.model.torque_limit
    w = policy.weights
    obs, _ = env.reset(seed=8)
    N = policy.N
    for k in range(25):
        action, _ = policy.predict(obs, episode_start=k == 0)
        d = policy.diagnostics()
        assert isinstance(d, MPCDiagnostics)
        assert d.solve_time > 0.0
        assert d.point.shape == d.lower.shape == d.upper.shape == (6,)
        assert np.all(d.lower <= d.upper)
        assert np.all(d.lower <= d.point) and np.all(d.point <= d.upper)
        if estimate == "point":
            np.testing.assert_allclose(d.point, 0.5 * (d.lower + d.upper), rtol=0, atol=1e-15)
        A, B = policy._rows[0].model
        _, preview, prev_action = policy.model.split(obs)
        u_prev = prev_action * limit

        def residual(u_flat, A=A, B=B, preview=preview, u_prev=u_prev, point=d.point):
            U = u_flat.reshape(N, 4)
            x, out = point.copy(), []
            for j in range(N):
                x = A @ x + B @ U[j]
                out.append(w.q_yw @ (OUTPUT_MATRIX @ x - preview[j]))
            if algorithm == "positional":
                out += [w.q_u @ u for u in U]
            else:
                out += [w.q_du @ du for du in np.diff(np.vstack([u_prev, U]), axis=0)]
            return np.concatenate(out)

        r0 = residual(np.zeros(4 * N))
        J_mat = np.column_stack([residual(e) - r0 for e in np.eye(4 * N)])
        U_ref, *_ = np.linalg.lstsq(J_mat, -r0, rcond=None)
        J_ref = float(np.sum((J_mat @ U_ref + r0) ** 2))
        planned = d.problem.sequence(d.point).ravel()
        assert d.cost == pytest.approx(J_ref, rel=1e-7)
        assert float(np.sum(residual(planned) ** 2)) == pytest.approx(J_ref, rel=1e-7)
        scale = np.abs(U_ref[:4]).max()
        np.testing.assert_allclose(d.torque, U_ref[:4], rtol=1e-7, atol=1e-7 * scale)
        np.testing.assert_array_equal(action,
                                      np.clip(d.torque / limit, -1, 1).astype(np.float32))
        assert d.saturated == bool(np.any(np.abs(d.torque) > limit))
        assert isinstance(d.inconsistencies, int) and d.inconsistencies >= 0
        obs, *_ = env.step(action)


def test_positional_cost_is_the_paper_cost_of_the_plan():
    """J_t = ||c_z||^2 (eq. 37) equals cost (26) of the planned inputs, simulated directly."""
    env = make_env()
    policy = MPCPolicy.from_env(env, algorithm="positional")
    w = MPCWeights.paper()
    obs, _ = env.reset(seed=1)
    for k in range(5):
        action, _ = policy.predict(obs, episode_start=k == 0)
        d = policy.diagnostics()
        A, B = policy._rows[0].model
        _, preview, _ = policy.model.split(obs)
        U = d.problem.sequence(d.point)
        x, J = d.point.copy(), 0.0
        for j in range(policy.N):
            J += np.sum((w.q_u @ U[j]) ** 2)
            x = A @ x + B @ U[j]
            J += np.sum((w.q_yw @ (OUTPUT_MATRIX @ x - preview[j])) ** 2)
        np.testing.assert_allclose(d.cost, J, rtol=1e-7)
        np.testing.assert_allclose(U[0], d.torque, rtol=1e-12, atol=1e-15)
        obs, *_ = env.step(action)


@pytest.mark.parametrize("algorithm", ["positional", "incremental"])
def test_optimal_selection_never_costs_more_than_vertices(algorithm):
    env = make_env()
    policy = MPCPolicy.from_env(env, algorithm=algorithm, estimate="set", selection="optimal")
    obs, _ = env.reset(seed=13)
    rng = np.random.default_rng(0)
    gaps = []
    for k in range(50):
        action, _ = policy.predict(obs, episode_start=k == 0)
        d = policy.diagnostics()
        for strategy in ("vertices", "center", "random:64"):
            point, J = d.problem.select(d.lower, d.upper, strategy, rng)
            assert d.cost <= J * (1 + 1e-12) + 1e-18, (k, strategy, d.cost, J)
            assert np.all(point >= d.lower) and np.all(point <= d.upper)
        gaps.append(d.problem.select(d.lower, d.upper, "vertices")[1] - d.cost)
        obs, *_ = env.step(action)
    assert max(gaps) > 0  # the box interior matters at least once


def test_vertices_policy_picks_the_best_of_the_65_candidates():
    import itertools

    env = make_env()
    policy = MPCPolicy.from_env(env, estimate="set", selection="vertices")
    obs, _ = env.reset(seed=4)
    for k in range(10):
        action, _ = policy.predict(obs, episode_start=k == 0)
        d = policy.diagnostics()
        corners = np.array(list(itertools.product(*zip(d.lower, d.upper, strict=True))))
        candidates = np.vstack([0.5 * (d.lower + d.upper), corners])
        costs = np.array([d.problem.cost(c) for c in candidates])
        np.testing.assert_allclose(d.cost, costs.min(), rtol=1e-12)
        assert any(np.array_equal(d.point, c) for c in candidates)
        obs, *_ = env.step(action)


# ----------------------------------------------------------------------------- model form
@pytest.mark.parametrize("estimate, selection", [("point", None), ("set", "optimal"),
                                                 ("set", "vertices")])
@pytest.mark.parametrize("lifted", [True, False], ids=["table1-machine", "default-machine"])
def test_first_incremental_action_after_reset_is_within_the_kick_bound(estimate, selection,
                                                                        lifted):
    """SquareRootMPC's kick bound: ||u_t - u_{t-1}|| <= sqrt(J_free(x_hat)) / sigma_min(q_du),
    with J_free the cost (27) of dU = 0, here simulated from the step's own (A, B)."""
    from experiments.table1 import env_kwargs

    env = make_env(**(env_kwargs() if lifted else {}))
    policy = policy_for(env, "incremental", estimate, selection)
    w = policy.weights
    sigma = np.linalg.svd(w.q_du, compute_uv=False).min()
    for seed in (0, 1, 2):
        obs, _ = env.reset(seed=seed)
        policy.reset()
        policy.predict(obs)  # a first step to move away from rest
        obs, *_ = env.step(policy.predict(obs)[0])
        policy.reset()
        action, _ = policy.predict(obs)
        d = policy.diagnostics()
        A, B = policy._rows[0].model
        _, preview, prev_action = policy.model.split(obs)
        u_prev = prev_action * policy.model.torque_limit
        x, J_free = d.point.copy(), 0.0
        for j in range(policy.N):
            x = A @ x + B @ u_prev
            J_free += np.sum((w.q_yw @ (OUTPUT_MATRIX @ x - preview[j])) ** 2)
        kick = np.linalg.norm(d.torque - u_prev)
        assert np.isfinite(action).all() and np.isfinite(d.torque).all()
        assert kick <= np.sqrt(J_free) / sigma * (1 + 1e-9), (kick, np.sqrt(J_free) / sigma)
        assert kick > 0


def test_random_selection_acts_alike_fresh_and_after_reset():
    env = make_env()
    obs, _ = env.reset(seed=0)
    policy = policy_for(env, "positional", "set", "random:8", seed=3)
    first = [policy.predict(obs)[0], policy.diagnostics().point]
    policy.reset()
    again = [policy.predict(obs)[0], policy.diagnostics().point]
    other = policy_for(env, "positional", "set", "random:8", seed=3)
    third = [other.predict(obs)[0], other.diagnostics().point]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(first, third, strict=True):
        np.testing.assert_array_equal(a, b)
    d = policy.diagnostics()
    assert not np.array_equal(d.point, 0.5 * (d.lower + d.upper))  # a random point won


def test_incremental_form_is_validated_and_named():
    env = make_env()
    with pytest.raises(ValueError, match="incremental_form"):
        MPCPolicy.from_env(env, algorithm="incremental", incremental_form="literal")
    names = {MPCPolicy.from_env(env, algorithm="incremental", incremental_form=f).name
             for f in ("model", "printed")}
    assert len(names) == 2


def test_policies_satisfy_the_policy_protocol():
    from controllers.baselines import ComputedTorquePolicy, ZeroPolicy
    from controllers.policies import Policy

    env = make_env()
    for cls in (MPCPolicy, ComputedTorquePolicy, ZeroPolicy):
        assert isinstance(cls.from_env(env), Policy), cls
    assert not isinstance(object(), Policy)
