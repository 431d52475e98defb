"""Tests of the native batched vector environment (``pkm_env.vector_env``).

The central property: ``make_vec(id, num_envs=n)`` is bit for bit the same as ``n``
single environments ``make(id)`` seeded ``seed + i``, including Gymnasium's NEXT_STEP
autoreset, so training on the fast vector environment is training on the documented task.
"""

from __future__ import annotations

import gymnasium as gym
import numba
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import pkm_env  # noqa: F401  (registers the environments)
from pkm_env.render import render_machine
from pkm_env.robot import RobotParams
from pkm_env.vector_env import PKMTrackVectorEnv

ARRAY_KEYS = ("true_pose", "true_velocity", "tracking_error", "reference", "torque")


def short_reference(n: int = 25) -> np.ndarray:
    """A short moving reference so episodes end (truncate) quickly."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    return s * np.array([0.01, -0.008, 0.03])


def test_make_vec_returns_native_vector_env():
    env = gym.make_vec("PKMTrack-v1", num_envs=4)
    assert isinstance(env.unwrapped, PKMTrackVectorEnv)
    assert env.num_envs == 4
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.unwrapped.max_episode_steps == 700
    assert env.single_observation_space == gym.make("PKMTrack-v1").observation_space
    assert env.single_action_space == gym.make("PKMTrack-v1").action_space
    assert env.observation_space.shape == (4, 37)
    assert env.action_space.shape == (4, 4)
    obs, info = env.reset(seed=0)
    assert obs.shape == (4, 37) and obs.dtype == np.float32
    assert obs in env.observation_space
    assert env.unwrapped.nominal_model.preview == 10
    env.close()


def _compare_step(vec_out, singles_out, i):
    """Compare sub-environment ``i`` of a vector step with the single environment's step."""
    obs, rewards, terminated, truncated, infos = vec_out
    s_obs, s_reward, s_term, s_trunc, s_info = singles_out
    # One kernel, one operation order: exact equality, not a tolerance.
    np.testing.assert_array_equal(obs[i], s_obs)
    assert rewards[i] == s_reward
    assert bool(terminated[i]) == s_term and bool(truncated[i]) == s_trunc
    for key in ARRAY_KEYS:
        assert infos["_" + key][i], key
        np.testing.assert_array_equal(infos[key][i], s_info[key], err_msg=key)
    assert bool(infos["clipped"][i]) == s_info["clipped"]
    assert int(infos["clip_count"][i]) == s_info["clip_count"]
    if "termination" in s_info:
        assert infos["_termination"][i] and infos["termination"][i] == s_info["termination"]
    else:
        assert not infos["_termination"][i]
    _compare_outlier(infos, s_info, i)


def _compare_outlier(infos, s_info, i):
    """``outlier`` (only with outliers on) of copy ``i`` against a single env's info."""
    if "outlier" in s_info:
        assert infos["_outlier"][i] and bool(infos["outlier"][i]) == s_info["outlier"]
    else:
        assert "outlier" not in infos


def _lockstep(vec, singles, seed, actions_fn, steps):
    """Step ``vec`` and ``singles`` side by side, comparing every sub-environment; returns
    counts of what happened."""
    n = len(singles)
    obs, infos = vec.reset(seed=seed)
    for i, env in enumerate(singles):
        s_obs, s_info = env.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], s_obs)
        _compare_outlier(infos, s_info, i)
    needs_reset = np.zeros(n, dtype=bool)
    counts = {"terminated": 0, "truncated": 0, "autoreset": 0, "one_active": 0}
    for k in range(steps):
        actions = actions_fn(k)
        counts["one_active"] += int((~needs_reset).sum() == 1)
        out = vec.step(actions)
        obs, rewards, terminated, truncated, infos = out
        for i, env in enumerate(singles):
            if needs_reset[i]:
                # NEXT_STEP: this call reset sub-environment i; its generator continues, so
                # the single environment is reset without a seed.
                s_obs, s_info = env.reset()
                np.testing.assert_array_equal(obs[i], s_obs)
                assert rewards[i] == 0.0 and not terminated[i] and not truncated[i]
                for key in ARRAY_KEYS + ("termination", "clipped", "clip_count"):
                    assert not infos["_" + key][i], key
                _compare_outlier(infos, s_info, i)  # of the reset observation
                counts["autoreset"] += 1
            else:
                _compare_step(out, env.step(actions[i]), i)
        needs_reset = terminated | truncated
        counts["terminated"] += int(terminated.sum())
        counts["truncated"] += int(truncated.sum())
    return counts


