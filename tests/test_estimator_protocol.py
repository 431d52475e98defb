"""The estimator protocol (controllers.estimators): every registry entry replays the episodes
recorded before it existed, bit for bit; each estimator gives through the protocol what its
filter class gives used directly; a user's estimator object drives the MPC; bad objects are
refused by name."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401
from controllers import estimators, registry
from controllers.baselines import ComputedTorquePolicy
from controllers.kalman import KalmanFilter
from controllers.model_error import model_error_bound
from controllers.observer import FilterObserver, ObserverLayout
from controllers.oracle import OracleMPCPolicy, TrueState
from controllers.policies import MPCPolicy
from controllers.set_filter import SoundSetFilter, UniformSetFilter
from controllers.zonotope import ConstrainedZonotopeFilter
from tests import _estimator_replay as replay

DATA = np.load("tests/data/estimator_replay.npz")
SLOW = ("zonotope",)


#: The entries recorded (those registered at 4438405; entries added later have no fixture).
RECORDED = tuple(dict.fromkeys(k.split("/")[0] for k in DATA.files if k.count("/") == 2))


def test_every_entry_of_the_recording_is_still_registered():
    assert len(RECORDED) == 26 and set(RECORDED) <= set(registry.names())


def _cases():
    for name in RECORDED:
        for case, kwargs, seed in replay.CASES:
            marks = [pytest.mark.slow] if any(s in name for s in SLOW) else []
            yield pytest.param(name, case, kwargs, seed, marks=marks, id=f"{name}-{case}")


@pytest.mark.parametrize(("name", "case", "kwargs", "seed"), list(_cases()))
def test_every_entry_replays_its_recorded_episode(name, case, kwargs, seed):
    got = replay.episode(name, kwargs, seed)
    for key, value in got.items():
        np.testing.assert_array_equal(value, DATA[f"{name}/{case}/{key}"], err_msg=key)


@pytest.mark.parametrize("filter_", [f for f, _, _ in replay.OBSERVER])
def test_observer_replays_its_recorded_features(filter_):
    _, seed, steps = next(o for o in replay.OBSERVER if o[0] == filter_)
    np.testing.assert_array_equal(replay.observer_features(filter_, seed, steps),
                                  DATA[f"observer/{filter_}"])


# ----------------------------------------------------------------------------- the protocol
ENV = gym.make("PKMTrack-v1")
MODEL = ENV.unwrapped.nominal_model


def _trajectory(steps=40, seed=5):
    """(y0, [(A, B, u, y), ...]) along a reference-PD run of the nominal machine."""
    env = gym.make("PKMTrack-v1")
    policy = registry.make("task-space-pd", env)
    obs, _ = env.reset(seed=seed)
    y0, out = obs[:3].astype(float), []
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        action = policy.predict(obs)[0]
        x = np.concatenate([obs[:3], rng.uniform(-0.01, 0.01, 3)]).astype(float)
        A, B = MODEL.discretize(x)
        obs, *_ = env.step(action)
        out.append((A, B, obs[-4:].astype(float) * MODEL.torque_limit, obs[:3].astype(float)))
    return y0, out


Y0, STEPS = _trajectory()


def _direct(name, lower, upper):
    rec = 1.0 / MODEL.Ts
    if name == "set":
        return UniformSetFilter(MODEL.rho, MODEL.r, lower, upper, velocity_recovery=rec)
    if name == "sound":
        return SoundSetFilter(MODEL.rho, MODEL.r, lower, upper, model_error_bound(MODEL),
                              velocity_recovery=rec)
    if name == "zonotope":
        return ConstrainedZonotopeFilter(MODEL.rho, MODEL.r, lower, upper,
                                         model_error_bound(MODEL), velocity_recovery=rec)
    return KalmanFilter.from_box(MODEL.rho, MODEL.r, lower, upper,
                                 process_scale=(10.0, 1000.0) if name == "kalman-tuned"
                                 else (1.0, 1.0))


@pytest.mark.parametrize("name", estimators.FILTERS)
def test_each_estimator_equals_its_filter_used_directly(name):
    prototype = estimators.from_name(name, MODEL)
    est = prototype.start(Y0)
    lower, upper = estimators.prior_box(Y0, MODEL.r, np.full(3, 1e-3))
    direct = _direct(name, lower, upper)
    np.testing.assert_array_equal(est.lower, direct.lower)
    for A, B, u, y in STEPS:
        est.update(A, B, u, y)
        if name in ("set", "zonotope"):  # the compiled update of both (the policy's)
            direct.update(A, B, u, y)
        else:
            direct.time_update(A, B, u)
            direct.data_update(y)
        np.testing.assert_array_equal(est.point, direct.center)
        np.testing.assert_array_equal(est.lower, direct.lower)
        np.testing.assert_array_equal(est.upper, direct.upper)
    assert est.inconsistencies == getattr(direct, "inconsistencies", 0)
    assert prototype.filter is None  # start left the prototype alone
    again = prototype.start(Y0)  # a fresh episode, not the one above
    np.testing.assert_array_equal(again.lower, _direct(name, lower, upper).lower)


def test_numpy_mode_of_the_set_estimator_is_the_numpy_filter():
    est = estimators.SetEstimator(MODEL, compiled=False).start(Y0)
    lower, upper = estimators.prior_box(Y0, MODEL.r, np.full(3, 1e-3))
    direct = UniformSetFilter(MODEL.rho, MODEL.r, lower, upper, velocity_recovery=1 / MODEL.Ts)
    for A, B, u, y in STEPS:
        est.update(A, B, u, y)
        direct.time_update(A, B, u)
        direct.data_update(y)
        np.testing.assert_array_equal(est.point, direct.center)
    assert est.kernel_box("center") is None


def test_shorthand_and_object_give_the_same_episode():
    for filter_ in ("set", "sound", "kalman"):
        a = MPCPolicy(MODEL, filter=filter_)
        b = MPCPolicy(MODEL, estimator=estimators.from_name(filter_, MODEL))
        assert a.name == b.name
        env = gym.make("PKMTrack-v1")
        obs, _ = env.reset(seed=3)
        for k in range(30):
            act_a = a.predict(obs, episode_start=np.array([k == 0]))[0]
            act_b = b.predict(obs, episode_start=np.array([k == 0]))[0]
            np.testing.assert_array_equal(act_a, act_b)
            obs, *_ = env.step(act_a)


class Lowpass:
    """A user's estimator: exponential smoothing of the pose, velocity from differences."""

    name = "lowpass"

    def __init__(self, gain=0.5, Ts=0.01):
        self.gain, self.Ts, self.x = gain, Ts, None
        self.updates = 0

    def start(self, y):
        started = Lowpass(self.gain, self.Ts)
        started.x = np.concatenate([y, np.zeros(3)])
        return started

    def update(self, A, B, u, y):
        pose = self.x[:3] + self.gain * (y - self.x[:3])
        self.x = np.concatenate([pose, (pose - self.x[:3]) / self.Ts])
        self.updates += 1

    point = property(lambda self: self.x.copy())
    lower = upper = point


