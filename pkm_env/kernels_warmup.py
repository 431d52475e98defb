"""JIT hygiene: compile (or load from numba's on-disk cache) every kernel of :mod:`pkm_env`.

A module of its own because it drives :class:`pkm_env.task.TrackingTask`, which imports the
kernels: kept beside them, it would close an import cycle.
"""

from __future__ import annotations

import numpy as np
from numba import typed

from pkm_env.kernels_lsu import decomposition_batch, discretize_batch, discretize_one
from pkm_env.kernels_machine import (
    acceleration_batch,
    constants,
    drift_and_input_batch,
    in_workspace_batch,
    kinematics_batch,
    rk4_batch,
    terms_batch,
)
from pkm_env.kernels_task import R_FLAGS, R_FLOATS, R_INTS, task_draw, task_report
from pkm_env.params import RobotParams
from pkm_env.task import TaskConfig, TrackingTask

__all__ = ["warmup"]


def warmup(with_vector: bool = True) -> None:
    """Compile (or load from the on-disk cache) every kernel with the package's signatures.

    Call once in a parent process before forking workers, so that they do not each compile
    or load.  ``with_vector=False`` skips what only the vector environment uses (its
    ``numba.typed.List`` of generators compiles numba's list code, ~1.4 s, uncached).
    """
    consts = constants(RobotParams())
    state = np.zeros((1, 6))
    torque = np.zeros((1, 4))
    rk4_batch(consts, state, torque, 0.01, 1, np.empty((1, 6)), np.empty(1, np.int64))
    discretize_batch(consts, state, 0.01, np.empty((1, 6, 6)), np.empty((1, 6, 4)))
    discretize_one(consts, state[0], 0.01)
    decomposition_batch(consts, state[:, :3], state[:, 3:], np.empty((1, 3, 3)),
                        np.empty((1, 3, 4)))
    in_workspace_batch(consts, state[:, :3], np.empty(1, np.bool_))
    kinematics_batch(consts, state[:, :3], np.empty((1, 4)), np.empty((1, 4, 2)),
                     np.empty((1, 4, 2)), np.empty((1, 4, 3)), np.empty((1, 4)), np.empty(1))
    drift_and_input_batch(consts, state[:, :3], np.zeros((1, 1, 3)), np.empty((1, 1, 3)),
                          np.empty((1, 3, 4)))
    terms_batch(consts, state[:, :3], np.zeros((1, 1, 3)), 0.0, np.empty((1, 6)),
                np.empty((1, 4, 3)), np.empty((1, 1, 3)))
    acceleration_batch(consts, state, torque, np.empty((1, 3)))
    task = TrackingTask(TaskConfig(), 1)
    rng = np.random.default_rng(0)
    task.reset(0, rng, None)
    task.step(np.zeros((1, 4)), [rng], np.zeros(1, dtype=np.int64))
    if with_vector:
        rngs = typed.List([rng])
        first = np.zeros(1, dtype=np.int64)
        task.step(np.zeros((1, 4)), rngs, first)
        task_report(first, task._fstate, task._istate, task.refs, task.last, 0, np.zeros(1),
                    np.zeros((R_FLAGS, 1), dtype=np.bool_), np.zeros((R_INTS, 1), np.int64),
                    np.zeros(R_FLOATS))
        task_draw(first, task._istate, rngs, np.empty((1, 9)))
        task.autoreset(first, [rng], rngs)
    task.observe()