@pytest.mark.parametrize("env_id", ["PKMTrack-v1", "PKMTrackRandom-v1"])
def test_vector_equals_single_envs_across_autoreset(env_id):
    n = 4
    # Strong drives so that random actions end some episodes early.
    kwargs = {"robot_params": RobotParams(torque_limit=5.0)}
    if env_id == "PKMTrack-v1":
        kwargs["reference"] = short_reference()
    vec = gym.make_vec(env_id, num_envs=n, **kwargs)
    singles = [gym.make(env_id, **kwargs) for _ in range(n)]
    rng = np.random.default_rng(0)

    def actions(_k):
        a = rng.uniform(-1.2, 1.2, (n, 4)) * rng.uniform(0.0, 0.5, (n, 1))
        return a.astype(np.float32)  # some beyond [-1, 1]: clipped

    counts = _lockstep(vec, singles, 10, actions, 120)
    # The comparison covered every way through an episode.
    assert counts["autoreset"] >= 4
    assert counts["terminated"] >= 2
    if env_id == "PKMTrack-v1":
        assert counts["truncated"] >= 2
    vec.close()


#: Robustness knobs (pkm_env.knobs), one case each and all at once, for the lockstep tests.
KNOB_CASES = {
    "friction": {"friction_mismatch": 0.3},
    "payload": {"payload_mass": 0.4, "payload_inertia": 0.004, "payload_time": 0.05},
    "payload-dropped": {"payload_mass": -0.3, "payload_inertia": -0.002, "payload_time": 0.1},
    "wrench-step": {"wrench": (0.3, -0.2, 0.01), "wrench_time": 0.03},
    "wrench-random": {"wrench": (0.3, 0.3, 0.01), "wrench_profile": "random",
                      "wrench_bandwidth": 5.0},
    "noise-scale": {"noise_scale": 3.0},
    "outliers": {"outlier_probability": 0.4, "outlier_size": 5.0},
    "speed-up": {"speed": 2.5},
    "slow-down": {"speed": 0.5},
    "fastest": {"speed": 10.0, "max_tracking_error": 0.5},  # truncates after 70 steps
    "delay": {"delay": 3},
    "all": {"friction_mismatch": 0.5, "payload_mass": 0.3, "payload_time": 0.2,
            "wrench": (0.2, 0.1, 0.01), "wrench_profile": "random", "noise_scale": 2.0,
            "outlier_probability": 0.3, "delay": 2, "speed": 2.0},
}


@pytest.mark.parametrize("case", KNOB_CASES)
def test_vector_equals_single_envs_with_knobs_across_autoreset(case):
    # Every knob, bit for bit against single environments, through terminations,
    # truncations and NEXT_STEP autoresets (speed needs a built-in reference).
    n = 3
    kwargs = {"robot_params": RobotParams(torque_limit=5.0), **KNOB_CASES[case]}
    if "speed" in kwargs:
        env_id = "PKMTrackRandom-v1"
    else:
        env_id, kwargs["reference"] = "PKMTrack-v1", short_reference(40)
    vec = gym.make_vec(env_id, num_envs=n, **kwargs)
    singles = [gym.make(env_id, **kwargs) for _ in range(n)]
    rng = np.random.default_rng(4)
    strength = np.array([[0.05], [0.3], [0.6]])

    def actions(_k):
        return (rng.uniform(-1.2, 1.2, (n, 4)) * strength).astype(np.float32)

    counts = _lockstep(vec, singles, 30, actions, 160)
    assert counts["autoreset"] >= 2 and counts["terminated"] >= 1
    if case in ("fastest",) or "speed" not in kwargs:
        assert counts["truncated"] >= 1
    vec.close()


