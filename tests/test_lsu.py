"""Tests of the LSU model (``pkm_env.lsu``): decomposition (eq. 4) and discretisation (eq. 7)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from _systems import workspace_poses
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.signal import cont2discrete

from pkm_env.lsu import (
    OUTPUT_MATRIX,
    LSUModel,
    continuous_matrices,
    discretize,
    linear_like_decomposition,
)
from pkm_env.robot import PKMRobot

ROBOT = PKMRobot()
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None)
FEW = settings(max_examples=12, deadline=None, derandomize=True, database=None)


@st.composite
def poses(draw):
    pose = np.array(
        [draw(st.floats(-0.1, 0.1)), draw(st.floats(-0.1, 0.1)), draw(st.floats(-0.3, 0.3))]
    )
    assume(bool(ROBOT.in_workspace(pose)))
    return pose


def _component(limit):
    # Exact zeros are frequent: they take the limit branch of eq. (4).
    return st.one_of(st.just(0.0), st.floats(-limit, limit))


velocities = st.tuples(_component(0.3), _component(0.3), _component(0.5)).map(np.array)
torques = st.tuples(*[st.floats(-10.0, 10.0)] * 4).map(np.array)


def _jacobian_of_f(pose, vel, h=1e-3):
    """d f / d v by central differences (exact up to rounding: f is quadratic in v)."""
    cols = [
        (ROBOT.f(pose, vel + h * e) - ROBOT.f(pose, vel - h * e)) / (2 * h) for e in np.eye(3)
    ]
    return np.stack(cols, axis=-1)


# ---------------------------------------------------------------------------- eq. (4)


@SETTINGS
@given(poses(), velocities)
def test_decomposition_reproduces_drift(pose, vel):
    a1 = linear_like_decomposition(ROBOT, pose, vel)
    assert a1.shape == (3, 3)
    assert np.all(np.isfinite(a1))
    f = ROBOT.f(pose, vel)
    scale = np.abs(f).max() + np.abs(a1).max() * np.abs(vel).max() + 1e-300
    np.testing.assert_allclose(a1 @ vel, f, rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("mask", list(itertools.product([0.0, 1.0], repeat=3)))
def test_decomposition_finite_for_every_zero_pattern(mask):
    pose = np.array([0.04, -0.07, 0.2])
    vel = np.array([0.21, -0.13, 0.37]) * np.array(mask)
    a1 = linear_like_decomposition(ROBOT, pose, vel)
    assert np.all(np.isfinite(a1))
    np.testing.assert_allclose(a1 @ vel, ROBOT.f(pose, vel), atol=1e-14)


@SETTINGS
@given(poses())
def test_decomposition_at_rest_is_the_velocity_jacobian_of_f(pose):
    # a1(0, y) is the limit of every quotient: df/dv at v = 0 (friction only: -M^-1 D).
    a1 = linear_like_decomposition(ROBOT, pose, np.zeros(3))
    np.testing.assert_allclose(a1, _jacobian_of_f(pose, np.zeros(3)), atol=1e-11)
    np.testing.assert_allclose(
        ROBOT.mass_matrix(pose) @ a1, -ROBOT.friction_matrix(pose), atol=1e-13
    )


@SETTINGS
@given(poses(), velocities, st.integers(0, 2))
def test_decomposition_is_continuous_at_a_zero_component(pose, vel, j):
    # A zero component j takes the limit of its quotient; 1e-8 takes the quotient itself.
    at_zero, near_zero = vel.copy(), vel.copy()
    at_zero[j], near_zero[j] = 0.0, 1e-8
    a_zero = linear_like_decomposition(ROBOT, pose, at_zero)
    a_near = linear_like_decomposition(ROBOT, pose, near_zero)
    np.testing.assert_allclose(a_near, a_zero, atol=1e-5 * (1 + np.abs(a_zero).max()))
    # The limit column j is df/dv_j at the velocity with components 0..j zeroed.
    tail = at_zero.copy()
    tail[: j + 1] = 0.0
    np.testing.assert_allclose(a_zero[:, j], _jacobian_of_f(pose, tail)[:, j], atol=1e-11)


@SETTINGS
@given(poses(), velocities)
def test_decomposition_columns_telescope(pose, vel):
    # Column j times v_j is f with components < j zeroed minus f with components <= j zeroed.
    a1 = linear_like_decomposition(ROBOT, pose, vel)
    for j in range(3):
        if abs(vel[j]) < 1e-6:
            continue  # the limit branch; see test_decomposition_is_continuous_at_a_zero_component
        before, after = vel.copy(), vel.copy()
        before[:j] = 0.0
        after[: j + 1] = 0.0
        diff = ROBOT.f(pose, before) - ROBOT.f(pose, after)
        np.testing.assert_allclose(a1[:, j] * vel[j], diff, atol=1e-13)


# ---------------------------------------------------------------------------- eq. (5)-(7)


def _state(pose, vel):
    return np.concatenate([pose, vel])


@SETTINGS
@given(poses(), velocities, torques)
def test_continuous_model_reproduces_the_nonlinear_derivative(pose, vel, torque):
    a_c, b_c = continuous_matrices(ROBOT, _state(pose, vel))
    assert a_c.shape == (6, 6) and b_c.shape == (6, 4)
    np.testing.assert_array_equal(a_c[:3, :3], 0.0)  # a0 = 0 ...
    np.testing.assert_array_equal(a_c[:3, 3:], np.eye(3))
    np.testing.assert_array_equal(a_c[3:, :3], 0.0)  # ... and no pose feedback
    np.testing.assert_array_equal(b_c[:3], 0.0)
    np.testing.assert_allclose(b_c[3:], ROBOT.g(pose), rtol=1e-12, atol=1e-15)
    # At the linearisation point the LTV model has the exact nonlinear derivative (eq. 2).
    x_dot = a_c @ _state(pose, vel) + b_c @ torque
    np.testing.assert_allclose(x_dot[:3], vel, rtol=0, atol=0)
    np.testing.assert_allclose(x_dot[3:], ROBOT.acceleration(pose, vel, torque), atol=1e-11)


@SETTINGS
@given(poses(), velocities, st.sampled_from([1e-3, 5e-3, 1e-2, 5e-2]))
def test_discretize_matches_scipy_zoh(pose, vel, ts):
    state = _state(pose, vel)
    a_c, b_c = continuous_matrices(ROBOT, state)
    a_ref, b_ref, *_ = cont2discrete((a_c, b_c, OUTPUT_MATRIX, np.zeros((3, 4))), ts, "zoh")
    a_t, b_t = discretize(ROBOT, state, ts)
    np.testing.assert_allclose(a_t, a_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b_t, b_ref, rtol=0, atol=1e-12)


@SETTINGS
@given(poses(), velocities, st.sampled_from([1e-3, 5e-3, 1e-2]))
def test_discrete_matrix_structure(pose, vel, ts):
    state = _state(pose, vel)
    a_t, b_t = discretize(ROBOT, state, ts)
    a1 = linear_like_decomposition(ROBOT, pose, vel)
    g = ROBOT.g(pose)
    norm_a, norm_g = np.abs(a1).sum(axis=1).max(), np.abs(g).max()
    np.testing.assert_allclose(a_t[:3, :3], np.eye(3), rtol=0, atol=1e-15)  # a0 = 0
    np.testing.assert_allclose(a_t[3:, :3], 0.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a_t[3:, 3:], expm(a1 * ts), atol=1e-13)
    np.testing.assert_allclose(a_t[:3, 3:], ts * np.eye(3), atol=ts**2 * norm_a + 1e-15)
    # ZOH input: B = [Ts^2/2 g; Ts g] + O(Ts^3 a1 g, Ts^2 a1 g).
    assert np.abs(b_t[:3] - ts**2 / 2 * g).max() <= ts**3 * norm_a * norm_g + 1e-15
    assert np.abs(b_t[3:] - ts * g).max() <= ts**2 * norm_a * norm_g + 1e-15


moving = st.tuples(
    st.floats(0.1, 0.3), st.floats(0.1, 0.3), st.floats(-0.5, 0.5), st.sampled_from([-1.0, 1.0]),
    st.sampled_from([-1.0, 1.0]),
).map(lambda t: np.array([t[0] * t[3], t[1] * t[4], t[2]]))


@FEW
@given(poses(), moving, st.tuples(*[st.floats(-1.0, 1.0)] * 4).map(np.array))
def test_lsu_prediction_agrees_with_rk4_to_second_order(pose, vel, torque_fraction):
    # The LTV model has the exact derivative at the linearisation point (see above), so its
    # one-period prediction differs from the nonlinear motion by O(Ts^2) in the velocity and
    # O(Ts^3) in the pose: halving Ts divides the errors by ~4 and ~8.  With full torque the
    # O(Ts^3) velocity term is large (it can cancel the O(Ts^2) one component-wise up to
    # Ts ~ 1 ms), so the order is read off in the asymptotic range of Ts.
    torque = ROBOT.params.torque_limit * torque_fraction
    state = _state(pose, vel)
    errors = []
    for ts in (1.25e-4, 6.25e-5, 3.125e-5):
        a_t, b_t = discretize(ROBOT, state, ts)
        exact = ROBOT.step(state, torque, ts, substeps=1)
        errors.append(a_t @ state + b_t @ torque - exact)
    errors = np.array(errors)
    pose_err = np.linalg.norm(errors[:, :3], axis=1)
    vel_err = np.linalg.norm(errors[:, 3:], axis=1)
    assert np.all(pose_err[:-1] / pose_err[1:] > 6.5), errors
    assert np.all(vel_err[:-1] / vel_err[1:] > 3.3), errors
    # ... and the O(Ts^2) constant, half a jerk mismatch, is of a physical size.
    assert vel_err[0] < 1e3 * 1.25e-4**2, errors


def test_lsu_prediction_is_exact_at_rest_without_torque():
    state = np.zeros(6)
    a_t, b_t = discretize(ROBOT, state, 0.01)
    np.testing.assert_array_equal(a_t @ state + b_t @ np.zeros(4), 0.0)


# ---------------------------------------------------------------------------- batching


def _batch(shape, seed=11):
    rng = np.random.default_rng(seed)
    n = int(np.prod(shape))
    out = workspace_poses(ROBOT, rng, n)
    vel = rng.uniform(-1, 1, (n, 3)) * [0.3, 0.3, 0.5]
    vel[0, 1] = 0.0  # one exact zero takes the limit branch in part of the batch
    vel[-1] = 0.0
    return np.concatenate([np.array(out), vel], axis=-1).reshape(shape + (6,))


FUNCTIONS = {
    "linear_like_decomposition": lambda s: linear_like_decomposition(ROBOT, s[..., :3], s[..., 3:]),
    "continuous_matrices.A": lambda s: continuous_matrices(ROBOT, s)[0],
    "continuous_matrices.B": lambda s: continuous_matrices(ROBOT, s)[1],
    "discretize.A": lambda s: discretize(ROBOT, s, 0.01)[0],
    "discretize.B": lambda s: discretize(ROBOT, s, 0.01)[1],
}


@pytest.mark.parametrize("shape", [(5,), (2, 3)])
@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_batched_equals_looped(name, shape):
    states = _batch(shape)
    batched = FUNCTIONS[name](states)
    looped = np.array([FUNCTIONS[name](states[i]) for i in np.ndindex(shape)])
    assert batched.shape == shape + looped.shape[1:]
    np.testing.assert_allclose(batched, looped.reshape(batched.shape), rtol=1e-12, atol=1e-14)


def test_decomposition_broadcasts_one_pose_over_many_velocities():
    pose = np.array([0.02, 0.05, -0.1])
    vels = _batch((4,))[:, 3:]
    a1 = linear_like_decomposition(ROBOT, pose, vels)
    assert a1.shape == (4, 3, 3)
    for k in range(4):
        np.testing.assert_allclose(a1[k], linear_like_decomposition(ROBOT, pose, vels[k]),
                                   rtol=1e-12, atol=1e-14)


# ---------------------------------------------------------------------------- LSUModel


def _model_args(**changes):
    a_t, b_t = discretize(ROBOT, np.zeros(6), 0.01)
    args = {"A": a_t, "B": b_t, "C": OUTPUT_MATRIX, "rho": np.full(6, 1e-6),
            "r": np.full(3, 1e-5), "Ts": 0.01}
    args.update(changes)
    return args


def test_lsu_model_from_state_and_predict():
    state = np.array([0.01, -0.02, 0.05, 0.1, 0.0, -0.2])
    model = LSUModel.from_state(ROBOT, state, 0.01, rho=1e-6, r=np.full(3, 1e-5))
    a_t, b_t = discretize(ROBOT, state, 0.01)
    np.testing.assert_array_equal(model.A, a_t)
    np.testing.assert_array_equal(model.B, b_t)
    np.testing.assert_array_equal(model.C, np.hstack([np.eye(3), np.zeros((3, 3))]))
    assert model.rho.shape == (6,) and model.r.shape == (3,)
    u = np.array([1.0, -2.0, 0.5, 3.0])
    np.testing.assert_allclose(model.predict(state, u), a_t @ state + b_t @ u, rtol=1e-15)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"A": np.eye(5)}, "A"),
        ({"B": np.zeros((6, 3))}, "B"),
        ({"C": np.eye(6)}, "C"),
        ({"rho": np.zeros(3)}, "rho"),
        ({"r": np.zeros(6)}, "r"),
        ({"rho": np.full(6, -1e-6)}, "rho"),
        ({"r": np.array([1e-5, -1e-5, 1e-5])}, "r"),
        ({"A": np.full((6, 6), np.nan)}, "A"),
        ({"Ts": 0.0}, "Ts"),
        ({"Ts": -0.01}, "Ts"),
        ({"Ts": np.nan}, "Ts"),
    ],
)
def test_lsu_model_validation(changes, field):
    with pytest.raises(ValueError, match=rf"^{field} "):
        LSUModel(**_model_args(**changes))


def test_from_state_rejects_batches_and_bad_period():
    with pytest.raises(ValueError, match="state"):
        LSUModel.from_state(ROBOT, np.zeros((2, 6)), 0.01, 0.0, 0.0)
    with pytest.raises(ValueError, match="Ts"):
        LSUModel.from_state(ROBOT, np.zeros(6), 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="rho"):
        LSUModel.from_state(ROBOT, np.zeros(6), 0.01, -1.0, 0.0)


@pytest.mark.parametrize("ts", [0.0, -1e-3, np.nan, np.inf])
def test_discretize_rejects_bad_period(ts):
    with pytest.raises(ValueError, match="Ts"):
        discretize(ROBOT, np.zeros(6), ts)


def test_decomposition_rejects_unassemblable_or_non_finite_state():
    with pytest.raises(ValueError, match="assembl|reach|workspace"):
        continuous_matrices(ROBOT, np.array([0.6, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="vel"):
        linear_like_decomposition(ROBOT, np.zeros(3), np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="state"):
        continuous_matrices(ROBOT, np.zeros(5))


# ---------------------------------------------------------------------------- the kernels


@SETTINGS
@given(poses(), velocities, st.sampled_from([1e-3, 5e-3, 1e-2, 5e-2]))
def test_closed_form_zoh_matches_expm_and_cont2discrete_to_rounding(pose, vel, ts):
    # The kernel's ZOH exploits A_c = [[0, I], [0, a1]]; scipy exponentiates the whole block.
    state = _state(pose, vel)
    a_c, b_c = continuous_matrices(ROBOT, state)
    block = np.zeros((10, 10))
    block[:6, :6], block[:6, 6:] = a_c * ts, b_c * ts
    phi = expm(block)
    a_t, b_t = discretize(ROBOT, state, ts)
    assert np.abs(a_t - phi[:6, :6]).max() <= 1e-14 * np.abs(phi[:6, :6]).max()
    assert np.abs(b_t - phi[:6, 6:]).max() <= 1e-14 * np.abs(phi[:6, 6:]).max()
    a_ref, b_ref, *_ = cont2discrete((a_c, b_c, OUTPUT_MATRIX, np.zeros((3, 4))), ts, "zoh")
    assert np.abs(a_t - a_ref).max() <= 1e-14 * np.abs(a_ref).max()
    assert np.abs(b_t - b_ref).max() <= 1e-14 * np.abs(b_ref).max()


@pytest.mark.parametrize("scale", [1.0, 30.0, 300.0])
def test_zoh_with_scaling_and_squaring_matches_a_40_digit_reference(scale):
    # A generic a1 of large norm exercises the squaring phase; mpmath gives the exact value.
    import mpmath

    from pkm_env.kernels_lsu import zoh_into

    rng = np.random.default_rng(int(scale))
    a1, g, ts = rng.standard_normal((3, 3)) * scale, rng.standard_normal((3, 4)), 0.01
    a_t, b_t = np.empty((6, 6)), np.empty((6, 4))
    zoh_into(a1, g, ts, a_t, b_t)
    block = np.zeros((10, 10))
    block[:3, 3:6] = np.eye(3) * ts
    block[3:6, 3:6], block[3:6, 6:] = a1 * ts, g * ts
    with mpmath.workdps(40):
        exact = np.array(mpmath.expm(mpmath.matrix(block.tolist())).tolist(), dtype=float)
    assert np.abs(a_t - exact[:6, :6]).max() <= 1e-14 * np.abs(exact[:6, :6]).max()
    assert np.abs(b_t - exact[:6, 6:]).max() <= 1e-14 * np.abs(exact[:6, 6:]).max()


@SETTINGS
@given(poses(), velocities)
def test_decomposition_agrees_with_the_numpy_oracle(pose, vel):
    # The oracle takes the limit of a tiny component by a central difference of step 1
    # (exact for quadratic-plus-linear f), the kernel by polarisation.
    from oracle import OracleRobot

    oracle = OracleRobot(ROBOT.params)
    a1 = linear_like_decomposition(ROBOT, pose, vel)
    want = oracle.decomposition(pose, vel)
    np.testing.assert_allclose(a1, want, rtol=1e-10, atol=1e-12 * (1 + np.abs(want).max()))
    a_t, b_t = discretize(ROBOT, _state(pose, vel), 0.01)
    a_o, b_o = oracle.discretize(_state(pose, vel), 0.01)
    np.testing.assert_allclose(a_t, a_o, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(b_t, b_o, rtol=1e-10, atol=1e-16)


def test_discretize_one_equals_the_python_wrapper():
    from pkm_env.kernels_lsu import discretize_one

    state = np.array([0.01, -0.02, 0.05, 0.1, 0.0, -0.2])
    a_t, b_t = discretize_one(ROBOT.kernel_constants, state, 0.01)
    a_w, b_w = discretize(ROBOT, state, 0.01)
    np.testing.assert_array_equal(a_t, a_w)
    np.testing.assert_array_equal(b_t, b_w)
    with pytest.raises(ValueError, match="assembled"):
        discretize_one(ROBOT.kernel_constants, np.array([0.6, 0, 0, 0, 0, 0.0]), 0.01)
    assert not ROBOT.kernel_constants.flags.writeable


_NO_JIT_SCRIPT = """
import json
import numpy as np
import numba.core.config
assert numba.core.config.DISABLE_JIT
from pkm_env.robot import PKMRobot
from pkm_env.lsu import discretize
robot = PKMRobot()
state = np.array([0.01, -0.02, 0.05, 0.1, 0.0, -0.2])
nxt = robot.step(np.stack([state, state]), np.array([0.3, -0.2, 0.1, 0.5]), 0.01, 2)
A, B = discretize(robot, state, 0.01)
from pkm_env.env import PKMTrackEnv
env = PKMTrackEnv()
env.reset(seed=3)
obs = [env.step(np.full(4, 0.2))[0].tolist() for _ in range(3)]
print(json.dumps([nxt.tolist(), A.tolist(), B.tolist(), bool(robot.in_workspace(state[:3])),
                  obs]))
