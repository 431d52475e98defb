"""Physics tests of the 4-RRR machine (``pkm_env.robot``).

Every test checks a property that a wrong formula would break -- energy balance, Lagrange's
equations from the mass matrix alone, an independent body-by-body kinetic energy, the
symmetries of the machine, an independent integrator -- rather than re-deriving the code.
"""

from __future__ import annotations

import numpy as np
import pytest
from _systems import workspace_poses
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from oracle import OracleRobot
from scipy.integrate import solve_ivp
from scipy.linalg import null_space

from pkm_env.robot import PKMRobot, RobotParams, UnassemblableError

ROBOT = PKMRobot()
P = ROBOT.params
FRICTIONLESS = PKMRobot(P.replace(drive_friction=0.0))
MIRROR = PKMRobot(P.replace(elbow_branch=(-1, -1, -1, -1)))
ORACLE = OracleRobot(P)
EPS = np.finfo(float).eps

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None)
FEW = settings(max_examples=12, deadline=None, derandomize=True, database=None)

# 90 degree rotation about the frame centre, acting on (x, y, phi) and on (vx, vy, omega).
ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# Mirror x -> -x: angles and angular velocities change sign.
MIR = np.diag([-1.0, 1.0, -1.0])
# Drive i of the mirrored machine sits where drive MIR_PERM[i] of the original does.
MIR_PERM = [1, 0, 3, 2]


def _wrap(angle):
    return np.angle(np.exp(1j * np.asarray(angle)))


@st.composite
def poses(draw, half_width=0.1, max_rot=0.3):
    pose = np.array(
        [
            draw(st.floats(-half_width, half_width)),
            draw(st.floats(-half_width, half_width)),
            draw(st.floats(-max_rot, max_rot)),
        ]
    )
    assume(bool(ROBOT.in_workspace(pose)))
    return pose


def velocities(vmax=0.2, wmax=0.5):
    comp = st.floats(-vmax, vmax)
    return st.tuples(comp, comp, st.floats(-wmax, wmax)).map(np.array)


torques = st.tuples(*[st.floats(-10.0, 10.0)] * 4).map(np.array)


def _fd_along(fun, pose, direction, h=1e-6):
    """Fourth-order central difference of ``fun`` along ``direction`` at ``pose``.

    (Second order left truncation errors of 1e-7 relative where the geometry curves fast.)
    """
    def f(k):
        return np.asarray(fun(pose + k * h * direction))

    return (8 * (f(1) - f(-1)) - (f(2) - f(-2))) / (12 * h)


def _power(robot, pose, vel, torque):
    """Drive power minus viscous loss, u . theta_dot - b |theta_dot|^2."""
    theta_d = robot.actuator_jacobian(pose) @ vel
    return torque @ theta_d - robot.params.drive_friction * theta_d @ theta_d


# ---------------------------------------------------------------------------- energy


@FEW
@given(poses(), velocities(0.05, 0.1))
def test_kinetic_energy_conserved_without_friction_and_torque(pose, vel):
    assume(np.linalg.norm(vel) > 1e-3)
    state = np.concatenate([pose, vel])
    energy0 = FRICTIONLESS.kinetic_energy(pose, vel)
    for _ in range(100):  # 1 s in 10 ms periods
        state = FRICTIONLESS.step(state, np.zeros(4), 0.01)
    energy1 = FRICTIONLESS.kinetic_energy(state[:3], state[3:])
    assert abs(energy1 - energy0) / energy0 < 1e-8


@SETTINGS
@given(poses(), velocities(), torques)
def test_energy_rate_equals_drive_power_minus_friction(pose, vel, torque):
    # dT/dt = v^T M a + 1/2 v^T (dM/dt) v along the exact acceleration of the model.
    acc = ROBOT.acceleration(pose, vel, torque)
    mass = ROBOT.mass_matrix(pose)
    mass_rate = _fd_along(ROBOT.mass_matrix, pose, vel, h=1e-5)
    rate = vel @ mass @ acc + 0.5 * vel @ mass_rate @ vel
    power = _power(ROBOT, pose, vel, torque)
    theta_d = ROBOT.actuator_jacobian(pose) @ vel
    scale = abs(torque) @ abs(theta_d) + abs(vel @ mass @ acc) + 1e-12
    assert abs(rate - power) < 1e-8 * scale


