"""Tests of controllers.registry: every entry builds a working policy, the MPC naming grammar,
the aliases (the names before it), and the errors of ``register``/``spec``."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from controllers import families, registry
from controllers.baselines import RandomPolicy
from controllers.policies import MPCPolicy
from experiments import leaderboard

REPO = Path(__file__).resolve().parents[1]
#: The leaderboard's names before the naming grammar -> the names now (docs/leaderboard.md).
OLD_NAMES = {
    "mpc-positional-point": "mpc-positional-set-point",
    "mpc-positional-set": "mpc-positional-set-vertices",
    "mpc-incremental-point": "mpc-incremental-set-point",
    "mpc-incremental-set": "mpc-incremental-set-vertices",
    "mpc-positional-optimal": "mpc-positional-set-optimal",
    "mpc-incremental-optimal": "mpc-incremental-set-optimal",
    "mpc-incremental-printed-point": "mpc-incremental-printed-set-point",
    "mpc-positional-sound": "mpc-positional-sound-point",
    "mpc-incremental-sound": "mpc-incremental-sound-point",
    "mpc-kalman": "mpc-positional-kalman-point",
    "mpc-kalman-tuned": "mpc-positional-kalman-tuned-point",
    "mpc-incremental-kalman": "mpc-incremental-kalman-point",
    "mpc-incremental-kalman-tuned": "mpc-incremental-kalman-tuned-point",
}
MPC_NAME = re.compile(r"mpc-(positional|incremental(-printed)?)-"
                      r"(set|sound|kalman|kalman-tuned|zonotope|mhe|adaptive)"
                      r"-(point|vertices|optimal|center|grid:\d+|random:\d+)(-constrained)?(-smooth)?(-gated)?")


@pytest.fixture
def scratch_registry(monkeypatch):
    """The registry's tables copied, so that a test may register without leaking."""
    monkeypatch.setattr(registry, "_SPECS", dict(registry._SPECS))
    monkeypatch.setattr(registry, "_NAMES", dict(registry._NAMES))


def dummy_factory(env, seed, **kwargs):
    return RandomPolicy.from_env(env, seed=seed)


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.slow) if "zonotope" in n else n  # ~30 s to compile
    for n in registry.names()])
def test_every_entry_builds_a_policy_that_predicts(name):
    env = gym.make("PKMTrack-v1")
    policy = registry.make(name, env, seed=0)
    obs, info = env.reset(seed=0)
    for k in range(3):
        if registry.is_oracle(name):  # what run_episode(..., true_state=True) hands it
            policy.set_true_state(np.concatenate([info["true_pose"], info["true_velocity"]]))
        action, state = policy.predict(obs, episode_start=np.array([k == 0]))
        assert state is None
        assert action.shape == (4,) and np.all(np.isfinite(action)), name
        assert np.all(np.abs(action) <= 1.0), name
        obs, _, _, _, info = env.step(action)


def test_mpc_entries_follow_the_naming_grammar_and_the_policy_name():
    env = gym.make("PKMTrack-v1")
    mpc = registry.entries("mpc")
    assert len(mpc) == 23  # + the two MHE and the two adaptive entries
    for spec in mpc:
        assert MPC_NAME.fullmatch(spec.name), spec.name
        assert registry.make(spec.name, env).name == spec.name
    assert MPCPolicy.from_env(env).name == "mpc-incremental-set-point"  # the reference
    assert MPCPolicy.from_env(env, estimate="set", selection="grid:3").name == \
        "mpc-incremental-set-grid:3"


def test_aliases_resolve_to_the_same_spec():
    assert registry.aliases() == OLD_NAMES
    for old, new in OLD_NAMES.items():
        assert registry.spec(old) is registry.spec(new)
        assert registry.canonical_name(old) == new
        assert old in registry.spec(new).aliases
    for name in registry.names():
        assert registry.canonical_name(name) == name


def test_an_alias_builds_the_same_policy():
    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=3)
    old, new = registry.make("mpc-kalman", env), registry.make("mpc-positional-kalman-point", env)
    assert type(old) is type(new) and old.name == new.name
    np.testing.assert_array_equal(old.predict(obs)[0], new.predict(obs)[0])


def test_unknown_name_lists_the_known_ones():
    env = gym.make("PKMTrack-v1")
    for call in (lambda: registry.spec("no-such-policy"),
                 lambda: registry.make("no-such-policy", env),
                 lambda: registry.canonical_name(["unhashable"])):
        with pytest.raises(ValueError, match="unknown policy") as err:
            call()
        for name in ("mpc-incremental-set-point", "computed-torque", "zero", "mpc-kalman"):
            assert name in str(err.value)


