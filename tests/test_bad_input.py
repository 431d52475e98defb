"""Property-based bad-input suite for the environment's public entry points (issue 12).

For ``gymnasium.make`` keyword arguments, ``reset(seed=..., options=...)``, ``step`` and
``LSUModel.predict``: generated invalid values (wrong shape, dtype or type, NaN/inf, out of
range, huge integers, unknown keys) raise ``ValueError`` whose message names the argument,
and a following valid call behaves exactly as on a fresh object (same numbers for the same
seed).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pkm_env  # noqa: F401  (registers the environments)
from pkm_env.env import PKMTrackEnv
from pkm_env.lsu import LSUModel
from pkm_env.robot import PKMRobot, RobotParams
from pkm_env.trajectories import paper_reference
from pkm_env.vector_env import PKMTrackVectorEnv

SETTINGS = settings(max_examples=60, deadline=None, database=None)
FEW = settings(max_examples=25, deadline=None, database=None)

NON_FINITE = st.sampled_from([np.nan, np.inf, -np.inf])
NOT_A_NUMBER = st.sampled_from(["1.2", "abc", None, [1.0, "x"], {"a": 1}, object(), b"1"])
HUGE = st.sampled_from([10**400, -(10**400)])


def _rollout(env, seed: int, steps: int = 5, action=None):
    """Observations, rewards and true poses of a short episode from ``reset(seed=seed)``."""
    action = np.full(4, 0.1, np.float32) if action is None else action
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(action)
        out += [obs, np.array([reward]), info["true_pose"]]
        if terminated or truncated:
            break
    return out


def _same(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------- gym.make kwargs


def _vector(size: int, *, negative_ok: bool = False):
    """Invalid values for a scalar-or-(size,) non-negative bound."""
    wrong_shape = st.integers(1, 7).filter(lambda k: k != size).map(lambda k: np.full(k, 1e-3))
    bad = [
        NON_FINITE,
        NON_FINITE.map(lambda v: np.r_[np.full(size - 1, 1e-3), v]),
        wrong_shape,
        NOT_A_NUMBER,
        HUGE,
        st.just(np.zeros((size, 2))),
    ]
    if not negative_ok:
        bad.append(st.floats(-1e3, -1e-9))
    return st.one_of(*bad)


BAD_KWARGS = st.one_of(
    st.tuples(st.just("Ts"), st.one_of(NON_FINITE, NOT_A_NUMBER, HUGE, st.floats(-1.0, 0.0),
                                       st.just(True), st.just(np.array([0.01, 0.01])))),
    st.tuples(st.just("preview"), st.one_of(
        NON_FINITE, NOT_A_NUMBER, st.integers(-5, 0), st.floats(0.1, 9.9).filter(
            lambda v: v != int(v)), st.just(10**400), st.just(5000), st.just(True))),
    st.tuples(st.just("substeps"), st.one_of(NON_FINITE, NOT_A_NUMBER, st.integers(-5, 0),
                                             st.just(1.5), st.just(10**400))),
    st.tuples(st.just("rho"), _vector(6)),
    st.tuples(st.just("r"), _vector(3)),
    st.tuples(st.just("initial_offset"), _vector(3)),
    st.tuples(st.just("max_tracking_error"), st.one_of(_vector(3), st.just(0.0))),
    st.tuples(st.just("error_scale"), st.one_of(_vector(3), st.just((1e-3, 0.0, 1e-3)))),
    st.tuples(st.just("action_cost"), st.one_of(NON_FINITE, NOT_A_NUMBER, HUGE,
                                                st.floats(-1e3, -1e-9), st.just([0.1]))),
    st.tuples(st.just("mass_mismatch"), st.one_of(NON_FINITE, NOT_A_NUMBER, HUGE,
                                                  st.floats(-1e3, 0.0), st.just([1.2]))),
    st.tuples(st.just("robot_params"), st.one_of(NOT_A_NUMBER, st.just({"torque_limit": 2.0}),
                                                 st.just(1.0))),
    st.tuples(st.just("reference"), st.one_of(
        st.sampled_from(["circle", "", "PAPER", None, 3.0, [1.0, 2.0], {"x": 1}]),
        st.just(np.zeros((30, 2))), st.just(np.full((30, 3), np.nan)), st.just(np.zeros(3)),
        st.just(np.zeros((5, 3))), st.just(np.full((30, 3), 0.4)),
        st.just([["a", "b", "c"]] * 30))),
    st.tuples(st.just("render_mode"), st.sampled_from(["human", "rgb", 1, ["rgb_array"]])),
)


@SETTINGS
@given(BAD_KWARGS)
def test_make_rejects_bad_keywords_naming_them(bad):
    name, value = bad
    with pytest.raises(ValueError, match=name):
        PKMTrackEnv(**{name: value})
    if name != "render_mode":  # gym.make handles render_mode itself ("human" is wrapped)
        with pytest.raises(ValueError, match=name):
            gym.make("PKMTrack-v1", **{name: value})
    with pytest.raises(ValueError, match=name):
        PKMTrackVectorEnv(num_envs=2, **{name: value})
    # Nothing global was disturbed: a valid environment still does what a fresh one does.
    _same(_rollout(gym.make("PKMTrack-v1"), 3), _rollout(PKMTrackEnv(), 3))


# ---------------------------------------------------------------------------- reset


BAD_SEEDS = st.one_of(st.integers(-(10**6), -1), st.floats(0.5, 1e6).filter(
    lambda v: v != int(v)), st.sampled_from(["7", [1], (1, 2, 3), {"seed": 1}, np.nan, 1.0, True]))

BAD_OPTIONS = st.one_of(
    st.sampled_from([[("reference", "paper")], "paper", 3, ("reference",)]).map(
        lambda v: ("options", v)),
    st.sampled_from(["seed", "offset", "Reference", ""]).map(
        lambda k: ("options", {k: 1})),
    st.one_of(_vector(3, negative_ok=True).filter(lambda v: np.ndim(v) != 0 or not (
        isinstance(v, float) and np.isfinite(v))), st.just((0.0, 0.0, 0.9))).map(
        lambda v: ("initial_offset", {"initial_offset": v})),
    st.sampled_from(["figure8", None, np.zeros((30, 2)), np.full((30, 3), np.inf),
                     np.full((30, 3), 0.4), [[1, 2]]]).map(
        lambda v: ("reference", {"reference": v})),
)


@SETTINGS
@given(BAD_SEEDS, st.integers(0, 2**31))
def test_reset_rejects_bad_seeds_and_then_behaves_as_fresh(seed, good):
    env = gym.make("PKMTrack-v1")
    env.reset(seed=1)
    env.step(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=seed)
    _same(_rollout(env, good), _rollout(gym.make("PKMTrack-v1"), good))
    vec, fresh = PKMTrackVectorEnv(num_envs=2), PKMTrackVectorEnv(num_envs=2)
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=seed)
    np.testing.assert_array_equal(vec.reset(seed=good)[0], fresh.reset(seed=good)[0])


@SETTINGS
@given(BAD_OPTIONS, st.integers(0, 2**31))
def test_reset_rejects_bad_options_and_then_behaves_as_fresh(bad, good):
    name, options = bad
    env = gym.make("PKMTrack-v1")
    # A first valid reset: Gymnasium's PassiveEnvChecker breaks (TypeError in its own data
    # reuse check) on the reset that follows a failed *first* reset.
    env.reset(seed=good + 1)
    with pytest.raises(ValueError, match=name):
        env.reset(seed=good, options=options)
    _same(_rollout(env, good), _rollout(gym.make("PKMTrack-v1"), good))


@FEW
@given(BAD_OPTIONS)
def test_rejected_unseeded_reset_leaves_the_generator_untouched(bad):
    _, options = bad
    env, twin = PKMTrackEnv(reference="random"), PKMTrackEnv(reference="random")
    env.reset(seed=11)
    twin.reset(seed=11)
    with pytest.raises(ValueError, match="options|reference|initial_offset"):
        env.reset(options=options)
    # The next (unseeded) episode is the one the twin gets: same reference, same noise.
    np.testing.assert_array_equal(env.reset()[0], twin.reset()[0])
    for _ in range(3):
        np.testing.assert_array_equal(env.step(np.zeros(4))[0], twin.step(np.zeros(4))[0])


# ---------------------------------------------------------------------------- step


BAD_ACTIONS = st.one_of(
    st.integers(0, 8).filter(lambda k: k != 4).map(lambda k: np.zeros(k)),
    st.just(np.zeros((1, 4))), st.just(np.zeros((4, 1))), st.just(np.float64(0.0)),
    NON_FINITE.map(lambda v: np.array([0.0, v, 0.0, 0.0])),
    NON_FINITE.map(lambda v: np.array([v, 0, 0, 0], dtype=np.float32)),
    st.sampled_from([[10**400, 0, 0, 0], ["a", "b", "c", "d"], None, "0000", {"a": 1},
                     [0.0, 0.0, 0.0, None], [[0.0, 0.0], [0.0, 0.0]]]),
)


@SETTINGS
@given(BAD_ACTIONS)
def test_step_rejects_bad_actions_and_then_behaves_as_fresh(action):
    env, twin = gym.make("PKMTrack-v1"), gym.make("PKMTrack-v1")
    env.reset(seed=4)
    twin.reset(seed=4)
    env.step(np.full(4, 0.3, np.float32))
    twin.step(np.full(4, 0.3, np.float32))
    with pytest.raises(ValueError, match="action"):
        env.step(action)
    for _ in range(3):
        a, b = env.step(np.full(4, -0.2)), twin.step(np.full(4, -0.2))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1]
        np.testing.assert_array_equal(a[4]["true_pose"], b[4]["true_pose"])


@FEW
@given(BAD_ACTIONS.map(lambda a: np.broadcast_to(a, (3,) + np.shape(a)) if isinstance(
    a, np.ndarray) and a.shape == (4,) else a))
def test_vector_step_rejects_bad_actions(actions):
    vec, twin = PKMTrackVectorEnv(num_envs=3), PKMTrackVectorEnv(num_envs=3)
    vec.reset(seed=0)
    twin.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        vec.step(actions)
    a, b = vec.step(np.full((3, 4), 0.1)), twin.step(np.full((3, 4), 0.1))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_step_after_termination_without_reset_raises():
    # Issue 12 item 12: a terminated episode does not silently continue.
    env = PKMTrackEnv(reference=np.zeros((300, 3)), max_tracking_error=1e-4,
                      robot_params=RobotParams(torque_limit=5.0))
    env.reset(seed=0)
    for _ in range(300):
        *_, terminated, truncated, _ = env.step(np.ones(4))
        if terminated:
            break
    assert terminated
    state = env._task.state.copy()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4))
    np.testing.assert_array_equal(env._task.state, state)
    env.reset(seed=0)  # and a reset makes it usable again
    env.step(np.zeros(4))


# ---------------------------------------------------------------------------- LSUModel.predict


def _model():
    return LSUModel.from_state(PKMRobot(), np.zeros(6), 0.01, rho=1e-6, r=1e-3)


@SETTINGS
@given(st.sampled_from(["x", "u"]), st.one_of(
    st.integers(0, 8).map(lambda k: np.zeros(k)), st.just(np.zeros((6, 1))),
    NON_FINITE.map(lambda v: np.full(6, v)), NON_FINITE.map(lambda v: np.full(4, v)),
    NOT_A_NUMBER, HUGE))
def test_lsu_predict_rejects_bad_arguments(which, value):
    model = _model()
    x, u = np.full(6, 0.01), np.full(4, 0.2)
    good_shape = (6,) if which == "x" else (4,)
    if isinstance(value, np.ndarray) and value.shape == good_shape and np.isfinite(value).all():
        return  # a valid value generated by the shape strategy
    args = {"x": x, "u": u, which: value}
    with pytest.raises(ValueError, match=f"^{which} "):
        model.predict(**args)
    np.testing.assert_array_equal(model.predict(x, u), _model().predict(x, u))


# ---------------------------------------------------------------------------- references


def test_the_env_keeps_a_copy_of_the_callers_reference():
    # Issue 12 item 1: changing the array after make() changes nothing.
    ref = paper_reference(0.01)
    env = gym.make("PKMTrack-v1", reference=ref)
    vec = gym.make_vec("PKMTrack-v1", num_envs=2, reference=ref)
    clean_env = gym.make("PKMTrack-v1", reference=ref.copy())
    ref[1:] = np.nan
    ref[:1] = 0.4  # and the first sample outside the workspace
    _same(_rollout(env, 2, 20), _rollout(clean_env, 2, 20))
    obs, _ = vec.reset(seed=0)
    for _ in range(20):
        obs, rewards, *_ = vec.step(np.zeros((2, 4)))
        assert np.isfinite(obs).all() and np.isfinite(rewards).all()


def test_a_reset_option_reference_is_copied_too():
    ref = paper_reference(0.01)[:100].copy()
    env, clean = PKMTrackEnv(), PKMTrackEnv()
    env.reset(seed=1, options={"reference": ref})
    clean.reset(seed=1, options={"reference": ref.copy()})
    ref[:] = np.nan
    for _ in range(10):
        a, b = env.step(np.zeros(4)), clean.step(np.zeros(4))
        np.testing.assert_array_equal(a[0], b[0])
        assert np.isfinite(a[0]).all()


# ---------------------------------------------------------------------------- observation space


@settings(max_examples=20, deadline=None, database=None)
@given(
    st.floats(0.0, 2.0), st.floats(0.0, 0.05), st.sampled_from([0.005, 0.01, 0.02]),
    st.integers(1, 12), st.sampled_from(["paper", "random"]), st.integers(0, 1000),
)
def test_every_observation_lies_in_the_observation_space(r, rho, ts, preview, reference, seed):
    # Issue 12 item 10: the bounds follow the noise bounds; strong random pushes end episodes
    # by leaving the workspace too, whose last observation must also be inside.
    env = PKMTrackEnv(r=r, rho=rho, Ts=ts, preview=preview, reference=reference,
                      robot_params=RobotParams(torque_limit=8.0), max_tracking_error=1.0)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    assert obs in env.observation_space
    for _ in range(150):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1.5, 1.5, 4))
        assert obs in env.observation_space, obs
        if terminated or truncated:
            obs, _ = env.reset()
            assert obs in env.observation_space
