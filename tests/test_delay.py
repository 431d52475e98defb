"""A declared measurement delay (``docs/model.md`` section 17): ``NominalModel.delay``,
``PKMTrack-v1``'s ``declare_delay`` and :class:`controllers.delay.DelayCompensated`.

The compensation is checked against an undelayed run shifted by ``d``: fed the delayed
stream, the wrapped (lagged) estimator after the update of step ``t`` is, bit for bit, the
undelayed estimator after the update of step ``t - d`` (the same calls with the same
numbers), and the wrapper's point and box are that estimate propagated through the inputs
of steps ``t - d … t - 1`` (``p' = A p + B u``; box centre ``A c + B u``, radius
``|A| rad + rho``), to 1e-12.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401 - registers the environments
from controllers.baselines import ComputedTorquePolicy
from controllers.delay import DelayCompensated, compensate
from controllers.estimators import (
    KalmanEstimator,
    SetEstimator,
    SoundEstimator,
    ZonotopeEstimator,
)
from controllers.policies import MPCPolicy
from experiments.evaluation import phase_metrics, run_episode
from experiments.robustness.grid import GRID, parse_grid
from pkm_env.knobs import MAX_DELAY
from tests._systems import double_integrator

SEEDS = range(20000, 20005)  # the board's first seeds
SCALE = np.array([5e-3, 5e-3, 1e-2])
#: The issue's target: a declared delay of 1-3 periods costs at most this factor.
COST_FACTOR = 1.3


def _model(**kwargs):
    return gym.make("PKMTrack-v1", **kwargs).unwrapped.nominal_model


def _snapshot(est):
    return (np.array(est.point), np.array(est.lower), np.array(est.upper))


def _predicted(snapshot, triples, rho):
    """The prediction of a snapshot through ``triples`` (A, B, u), written independently."""
    point, lo, hi = snapshot
    c, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
    for A, B, u in triples:
        point = A @ point + B @ u
        c, rad = A @ c + B @ u, np.abs(A) @ rad + rho
    return point, c - rad, c + rad


def _check_shifted(make, stream, d, rho, truth=None):
    """Feed ``make()`` the undelayed stream and ``DelayCompensated(make(), delay=d)`` the
    same stream delayed by ``d``; assert the shift and the prediction at every step.
    ``stream`` is ``(y (T+1, 3), [(A_k, B_k, u_k)] * T)``: measurement k, model and input of
    the step k -> k+1.  Returns the prediction's and the lagged point's errors against
    ``truth`` (T+1, 6) if given."""
    ys, triples = stream
    model = _model()
    plain = make(model).start(ys[0])
    undelayed = [_snapshot(plain)]
    for k, (A, B, u) in enumerate(triples):
        plain.update(A, B, u, ys[k + 1])
        undelayed.append(_snapshot(plain))
    wrapped = DelayCompensated(make(model), model, delay=d).start(ys[0])
    errors = []
    for t in range(len(triples) + 1):
        if t:
            A, B, u = triples[t - 1]
            wrapped.update(A, B, u, ys[max(t - d, 0)])  # what a delayed sensor shows
        lag = max(t - d, 0)
        for got, want in zip(_snapshot(wrapped.lagged), undelayed[lag], strict=True):
            np.testing.assert_array_equal(got, want)  # bit for bit, d steps late
        want = _predicted(undelayed[lag], triples[lag:t], rho)
        for got, exp in zip(_snapshot(wrapped), want, strict=True):
            np.testing.assert_allclose(got, exp, rtol=0, atol=1e-12)
        if truth is not None:
            errors.append((wrapped.point - truth[t], wrapped.lagged.point - truth[t]))
    return np.array(errors)


# ------------------------------------------------------------------ linear plant
def _linear_stream(rng, model, steps=200):
    A, B = double_integrator(rng)
    rho, r = np.asarray(model.rho), np.asarray(model.r)
    x = np.zeros(6)
    xs, ys, triples = [x], [x[:3] + rng.uniform(-r, r)], []
    for k in range(steps):
        u = 0.3 * np.array([np.sin(0.05 * k), np.cos(0.03 * k), 0.2, -0.1])
        x = A @ x + B @ u + rng.uniform(-rho, rho)
        xs.append(x)
        ys.append(x[:3] + rng.uniform(-r, r))
        triples.append((A, B, u))
    return (np.array(ys), triples), np.array(xs)


@pytest.mark.parametrize("d", [1, 2, 3, 7])
@pytest.mark.parametrize("make", [SetEstimator, lambda m: SetEstimator(m, compiled=False),
                                  KalmanEstimator], ids=["set", "set-numpy", "kalman"])
def test_linear_plant_compensation_is_the_undelayed_filter_shifted_then_predicted(make, d):
    rng = np.random.default_rng(d)
    model = _model()
    stream, truth = _linear_stream(rng, model)
    _check_shifted(make, stream, d, np.asarray(model.rho), truth)


@pytest.mark.parametrize("d", [1, 3])
def test_linear_plant_predicted_box_holds_the_state_when_the_lagged_box_does(d):
    rng = np.random.default_rng(100 + d)
    model = _model()
    (ys, triples), truth = _linear_stream(rng, model, steps=300)
    wrapped = DelayCompensated(SetEstimator(model), model, delay=d).start(ys[0])
    held = 0
    for t in range(1, len(ys)):
        wrapped.update(*triples[t - 1], ys[max(t - d, 0)])
        lag = wrapped.lagged
        if np.all((lag.lower <= truth[t - d]) & (truth[t - d] <= lag.upper)) and t > d:
            held += 1
            assert wrapped.contains(truth[t]), t
    assert held > 0.9 * (len(ys) - 1 - d)  # the check ran on (almost) every step


# ------------------------------------------------------------------ the environment
def _env_stream(d: int, actions, seed: int):
    """Measured poses, (A, B, u) at the true state and true states of an episode of
    PKMTrack-v1 with ``delay=d`` (undeclared) driven by ``actions``."""
    env = gym.make("PKMTrack-v1", delay=d)
    model = env.unwrapped.nominal_model
    obs, info = env.reset(seed=seed)
    ys, triples = [obs[:3].astype(float)], []
    truth = [np.concatenate([info["true_pose"], info["true_velocity"]])]
    for a in actions:
        A, B = model.discretize(truth[-1])
        obs, _, terminated, truncated, info = env.step(a)
        ys.append(obs[:3].astype(float))
        u = obs[model.slices["previous_action"]].astype(float) * model.torque_limit
        triples.append((A, B, u))
        truth.append(np.concatenate([info["true_pose"], info["true_velocity"]]))
        assert not terminated
    return np.array(ys), triples, np.array(truth)


@pytest.fixture(scope="module")
def mpc_actions():
    """The reference MPC's actions on the first 300 steps of a paper episode."""
    env = gym.make("PKMTrack-v1")
    policy = MPCPolicy.from_env(env)
    obs, _ = env.reset(seed=SEEDS[0])
    actions = []
    for t in range(300):
        action, _ = policy.predict(obs, episode_start=np.array([t == 0]))
        actions.append(np.asarray(action, dtype=np.float32))
        obs, *_ = env.step(actions[-1])
    return actions


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("make", [SetEstimator, SoundEstimator], ids=["set", "sound"])
def test_env_compensation_is_the_undelayed_filter_shifted_then_predicted(mpc_actions, make,
                                                                        d):
    ys0, triples0, truth = _env_stream(0, mpc_actions, SEEDS[0])
    ys, triples, truth_d = _env_stream(d, mpc_actions, SEEDS[0])
    # The same noise draws: the delayed env shows the undelayed measurements d steps late.
    np.testing.assert_array_equal(truth_d, truth)
    np.testing.assert_array_equal(ys, ys0[np.maximum(np.arange(len(ys)) - d, 0)])
    model = _model()
    rho = np.asarray(model.rho) + getattr(make(model), "model_error", 0.0)
    errors = _check_shifted(make, (ys0, triples0), d, rho, truth)
    # The point is the prediction to now: its pose is far nearer the machine than the
    # lagged estimate's (the platform moves ~1 mm per period on the paper's path).
    predicted, lagged = np.abs(errors[50:, 0, :3]).mean(), np.abs(errors[50:, 1, :3]).mean()
    assert predicted < 0.3 * lagged, (predicted, lagged)