def test_vector_blocks_of_lanes_equal_single_envs_with_knobs():
    # More copies than a block of lanes: the knobs' per-lane load in the vectorised loops.
    from pkm_env.kernels_machine import LANES

    n = LANES + 3
    kwargs = {"robot_params": RobotParams(torque_limit=5.0), "reference": short_reference(30),
              **{k: v for k, v in KNOB_CASES["all"].items() if k != "speed"}}
    vec = gym.make_vec("PKMTrack-v1", num_envs=n, **kwargs)
    singles = [gym.make("PKMTrack-v1", **kwargs) for _ in range(n)]
    rng = np.random.default_rng(5)

    def actions(_k):
        return (rng.uniform(-1.2, 1.2, (n, 4)) * rng.uniform(0.0, 0.5, (n, 1))).astype(
            np.float32)

    counts = _lockstep(vec, singles, 40, actions, 45)
    assert counts["autoreset"] >= n // 2
    vec.close()


def test_vector_is_bit_identical_to_single_envs_over_1000_steps():
    # Issue 12 item 11: every float of every step, through terminations, truncations and
    # NEXT_STEP autoresets, on the random-reference task with strong drives and noise.
    n = 3
    kwargs = {"robot_params": RobotParams(torque_limit=4.0), "rho": 1e-5, "r": 2e-3}
    vec = gym.make_vec("PKMTrackRandom-v1", num_envs=n, **kwargs)
    singles = [gym.make("PKMTrackRandom-v1", **kwargs) for _ in range(n)]
    rng = np.random.default_rng(1)

    def actions(_k):
        return (rng.uniform(-1.1, 1.1, (n, 4)) * rng.uniform(0.0, 0.3, (n, 1))).astype(
            np.float32
        )

    counts = _lockstep(vec, singles, 3, actions, 1000)
    assert counts["autoreset"] >= 3 and counts["terminated"] >= 3
    vec.close()


def test_vector_equals_single_envs_with_one_active_copy():
    # While copy 0 resets, the batched step has a single row (the one-machine code path).
    ref = short_reference(40)
    vec = gym.make_vec("PKMTrack-v1", num_envs=2, reference=ref)
    singles = [gym.make("PKMTrack-v1", reference=ref) for _ in range(2)]
    push = np.array([[1.0, 1.0, -1.0, -1.0], [0.0, 0.0, 0.0, 0.0]], dtype=np.float32)
    counts = _lockstep(vec, singles, 5, lambda _k: push, 45)
    assert counts["one_active"] >= 1
    assert counts["terminated"] >= 1 and counts["truncated"] >= 1


def test_vector_bad_actions_rejected_state_untouched():
    vec = gym.make_vec("PKMTrack-v1", num_envs=3)
    twin = gym.make_vec("PKMTrack-v1", num_envs=3)
    vec.reset(seed=1)
    twin.reset(seed=1)
    state = vec.unwrapped._task.state.copy()
    for bad in (np.zeros((2, 4)), np.zeros((3, 5)), np.zeros(4), np.zeros((4, 3)),
                np.where(np.eye(3, 4) == 1, np.nan, 0.0),
                np.where(np.eye(3, 4) == 1, np.inf, 0.0)):
        with pytest.raises(ValueError, match="action"):
            vec.step(bad)
    np.testing.assert_array_equal(vec.unwrapped._task.state, state)
    actions = np.full((3, 4), 0.1)
    for _ in range(3):
        a, b = vec.step(actions), twin.step(actions)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


