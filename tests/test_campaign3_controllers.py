"""Regressions of the third hostile campaign (issue 28), controller and environment side."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # registers the environments
from controllers.baselines import ComputedTorquePolicy, RandomPolicy, TaskSpacePDPolicy
from controllers.mpc import MPCWeights
from controllers.observer import FilterObserver, ObserverLayout
from controllers.policies import MPCPolicy, prior_box, workspace_state
from controllers.zonotope import FLOAT32_ROUNDING
from pkm_env.env import PKMTrackEnv
from pkm_env.task import MEASUREMENT_LIMIT

#: The eight MPC configurations the campaign tried.
CONFIGURATIONS = {
    "set": {}, "sound": {"filter": "sound"}, "kalman": {"filter": "kalman"},
    "constrained": {"constraints": "torque"}, "zonotope": {"filter": "zonotope"},
    "positional": {"algorithm": "positional"}, "numpy": {"backend": "numpy"},
    "gated": {"outlier_gate": True},
}


@pytest.fixture(scope="module")
def env_obs():
    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=0)
    return env, obs


def _bad_observations(model, obs):
    s = model.slices
    for where, value in (("measured_pose", 1e30), ("measured_pose", np.nan),
                         ("reference_preview", 1e30), ("previous_action", 1e6),
                         ("previous_action", 1.5)):
        bad = obs.copy()
        bad[s[where]][0] = value
        yield where, bad


def _stateful_policies(env):
    for name, kwargs in CONFIGURATIONS.items():
        yield name, lambda kwargs=kwargs: MPCPolicy.from_env(env, **kwargs)
    yield "computed-torque", lambda: ComputedTorquePolicy.from_env(env)
    yield "task-space-pd", lambda: TaskSpacePDPolicy.from_env(env)


def test_a_refused_observation_leaves_every_stateful_policy_as_it_was(env_obs):
    """Defect 1: a pose of 1e30, a preview of 1e30 or a previous action of 1e6 entered the
    row's filter before predict raised; the next valid observation then failed or acted
    differently.  Now each is refused, naming the part, and a twin never shown it acts the
    same afterwards (single rows and a batch whose second row is bad)."""
    env, obs = env_obs
    model = env.unwrapped.nominal_model
    for name, make in _stateful_policies(env):
        for where, bad in _bad_observations(model, obs):
            policy, twin = make(), make()
            policy.predict(obs)
            twin.predict(obs)
            with pytest.raises(ValueError, match="observation") as err:
                policy.predict(bad)
            assert where.split("_")[0] in str(err.value) or "finite" in str(err.value), name
            with pytest.raises(ValueError, match="observation"):
                policy.predict(np.stack([obs, bad]))  # row 0 valid: not stepped either
            for _ in range(2):
                a, _ = policy.predict(obs)
                b, _ = twin.predict(obs)
                np.testing.assert_array_equal(a, b, err_msg=f"{name}, {where}")


def test_the_observer_refuses_before_any_row_changes(env_obs):
    env, obs = env_obs
    observer = FilterObserver(env.unwrapped.nominal_model, ObserverLayout.from_env(env))
    twin = FilterObserver(env.unwrapped.nominal_model, ObserverLayout.from_env(env))
    observer(obs[None], np.ones(1, bool))
    twin(obs[None], np.ones(1, bool))
    for _, bad in _bad_observations(env.unwrapped.nominal_model, obs):
        with pytest.raises(ValueError, match="observation"):
            observer(np.stack([obs, bad]))  # a new n would have restarted every row
    np.testing.assert_array_equal(observer(obs[None]), twin(obs[None]))


@pytest.mark.parametrize("name", ["set", "sound", "kalman", "zonotope", "numpy"])
def test_a_pose_the_machine_cannot_take_still_gives_an_action(env_obs, name):
    """Defects 1 and 2: a measured pose of 10 m (inside MEASUREMENT_LIMIT) used to raise
    UnassemblableError after the filter had taken it; now the model is taken at the pose
    moved into the workspace, counted, and the next valid observation acts as a twin's."""
    env, obs = env_obs
    policy = MPCPolicy.from_env(env, **CONFIGURATIONS[name])
    policy.predict(obs)
    far = obs.copy()
    far[:3] = (10.0, -MEASUREMENT_LIMIT, 3.0)
    action, _ = policy.predict(far)
    assert np.isfinite(action).all() and np.abs(action).max() <= 1
    assert policy.projections >= 1 and policy.diagnostics().projections >= 1
    for _ in range(3):
        assert np.isfinite(policy.predict(obs)[0]).all()