def test_a_user_defined_estimator_drives_the_mpc():
    prototype = Lowpass(Ts=MODEL.Ts)
    assert isinstance(prototype.start(Y0), estimators.Estimator)
    policy = MPCPolicy(MODEL, estimator=prototype, constraints="torque")
    assert policy.name == "mpc-incremental-lowpass-point-constrained"
    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=4)
    errors = []
    for k in range(120):
        action = policy.predict(obs, episode_start=np.array([k == 0]))[0]
        obs, _, terminated, truncated, info = env.step(action)
        errors.append(np.abs(info["tracking_error"][:2]).max())
        assert not (terminated or truncated)
    row = policy._rows[0]
    assert row.estimator is not prototype and row.estimator.updates == 119
    assert prototype.x is None  # the prototype was never stepped
    np.testing.assert_array_equal(policy.diagnostics().point, row.x_prev)
    assert max(errors[60:]) < 0.01  # it tracks (within 10 mm) on its own estimate
    ct = ComputedTorquePolicy(MODEL, estimator=Lowpass(Ts=MODEL.Ts))
    assert ct.name == "computed-torque-lowpass"
    assert np.isfinite(ct.predict(obs)[0]).all()


def test_estimate_set_needs_a_selecting_estimator():
    with pytest.raises(ValueError, match="estimate='set' needs .*'lowpass' gives a point"):
        MPCPolicy(MODEL, estimator=Lowpass(), estimate="set")
    with pytest.raises(ValueError, match="selection must be one of the 'zonotope'"):
        MPCPolicy(MODEL, filter="zonotope", estimate="set", selection="vertices")
    with pytest.raises(ValueError, match="'sound' gives a point estimate only"):
        MPCPolicy(MODEL, filter="sound", estimate="set")
    assert MPCPolicy(MODEL, filter="zonotope", estimate="set").selection == "optimal"
    assert MPCPolicy(MODEL, estimate="set").selection == "vertices"


