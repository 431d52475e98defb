"""The tracking task, compiled: the packed-array layout and the step, reset and observe kernels.

One period of the noisy machine (paper eq. 7-8) for any number of copies, shared by the single
and the vector environment through :class:`pkm_env.task.TrackingTask`, which owns the packed
arrays.  ``packed`` is the read-only float64 task vector (sample period, costs, noise bounds,
limits; layout ``P_*``), not the machine's parameter vector ``consts``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pkm_env.kernels_machine import (
    ACC_ROWS,
    HALF_WIDTH,
    INPUT_ROWS,
    LANES,
    LOAD,
    LOAD_ROWS,
    MAX_ROTATION,
    PLATFORM_INERTIA,
    PLATFORM_MASS,
    RK4_ROWS,
    SINGULARITY,
    TORQUE_LIMIT,
    in_workspace_one,
    min_singularity_lanes,
    rk4_lanes,
)

__all__ = [
    "RUNNING",
    "LEFT_WORKSPACE",
    "SINGULAR",
    "TRACKING_ERROR",
    "STEP_DONE",
    "EPISODE_ENDED",
    "REFERENCE_OVER",
    "task_step",
    "task_draw",
    "task_step_drawn",
    "task_reset",
    "task_observe",
    "task_report",
    "WRENCH_SINES",
    "WRENCH_NONE",
    "WRENCH_STEP",
    "WRENCH_RANDOM",
]

#: Termination codes of :func:`task_step` (index into ``pkm_env.task.TERMINATIONS`` + 1).
RUNNING = 0
LEFT_WORKSPACE = 1
SINGULAR = 2
TRACKING_ERROR = 3

#: Return values of :func:`task_step` that refuse the step (nothing is changed).
STEP_DONE = 0
EPISODE_ENDED = 1
REFERENCE_OVER = 2

# Layout of the packed task arrays (see pkm_env.task.TrackingTask).
F_STATE = 0  # fstate[:, 0:6]: true state [y, y_dot]
F_NOISE = 6  # fstate[:, 6:9]: measurement noise of the current observation
F_ACTION = 9  # fstate[:, 9:13]: previous (clipped) action
#: Sinusoids per axis of the random wrench (``wrench_profile="random"``).
WRENCH_SINES = 8
#: Columns of every task; the random wrench's follow only when it is on (a narrow fstate
#: keeps the default step's copies close together in the cache).
F_BASE_COLUMNS = 13
F_WRENCH_FREQUENCY = 13  # fstate[:, 13:37]: their frequencies (3, WRENCH_SINES) [Hz]
F_WRENCH_PHASE = F_WRENCH_FREQUENCY + 3 * WRENCH_SINES  # fstate[:, 37:61]: phases [rad]
F_COLUMNS = F_WRENCH_PHASE + 3 * WRENCH_SINES
I_T = 0  # istate[:, 0]: step index t
I_LENGTH = 1  # reference length
I_CLIPS = 2  # clipped steps this episode
I_ENDED = 3  # 1 once terminated or the reference is over, until reset
I_COLUMNS = 4
P_TS = 0  # packed[0]: sample period [s]
P_ACTION_COST = 1
P_RHO = 2  # packed[2:8]
P_R = 8  # packed[8:11]
P_MAX_ERROR = 11  # packed[11:14]
P_ERROR_SCALE = 14  # packed[14:17]
P_PAYLOAD_TIME = 17  # from this time on [s] the platform carries the payload:
P_LOADED_MASS = 18  # its mass [kg]
P_LOADED_INERTIA = 19  # and inertia [kg m^2] then
P_WRENCH_MODE = 20  # WRENCH_NONE, WRENCH_STEP or WRENCH_RANDOM
P_WRENCH_TIME = 21  # start of the step wrench [s]
P_WRENCH = 22  # packed[22:25]: wrench amplitude (force x, y [N], moment [N m])
P_COLUMNS = 25
#: Values of ``packed[P_WRENCH_MODE]``: no wrench (a zero amplitude), ``"step"``,
#: ``"random"``.
WRENCH_NONE = 0.0
WRENCH_STEP = 1.0
WRENCH_RANDOM = 2.0
O_REWARD = 0  # out[:, 0]
O_CODE = 1
O_CLIPPED = 2
O_TRUNCATED = 3
O_TORQUE = 4  # out[:, 4:8]
O_ERROR = 8  # out[:, 8:11]
O_COLUMNS = 11
# Layout of the vector environment's step report (task_report), arrays over all n copies.
R_TERMINATED = 0  # flags[0] (bool)
R_TRUNCATED = 1
R_CLIPPED = 2
R_FLAGS = 3
R_CLIPS = 0  # ints[0]: clipped steps this episode
R_STEP = 1  # step index t
R_CODE = 2  # termination code
R_INTS = 3
#: floats: consecutive C-contiguous blocks (n, width), by name and width.
R_BLOCKS = (("true_pose", 3), ("true_velocity", 3), ("tracking_error", 3), ("reference", 3),
            ("torque", 4))
R_FLOATS = 16  # floats has R_FLOATS * n entries


@njit(cache=True)
def task_observe(idx, fstate, istate, refs, preview, obs):
    """Observations (k, 3 (1 + H) + 4) float32 of the copies ``idx``: measured pose
    ``y + n``, the reference preview ``refs[n, t+1 .. t+H]`` and the previous action."""
    for j in range(idx.shape[0]):
        n = idx[j]
        t = istate[n, I_T]
        for i in range(3):
            obs[j, i] = fstate[n, F_STATE + i] + fstate[n, F_NOISE + i]
        for h in range(preview):
            for i in range(3):
                obs[j, 3 + 3 * h + i] = refs[n, t + 1 + h, i]
        base = 3 + 3 * preview
        for i in range(4):
            obs[j, base + i] = fstate[n, F_ACTION + i]


@njit(cache=True)
def task_report(idx, fstate, istate, refs, out, limit, rewards, flags, ints, floats):
    """Scatter the outputs ``out`` (k, O_COLUMNS) of the step of the copies ``idx`` (k,) into
    the vector environment's arrays over all ``n`` copies (layout ``R_*``; entries of other
    copies are left untouched): ``rewards`` (n,), ``flags`` (R_FLAGS, n) bool, ``ints``
    (R_INTS, n) int64, ``floats`` (R_FLOATS n,).  A copy at step ``limit`` (> 0) that did
    not terminate is truncated."""
    n = rewards.shape[0]
    for j in range(idx.shape[0]):
        c = idx[j]
        t = istate[c, I_T]
        code = int(out[j, O_CODE])
        rewards[c] = out[j, O_REWARD]
        flags[R_TERMINATED, c] = code != RUNNING
        flags[R_TRUNCATED, c] = out[j, O_TRUNCATED] != 0.0 or (
            limit > 0 and code == RUNNING and t >= limit)
        flags[R_CLIPPED, c] = out[j, O_CLIPPED] != 0.0
        ints[R_CLIPS, c] = istate[c, I_CLIPS]
        ints[R_STEP, c] = t
        ints[R_CODE, c] = code
        for i in range(3):
            floats[3 * c + i] = fstate[c, F_STATE + i]
            floats[3 * (n + c) + i] = fstate[c, F_STATE + 3 + i]
            floats[3 * (2 * n + c) + i] = out[j, O_ERROR + i]
            floats[3 * (3 * n + c) + i] = refs[c, t, i]
        for i in range(4):
            floats[12 * n + 4 * c + i] = out[j, O_TORQUE + i]


@njit(cache=True)
def task_reset(consts, packed, offset_bound, idx, rngs, start, fstate, istate):
    """Reset the copies ``idx`` to rest at ``start`` (3,) plus a random offset.

    Per copy ``n = idx[j]``, drawing from ``rngs[n]`` in the order of
    ``pkm_env.task.TrackingTask.reset``: the offset ``U(-1, 1)^3 * offset_bound``, then the
    measurement noise ``U(-1, 1)^3 * r``.  Returns -1, or the index ``j`` of the first copy
    whose initial pose lies outside the usable workspace (that copy and the following ones
    are left as they were, the generator of ``idx[j]`` advanced by its offset draw).
    """
    for j in range(idx.shape[0]):
        n = idx[j]
        rng = rngs[n]
        o0 = rng.uniform(-1.0, 1.0) * offset_bound[0]
        o1 = rng.uniform(-1.0, 1.0) * offset_bound[1]
        o2 = rng.uniform(-1.0, 1.0) * offset_bound[2]
        x = start[0] + o0
        y = start[1] + o1
        phi = start[2] + o2
        if not in_workspace_one(consts, x, y, phi):
            return j
        fstate[n, F_STATE] = x
        fstate[n, F_STATE + 1] = y
        fstate[n, F_STATE + 2] = phi
        for i in range(3):
            fstate[n, F_STATE + 3 + i] = 0.0
        for i in range(3):
            fstate[n, F_NOISE + i] = rng.uniform(-1.0, 1.0) * packed[P_R + i]
        for i in range(4):
            fstate[n, F_ACTION + i] = 0.0
        istate[n, I_T] = 0
        istate[n, I_CLIPS] = 0
        istate[n, I_ENDED] = 0
    return -1


@njit(cache=True)
def _refusal(idx, istate):
    """``EPISODE_ENDED`` / ``REFERENCE_OVER`` if a copy of ``idx`` cannot step, else
    ``STEP_DONE``."""
    for j in range(idx.shape[0]):
        n = idx[j]
        if istate[n, I_ENDED] != 0:
            return EPISODE_ENDED
        if istate[n, I_T] >= istate[n, I_LENGTH] - 1:
            return REFERENCE_OVER
    return STEP_DONE


@njit(cache=True)
def _draw(idx, rngs):
    """The step's noise (k, 9): 9 uniforms in [-1, 1) from ``rngs[idx[j]]`` per copy, the draw
    order of ``rng.uniform(-1, 1, 9)``."""
    noise = np.empty((idx.shape[0], 9))
    for j in range(idx.shape[0]):
        rng = rngs[idx[j]]
        for i in range(9):
            noise[j, i] = rng.uniform(-1.0, 1.0)
    return noise


@njit(cache=True)
def task_step(consts, packed, substeps, idx, rngs, actions, fstate, istate, refs, out, obs):
    """:func:`task_step_drawn` with the noise drawn from the copies' generators ``rngs`` (a
    ``numba.typed.List``): 9 uniforms in [-1, 1) from ``rngs[idx[j]]`` per copy, the draw
    order of ``rng.uniform(-1, 1, 9)``.  Refuses (returns ``EPISODE_ENDED`` or
    ``REFERENCE_OVER``, drawing and changing nothing) if a copy's episode has ended."""
    status = _refusal(idx, istate)
    if status != STEP_DONE:
        return status
    return task_step_drawn(consts, packed, substeps, idx, _draw(idx, rngs), actions, fstate,
                           istate, refs, out, obs)


