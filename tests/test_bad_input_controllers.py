"""Bad input at the controllers' public entry points (issue 12, item 12).

For every entry point, generated invalid values (wrong shape, NaN/inf, out of range, wrong
type, strings, None, ragged nesting, complex numbers, integers beyond float range) raise a
``ValueError`` whose message names the argument, and a following valid call behaves exactly as
on a fresh object (same output, same internal state).
"""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest
from _systems import C0, NU, NX, NY, double_integrator
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pkm_env  # noqa: F401
from controllers.mpc import MPCWeights, SquareRootMPC, block_penalty, bvls
from controllers.policies import MPCPolicy, nominal_model_of
from controllers.set_filter import UniformSetFilter

SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])

ENV = gym.make("PKMTrack-v1")
MODEL = nominal_model_of(ENV)
OBS = [ENV.reset(seed=11)[0]]
for _ in range(6):
    OBS.append(ENV.step(np.zeros(4, dtype=np.float32))[0])


def names_argument(exc: BaseException, *names: str) -> bool:
    words = set(re.findall(r"[A-Za-z_][A-Za-z_0-9]*", str(exc)))
    return any(name in words for name in names)


def raises_naming(fn, *names):
    with pytest.raises(ValueError, match="|".join(map(re.escape, names))) as info:
        fn()
    assert names_argument(info.value, *names), (names, str(info.value))


# ----------------------------------------------------------------------------- generators
GARBAGE = st.one_of(
    st.none(),
    st.text(max_size=4),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
    st.sampled_from([[["a"]], [1, [2, 3]], 1j, [1j, 2.0], 10**400, [10**400], object()]),
)


def bad_array(shape):
    """Values that are not a finite float array of ``shape``."""
    n = int(np.prod(shape))

    def with_value(args):
        value, i = args
        arr = np.zeros(shape)
        arr.flat[i % n] = value
        return arr

    wrong_shape = st.sampled_from([
        np.zeros(shape[:-1] + (shape[-1] + 1,)), np.zeros(shape[:-1] + (max(shape[-1] - 1, 0),)),
        np.zeros(shape + (1,)), np.zeros(()) if len(shape) else np.zeros(2),
    ])
    nonfinite = st.tuples(st.sampled_from([np.nan, np.inf, -np.inf]),
                          st.integers(0, 10**6)).map(with_value)
    return st.one_of(GARBAGE, wrong_shape, nonfinite)


# ----------------------------------------------------------------------------- MPCPolicy
def policy_actions(policy, observations=OBS):
    return np.array([policy.predict(o)[0] for o in observations])


POLICY_KW = dict(algorithm="incremental", estimate="set", selection="optimal")
REFERENCE = policy_actions(MPCPolicy(MODEL, **POLICY_KW))

BAD_POLICY_ARGS = {
    "model": GARBAGE,
    "algorithm": st.one_of(GARBAGE, st.sampled_from(["Positional", "absolute", ""])),
    "estimate": st.one_of(GARBAGE, st.sampled_from(["points", "box"])),
    "selection": st.one_of(st.sampled_from([3, 1.5, ["optimal"], "best", "grid:1", "grid:11",
                                            "random:0", "random:x", "vertices:2"])),
    "N": st.one_of(GARBAGE, st.sampled_from([0, -1, 2.5, True, np.nan, 11, 10**6])),
    "weights": st.one_of(GARBAGE.filter(lambda v: v is not None),
                         st.just(MPCWeights(np.eye(2), np.eye(4), np.eye(4))),
                         st.just(np.eye(3))),
    "filter": st.one_of(GARBAGE, st.sampled_from(["Set", "particle"])),
    # (a scalar bound is valid: it applies to all three velocities)
    "initial_velocity_bound": st.one_of(
        bad_array((3,)).filter(lambda v: not (isinstance(v, np.ndarray) and v.shape == ()
                                              and np.isfinite(v) and v >= 0)),
        st.sampled_from([-1.0, [1, -1, 1]])),
    # Any non-negative int is a valid seed (numpy's SeedSequence takes big ints too).
    "seed": st.one_of(GARBAGE.filter(lambda v: not isinstance(v, int)),
                      st.sampled_from([-1, 1.5, True, "3"])),
    "incremental_form": st.one_of(GARBAGE, st.sampled_from(["literal", "Model"])),
    "backend": st.one_of(GARBAGE, st.sampled_from(["numba", "jax"])),
    "outlier_gate": st.one_of(GARBAGE.filter(lambda v: not isinstance(v, bool | np.bool_)),
                              st.sampled_from(["yes", 1, 0.0, None])),
}