class _NoStart:
    name = "x"

    def update(self, A, B, u, y):
        pass


class _NoName:
    def start(self, y):
        return self

    def update(self, A, B, u, y):
        pass


class _UpdateNotCallable(Lowpass):
    update = 3


class _BadStart(Lowpass):
    def start(self, y):
        started = super().start(y)
        started.x = started.x[:3]  # a (3,) point
        return started


@pytest.mark.parametrize(("obj", "missing"), [
    (_NoStart(), "'start'"), (_NoName(), "'name'"), (object(), "'name'"),
    ("set", "'name'"), (_UpdateNotCallable(), "callable 'update'")])
def test_bad_estimator_objects_are_refused_by_name(obj, missing):
    with pytest.raises(ValueError, match=f"estimator must implement .*{missing}"):
        MPCPolicy(MODEL, estimator=obj)


def test_an_estimator_whose_start_returns_a_bad_state_is_refused():
    policy = MPCPolicy(MODEL, estimator=_BadStart())
    obs, _ = ENV.reset(seed=0)
    with pytest.raises(ValueError, match="'point' has shape \\(3,\\)"):
        policy.predict(obs)
    bad = Lowpass()
    bad.select = "optimal"
    with pytest.raises(ValueError, match="estimator.select must be callable"):
        MPCPolicy(MODEL, estimator=bad)


@pytest.mark.parametrize("kwargs", [
    {"filter": "kalman"}, {"outlier_gate": True}, {"process_scale": (1, 1)},
    {"initial_velocity_bound": 0.0}])
def test_shorthand_arguments_with_an_object_are_refused_by_name(kwargs):
    with pytest.raises(ValueError, match=f"^{next(iter(kwargs))} builds the estimator"):
        MPCPolicy(MODEL, estimator=Lowpass(), **kwargs)


def test_the_oracle_is_the_mpc_given_the_true_state():
    oracle = OracleMPCPolicy(MODEL)
    assert isinstance(oracle.estimator, TrueState)
    assert oracle.name == "oracle-mpc-incremental-constrained"
    env = gym.make("PKMTrack-v1")
    obs, info = env.reset(seed=1)
    x = np.concatenate([info["true_pose"], info["true_velocity"]])
    oracle.set_true_state(x)
    oracle.predict(obs, episode_start=np.array([True]))
    np.testing.assert_array_equal(oracle.diagnostics().lower, x)
    with pytest.raises(RuntimeError, match="not handed the true state"):
        oracle.predict(obs)


def test_the_observer_takes_an_estimator_object():
    layout = ObserverLayout.from_env(ENV)
    obs, _ = ENV.reset(seed=2)
    by_name = FilterObserver(MODEL, layout, "sound")
    by_object = FilterObserver(MODEL, layout, estimators.SoundEstimator(MODEL))
    generic = FilterObserver(MODEL, layout, estimators.SoundEstimator(MODEL, outlier_gate=True))
    assert by_object.filter == "sound" and generic.filter == "sound-gated"
    for k in range(30):
        start = np.array([k == 0])
        a, b, c = (o(obs[None], start)[0] for o in (by_name, by_object, generic))
        np.testing.assert_array_equal(a, b)
        # No outlier here, so the gated filter in the generic (Python) loop agrees to rounding.
        np.testing.assert_allclose(c, a, rtol=0, atol=1e-5)
        obs, *_ = ENV.step(np.zeros(4, dtype=np.float32))
    with pytest.raises(ValueError, match="filter must implement"):
        FilterObserver(MODEL, layout, object())