def test_delay_zero_passes_through_bit_for_bit(mpc_actions):
    ys, triples, _ = _env_stream(0, mpc_actions[:50], SEEDS[1])
    model = _model()
    plain = SetEstimator(model).start(ys[0])
    wrapped = DelayCompensated(SetEstimator(model), model).start(ys[0])
    assert wrapped.delay == 0
    for k, (A, B, u) in enumerate(triples):
        plain.update(A, B, u, ys[k + 1])
        wrapped.update(A, B, u, ys[k + 1])
        for got, want in zip(_snapshot(wrapped), _snapshot(plain), strict=True):
            np.testing.assert_array_equal(got, want)


# ------------------------------------------------------------------ declaration
def test_the_env_declares_its_delay_only_when_asked():
    assert _model().delay == 0
    assert _model(delay=2).delay == 0  # the robustness knob: undeclared
    assert _model(delay=2, declare_delay=True).delay == 2
    assert _model(declare_delay=True).delay == 0
    vec = gym.make_vec("PKMTrack-v1", num_envs=2, delay=3, declare_delay=True)
    assert vec.nominal_model.delay == 3


def test_the_simulation_does_not_depend_on_the_declaration():
    runs = []
    for declare in (False, True):
        env = gym.make("PKMTrack-v1", delay=2, declare_delay=declare)
        obs, _ = env.reset(seed=3)
        out = [obs]
        for _ in range(20):
            obs, reward, *_ = env.step(np.full(4, 0.1, dtype=np.float32))
            out.append(np.append(obs, reward))
        runs.append(np.concatenate(out))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_policies_wrap_their_estimator_when_and_only_when_a_delay_is_declared():
    for kwargs in ({}, {"delay": 1}):  # nothing declared: the estimator itself
        env = gym.make("PKMTrack-v1", **kwargs)
        assert isinstance(MPCPolicy.from_env(env).estimator, SetEstimator)
        assert isinstance(ComputedTorquePolicy.from_env(env).estimator, KalmanEstimator)
    env = gym.make("PKMTrack-v1", delay=2, declare_delay=True)
    policy = MPCPolicy.from_env(env)
    assert isinstance(policy.estimator, DelayCompensated)
    assert policy.estimator.delay == 2 and policy.name == "mpc-incremental-set-point"
    assert isinstance(policy.estimator.estimator, SetEstimator)
    assert policy.estimator.estimator.compiled  # the shorthand's compiled step survives
    assert policy.velocity_bound is not None  # read from the wrapped estimator
    ct = ComputedTorquePolicy.from_env(env)
    assert isinstance(ct.estimator, DelayCompensated) and ct.name == "computed-torque"
    # A user's own wrapper is kept (not wrapped twice).
    model = env.unwrapped.nominal_model
    own = DelayCompensated(SetEstimator(model), model, delay=1)
    assert MPCPolicy(model, estimator=own).estimator is own
    assert compensate(own, model) is own
    # Capabilities that would bypass the delay are not read from the wrapped estimator.
    assert own.compiled_boxes is None and SetEstimator(model).compiled_boxes() is not None