@SETTINGS
@given(data=st.data(), name=st.sampled_from(sorted(BAD_POLICY_ARGS)))
def test_policy_constructor_rejects_bad_arguments(data, name):
    value = data.draw(BAD_POLICY_ARGS[name], label=name)
    kw = dict(POLICY_KW)
    if name == "selection":
        kw["estimate"] = "set"
    if name == "model":
        raises_naming(lambda: MPCPolicy(value, **kw), "model")
    else:
        kw[name] = value
        raises_naming(lambda: MPCPolicy(MODEL, **kw), name)
    np.testing.assert_array_equal(policy_actions(MPCPolicy(MODEL, **POLICY_KW)), REFERENCE)


@pytest.mark.parametrize("filter_", ["kalman", "kalman-tuned", "zonotope"])
def test_outlier_gate_only_for_the_box_filters(filter_):
    with pytest.raises(ValueError, match="^outlier_gate applies to filter='set' or 'sound'"):
        MPCPolicy(MODEL, filter=filter_, outlier_gate=True)


def test_policy_constructor_names_selection_with_point_estimate():
    raises_naming(lambda: MPCPolicy(MODEL, estimate="point", selection="optimal"), "selection")
    raises_naming(lambda: MPCPolicy(MODEL, filter="kalman", estimate="set"), "estimate")


BAD_PREDICT_ARGS = {
    "observation": bad_array((MODEL.obs_dim,)),
    "episode_start": st.one_of(st.sampled_from([[True, False], np.zeros(3, bool), "yes",
                                                [[True]], 2, -1, 0.5, {"a": 1}]),
                               st.just(object())),
}


@SETTINGS
@given(data=st.data(), name=st.sampled_from(sorted(BAD_PREDICT_ARGS)),
       when=st.integers(0, len(OBS) - 1))
def test_predict_rejects_bad_input_and_keeps_its_state(data, name, when):
    """A rejected call mid-episode changes nothing: the episode continues as without it."""
    value = data.draw(BAD_PREDICT_ARGS[name], label=name)
    policy = MPCPolicy(MODEL, **POLICY_KW)
    actions = [policy.predict(o)[0] for o in OBS[:when]]
    if name == "observation":
        raises_naming(lambda: policy.predict(value), "observation")
    else:
        raises_naming(lambda: policy.predict(OBS[when], episode_start=value), "episode_start")
    actions += [policy.predict(o)[0] for o in OBS[when:]]
    np.testing.assert_array_equal(np.array(actions), REFERENCE)


@pytest.mark.parametrize("row", ["0", 0.0, None, [0], True])
def test_diagnostics_row_must_be_an_integer(row):
    policy = MPCPolicy(MODEL)
    policy.predict(OBS[0])
    raises_naming(lambda: policy.diagnostics(row), "row")
    assert policy.diagnostics(0) is not None and policy.diagnostics(1) is None


def test_random_selection_validation_does_not_consume_the_generator():
    kw = dict(estimate="set", selection="random:16", seed=5)
    first = policy_actions(MPCPolicy(MODEL, **kw))
    policy = MPCPolicy(MODEL, **kw)
    raises_naming(lambda: policy.predict(OBS[0][:-1]), "observation")
    np.testing.assert_array_equal(policy_actions(policy), first)
    policy.reset()
    np.testing.assert_array_equal(policy_actions(policy), first)


# ----------------------------------------------------------------------------- set filter
RHO, R = np.full(NX, 1e-6), np.full(NY, 1e-3)
LO, HI = -np.full(NX, 1e-2), np.full(NX, 1e-2)
A0, B0 = double_integrator(np.random.default_rng(0))
STEPS = [(np.random.default_rng(k).uniform(-1, 1, NU),
          np.random.default_rng(k).uniform(-1e-3, 1e-3, NY)) for k in range(4)]


def filter_trace(f, steps=STEPS):
    out = []
    for u, y in steps:
        f.update(A0, B0, u, y)
        out.append(np.concatenate([f.lower, f.upper]))
    return np.array(out)


FILTER_REFERENCE = filter_trace(UniformSetFilter(RHO, R, LO, HI, velocity_recovery=100.0))