@FEW
@given(poses(0.08, 0.25), velocities(0.2, 0.4), torques)
def test_energy_change_over_a_step_equals_work(pose, vel, torque):
    # Integrate 5 ms in 10 RK4 steps; the work is the Simpson integral of the power.
    n, h = 10, 5e-4
    states = [np.concatenate([pose, vel])]
    for _ in range(n):
        states.append(ROBOT.step(states[-1], torque, h, substeps=1))
    power = np.array([_power(ROBOT, s[:3], s[3:], torque) for s in states])
    work = h / 3 * (power[0] + power[-1] + 4 * power[1:-1:2].sum() + 2 * power[2:-1:2].sum())
    change = ROBOT.kinetic_energy(states[-1][:3], states[-1][3:]) - ROBOT.kinetic_energy(
        pose, vel
    )
    scale = h * n * np.abs(power).max() + 1e-12
    assert abs(change - work) < 1e-7 * scale


@settings(max_examples=40, deadline=None, database=None)
@given(poses(), velocities())
# Tiny velocity, c ~ |v|^2 ~ 1e-8: the case that a tolerance without a round-off floor failed.
@example(np.zeros(3), np.array([0.0, 0.0, 1e-4]))
def test_velocity_product_follows_lagrange_equations_of_the_mass_matrix(pose, vel):
    # No potential energy: c = (dM/dt) v - 1/2 grad_y (v^T M v), from M alone.
    h = 1e-5
    mass_rate = _fd_along(ROBOT.mass_matrix, pose, vel, h)
    grad = np.array(
        [_fd_along(lambda y: vel @ ROBOT.mass_matrix(y) @ vel, pose, e, h) for e in np.eye(3)]
    )
    expected = mass_rate @ vel - 0.5 * grad
    got = ROBOT.velocity_product(pose, vel)
    scale = np.abs(mass_rate @ vel).max() + np.abs(grad).max()
    # Round-off floor of the difference quotients: entries of M carry ~eps |M| of rounding,
    # which the 4th-order stencil divides by h (1.5 / h in total), once along v (times |v|)
    # and once in the gradient of v^T M v (times |v|^2).
    speed = np.abs(vel).max()
    floor = 20 * EPS * np.abs(ROBOT.mass_matrix(pose)).max() * (speed + speed**2) / h
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8 * scale + floor)


@SETTINGS
@given(poses(), velocities())
def test_kinetic_energy_equals_sum_over_bodies(pose, vel):
    # Body velocities by finite differences of positions along the motion.
    def positions(y):
        theta, elbows = ROBOT.inverse_kinematics(y)
        joints = ROBOT.platform_points(y)
        rel = joints - elbows
        return theta, elbows, joints, np.arctan2(rel[..., 1], rel[..., 0])

    h = 1e-6
    plus, minus = positions(pose + h * vel), positions(pose - h * vel)
    theta_d = (plus[0] - minus[0]) / (2 * h)
    base = ROBOT.base_points
    v_prox = ((base + plus[1]) / 2 - (base + minus[1]) / 2) / (2 * h)  # proximal COM
    v_dist = ((plus[1] + plus[2]) / 2 - (minus[1] + minus[2]) / 2) / (2 * h)  # distal COM
    w_dist = _wrap(plus[3] - minus[3]) / (2 * h)
    energy = (
        0.5 * P.rotor_inertia * P.gear_ratio**2 * theta_d @ theta_d
        + 0.5 * P.proximal_mass * np.sum(v_prox**2)
        + 0.5 * P.proximal_inertia * theta_d @ theta_d
        + 0.5 * P.distal_mass * np.sum(v_dist**2)
        + 0.5 * P.distal_inertia * w_dist @ w_dist
        + 0.5 * P.platform_mass * vel[:2] @ vel[:2]
        + 0.5 * P.platform_inertia * vel[2] ** 2
    )
    # The drive inertia is the reflected rotor plus the proximal bar about its axis.
    drive_energy = 0.5 * P.drive_inertia * theta_d @ theta_d
    assert drive_energy == pytest.approx(
        0.5 * P.rotor_inertia * P.gear_ratio**2 * theta_d @ theta_d
        + 0.5 * P.proximal_mass * np.sum(v_prox**2)
        + 0.5 * P.proximal_inertia * theta_d @ theta_d,
        rel=1e-6,
        abs=1e-15,
    )
    assert ROBOT.kinetic_energy(pose, vel) == pytest.approx(energy, rel=1e-6, abs=1e-15)


# ---------------------------------------------------------------------------- drift term