def test_workspace_state_is_a_usable_pose_at_rest(env_obs):
    model = env_obs[0].unwrapped.nominal_model
    for pose in ((10.0, 0.0, 0.0), (-0.3, 0.3, 0.9), (0.149, 0.149, 0.49), (0.0, 0.0, 0.0)):
        state = workspace_state(model, np.concatenate([pose, [5.0, 5.0, 5.0]]))
        assert model.in_workspace(state[:3]) and not state[3:].any()
    inside = np.array([0.01, -0.02, 0.1, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(workspace_state(model, inside), inside)


def test_valid_outlier_observations_give_every_model_based_builtin_an_action():
    """Defect 2: outlier_probability=0.5, outlier_size=100 (10 cm), seed 40001: every
    model-based built-in raised UnassemblableError on the reset observation."""
    env = gym.make("PKMTrack-v1", outlier_probability=0.5, outlier_size=100.0)
    for make in (lambda: MPCPolicy.from_env(env), lambda: MPCPolicy.from_env(env, filter="sound"),
                 lambda: MPCPolicy.from_env(env, filter="kalman"),
                 lambda: MPCPolicy.from_env(env, constraints="torque"),
                 lambda: ComputedTorquePolicy.from_env(env),
                 lambda: TaskSpacePDPolicy.from_env(env)):
        policy = make()
        obs, _ = env.reset(seed=40001)
        assert env.observation_space.contains(obs)
        for _ in range(60):
            action, _ = policy.predict(obs)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        assert policy.projections >= 1


def test_noise_that_overflows_the_observation_is_refused():
    """Defect 9: noise_scale=1e300 / outlier_size=1e300 gave ±inf observations silently."""
    for kwargs in ({"noise_scale": 1e300}, {"outlier_size": 1e300, "outlier_probability": 0.1},
                   {"noise_scale": 2e5}):
        with pytest.raises(ValueError, match="MEASUREMENT_LIMIT"):
            gym.make("PKMTrack-v1", **kwargs)
        with pytest.raises(ValueError, match="MEASUREMENT_LIMIT"):
            gym.make_vec("PKMTrack-v1", num_envs=2, **kwargs)
    env = gym.make("PKMTrack-v1", noise_scale=1e4)  # 10 m of noise: still finite, accepted
    assert np.isfinite(env.observation_space.high).all()


@pytest.mark.parametrize("wrench", [True, [True, True, True], np.ones(3, bool), [0.5, True, 0]])
def test_a_bool_wrench_is_refused(wrench):
    """Defect 10: wrench=True was taken as 1 N; every other knob refuses bools."""
    with pytest.raises(ValueError, match="wrench"):
        PKMTrackEnv(wrench=wrench)
    np.testing.assert_array_equal(PKMTrackEnv(wrench=[1, 0, 0.5])._task.config.wrench,
                                  [1.0, 0.0, 0.5])


def test_preset_weights_need_sane_dimensions():
    """Defect 15: smooth(0) built empty weights; smooth(3, 10**5) tried to allocate 74.5 GiB."""
    for ny, nu in ((0, 4), (3, 0), (3, 10**5), (True, 4), (2.5, 4), (-1, 4)):
        for preset in (MPCWeights.paper, MPCWeights.smooth):
            with pytest.raises(ValueError, match="ny|nu"):
                preset(ny, nu)
    with pytest.raises(ValueError, match="empty"):
        MPCWeights(np.zeros((0, 0)), np.eye(4), np.eye(4))
    assert MPCWeights.smooth().is_preset("smooth") and MPCWeights.smooth(2, 3).nu == 3


def test_the_prior_box_covers_the_float32_rounding_of_the_measurement():
    """Defect 18: y ± r ignored the float32 rounding of the observation, so the true pose
    could lie ~1e-9 m outside it; widened by half a float32 ulp as the data update is."""
    rng = np.random.default_rng(0)
    r = np.full(3, 1e-3)
    for _ in range(2000):
        pose = rng.uniform(-0.15, 0.15, 3)
        measured = pose + r * np.sign(rng.uniform(-1, 1, 3))  # at the noise bound
        y = measured.astype(np.float32).astype(np.float64)
        lo, hi = prior_box(y, r, np.zeros(3))
        assert (lo[:3] <= pose).all() and (pose <= hi[:3]).all()
    lo, hi = prior_box(np.array([0.1, -0.1, 0.0]), r, np.zeros(3))
    np.testing.assert_allclose(hi[:3] - lo[:3] - 2 * r,
                               2 * FLOAT32_ROUNDING * np.array([0.1, 0.1, 0.0]), rtol=1e-6)


@pytest.mark.parametrize("seed", [-1, "abc", 1.5, None, True])
def test_random_policy_seed_is_a_non_negative_integer(env_obs, seed):
    """Defect 19: RandomPolicy(seed=-1 | 'abc' | 1.5) errors named nothing, seed=None was
    silently unreproducible."""
    with pytest.raises(ValueError, match="seed"):
        RandomPolicy.from_env(env_obs[0], seed=seed)
    assert RandomPolicy.from_env(env_obs[0], seed=np.int64(3)).seed == 3


@pytest.mark.parametrize("policy", ["RandomPolicy", "ZeroPolicy", "MPCPolicy"])
def test_a_policy_given_an_env_for_its_model_says_so(env_obs, policy):
    """Found re-running the campaign: RandomPolicy(env) died in numpy on
    'OrderEnforcing' object has no attribute 'robot_params'."""
    from controllers import baselines, policies

    cls = getattr(baselines, policy, None) or getattr(policies, policy)
    with pytest.raises(ValueError, match="model must be a NominalModel .*from_env"):
        cls(env_obs[0])


def test_reset_reference_refuses_what_numpy_would_convert():
    """Defect 19: reset(options={"reference": ...}) accepted complex (imaginary part dropped),
    bools, numeric strings and Decimals."""
    from decimal import Decimal

    env = PKMTrackEnv()
    ref = np.zeros((50, 3))
    for bad in (ref + 1j, ref.astype(bool), ref.astype(str), [[Decimal(0)] * 3] * 50,
                [[True, 0, 0]] + [[0, 0, 0]] * 49):
        with pytest.raises(ValueError, match="reference"):
            env.reset(options={"reference": bad})
    for good in (ref, ref.tolist(), ref.astype(np.float32), ref.astype(int)):
        env.reset(options={"reference": good})


def _copied_run(tmp_path, name="run"):
    import shutil

    src = "results/agents/sac/PKMTrackRandomError-v0_1"  # an sbx (jax) SAC run
    pytest.importorskip("sbx")
    return shutil.copytree(src, tmp_path / name, ignore=shutil.ignore_patterns("*.png", "*.csv"))


def test_load_agent_reads_the_framework_and_algorithm_of_the_model(tmp_path):
    """Defect 14: an sbx run without metadata.json was said to be corrupt (loaded as torch);
    metadata algo 'td3' on an sbx SAC model loaded silently as td3."""
    import json

    from controllers.agents import load_agent

    bare = _copied_run(tmp_path, "bare")
    (bare / "metadata.json").unlink()
    assert load_agent(bare).name == "sac-seed0"
    run = _copied_run(tmp_path)
    meta = json.loads((run / "metadata.json").read_text())
    for field, value in (("algo", "td3"), ("framework", "torch")):
        (run / "metadata.json").write_text(json.dumps({**meta, field: value}))
        with pytest.raises(ValueError, match=f"'{field}' does not match the model"):
            load_agent(run)


def test_load_agent_refuses_an_env_that_is_no_environment():
    """Defect 19: load_agent(run, env=object()) raised AttributeError."""
    from controllers.agents import load_agent

    with pytest.raises(ValueError, match="env must be a PKMTrack environment"):
        load_agent("tests/data/agents-0.1/td3/PKMTrackRandom-v0_1", env=object())


def test_one_list_of_compiled_modules_matches_the_njit_sites():
    """Defect 16: the cold-cache notice listed 6 of the 10 compiled modules."""
    import re
    from pathlib import Path

    import controllers
    from experiments import cli

    root = Path(__file__).resolve().parents[1]
    sites = {".".join(p.relative_to(root).with_suffix("").parts)
             for package in ("pkm_env", "controllers", "experiments")
             for p in (root / package).rglob("*.py")
             if re.search(r"^\s*@(numba\.)?n?jit\b", p.read_text(), re.M)}
    assert sorted(controllers.COMPILED_MODULES) == sorted(sites)
    assert set(pkm_env.COMPILED_MODULES) == {s for s in sites if s.startswith("pkm_env.")}
    assert [m.replace(".", "/") + ".py" for m in controllers.COMPILED_MODULES] == \
        list(cli.KERNEL_MODULES)


def test_the_warmup_compiles_the_zonotope_the_constrained_qp_and_the_observer():
    """Defect 16: the first zonotope update took 21.7 s after both warmup()s.  After the one
    warmup, no kernel of any compiled module gains a signature in those configurations."""
    import importlib

    import numba
    from numba.core.registry import CPUDispatcher

    import controllers
    from controllers.kernels_warmup import warmup

    if numba.config.DISABLE_JIT:
        pytest.skip("no dispatchers with NUMBA_DISABLE_JIT=1")
    warmup()
    dispatchers = [f for m in controllers.COMPILED_MODULES
                   for f in vars(importlib.import_module(m)).values()
                   if isinstance(f, CPUDispatcher)]
    before = {f: len(f.signatures) for f in dispatchers}
    env = gym.make("PKMTrackFiltered-v1", filter="sound")
    env.reset(seed=1)
    for _ in range(8):
        env.step(np.zeros(4, np.float32))
    raw = gym.make("PKMTrack-v1")
    obs, _ = raw.reset(seed=1)
    policies = [MPCPolicy.from_env(raw, filter="zonotope", estimate="set"),
                MPCPolicy.from_env(raw, constraints="torque"),
                MPCPolicy.from_env(raw, algorithm="positional", constraints="torque")]
    for _ in range(8):
        for policy in policies:
            policy.predict(obs)
        obs, *_ = raw.step(np.ones(4, np.float32))
    assert {f: len(f.signatures) for f in dispatchers} == before