BAD_FILTER_INIT = {
    "rho": st.one_of(bad_array((NX,)), st.just(-RHO)),
    "r": st.one_of(bad_array((NY,)).filter(lambda v: not (isinstance(v, np.ndarray)
                                                          and v.ndim == 1 and v.size <= NX
                                                          and v.size > 0
                                                          and np.isfinite(v).all())),
                   st.just(-R)),
    "lower": st.one_of(bad_array((NX,)), st.just(HI + 1.0)),
    "upper": st.one_of(bad_array((NX,)), st.just(LO - 1.0)),
    "C": bad_array((NY, NX)).filter(lambda v: v is not None),
    "velocity_recovery": st.one_of(st.sampled_from([-1.0, np.nan, np.inf, "fast", [1.0, 2.0],
                                                    1j])),
    "outlier_gate": st.sampled_from(["yes", 1, None, [True]]),
}


@SETTINGS
@given(data=st.data(), name=st.sampled_from(sorted(BAD_FILTER_INIT)))
def test_filter_constructor_rejects_bad_arguments(data, name):
    value = data.draw(BAD_FILTER_INIT[name], label=name)
    kw = dict(rho=RHO, r=R, lower=LO, upper=HI, velocity_recovery=100.0)
    kw[name] = value
    if name == "C":
        kw["velocity_recovery"] = None
    # A length that is valid alone may contradict another argument: that one may be named.
    raises_naming(lambda: UniformSetFilter(**kw), name, *(kw if name in ("rho", "r") else
                                                          ("lower", "upper")))
    fresh = UniformSetFilter(RHO, R, LO, HI, velocity_recovery=100.0)
    np.testing.assert_array_equal(filter_trace(fresh), FILTER_REFERENCE)


BAD_FILTER_CALLS = {
    ("update", "A"): bad_array((NX, NX)),
    ("update", "B"): bad_array((NX, NU)).filter(
        lambda v: not (isinstance(v, np.ndarray) and v.ndim == 2 and v.shape[0] == NX
                       and np.isfinite(v).all())),
    ("update", "u"): bad_array((NU,)),
    ("update", "y"): bad_array((NY,)),
    ("time_update", "A"): bad_array((NX, NX)),
    ("time_update", "u"): bad_array((NU,)),
    ("data_update", "y"): bad_array((NY,)),
    ("reset", "lower"): st.one_of(bad_array((NX,)), st.just(HI + 1.0)),
    ("contains", "x"): bad_array((NX,)),
}


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@SETTINGS
@given(data=st.data(), call=st.sampled_from(sorted(BAD_FILTER_CALLS)),
       when=st.integers(0, len(STEPS)))
def test_filter_methods_reject_bad_input_and_keep_the_box(data, call, when):
    method, name = call
    value = data.draw(BAD_FILTER_CALLS[call], label=name)
    f = UniformSetFilter(RHO, R, LO, HI, velocity_recovery=100.0)
    trace = list(filter_trace(f, STEPS[:when]))
    before = (f.lower, f.upper, f.inconsistencies)
    u, y = STEPS[min(when, len(STEPS) - 1)]
    args = {
        "update": dict(A=A0, B=B0, u=u, y=y),
        "time_update": dict(A=A0, B=B0, u=u),
        "data_update": dict(y=y),
        "reset": dict(lower=LO, upper=HI),
        "contains": dict(x=np.zeros(NX)),
    }[method]
    args[name] = value
    raises_naming(lambda: getattr(f, method)(**args), name, "upper")
    np.testing.assert_array_equal(f.lower, before[0])
    np.testing.assert_array_equal(f.upper, before[1])
    assert f.inconsistencies == before[2]
    trace += list(filter_trace(f, STEPS[when:]))
    np.testing.assert_array_equal(np.array(trace), FILTER_REFERENCE)


# ----------------------------------------------------------------------------- SquareRootMPC
W0 = np.cumsum(np.random.default_rng(3).standard_normal((10, NY)) * 1e-3, axis=0)
X0 = np.random.default_rng(4).standard_normal(NX) * 1e-2
U_PREV = np.random.default_rng(5).uniform(-1, 1, NU)
SETUP = dict(A=A0, B=B0, C=C0, W=W0, y=C0 @ X0, x_prev=X0, u_prev=U_PREV)


def step_signature(step):
    lo, hi = X0 - 1e-3, X0 + 1e-3
    return np.concatenate([step.z0, step.Z.ravel(), step.U0, step.KU.ravel(),
                           step.select(lo, hi, "optimal")[0], step.control(X0)])


MPC_REFERENCE = {form: step_signature(SquareRootMPC(10, MPCWeights.paper(), "incremental", form)
                                      .setup(**SETUP)) for form in ("model", "printed")}