def test_set_estimates_select_in_the_predicted_box():
    model = _model(delay=2, declare_delay=True)
    policy = MPCPolicy(model, estimate="set", selection="vertices")
    assert policy.estimator.selections[0] == "vertices"
    env = gym.make("PKMTrack-v1", delay=2, declare_delay=True)
    rec = run_episode(env, policy, SEEDS[0])
    assert rec.termination == ""
    d = policy.diagnostics()
    assert np.all((d.lower <= d.point) & (d.point <= d.upper))
    # The zonotope's set is not its box: the predicted box is no set to select in.
    with pytest.raises(ValueError, match="estimate='point'"):
        MPCPolicy(model, estimator=ZonotopeEstimator(model), estimate="set")


def _score(env_kwargs, seeds=SEEDS, **policy_kwargs):
    """(whole-episode, tracking-phase) scaled true RMSE (failures filled as the board
    does) and the number of failed episodes of the reference MPC."""
    env = gym.make("PKMTrack-v1", **env_kwargs)
    policy = MPCPolicy.from_env(env, **policy_kwargs)
    whole, tracking, failed = [], [], 0
    for seed in seeds:
        rec = run_episode(env, policy, seed)
        err, fill = np.asarray(rec.true_error), np.asarray(rec.failure_error)
        rmse = np.sqrt((np.sum(err**2, axis=0) + (rec.steps - len(err)) * fill**2) / rec.steps)
        whole.append(np.mean(rmse / SCALE))
        tracking.append(np.mean(np.asarray(phase_metrics(rec)["rmse_tracking"]) / SCALE))
        failed += rec.termination != ""
    return float(np.mean(whole)), float(np.mean(tracking)), failed