@SETTINGS
@given(poses())
def test_drift_vanishes_at_rest(pose):
    np.testing.assert_allclose(ROBOT.f(pose, np.zeros(3)), 0.0, atol=1e-15)
    np.testing.assert_allclose(ROBOT.velocity_product(pose, np.zeros(3)), 0.0, atol=1e-15)


@SETTINGS
@given(poses(), velocities(), st.floats(-3.0, 3.0))
def test_frictionless_drift_is_quadratic_in_velocity(pose, vel, k):
    f1 = FRICTIONLESS.f(pose, vel)
    np.testing.assert_allclose(
        FRICTIONLESS.f(pose, k * vel), k * k * f1, atol=1e-12 * (1 + k * k) * np.abs(f1).max()
        + 1e-18
    )


@SETTINGS
@given(poses(), velocities())
def test_friction_is_the_odd_part_of_the_drift(pose, vel):
    # f = quadratic (even) + friction (odd): (f(v) - f(-v)) / 2 = -M^-1 D v.
    odd = 0.5 * (ROBOT.f(pose, vel) - ROBOT.f(pose, -vel))
    mass = ROBOT.mass_matrix(pose)
    theta_d = ROBOT.actuator_jacobian(pose) @ vel
    # Friction force J^T (b theta_d) from the drive torques it opposes.
    friction_force = ROBOT.actuator_jacobian(pose).T @ (P.drive_friction * theta_d)
    np.testing.assert_allclose(mass @ odd, -friction_force, atol=1e-12)
    np.testing.assert_allclose(
        ROBOT.friction_matrix(pose) @ vel, friction_force, rtol=1e-12, atol=1e-15
    )
    even = 0.5 * (ROBOT.f(pose, vel) + ROBOT.f(pose, -vel))
    np.testing.assert_allclose(even, FRICTIONLESS.f(pose, vel), atol=1e-13)


