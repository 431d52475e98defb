"""Offset-free estimation by a bounded mass scale (controllers/adaptive.py): the scale
converges to the machine's on a heavier plant and its box then holds the true state, stays at
1 on the nominal plant, stays within its bounds; the policy predicts with the adapted model;
bad arguments are refused by name; the registry entries run deterministic episodes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401
from controllers import registry
from controllers.adaptive import SCALE_BOUNDS, MassScaleEstimator
from controllers.estimators import KalmanEstimator, SetEstimator
from controllers.policies import MPCPolicy, nominal_model_of
from experiments.evaluation import run_episode

MODEL = nominal_model_of(gym.make("PKMTrack-v1"))


def _episode(mass, seed, steps=700, **kwargs):
    """(scales (T,), truth inside the box (T,) bools, policy) of one constrained episode."""
    env = gym.make("PKMTrack-v1", mass_mismatch=mass)
    policy = MPCPolicy(MODEL, estimator=MassScaleEstimator(MODEL, **kwargs),
                       constraints="torque")
    obs, info = env.reset(seed=seed)
    scales, inside = [], []
    for k in range(steps):
        action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
        est = policy._rows[0].estimator
        x = np.concatenate([info["true_pose"], info["true_velocity"]])
        scales.append(est.scale)
        inside.append(est.contains(x))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return np.array(scales), np.array(inside), policy


def test_scale_converges_on_a_heavier_machine_and_the_box_then_holds_it():
    scales, inside, _ = _episode(1.2, seed=0)
    assert len(scales) == 700
    assert abs(scales[-1] - 1.2) < 0.01
    assert np.all(np.abs(scales[400:] - 1.2) < 0.02)
    # Measured: every step from 300 on holds the true state in the adapted model's box (the
    # paper's filter on the nominal model loses it for good: tests below).
    assert inside[300:].all()


def test_the_nominal_models_box_loses_the_heavier_machine():
    # What the adaptation removes: the same filter and MPC with the scale held at 1.
    scales, inside, _ = _episode(1.2, seed=0, bounds=(1.0, 1.0))
    assert np.all(scales == 1.0)
    assert inside[300:].mean() < 0.9


def test_scale_stays_at_one_on_the_nominal_machine():
    scales, inside, _ = _episode(1.0, seed=0)
    # The gate keeps the nominal model: within 0.5 % at every step (measured: exactly 1).
    assert np.all(np.abs(scales - 1.0) < 5e-3)
    assert inside.all()


def test_scale_stays_within_its_bounds():
    scales, _, _ = _episode(3.0, seed=0, steps=400)
    lo, hi = SCALE_BOUNDS
    assert np.all((scales >= lo) & (scales <= hi))
    assert scales.max() == hi  # a machine three times as heavy: the bound holds the estimate
    scales, _, _ = _episode(1.2, seed=0, steps=400, bounds=(0.9, 1.1))
    assert scales.max() == 1.1


def test_the_policy_predicts_with_the_adapted_model():
    _, _, policy = _episode(1.2, seed=0, steps=300)
    row = policy._rows[0]
    est = row.estimator
    adapted = est.prediction_model
    assert adapted.robot_params.platform_mass == pytest.approx(MODEL.robot_params.platform_mass
                                                               * est.scale)
    A, B = adapted.discretize(np.array(row.x_prev))
    np.testing.assert_array_equal(row.model[0], A)
    np.testing.assert_array_equal(row.model[1], B)
    assert not np.array_equal(B, MODEL.discretize(np.array(row.x_prev))[1])


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"window": 0}, "window"), ({"window": 2.5}, "window"), ({"window": True}, "window"),
    ({"bounds": (np.nan, 2.0)}, "bounds"), ({"bounds": (0.5, np.inf)}, "bounds"),
    ({"bounds": (1.1, 2.0)}, "bounds"), ({"bounds": 2.0}, "bounds"),
    ({"gate": np.nan}, "gate"), ({"gate": -1.0}, "gate"), ({"recentre": "x"}, "recentre"),
    ({"inner": KalmanEstimator(MODEL)}, "inner"), ({"inner": object()}, "inner"),
])
def test_bad_arguments_are_refused_by_name(kwargs, name):
    with pytest.raises(ValueError, match=name):
        MassScaleEstimator(MODEL, **kwargs)


def test_bad_updates_leave_the_estimate_as_it_was():
    est = MassScaleEstimator(MODEL).start(np.zeros(3))
    A, B = MODEL.discretize(np.zeros(6))
    before = est.point.copy()
    for args, name in (((A, B, np.full(4, np.nan), np.zeros(3)), "u"),
                       ((A, B, np.zeros(4), np.array([np.nan, 0, 0])), "y")):
        with pytest.raises(ValueError, match=name):
            est.update(*args)
    np.testing.assert_array_equal(est.point, before)
    assert est._count == 1
    with pytest.raises(ValueError, match="model"):
        MassScaleEstimator("model")
    with pytest.raises(RuntimeError, match="start"):
        MassScaleEstimator(MODEL).point  # noqa: B018 - a prototype has no estimate


def test_the_prototype_is_not_changed_by_start():
    proto = MassScaleEstimator(MODEL, inner=SetEstimator(MODEL))
    a, b = proto.start(np.zeros(3)), proto.start(np.ones(3) * 1e-3)
    assert a is not proto and a._est is not b._est and proto._est is None


@pytest.mark.parametrize("name", ["mpc-incremental-adaptive-point",
                                  "mpc-incremental-adaptive-point-constrained"])
def test_registry_entries_run_deterministic_episodes(name):
    env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
    records = []
    for _ in range(2):
        policy = registry.make(name, env, seed=0)
        assert policy.name == name and registry.spec(name).family == "mpc"
        records.append(run_episode(env, policy, seed=3))
    assert records[0].termination == ""
    np.testing.assert_array_equal(records[0].torque, records[1].torque)
    np.testing.assert_array_equal(records[0].true_error, records[1].true_error)