def test_vector_constructor_validation():
    with pytest.raises(ValueError, match="num_envs"):
        PKMTrackVectorEnv(num_envs=0)
    with pytest.raises(ValueError, match="max_episode_steps"):
        PKMTrackVectorEnv(num_envs=2, max_episode_steps=0)
    with pytest.raises(ValueError, match="render_mode"):
        PKMTrackVectorEnv(num_envs=2, render_mode="human")
    with pytest.raises(ValueError, match="rho"):
        PKMTrackVectorEnv(num_envs=2, rho=-1.0)
    vec = PKMTrackVectorEnv(num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=[1, 2, 3])


@pytest.mark.parametrize("seed", [[7, 8, -1], [7, 8, 1.5], [7, "8", 9], 1.5, -3, "7", (7,)])
def test_vector_reset_is_all_or_nothing(seed):
    # Issue 12 item 8: a rejected reset touches no copy (and names the seed).
    vec = PKMTrackVectorEnv(num_envs=3)
    twin = PKMTrackVectorEnv(num_envs=3)
    vec.reset(seed=0)
    twin.reset(seed=0)
    for _ in range(3):
        vec.step(np.full((3, 4), 0.2))
        twin.step(np.full((3, 4), 0.2))
    state = vec._task.state.copy()
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=seed)
    np.testing.assert_array_equal(vec._task.state, state)
    np.testing.assert_array_equal(vec._task.t, twin._task.t)
    a, b = vec.step(np.full((3, 4), 0.1)), twin.step(np.full((3, 4), 0.1))
    np.testing.assert_array_equal(a[0], b[0])


def test_vector_reset_with_a_bad_option_touches_no_copy():
    # Issue 12 item 8: the offset of the last copy leaves the workspace; none is reset.
    vec = PKMTrackVectorEnv(num_envs=2, reference="random")
    vec.reset(seed=0)
    vec.step(np.full((2, 4), 0.2))
    state, t = vec._task.state.copy(), vec._task.t.copy()
    with pytest.raises(ValueError, match="initial_offset"):
        vec.reset(seed=1, options={"initial_offset": (0.0, 0.0, 0.9)})
    np.testing.assert_array_equal(vec._task.state, state)
    np.testing.assert_array_equal(vec._task.t, t)


def test_vector_render_before_reset_is_the_single_env_error():
    # Issue 12 item 9: a RuntimeError naming reset, as the single environment raises.
    from pkm_env.env import PKMTrackEnv

    with pytest.raises(RuntimeError, match="reset") as vec_err:
        PKMTrackVectorEnv(num_envs=2, render_mode="rgb_array").render()
    with pytest.raises(RuntimeError, match="reset") as single_err:
        PKMTrackEnv(render_mode="rgb_array").render()
    assert str(vec_err.value) == str(single_err.value)


def test_vector_max_episode_steps_truncation():
    n, limit = 3, 5
    vec = gym.make_vec("PKMTrack-v1", num_envs=n, max_episode_steps=limit)
    single = gym.make("PKMTrack-v1", max_episode_steps=limit)
    obs, _ = vec.reset(seed=0)
    single.reset(seed=0)
    zero = np.zeros((n, 4), dtype=np.float32)
    for k in range(1, limit + 1):
        obs, rewards, terminated, truncated, infos = vec.step(zero)
        _, _, s_term, s_trunc, _ = single.step(zero[0])
        assert not terminated.any()
        assert np.all(truncated == (k == limit)) and s_trunc == (k == limit) and not s_term
        assert np.all(rewards > 0)
    # The next call resets all of them.
    obs, rewards, terminated, truncated, infos = vec.step(zero)
    assert np.all(rewards == 0.0) and not truncated.any() and not terminated.any()
    s_obs, _ = single.reset()
    np.testing.assert_array_equal(obs[0], s_obs)
    assert np.all(vec.unwrapped._task.t == 0)
    obs, rewards, terminated, truncated, infos = vec.step(zero)
    assert np.all(infos["_true_pose"]) and np.all(rewards > 0)