@SETTINGS
@given(poses(), velocities(), torques)
def test_acceleration_is_drift_plus_input(pose, vel, torque):
    expected = ROBOT.f(pose, vel) + ROBOT.g(pose) @ torque
    np.testing.assert_allclose(ROBOT.acceleration(pose, vel, torque), expected, atol=1e-11)
    drift, g = ROBOT.drift_and_input(pose, np.stack([vel, -vel, np.zeros(3)]))
    np.testing.assert_allclose(drift[0], ROBOT.f(pose, vel), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(drift[1], ROBOT.f(pose, -vel), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(drift[2], 0.0, atol=1e-15)
    np.testing.assert_allclose(g, ROBOT.g(pose), rtol=1e-12, atol=1e-15)


@SETTINGS
@given(poses(), velocities(), st.floats(0.2, 5.0))
def test_mass_scaling(pose, vel, factor):
    # Scaling every mass by k scales M and T by k and g by 1/k; without friction f is unchanged.
    scaled = PKMRobot(FRICTIONLESS.params.scaled_masses(factor))
    np.testing.assert_allclose(
        scaled.mass_matrix(pose), factor * FRICTIONLESS.mass_matrix(pose), rtol=1e-12,
        atol=1e-14 * factor,
    )
    np.testing.assert_allclose(scaled.g(pose) * factor, FRICTIONLESS.g(pose), atol=1e-12)
    np.testing.assert_allclose(scaled.f(pose, vel), FRICTIONLESS.f(pose, vel), atol=1e-13)


# ---------------------------------------------------------------------------- kinematics


@SETTINGS
@given(poses())
def test_inverse_kinematics_closes_every_arm(pose):
    theta, elbows = ROBOT.inverse_kinematics(pose)
    base, joints = ROBOT.base_points, ROBOT.platform_points(pose)
    proximal, distal = elbows - base, joints - elbows
    np.testing.assert_allclose(np.linalg.norm(proximal, axis=-1), P.proximal_length, rtol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(distal, axis=-1), P.distal_length, rtol=1e-13)
    np.testing.assert_allclose(np.arctan2(proximal[:, 1], proximal[:, 0]), _wrap(theta),
                               atol=1e-13)
    # Branch +1: elbow counter-clockwise of the drive-to-platform line.
    line = joints - base
    assert np.all(line[:, 0] * proximal[:, 1] - line[:, 1] * proximal[:, 0] > 0)
    # Elbow sine from the geometry.
    sine = (proximal[:, 0] * distal[:, 1] - proximal[:, 1] * distal[:, 0]) / (
        P.proximal_length * P.distal_length
    )
    np.testing.assert_allclose(ROBOT.singularity_measure(pose), np.abs(sine), atol=1e-13)
    assert np.all(ROBOT.singularity_measure(pose) >= P.singularity_threshold)
    # Platform joints are the corners of the platform square.
    side = np.linalg.norm(joints - np.roll(joints, 1, axis=0), axis=-1)
    np.testing.assert_allclose(side, 2 * P.platform_half_size, rtol=1e-13)
    np.testing.assert_allclose(joints.mean(axis=0), pose[:2], atol=1e-15)


@SETTINGS
@given(poses())
def test_forward_kinematics_inverts_inverse_kinematics(pose):
    theta, _ = ROBOT.inverse_kinematics(pose)
    np.testing.assert_allclose(ROBOT.forward_kinematics(theta), pose, atol=1e-11)


@SETTINGS
@given(poses(), velocities())
def test_actuator_jacobian_matches_finite_differences(pose, vel):
    assume(np.linalg.norm(vel) > 1e-3)
    theta_d = _fd_along(lambda y: ROBOT.inverse_kinematics(y)[0], pose, vel)
    got = ROBOT.actuator_jacobian(pose) @ vel
    np.testing.assert_allclose(got, theta_d, rtol=1e-6, atol=1e-8 * np.abs(theta_d).max())


@SETTINGS
@given(poses())
def test_mass_matrix_symmetric_positive_definite(pose):
    mass = ROBOT.mass_matrix(pose)
    np.testing.assert_allclose(mass, mass.T, rtol=0, atol=1e-15)
    eig = np.linalg.eigvalsh(mass)
    # At least the bare platform: M - diag(m, m, I) is positive semi-definite.
    assert eig.min() > 0
    bare = np.diag([P.platform_mass, P.platform_mass, P.platform_inertia])
    assert np.linalg.eigvalsh(mass - bare).min() > -1e-12


@SETTINGS
@given(poses(), velocities(), torques)
def test_internal_preload_does_not_move_the_platform(pose, vel, torque):
    jac = ROBOT.actuator_jacobian(pose)
    kernel = null_space(jac.T)
    assert kernel.shape == (4, 1)
    preload = 10.0 * kernel[:, 0]
    np.testing.assert_allclose(ROBOT.acceleration(pose, np.zeros(3), preload), 0, atol=1e-12)
    np.testing.assert_allclose(
        ROBOT.acceleration(pose, vel, torque + preload),
        ROBOT.acceleration(pose, vel, torque),
        atol=1e-11,
    )
    g = ROBOT.g(pose)
    assert np.linalg.matrix_rank(g) == 3
    np.testing.assert_allclose(g @ kernel, 0, atol=1e-13)


# ---------------------------------------------------------------------------- symmetries


@SETTINGS
@given(poses(), velocities(), torques)
def test_quarter_turn_symmetry(pose, vel, torque):
    # The square frame and platform map onto themselves; drive i takes the place of i + 1.
    turned = ROT @ pose
    assume(bool(ROBOT.in_workspace(turned)))
    mass = ROBOT.mass_matrix(pose)
    np.testing.assert_allclose(ROBOT.mass_matrix(turned), ROT @ mass @ ROT.T, atol=1e-13)
    assert ROBOT.kinetic_energy(turned, ROT @ vel) == pytest.approx(
        ROBOT.kinetic_energy(pose, vel), rel=1e-12, abs=1e-16
    )
    np.testing.assert_allclose(
        ROBOT.acceleration(turned, ROT @ vel, np.roll(torque, 1)),
        ROT @ ROBOT.acceleration(pose, vel, torque),
        atol=1e-11,
    )
    theta = ROBOT.inverse_kinematics(pose)[0]
    np.testing.assert_allclose(
        _wrap(ROBOT.inverse_kinematics(turned)[0] - np.roll(theta, 1) - np.pi / 2), 0, atol=1e-12
    )


@SETTINGS
@given(poses(), velocities(), torques)
def test_mirror_symmetry_of_the_assembly_modes(pose, vel, torque):
    # Mirroring x -> -x swaps drives 0<->1, 2<->3, flips the elbows (branch -1) and the sign
    # of every angle, angular velocity and torque.
    mirrored = MIR @ pose
    assert bool(MIRROR.in_workspace(mirrored))
    np.testing.assert_allclose(
        MIRROR.mass_matrix(mirrored), MIR @ ROBOT.mass_matrix(pose) @ MIR, atol=1e-13
    )
    assert MIRROR.kinetic_energy(mirrored, MIR @ vel) == pytest.approx(
        ROBOT.kinetic_energy(pose, vel), rel=1e-12, abs=1e-16
    )
    np.testing.assert_allclose(
        MIRROR.acceleration(mirrored, MIR @ vel, -torque[MIR_PERM]),
        MIR @ ROBOT.acceleration(pose, vel, torque),
        atol=1e-11,
    )
    theta = ROBOT.inverse_kinematics(pose)[0]
    np.testing.assert_allclose(
        _wrap(MIRROR.inverse_kinematics(mirrored)[0][MIR_PERM] - (np.pi - theta)), 0, atol=1e-12
    )
    np.testing.assert_allclose(
        MIRROR.singularity_measure(mirrored)[MIR_PERM], ROBOT.singularity_measure(pose),
        atol=1e-13,
    )


# ---------------------------------------------------------------------------- integration


def _reference(robot, state, torque, dt):
    def rhs(_t, s):
        return np.concatenate([s[3:], robot.acceleration(s[:3], s[3:], torque)])

    sol = solve_ivp(rhs, (0.0, dt), state, method="DOP853", rtol=1e-11, atol=1e-13)
    assert sol.success
    return sol.y[:, -1]


@FEW
@given(poses(), velocities(0.05, 0.1), st.tuples(*[st.floats(-2.0, 2.0)] * 4).map(np.array))
def test_rk4_period_matches_adaptive_reference(pose, vel, torque):
    state = np.concatenate([pose, vel])
    ref = _reference(ROBOT, state, torque, 0.01)
    pair = np.stack([state, state])  # the batched wrapper as well as the one-state fast path
    for out in (
        ROBOT.step(state, torque, 0.01),
        ROBOT.step(state, torque, 0.01, substeps=2),
        ROBOT.step(pair, np.stack([torque, torque]), 0.01)[1],
    ):
        assert np.abs(out[:3] - ref[:3]).max() < 1e-9
        assert np.abs(out[3:] - ref[3:]).max() < 1e-7


def test_rk4_is_fourth_order_under_representative_conditions():
    # 0.3 m/s, 0.5 rad/s, full torque: the error of one 10 ms period falls ~16x per halving.
    rng = np.random.default_rng(7)
    ratios = []
    for _ in range(4):
        while True:
            pose = rng.uniform(-1, 1, 3) * [0.08, 0.08, 0.25]
            if ROBOT.in_workspace(pose):
                break
        direction = rng.uniform(0, 2 * np.pi)
        vel = np.array([0.3 * np.cos(direction), 0.3 * np.sin(direction), 0.5])
        torque = P.torque_limit * rng.choice([-1.0, 1.0], 4)
        state = np.concatenate([pose, vel])
        ref = _reference(ROBOT, state, torque, 0.01)
        pair, torques_ = np.stack([state, state]), np.stack([torque, torque])
        for runs in (
            [ROBOT.step(state, torque, 0.01, n) for n in (1, 2, 4)],
            [ROBOT.step(pair, torques_, 0.01, n)[0] for n in (1, 2, 4)],
        ):
            err = [np.abs(out - ref).max() for out in runs]
            assert err[2] < 1e-6
            ratios += [err[0] / err[1], err[1] / err[2]]
    assert 12 < min(ratios) and max(ratios) < 20, ratios


def test_step_holds_zero_state_without_torque():
    state = np.zeros(6)
    np.testing.assert_array_equal(ROBOT.step(state, np.zeros(4), 0.01), state)


def test_step_rejects_bad_period_and_substeps():
    state = np.zeros(6)
    for dt in (0.0, -0.01, np.nan, np.inf):
        with pytest.raises(ValueError, match="dt"):
            ROBOT.step(state, np.zeros(4), dt)
    for substeps in (0, -1, 1.5):
        with pytest.raises(ValueError, match="substeps"):
            ROBOT.step(state, np.zeros(4), 0.01, substeps=substeps)
    with pytest.raises(ValueError, match="state"):
        ROBOT.step(np.zeros(5), np.zeros(4), 0.01)
    with pytest.raises(ValueError, match="torque"):
        ROBOT.step(state, np.zeros(3), 0.01)


def test_step_raises_when_the_motion_leaves_the_assemblable_set():
    state = np.array([0.14, 0.14, 0.0, 3.0, 3.0, 0.0])
    with pytest.raises(UnassemblableError):
        ROBOT.step(state, np.zeros(4), 0.01)


# ---------------------------------------------------------------------------- the oracle


@SETTINGS
@given(poses(), velocities(), torques)
def test_kernel_agrees_with_the_numpy_oracle(pose, vel, torque):
    # tests/oracle.py: the matrix-form derivation (S^T S, S^T dS/dt v, LU solves).
    mass = ORACLE.mass_matrix(pose)
    np.testing.assert_allclose(ROBOT.mass_matrix(pose), mass, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(ROBOT.actuator_jacobian(pose), ORACLE.geometry(pose).jac,
                               rtol=1e-13, atol=1e-14)
    c = ORACLE.velocity_product(pose, vel)
    np.testing.assert_allclose(ROBOT.velocity_product(pose, vel), c, rtol=1e-12,
                               atol=1e-14 * (1 + np.abs(c).max()))
    acc = ORACLE.acceleration(pose, vel, torque)
    np.testing.assert_allclose(ROBOT.acceleration(pose, vel, torque), acc, rtol=1e-11,
                               atol=1e-13 * (1 + np.abs(acc).max()))
    np.testing.assert_allclose(ROBOT.f(pose, vel), ORACLE.f(pose, vel), rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(ROBOT.g(pose), ORACLE.g(pose), rtol=1e-12, atol=1e-14)
    state = np.concatenate([pose, vel])
    np.testing.assert_allclose(ROBOT.step(state, torque, 0.01, 2),
                               ORACLE.step(state, torque, 0.01, 2), rtol=1e-12, atol=1e-13)


@FEW
@given(poses(), velocities(), torques)
def test_the_oracle_itself_obeys_the_energy_balance(pose, vel, torque):
    # The oracle is a second derivation, not a copy: it passes the physics checks on its own,
    # so agreement with it is evidence for the kernel.
    acc = ORACLE.acceleration(pose, vel, torque)
    mass = ORACLE.mass_matrix(pose)
    rate = vel @ mass @ acc + 0.5 * vel @ _fd_along(ORACLE.mass_matrix, pose, vel, h=1e-5) @ vel
    jac = ORACLE.geometry(pose).jac
    theta_d = jac @ vel
    power = torque @ theta_d - P.drive_friction * theta_d @ theta_d
    scale = abs(torque) @ abs(theta_d) + abs(vel @ mass @ acc) + 1e-12
    assert abs(rate - power) < 1e-8 * scale


def test_a_wrong_singularity_measure_is_caught():
    # The elbow sine is checked against the geometry, not against itself: a 10 % error in the
    # measure moves the workspace boundary, which the oracle's geometry sees.
    rng = np.random.default_rng(2)
    poses_ = workspace_poses(ROBOT, rng, 50, extent=(0.15, 0.15, 0.5))
    for pose in poses_:
        geo = ORACLE.geometry(pose)
        sine = -ORACLE._branch * geo.cross / (P.proximal_length * P.distal_length)
        np.testing.assert_allclose(ROBOT.singularity_measure(pose), sine, rtol=1e-12)
        inside = (np.abs(pose[:2]) <= P.workspace_half_width).all() and abs(pose[2]) <= (
            P.workspace_max_rotation) and sine.min() >= P.singularity_threshold
        assert bool(ROBOT.in_workspace(pose)) == bool(inside)


# ---------------------------------------------------------------------------- batching


def _batch(shape, seed=3):
    rng = np.random.default_rng(seed)
    n = int(np.prod(shape))
    out = workspace_poses(ROBOT, rng, n)
    pose = out.reshape(shape + (3,))
    vel = (rng.uniform(-1, 1, (n, 3)) * [0.2, 0.2, 0.5]).reshape(shape + (3,))
    torque = rng.uniform(-10, 10, shape + (4,))
    return pose, vel, torque


PUBLIC = {
    "platform_points": lambda y, v, u: ROBOT.platform_points(y),
    "inverse_kinematics.theta": lambda y, v, u: ROBOT.inverse_kinematics(y)[0],
    "inverse_kinematics.elbows": lambda y, v, u: ROBOT.inverse_kinematics(y)[1],
    "actuator_jacobian": lambda y, v, u: ROBOT.actuator_jacobian(y),
    "forward_kinematics": lambda y, v, u: ROBOT.forward_kinematics(
        ROBOT.inverse_kinematics(y)[0]
    ),
    "singularity_measure": lambda y, v, u: ROBOT.singularity_measure(y),
    "in_workspace": lambda y, v, u: ROBOT.in_workspace(y + [0.05, 0.0, 0.0]),
    "mass_matrix": lambda y, v, u: ROBOT.mass_matrix(y),
    "velocity_product": lambda y, v, u: ROBOT.velocity_product(y, v),
    "friction_matrix": lambda y, v, u: ROBOT.friction_matrix(y),
    "kinetic_energy": lambda y, v, u: ROBOT.kinetic_energy(y, v),
    "f": lambda y, v, u: ROBOT.f(y, v),
    "g": lambda y, v, u: ROBOT.g(y),
    "acceleration": lambda y, v, u: ROBOT.acceleration(y, v, u),
    "drift_and_input.f": lambda y, v, u: ROBOT.drift_and_input(y, np.stack([v, -2 * v], -2))[0],
    "drift_and_input.g": lambda y, v, u: ROBOT.drift_and_input(y, np.stack([v, -2 * v], -2))[1],
    "step": lambda y, v, u: ROBOT.step(np.concatenate([y, v], -1), u, 0.01),
}


@pytest.mark.parametrize("shape", [(5,), (2, 3)])
@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_batched_equals_looped(name, shape):
    fun = PUBLIC[name]
    pose, vel, torque = _batch(shape)
    batched = np.asarray(fun(pose, vel, torque))
    looped = np.array(
        [fun(pose[i], vel[i], torque[i]) for i in np.ndindex(shape)]
    ).reshape(batched.shape)
    assert batched.shape[: len(shape)] == shape
    np.testing.assert_allclose(batched, looped, rtol=1e-12, atol=1e-13)


ORACLE_PUBLIC = {
    "mass_matrix": (ROBOT.mass_matrix, ORACLE.mass_matrix, 1),
    "velocity_product": (ROBOT.velocity_product, ORACLE.velocity_product, 2),
    "f": (ROBOT.f, ORACLE.f, 2),
    "g": (ROBOT.g, ORACLE.g, 1),
    "acceleration": (ROBOT.acceleration, ORACLE.acceleration, 3),
}


@pytest.mark.parametrize("name", sorted(ORACLE_PUBLIC))
def test_batched_kernel_equals_looped_oracle(name):
    kernel, oracle, nargs = ORACLE_PUBLIC[name]
    args = _batch((2, 3), seed=5)[:nargs]
    batched = kernel(*args)
    looped = np.array([oracle(*(a[i] for a in args)) for i in np.ndindex((2, 3))])
    np.testing.assert_allclose(batched, looped.reshape(batched.shape), rtol=1e-11, atol=1e-13)


def test_lanes_compute_each_state_as_it_computes_alone():
    # The batch kernels integrate LANES states per pass in SIMD lanes: a state's numbers (bit
    # for bit) and status must not depend on its neighbours or on its place in a block, also
    # next to states that fail (out of reach, or jumping out within the period).
    from pkm_env import kernels_machine as kernels

    rng = np.random.default_rng(4)
    n = 2 * kernels.LANES + 7
    states = np.zeros((n, 6))
    wide = np.where(rng.random(n) < 0.3, 0.45, 0.08)
    states[:, :2] = rng.uniform(-1, 1, (n, 2)) * wide[:, None]
    states[:, 2] = rng.uniform(-1, 1, n) * wide * 6
    states[:, 3:] = rng.normal(0.0, 2.0, (n, 3))
    torques = rng.normal(0.0, 3.0, (n, 4))
    consts = ROBOT.kernel_constants
    out = np.zeros((n, 6))
    status = np.zeros(n, dtype=np.int64)
    kernels.rk4_batch(consts, states, torques, 0.02, 2, out, status)
    assert 0 < np.count_nonzero(status) < n
    for i in range(n):
        alone = np.zeros(6)
        assert kernels.rk4_into(consts, states[i], torques[i], 0.02, 2, alone) == status[i]
        if status[i] == kernels.OK:
            np.testing.assert_array_equal(out[i], alone)
        one = np.zeros((1, 3))
        row = kernels.acceleration_batch(consts, states[i : i + 1], torques[i : i + 1], one)
        many = np.zeros((n - i, 3))
        first = kernels.acceleration_batch(consts, states[i:], torques[i:], many)
        assert (row == 0) == (first == 0)
        if row < 0:
            np.testing.assert_array_equal(many[0], one[0])


def test_in_workspace_batch_mixes_true_and_false():
    poses_ = np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [0.0, 0.0, 0.6], [0.14, 0.0, 0.0]])
    np.testing.assert_array_equal(ROBOT.in_workspace(poses_), [True, False, False, True])


# ---------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"proximal_length": 0.0}, "proximal_length"),
        ({"distal_length": -0.35}, "distal_length"),
        ({"frame_half_size": -1.0}, "frame_half_size"),
        ({"platform_mass": 0.0}, "platform_mass"),
        ({"proximal_mass": -1.0}, "proximal_mass"),
        ({"distal_mass": 0.0}, "distal_mass"),
        ({"platform_inertia": 0.0}, "platform_inertia"),
        ({"distal_inertia": -1e-3}, "distal_inertia"),
        ({"rotor_inertia": -1e-3}, "rotor_inertia"),
        ({"drive_friction": -0.1}, "drive_friction"),
        ({"gear_ratio": 0.0}, "gear_ratio"),
        ({"torque_limit": np.nan}, "torque_limit"),
        ({"proximal_mass": np.inf}, "proximal_mass"),
        ({"platform_half_size": 0.6}, "platform_half_size"),
        ({"platform_half_size": 0.5}, "platform_half_size"),
        ({"distal_length": 0.01}, "distal_length"),
        ({"proximal_length": 2.0}, "proximal_length"),
        ({"elbow_branch": (1, 1, 1)}, "elbow_branch"),
        ({"elbow_branch": (1, 0, 1, 1)}, "elbow_branch"),
        ({"elbow_branch": (1, 2, 1, 1)}, "elbow_branch"),
        ({"singularity_threshold": 1.0}, "singularity_threshold"),
    ],
)
def test_invalid_parameters_name_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        RobotParams(**changes)
    with pytest.raises(ValueError, match=field):
        P.replace(**changes)