"""


def test_the_same_source_runs_without_jit():
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    from pathlib import Path

    from pkm_env.env import PKMTrackEnv

    root = Path(__file__).resolve().parents[1]  # this checkout's pkm_env, not an installed one
    out = subprocess.run([sys.executable, "-c", _NO_JIT_SCRIPT], env=env, capture_output=True,
                         text=True, check=True, timeout=300, cwd=root)
    nxt, A, B, inside, obs = json.loads(out.stdout)
    state = np.array([0.01, -0.02, 0.05, 0.1, 0.0, -0.2])
    want = ROBOT.step(np.stack([state, state]), np.array([0.3, -0.2, 0.1, 0.5]), 0.01, 2)
    np.testing.assert_allclose(nxt, want, rtol=1e-14, atol=1e-16)
    a_t, b_t = discretize(ROBOT, state, 0.01)
    np.testing.assert_allclose(A, a_t, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(B, b_t, rtol=1e-14, atol=1e-18)
    assert inside
    env = PKMTrackEnv()
    env.reset(seed=3)
    want = [env.step(np.full(4, 0.2))[0] for _ in range(3)]
    np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-9)  # float32 observations


def test_discretize_one_is_callable_from_compiled_code():
    # The controllers call it inside their own @njit functions.
    from numba import njit

    from pkm_env.kernels_lsu import discretize_one

    @njit
    def predicted(consts, state, u, ts):
        A, B = discretize_one(consts, state, ts)
        return A @ state + B @ u

    state, u = np.array([0.01, -0.02, 0.05, 0.1, 0.0, -0.2]), np.array([0.3, -0.1, 0.2, 0.0])
    a_t, b_t = discretize(ROBOT, state, 0.01)
    np.testing.assert_allclose(predicted(ROBOT.kernel_constants, state, u, 0.01),
                               a_t @ state + b_t @ u, rtol=1e-14, atol=1e-16)


def test_warmup_compiles_what_the_package_calls():
    from pkm_env import kernels_lsu, kernels_machine, kernels_task
    from pkm_env.kernels_warmup import warmup

    warmup()
    for kernel in (kernels_machine.rk4_batch, kernels_lsu.discretize_batch,
                   kernels_lsu.discretize_one, kernels_task.task_step,
                   kernels_task.task_step_drawn, kernels_task.task_reset,
                   kernels_machine.in_workspace_batch, kernels_machine.kinematics_batch):
        assert kernel.signatures, kernel