@pytest.fixture(scope="module")
def undelayed_score():
    return _score({})


@pytest.mark.parametrize("d", [1, 2, 3])
def test_declared_delay_costs_the_reference_little(undelayed_score, d):
    whole0, tracking0, failed0 = undelayed_score
    whole, tracking, failed = _score({"delay": d, "declare_delay": True})
    assert failed0 == failed == 0
    assert whole <= COST_FACTOR * whole0, (whole, whole0)
    assert tracking <= COST_FACTOR * tracking0, (tracking, tracking0)


def test_an_undeclared_delay_is_still_the_robustness_knob():
    # What the compensation is for: the same one-period delay, undeclared, ends every
    # episode of the reference (measured on 10 seeds: all fail).
    _, _, failed = _score({"delay": 1}, seeds=SEEDS[:2])
    assert failed == 2


# ------------------------------------------------------------------ bad arguments
@pytest.mark.parametrize("bad", [-1, 1.5, 1.0, True, np.True_, "2", None, MAX_DELAY + 1])
def test_bad_delays_are_refused_naming_the_argument(bad):
    model = _model()
    with pytest.raises(ValueError, match="delay"):
        dataclasses.replace(model, delay=bad)
    if bad is None:  # the wrapper's default: the model's delay
        return
    with pytest.raises(ValueError, match="delay"):
        DelayCompensated(SetEstimator(model), model, delay=bad)
    with pytest.raises(ValueError, match="delay"):
        gym.make("PKMTrack-v1", delay=bad, declare_delay=True)


def test_bad_wrapper_arguments_are_refused():
    model = _model()
    with pytest.raises(ValueError, match="declare_delay"):
        gym.make("PKMTrack-v1", delay=1, declare_delay=1)
    with pytest.raises(ValueError, match="estimator"):
        DelayCompensated(object(), model)
    with pytest.raises(ValueError, match="model"):
        DelayCompensated(SetEstimator(model), "model")
    once = DelayCompensated(SetEstimator(model), model, delay=1)
    with pytest.raises(ValueError, match="already"):
        DelayCompensated(once, model, delay=1)
    with pytest.raises(RuntimeError, match="start"):
        once.point  # noqa: B018 - a prototype has no estimate


@pytest.mark.parametrize("steps_before", [0, 3])  # within the first d updates, and after
def test_a_refused_update_leaves_the_estimate_as_it_was(mpc_actions, steps_before):
    ys, triples, _ = _env_stream(0, mpc_actions[:10], SEEDS[2])
    model = _model()
    est = DelayCompensated(SetEstimator(model), model, delay=2).start(ys[0])
    for k in range(steps_before):
        est.update(*triples[k], ys[k + 1])
    before = _snapshot(est), _snapshot(est.lagged)
    A, B, u = triples[steps_before]
    y = ys[steps_before + 1]
    for bad, name in (((A, B, u, np.full(3, np.nan)), "y"), ((A[:3], B, u, y), "A"),
                      ((A, B, u[:2], y), "u"), ((A, B * np.inf, u, y), "B")):
        with pytest.raises(ValueError, match=name):
            est.update(*bad)
        for got, want in zip(_snapshot(est) + _snapshot(est.lagged), before[0] + before[1],
                             strict=True):
            np.testing.assert_array_equal(got, want)
    est.update(A, B, u, y)  # and it goes on


# ------------------------------------------------------------------ robustness study
def test_the_robustness_study_has_a_declared_delay_knob():
    knob = GRID["declared_delay"]
    assert knob.env_kwargs(0.0) == {}
    assert knob.env_kwargs(2.0) == {"delay": 2, "declare_delay": True}
    assert GRID["delay"].env_kwargs(2.0) == {"delay": 2}  # undeclared as before
    assert parse_grid("declared_delay=0:3") == {"declared_delay": (0.0, 3.0)}
    with pytest.raises(ValueError, match="whole periods"):
        parse_grid("declared_delay=0:1.5")