def test_vector_random_reference_per_copy():
    vec = gym.make_vec("PKMTrackRandom-v1", num_envs=3)
    slc = vec.unwrapped.nominal_model.slices["reference_preview"]
    obs, _ = vec.reset(seed=0)
    previews = obs[:, slc]
    assert np.max(np.abs(previews[0] - previews[1])) > 1e-3
    assert np.max(np.abs(previews[1] - previews[2])) > 1e-3
    again, _ = vec.reset(seed=0)
    np.testing.assert_array_equal(again, obs)
    vec.action_space.seed(0)
    for _ in range(30):
        obs, rewards, terminated, truncated, _ = vec.step(vec.action_space.sample())
        assert obs in vec.observation_space
        assert np.all((rewards >= 0.0) & (rewards <= 1.0))


def test_vector_reset_options_apply_to_every_copy():
    ref = short_reference(30)
    vec = gym.make_vec("PKMTrack-v1", num_envs=3, r=0.0)
    obs, _ = vec.reset(seed=0, options={"reference": ref, "initial_offset": (1e-3, 0.0, 0.0)})
    np.testing.assert_allclose(obs[:, :3], np.tile([1e-3, 0.0, 0.0], (3, 1)), atol=1e-8)
    slc = vec.unwrapped.nominal_model.slices["reference_preview"]
    np.testing.assert_allclose(obs[:, slc], np.tile(ref[1:11].ravel(), (3, 1)), atol=1e-7)
    with pytest.raises(ValueError, match="bogus|options"):
        vec.reset(seed=0, options={"bogus": 1})


def test_vector_seed_list_and_independent_copies():
    vec = gym.make_vec("PKMTrack-v1", num_envs=3)
    obs_a, _ = vec.reset(seed=[4, 4, 7])
    np.testing.assert_array_equal(obs_a[0], obs_a[1])
    assert not np.array_equal(obs_a[0], obs_a[2])
    single = gym.make("PKMTrack-v1")
    np.testing.assert_array_equal(single.reset(seed=7)[0], obs_a[2])


