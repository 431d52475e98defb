"""Synthetic linear systems shared by the estimator and MPC tests."""

import numpy as np

TS = 0.01
NX, NY, NU = 6, 3, 4
C0 = np.hstack([np.eye(NY), np.zeros((NY, NX - NY))])


def double_integrator(rng, ts=TS):
    """Discretised double integrator with mild damping and a well-conditioned input matrix."""
    u_, _, vt = np.linalg.svd(rng.standard_normal((NY, NU)), full_matrices=False)
    b_inp = u_ @ np.diag(rng.uniform(0.5, 2.0, NY)) @ vt
    damping = np.diag(rng.uniform(0.5, 2.0, NY))
    A = np.block([[np.eye(NY), ts * np.eye(NY)], [np.zeros((NY, NY)), np.eye(NY) - ts * damping]])
    B = np.vstack([0.5 * ts**2 * b_inp, ts * b_inp])
    return A, B


def workspace_poses(robot, rng, n, extent=(0.1, 0.1, 0.3)):
    """``n`` poses uniform in ``±extent`` that lie in the robot's usable workspace, (n, 3)."""
    out = []
    while len(out) < n:
        pose = rng.uniform(-1, 1, 3) * np.asarray(extent)
        if robot.in_workspace(pose):
            out.append(pose)
    return np.array(out)