def test_registering_a_taken_name_raises(scratch_registry):
    before = registry.names()
    with pytest.raises(ValueError, match="already registered"):
        registry.register("zero", dummy_factory, family="floor", description="again")
    with pytest.raises(ValueError, match="already registered.*alias"):
        registry.register("mpc-kalman", dummy_factory, family="mpc", description="old name")
    with pytest.raises(ValueError, match="already registered"):
        registry.register("fresh-name", dummy_factory, family="floor", description="x",
                          aliases=("random",))
    with pytest.raises(ValueError, match="aliases"):
        registry.register("fresh-name", dummy_factory, family="floor", description="x",
                          aliases=("fresh-name",))
    assert registry.names() == before
    spec = registry.register("fresh-name", dummy_factory, family="floor", description="x",
                             aliases="fresh-old")
    assert registry.spec("fresh-old") is spec and registry.names()[-1] == "fresh-name"
    with pytest.raises(ValueError, match="already registered"):
        registry.register("fresh-name", dummy_factory, family="floor", description="x")


@pytest.mark.parametrize("change, message", [
    ({"name": "Bad Name"}, "name must be"), ({"name": ""}, "name must be"),
    ({"name": 3}, "name must be"), ({"family": "learned"}, "family must be one of"),
    ({"factory": "not callable"}, "factory must be callable"),
    ({"description": ""}, "description must be"),
])
def test_register_validates_its_arguments(scratch_registry, change, message):
    kwargs = {"name": "fresh-name", "factory": dummy_factory, "family": "floor",
              "description": "x", **change}
    with pytest.raises(ValueError, match=message):
        registry.register(kwargs.pop("name"), kwargs.pop("factory"), **kwargs)
    assert "fresh-name" not in registry.names()


def test_families_are_from_the_allowed_set():
    assert set(families.REGISTRY_IDS) == {"mpc", "classical", "floor", "model-free RL",
                                          "RL with memory", "RL with estimator", "residual RL",
                                          "oracle"}
    assert all(spec.family in families.REGISTRY_IDS for spec in registry.entries())
    # every board label of a registered entry is the table's, learned or not as it says
    for spec in registry.entries():
        fam = next(f for f in families.FAMILIES if f.id == spec.family)
        assert leaderboard.family_of(spec.name) == fam.label
    assert [s.name for s in registry.entries("floor")] == ["zero", "random"]
    assert [s.name for s in registry.entries("classical")] == [
        "computed-torque", "computed-torque-tuned", "task-space-pd"]
    with pytest.raises(ValueError, match="family must be one of"):
        registry.entries("learned")


def test_the_seed_and_keyword_arguments_reach_the_policy():
    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(registry.make("random", env, seed=5).predict(obs)[0],
                                  RandomPolicy.from_env(env, seed=5).predict(obs)[0])
    assert registry.make("random", env, seed=5).seed == 5
    # The untuned Kalman entry with the tuned inflation is the tuned entry.
    scaled = registry.make("mpc-positional-kalman-point", env, process_scale=(10.0, 1000.0))
    tuned = registry.make("mpc-positional-kalman-tuned-point", env)
    assert scaled.name == tuned.name.replace("-tuned", "-q10,1000")
    for k in range(20):
        a, _ = scaled.predict(obs, episode_start=k == 0)
        b, _ = tuned.predict(obs, episode_start=k == 0)
        np.testing.assert_array_equal(a, b)
        obs, *_ = env.step(a)
    with pytest.raises(ValueError, match="process_scale"):
        registry.make("mpc-incremental-set-point", env, process_scale=(10.0, 1000.0))


def test_the_registry_imports_nothing_from_experiments():
    """Layering: pkm_env <- controllers <- experiments."""
    code = ("import sys, gymnasium as gym, pkm_env; from controllers import registry; "
            "env = gym.make('PKMTrack-v1'); [registry.make(n, env) for n in registry.names()]; "
            "assert not [m for m in sys.modules if m.split('.')[0] == 'experiments'], 'imported'")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=300)


def test_research_entries_are_off_the_default_board_but_can_be_named():
    """The constrained-zonotope entries are research entries (issue 27: their point gave the
    sound box's scores): registered and runnable, not on the default board."""
    from experiments import leaderboard

    research = [s.name for s in registry.entries() if not s.board]
    assert research == ["mpc-incremental-zonotope-point", "mpc-incremental-zonotope-optimal"]
    settings = leaderboard.parse(["--tracks", "paper", "--agents", "/nonexistent-agents"])
    assert not set(research) & set(settings.entries)
    assert set(settings.entries) == set(leaderboard.DEFAULT_BUILTIN)
    named = leaderboard.parse(["--entries", research[0], "--agents", "/nonexistent-agents"])
    assert named.entries == [research[0]]
    with pytest.raises(ValueError, match="board must be"):
        registry.register("x-test", lambda env, seed: None, family="mpc", description="x",
                          board="no")