BAD_SETUP = {
    "A": bad_array((NX, NX)),
    "B": bad_array((NX, NU)),
    "C": bad_array((NY, NX)),
    "W": bad_array((10, NY)),
    "y": bad_array((NY,)),
    "x_prev": bad_array((NX,)),
    "u_prev": bad_array((NU,)),
}


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@SETTINGS
@given(data=st.data(), name=st.sampled_from(sorted(BAD_SETUP)),
       form=st.sampled_from(["model", "printed"]))
def test_setup_rejects_bad_input(data, name, form):
    if form == "model" and name in ("y", "x_prev"):
        form = "printed"  # the model form does not use them (documented)
    value = data.draw(BAD_SETUP[name], label=name)
    mpc = SquareRootMPC(10, MPCWeights.paper(), "incremental", form)
    raises_naming(lambda: mpc.setup(**{**SETUP, name: value}), name)
    np.testing.assert_array_equal(step_signature(mpc.setup(**SETUP)), MPC_REFERENCE[form])


BAD_MPC_INIT = {
    "N": st.one_of(GARBAGE, st.sampled_from([0, -3, 2.5, True, np.nan])),
    "weights": st.one_of(GARBAGE, st.just(np.eye(3))),
    "algorithm": st.one_of(GARBAGE, st.sampled_from(["Incremental", np.array(["a", "b"])])),
    "incremental_form": st.one_of(GARBAGE, st.sampled_from(["paper", np.array(["a", "b"])])),
}


@SETTINGS
@given(data=st.data(), name=st.sampled_from(sorted(BAD_MPC_INIT)))
def test_square_root_mpc_constructor_rejects_bad_arguments(data, name):
    kw = dict(N=10, weights=MPCWeights.paper(), algorithm="incremental",
              incremental_form="model")
    kw[name] = data.draw(BAD_MPC_INIT[name], label=name)
    raises_naming(lambda: SquareRootMPC(**kw), name)


STEP = SquareRootMPC(10, MPCWeights.paper(), "incremental").setup(**SETUP)
BAD_STEP_CALLS = {
    ("select", "lower"): st.one_of(bad_array((NX,)), st.just(X0 + 1.0)),
    ("select", "upper"): bad_array((NX,)),
    ("select", "strategy"): st.one_of(GARBAGE, st.sampled_from(["best", "grid:1", "grid:11",
                                                                "random:-1", "optimal:2"])),
    ("select", "rng"): st.one_of(GARBAGE, st.just(np.random.RandomState(0)), st.just(3)),
    ("control", "point"): bad_array((NX,)).filter(lambda v: not (isinstance(v, np.ndarray)
                                                                 and v.shape == (NX,))),
    ("loss_vector", "point"): bad_array((NX,)).filter(
        lambda v: not (isinstance(v, np.ndarray) and v.shape == (NX,))),
    ("optimal_point", "upper"): bad_array((NX,)),
    ("cost", "points"): GARBAGE.filter(lambda v: v is not None and not isinstance(v, int)),
}


@SETTINGS
@given(data=st.data(), call=st.sampled_from(sorted(BAD_STEP_CALLS)))
def test_mpc_step_methods_reject_bad_input(data, call):
    method, name = call
    value = data.draw(BAD_STEP_CALLS[call], label=name)
    lo, hi = X0 - 1e-3, X0 + 1e-3
    args = {
        "select": dict(lower=lo, upper=hi, strategy="random:3", rng=np.random.default_rng(0)),
        "control": dict(point=X0),
        "loss_vector": dict(point=X0),
        "optimal_point": dict(lower=lo, upper=hi),
        "cost": dict(points=X0),
    }[method]
    args[name] = value
    raises_naming(lambda: getattr(STEP, method)(**args), name, "lower", "strategy")
    np.testing.assert_array_equal(step_signature(STEP), MPC_REFERENCE["model"])


@pytest.mark.parametrize("bad", [None, "x", [[1j]], [[1, 2], [3]], 10**400])
def test_weights_bvls_and_penalty_name_their_arguments(bad):
    raises_naming(lambda: MPCWeights(bad, np.eye(NU), np.eye(NU)), "q_yw")
    raises_naming(lambda: MPCWeights(np.eye(NY), np.eye(NU), bad), "q_du")
    raises_naming(lambda: bvls(bad, np.zeros(3), np.zeros(2), np.ones(2)), "Z")
    raises_naming(lambda: bvls(np.eye(3)[:, :2], bad, np.zeros(2), np.ones(2)), "z0")
    raises_naming(lambda: bvls(np.eye(3)[:, :2], np.zeros(3), bad, np.ones(2)), "lower")
    raises_naming(lambda: block_penalty(bad, 3), "Q")