@njit(cache=True)
def task_draw(idx, istate, rngs, noise):
    """The noise of :func:`task_step` into ``noise`` (k, 9), for a step split between
    threads (:func:`task_step_drawn` on parts of ``idx``); refuses as :func:`task_step`."""
    status = _refusal(idx, istate)
    if status == STEP_DONE:
        noise[:] = _draw(idx, rngs)
    return status


@njit(cache=True, nogil=True)  # nogil: threads may step disjoint sets of copies at once
def task_step_drawn(consts, packed, substeps, idx, noise, actions, fstate, istate, refs, out,
                    obs):
    """One period of the noisy machine (paper eq. 7-8) for the copies ``idx`` (k,).

    Refuses (returns ``EPISODE_ENDED`` or ``REFERENCE_OVER``, changing nothing) if a copy's
    episode has ended.  Otherwise, per copy ``n = idx[j]``: clip ``actions[j]`` (4,) to
    [-1, 1], hold the torque, the platform's mass and inertia (with the payload from
    ``packed[P_PAYLOAD_TIME]`` on) and the external wrench (:func:`_wrench`) at their values
    at the period's start over ``Ts`` (RK4 with ``substeps``), add the process noise
    ``noise[j, :6] * rho`` (``noise`` (k, 9): uniforms in [-1, 1)), set the measurement
    noise ``noise[j, 6:] * r``, advance ``t``, score the true pose against ``refs[n, t]``,
    write the per-step outputs ``out[j]`` and the observation ``obs[j]``.  A period whose
    motion reaches an unassemblable pose (at a stage of RK4 or at its end, noise included)
    keeps the state before the step and ends the episode as ``LEFT_WORKSPACE``.  Returns
    ``STEP_DONE``.  The copies are integrated :data:`~pkm_env.kernels_machine.LANES` at a
    time by the lane kernels; one copy is a block of one lane.
    """
    status = _refusal(idx, istate)
    if status != STEP_DONE:
        return status
    k = idx.shape[0]
    for start in range(0, k, LANES):
        _step_lanes(consts, packed, substeps, idx, noise, actions, fstate, istate, refs, out,
                    start, min(start + LANES, k))
    task_observe(idx, fstate, istate, refs, obs.shape[1] // 3 - 2, obs)
    return STEP_DONE


# Rows of the scratch of _step_lanes after those of rk4_lanes (whose first six are the state).
_W_TORQUE = RK4_ROWS  # INPUT_ROWS rows: the torques (4), then the load of the period:
_W_LOAD = _W_TORQUE + LOAD  # platform mass and inertia, wrench (LOAD_ROWS rows)
_W_NOISY = _W_TORQUE + INPUT_ROWS  # 6 rows: the state after the period, noise included
_W_EFFORT = _W_NOISY + 6  # sum of the squared clipped actions
_W_CLIPPED = _W_NOISY + 7  # 1 where an action was clipped
_W_BAD = _W_NOISY + 8  # nonzero where RK4 met an unassemblable pose
_W_SINE = _W_NOISY + 9  # smallest elbow sine of the noisy pose
_W_ROWS = _W_NOISY + 10


@njit(cache=True)
def _step_lanes(consts, packed, substeps, idx, noise, actions, fstate, istate, refs, out,
                start, stop):
    """:func:`task_step_drawn` (without the refusal and the observation) for the copies
    ``idx[start:stop]``, one per lane."""
    work = np.empty((_W_ROWS, stop - start))
    _load_lanes(consts, idx, actions, fstate, out, start, work)
    _platform_load(consts, packed, idx, fstate, istate, start, work)
    rk4_lanes(consts, work[_W_TORQUE : _W_TORQUE + INPUT_ROWS], packed[P_TS], substeps,
              work[:RK4_ROWS], work[_W_BAD])
    noisy = work[_W_NOISY : _W_NOISY + 6]
    for lane in range(stop - start):
        j = start + lane
        n = idx[j]
        for i in range(6):
            noisy[i, lane] = work[i, lane] + noise[j, i] * packed[P_RHO + i]
        for i in range(3):
            fstate[n, F_NOISE + i] = noise[j, 6 + i] * packed[P_R + i]
    # The new pose must be one the machine can take; if not, the state stays put.
    min_singularity_lanes(consts, noisy, work[_W_SINE], work[RK4_ROWS - ACC_ROWS : RK4_ROWS])
    for lane in range(stop - start):
        j = start + lane
        failed = work[_W_BAD, lane] != 0.0
        sine = -math.inf if failed else work[_W_SINE, lane]
        _settle(consts, packed, idx[j], work, lane, sine, fstate, istate, refs, out, j)


@njit(cache=True)
def _load_lanes(consts, idx, actions, fstate, out, start, work):
    """Clip the actions of the copies ``idx[start:]`` (one per lane of ``work``), keep them as
    the previous actions, write the torques to ``out`` and to the lanes with the states."""
    limit = consts[TORQUE_LIMIT]
    for lane in range(work.shape[1]):
        j = start + lane
        n = idx[j]
        was_clipped = False
        effort = 0.0
        for i in range(4):
            a = actions[j, i]
            ca = min(max(a, -1.0), 1.0)
            if ca != a:
                was_clipped = True
            fstate[n, F_ACTION + i] = ca
            effort += ca * ca
            u = ca * limit
            work[_W_TORQUE + i, lane] = u
            out[j, O_TORQUE + i] = u
        for i in range(6):
            work[i, lane] = fstate[n, F_STATE + i]
        work[_W_EFFORT, lane] = effort
        work[_W_CLIPPED, lane] = 1.0 if was_clipped else 0.0
        work[_W_BAD, lane] = 0.0


@njit(cache=True)
def _platform_load(consts, packed, idx, fstate, istate, start, work):
    """The load of the period of the copies ``idx[start:]`` (one per lane of ``work``): the
    platform's mass and inertia, with the payload from ``packed[P_PAYLOAD_TIME]`` on, and the
    wrench (:func:`_wrench`), both held over the period at their values at its start t Ts
    (zero-order hold, like the torque).  Without a payload or a wrench (the defaults) it
    only fills constants."""
    lanes = work.shape[1]
    ts = packed[P_TS]
    mass, inertia = consts[PLATFORM_MASS], consts[PLATFORM_INERTIA]
    loaded_mass, loaded_inertia = packed[P_LOADED_MASS], packed[P_LOADED_INERTIA]
    if loaded_mass == mass and loaded_inertia == inertia:
        for lane in range(lanes):
            work[_W_LOAD, lane] = mass
            work[_W_LOAD + 1, lane] = inertia
    else:
        for lane in range(lanes):
            loaded = istate[idx[start + lane], I_T] * ts >= packed[P_PAYLOAD_TIME]
            work[_W_LOAD, lane] = loaded_mass if loaded else mass
            work[_W_LOAD + 1, lane] = loaded_inertia if loaded else inertia
    if packed[P_WRENCH_MODE] == WRENCH_NONE:
        for i in range(2, LOAD_ROWS):
            for lane in range(lanes):
                work[_W_LOAD + i, lane] = 0.0
    else:
        for lane in range(lanes):
            n = idx[start + lane]
            _wrench(packed, fstate, n, istate[n, I_T] * ts, work[_W_LOAD + 2 : _W_LOAD + 5, lane])


@njit(cache=True)
def _wrench(packed, fstate, n, time, out):
    """The external wrench (3,) on the platform of copy ``n`` at ``time`` [s] into ``out``.

    ``"step"``: the amplitude ``packed[P_WRENCH:]`` from ``packed[P_WRENCH_TIME]`` on, zero
    before.  ``"random"``: per axis the amplitude times the mean of ``WRENCH_SINES`` sinusoids
    ``sin(2 pi f_k time + theta_k)`` whose frequencies and phases the copy drew at its reset
    (``fstate`` columns ``F_WRENCH_FREQUENCY``, ``F_WRENCH_PHASE``): band-limited, and never
    beyond the amplitude.
    """
    mode = packed[P_WRENCH_MODE]
    for i in range(3):
        out[i] = 0.0
    if mode == WRENCH_STEP:
        if time >= packed[P_WRENCH_TIME]:
            for i in range(3):
                out[i] = packed[P_WRENCH + i]
    elif mode == WRENCH_RANDOM:
        for i in range(3):
            total = 0.0
            for k in range(WRENCH_SINES):
                column = i * WRENCH_SINES + k
                total += math.sin(2.0 * math.pi * fstate[n, F_WRENCH_FREQUENCY + column] * time
                                  + fstate[n, F_WRENCH_PHASE + column])
            out[i] = packed[P_WRENCH + i] * (total / WRENCH_SINES)


@njit(cache=True, error_model="numpy")  # its divisors are validated positive: no zero check
def _settle(consts, packed, n, work, lane, sine, fstate, istate, refs, outs, j):  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """Copy ``n`` (lane ``lane`` of ``work``, row ``j`` of ``outs``) after its period: take the
    noisy state unless ``sine`` is -inf (an unassemblable pose), advance ``t``, score, and
    write the outputs ``outs[j]``."""
    out = outs[j]
    was_clipped = work[_W_CLIPPED, lane] != 0.0
    effort = work[_W_EFFORT, lane]
    state = fstate[n, F_STATE : F_STATE + 6]
    failed = sine == -math.inf
    if not failed:
        for i in range(6):
            state[i] = work[_W_NOISY + i, lane]
    t = istate[n, I_T] + 1
    istate[n, I_T] = t
    out[O_CLIPPED] = 1.0 if was_clipped else 0.0
    if was_clipped:
        istate[n, I_CLIPS] += 1
    far = False
    score = 0.0
    for i in range(3):
        e = state[i] - refs[n, t, i]
        out[O_ERROR + i] = e
        if abs(e) > packed[P_MAX_ERROR + i]:
            far = True
        q = e / packed[P_ERROR_SCALE + i]
        score += q * q
    x = state[0]
    y = state[1]
    phi = state[2]
    outside = (
        abs(x) > consts[HALF_WIDTH]
        or abs(y) > consts[HALF_WIDTH]
        or abs(phi) > consts[MAX_ROTATION]
    )
    c = RUNNING
    if failed or outside:
        c = LEFT_WORKSPACE
    elif sine < consts[SINGULARITY]:
        c = SINGULAR
    elif far:
        c = TRACKING_ERROR
    out[O_CODE] = c
    over = c == RUNNING and t >= istate[n, I_LENGTH] - 1
    out[O_TRUNCATED] = 1.0 if over else 0.0
    if c != RUNNING or over:
        istate[n, I_ENDED] = 1
    if c == RUNNING:
        out[O_REWARD] = 1.0 / (1.0 + (score + packed[P_ACTION_COST] / 4 * effort))
    else:
        out[O_REWARD] = 0.0