def test_scaled_masses_rejects_bad_factor():
    for factor in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="factor"):
            P.scaled_masses(factor)


def test_params_are_frozen():
    with pytest.raises(AttributeError):
        P.proximal_length = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "pose", [[0.6, 0.0, 0.0], [0.0, -0.6, 0.0], [0.3, 0.3, 0.0], [0.0, 0.0, 3.0]]
)
def test_unreachable_pose_raises_but_is_outside_workspace(pose):
    assert issubclass(UnassemblableError, ValueError)
    for fun in (
        ROBOT.inverse_kinematics, ROBOT.actuator_jacobian, ROBOT.mass_matrix, ROBOT.g,
        ROBOT.singularity_measure,
    ):
        with pytest.raises(UnassemblableError):
            fun(pose)
    with pytest.raises(UnassemblableError):
        ROBOT.f(pose, np.zeros(3))
    assert not ROBOT.in_workspace(pose)
    assert ROBOT.in_workspace(np.array([pose, [0.0, 0.0, 0.0]])).tolist() == [False, True]


@pytest.mark.parametrize("bad", [[np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [0.0, 0.0]])
def test_non_finite_or_misshapen_pose_raises(bad):
    for fun in (
        ROBOT.inverse_kinematics, ROBOT.mass_matrix, ROBOT.in_workspace, ROBOT.g,
        ROBOT.platform_points,
    ):
        with pytest.raises(ValueError, match="pose"):
            fun(bad)
    with pytest.raises(ValueError, match="vel"):
        ROBOT.f(np.zeros(3), bad)
    with pytest.raises(ValueError, match="torque"):
        ROBOT.acceleration(np.zeros(3), np.zeros(3), [np.nan, 0.0, 0.0, 0.0])


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-7, 7)).map(np.array))
def test_in_workspace_never_raises_for_finite_poses(pose):
    inside = ROBOT.in_workspace(pose)
    assert inside.dtype == bool
    assert ROBOT.in_workspace(np.stack([pose, pose])).tolist() == [bool(inside)] * 2
    if inside:
        assert np.all(np.isfinite(ROBOT.mass_matrix(pose)))
        assert ROBOT.singularity_measure(pose).min() >= P.singularity_threshold


def test_pose_with_a_platform_joint_on_a_drive_axis_is_not_in_workspace():
    # Platform joint 0 exactly on drive axis 0: finite, unassemblable (distance 0).
    corner = ROBOT.base_points[0] - ROBOT.platform_points(np.zeros(3))[0]
    pose = np.array([corner[0], corner[1], 0.0])
    assert np.all(ROBOT.platform_points(pose)[0] == ROBOT.base_points[0])
    with np.errstate(invalid="ignore", divide="ignore"):
        assert not ROBOT.in_workspace(pose[None])[0]
        assert not ROBOT.in_workspace(pose)  # "never raises for finite poses"
        with pytest.raises(UnassemblableError):
            ROBOT.step(np.concatenate([pose, np.zeros(3)]), np.zeros(4), 0.01)