def test_vector_render():
    vec = gym.make_vec("PKMTrack-v1", num_envs=2, render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2
    for frame in frames:
        assert frame.dtype == np.uint8 and frame.shape == (400, 800, 3)
    assert gym.make_vec("PKMTrack-v1", num_envs=2).render() is None


@pytest.mark.parametrize("env_id", ["PKMTrack-v1", "PKMTrackRandom-v1"])
def test_vector_frame_is_the_single_env_frame(env_id):
    """Copy 0 of the vector env and a single env, same seed and actions: the same picture,
    reference path included."""
    vec = gym.make_vec(env_id, num_envs=2, render_mode="rgb_array")
    single = gym.make(env_id, render_mode="rgb_array")
    vec.reset(seed=7)
    single.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(3):
        np.testing.assert_array_equal(vec.render()[0], single.render())
        actions = rng.uniform(-1, 1, (2, 4)).astype(np.float32)
        vec.step(actions)
        single.step(actions[0])
    frame = single.render()
    np.testing.assert_array_equal(vec.render()[0], frame)
    # The path is drawn: the frame differs from the machine alone.
    task = single.unwrapped._task
    bare = render_machine(task.plant, task.state[0, :3], task.refs[0, task.t[0]])
    assert (frame[:, :400] != bare).any()


def test_vector_info_keys_match_single_env():
    vec = gym.make_vec("PKMTrack-v1", num_envs=2)
    single = gym.make("PKMTrack-v1")
    _, v_info = vec.reset(seed=0)
    _, s_info = single.reset(seed=0)
    assert set(s_info) <= set(v_info)
    for key in ("true_pose", "true_velocity"):  # the initial state, copy 0 = seed 0
        np.testing.assert_array_equal(v_info[key][0], s_info[key])
        assert v_info["_" + key].all()
    _, _, _, _, v_info = vec.step(np.zeros((2, 4)))
    _, _, _, _, s_info = single.step(np.zeros(4))
    assert set(s_info) - {"termination"} <= set(v_info)


@pytest.mark.slow
@pytest.mark.parametrize("knobs", ["none", "all"])
def test_vector_env_pickles_and_continues_identically(knobs):
    # The typed list of generators the step kernel uses is rebuilt, on the same generators.
    import copy
    import pickle

    vec = PKMTrackVectorEnv(num_envs=3, **(KNOB_CASES["all"] if knobs == "all" else {}))
    vec.reset(seed=2)
    vec.step(np.full((3, 4), 0.1))
    for duplicate in (lambda v: pickle.loads(pickle.dumps(v)), copy.deepcopy):
        twin = duplicate(vec)
        for _ in range(3):
            a, b = vec.step(np.full((3, 4), -0.1)), twin.step(np.full((3, 4), -0.1))
            np.testing.assert_array_equal(a[0], b[0])
            np.testing.assert_array_equal(a[1], b[1])
        vec = twin


def _step_outputs_equal(a, b) -> bool:
    same = all(np.array_equal(x, y) for x, y in zip(a[:4], b[:4], strict=True))
    return same and a[4].keys() == b[4].keys() and all(
        np.array_equal(a[4][key], b[4][key]) for key in a[4])


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="one CPU")
@pytest.mark.parametrize("knobs", ["none", "all"])
def test_threads_give_the_numbers_of_one_thread(knobs):
    # Blocks of copies on two threads, through terminations, truncations and autoresets; a
    # deep copy (without its threads) continues the same.
    import copy

    from pkm_env.kernels_machine import LANES

    n = 2 * LANES + 5
    kwargs = {"reference": short_reference(30), "robot_params": RobotParams(torque_limit=5.0)}
    if knobs == "all":
        kwargs.update({k: v for k, v in KNOB_CASES["all"].items() if k != "speed"})
    one = gym.make_vec("PKMTrack-v1", num_envs=n, **kwargs)
    two = gym.make_vec("PKMTrack-v1", num_envs=n, num_threads=2, **kwargs)
    assert two.unwrapped.num_threads == 2
    np.testing.assert_array_equal(one.reset(seed=3)[0], two.reset(seed=3)[0])
    rng = np.random.default_rng(0)
    ended = 0
    for k in range(70):
        actions = (rng.uniform(-1.2, 1.2, (n, 4)) * rng.uniform(0, 0.5, (n, 1))).astype(
            np.float32)
        a, b = one.step(actions), two.step(actions)
        assert _step_outputs_equal(a, b), k
        ended += int(a[2].sum() + a[3].sum())
        if k == 40:
            two = copy.deepcopy(two)
    assert ended > n
    one.close()
    two.close()


def test_num_threads_is_validated():
    for bad in (0, -1, 1.5, "2", numba.config.NUMBA_NUM_THREADS + 1):
        with pytest.raises(ValueError, match="num_threads"):
            PKMTrackVectorEnv(num_envs=2, num_threads=bad)


def test_infos_are_fresh_contiguous_arrays():
    # The infos are views of per-step buffers: each its own memory, C-contiguous, and not
    # overwritten by the next step.
    vec = PKMTrackVectorEnv(num_envs=3)
    vec.reset(seed=0)
    first = vec.step(np.full((3, 4), 0.3))[4]
    kept = {key: value.copy() for key, value in first.items()}
    second = vec.step(np.full((3, 4), -0.3))[4]
    arrays = [value for value in first.values()] + [value for value in second.values()]
    for i, x in enumerate(arrays):
        assert x.flags.c_contiguous
        for y in arrays[i + 1 :]:
            assert not np.shares_memory(x, y)
    for key, value in kept.items():
        np.testing.assert_array_equal(first[key], value)
    assert first["true_pose"].shape == (3, 3) and first["torque"].shape == (3, 4)
    assert first["clip_count"].dtype == np.int64 and first["clipped"].dtype == np.bool_
