"""The compiled kernels of :mod:`pkm_env`, under one name: a re-export.

The kernels live by subject in :mod:`pkm_env.kernels_machine` (parameter layout, kinematics,
dynamics, RK4, workspace checks), :mod:`pkm_env.kernels_lsu` (the linear-like decomposition
``a1`` of eq. 4, the zero-order hold of eq. 7), :mod:`pkm_env.kernels_task` (the task's packed
layout and its step, reset and observe kernels) and :mod:`pkm_env.kernels_warmup`
(:func:`warmup`).  Code inside the package imports those modules; ``from pkm_env import
kernels`` stays the public entry point.  Conventions: ``docs/kernels.md``.
"""

from __future__ import annotations

from pkm_env.kernels_lsu import (
    TINY_VELOCITY,
    decomposition_batch,
    decomposition_into,
    discretize_batch,
    discretize_into,
    discretize_one,
    zoh_into,
)
from pkm_env.kernels_machine import (
    ACC_ROWS,
    AX,
    AY,
    BRANCH,
    CX,
    CY,
    DISTAL_INERTIA,
    DISTAL_MASS,
    DRIVE_INERTIA,
    FRICTION,
    HALF_WIDTH,
    L1,
    L2,
    LANES,
    MAX_ROTATION,
    N_CONSTANTS,
    OK,
    PLATFORM_INERTIA,
    PLATFORM_MASS,
    RK4_ROWS,
    SINGULARITY,
    TORQUE_LIMIT,
    UNASSEMBLABLE,
    acceleration_batch,
    constants,
    drift_and_input_batch,
    in_workspace_batch,
    in_workspace_one,
    kinematics_batch,
    min_singularity,
    min_singularity_lanes,
    rk4_batch,
    rk4_into,
    rk4_lanes,
    terms_batch,
)
from pkm_env.kernels_task import (
    EPISODE_ENDED,
    F_ACTION,
    F_COLUMNS,
    F_NOISE,
    F_STATE,
    I_CLIPS,
    I_COLUMNS,
    I_ENDED,
    I_LENGTH,
    I_T,
    LEFT_WORKSPACE,
    O_CLIPPED,
    O_CODE,
    O_COLUMNS,
    O_ERROR,
    O_REWARD,
    O_TORQUE,
    O_TRUNCATED,
    P_ACTION_COST,
    P_COLUMNS,
    P_ERROR_SCALE,
    P_MAX_ERROR,
    P_R,
    P_RHO,
    P_TS,
    REFERENCE_OVER,
    RUNNING,
    SINGULAR,
    STEP_DONE,
    TRACKING_ERROR,
    task_observe,
    task_reset,
    task_step,
    task_step_drawn,
)
from pkm_env.kernels_warmup import (
    warmup,
)

__all__ = [
    "L1", "L2", "DRIVE_INERTIA", "DISTAL_MASS", "DISTAL_INERTIA", "FRICTION", "PLATFORM_MASS",
    "PLATFORM_INERTIA", "HALF_WIDTH", "MAX_ROTATION", "SINGULARITY", "TORQUE_LIMIT", "CX",
    "CY", "AX", "AY", "BRANCH", "N_CONSTANTS", "OK", "UNASSEMBLABLE", "constants",
    "kinematics_batch", "min_singularity", "in_workspace_one", "in_workspace_batch",
    "terms_batch", "drift_and_input_batch", "acceleration_batch", "rk4_into", "rk4_batch",
    "LANES", "ACC_ROWS", "RK4_ROWS", "rk4_lanes", "min_singularity_lanes",
    "TINY_VELOCITY", "decomposition_into", "decomposition_batch", "zoh_into",
    "discretize_into", "discretize_one", "discretize_batch", "RUNNING", "LEFT_WORKSPACE",
    "SINGULAR", "TRACKING_ERROR", "STEP_DONE", "EPISODE_ENDED", "REFERENCE_OVER", "F_STATE",
    "F_NOISE", "F_ACTION", "F_COLUMNS", "I_T", "I_LENGTH", "I_CLIPS", "I_ENDED", "I_COLUMNS",
    "P_TS", "P_ACTION_COST", "P_RHO", "P_R", "P_MAX_ERROR", "P_ERROR_SCALE", "P_COLUMNS",
    "O_REWARD", "O_CODE", "O_CLIPPED", "O_TRUNCATED", "O_TORQUE", "O_ERROR", "O_COLUMNS",
    "task_observe", "task_reset", "task_step", "task_step_drawn", "warmup",
]
