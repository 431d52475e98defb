"""Run one policy for one episode and measure it: the one rollout of Table 1, the figures,
training evaluations and the leaderboard; its metrics; and the privileged containment
measurement (the filter's box against the true state at every step)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from pkm_env.params import POSE_DIM

__all__ = ["EpisodeRecord", "run_episode", "episode_metrics", "phase_metrics", "progress_bar",
           "SETTLING_STEPS", "SETTLING_BAND", "PHASE_FIELDS", "error_norm", "TrueStateRecorder",
           "containment_episode", "containment_fractions"]

#: Steps of the *transient* (0.5 s at Ts = 10 ms): the tracking phase is every later step.
#: The env starts at rest up to ±2 mm, ±2 mm, ±5 mrad off the reference and one period at
#: the torque limit moves the platform ~0.2 mm, so the initial offset dominates the first
#: steps of every policy.  Measured on the board's seeds (``python -m experiments.error_time``,
#: ``docs/leaderboard.md``): the oracle reaches its floor by step 12, the median error of the
#: reference MPC, residual RL and Exp. 1 is within 1.5x of its later level from step 7-15 on
#: every track; 50 steps leave a margin of three.
SETTLING_STEPS = 50
#: The settling band on the scaled true error norm ``sqrt(mean_i (e_i / error_scale_i)^2)``
#: (0.1 ≈ 0.5 mm, 0.5 mm, 1 mrad at the default scale).  A policy has *settled* at the first
#: step after which its error norm never leaves the band again.  Chosen from the board's
#: seeds (``docs/leaderboard.md``, "The tracking phase"; ``python -m experiments.error_time``
#: tabulates the alternatives): 0.1 is ~10x the reference MPC's tracking-phase level on
#: ``paper`` and below a typical initial offset; a tighter band (0.05) is left again by
#: every estimate-fed MPC late in most ``heldout`` episodes, so its "settling" measures rare
#: excursions, not the transient; a wider one (0.2) is met by the initial offset of many
#: episodes.  At 0.1 the oracle settles in 2 steps, the reference in 5-6 on ``paper`` and
#: ``heldout``, while an entry that drifts out later (the positional MPC on ``heldout``, the
#: filters fed the wrong masses on ``mismatch``) settles only near the end.
SETTLING_BAND = 0.1
#: The per-episode fields :func:`phase_metrics` returns.
PHASE_FIELDS = ("rmse_tracking", "rmse_transient", "settling_step")


@dataclass
class EpisodeRecord:
    """Time series of one episode, ``T`` steps (t = 1 … T after the initial observation)."""

    measured_error: np.ndarray  # (T, 3) measured pose minus reference, y_t - w_t (eq. 40)
    true_error: np.ndarray  # (T, 3) true pose minus reference (privileged info)
    torque: np.ndarray  # (T, 4) applied drive torques [N·m]
    action: np.ndarray  # (T, 4) applied (clipped) normalised actions
    reward: np.ndarray  # (T,)
    compute: np.ndarray  # (T,) wall time of each predict call [s]
    cost: np.ndarray  # (T,) MPC cost J_t, NaN for policies without one
    termination: str  # "" if the episode ran to the end of the reference
    inconsistencies: int  # set-filter empty intersections (0 for other policies)
    #: Steps of a complete episode (a ``TimeLimit``'s, else the env's ``episode_steps``), 0
    #: if unknown.
    steps: int = 0
    #: The env's ``max_tracking_error`` (3,) [m, m, rad]: the largest error a step of an
    #: episode that did not fail can have; what :func:`phase_metrics` counts after a failure.
    failure_error: np.ndarray | None = None
    #: The env's ``error_scale`` (3,) [m, m, rad] (the reward's and the board's scale).
    error_scale: np.ndarray | None = None


def _true_state(info: dict) -> np.ndarray:
    """The simulator's state (6,) from an ``info`` of ``reset`` or ``step``."""
    return np.concatenate([info["true_pose"], info["true_velocity"]]).astype(float)


def _episode_constants(env) -> dict:
    """``steps``, ``failure_error`` and ``error_scale`` of an :class:`EpisodeRecord` from a
    (possibly wrapped) ``PKMTrack`` environment; what an unknown env lacks stays unset."""
    base = getattr(env, "unwrapped", env)
    spec = getattr(env, "spec", None)  # a TimeLimit's limit, else the env's own length
    steps = getattr(spec, "max_episode_steps", None) if spec is not None else None
    if not isinstance(steps, int):
        steps = getattr(base, "episode_steps", None)
    out: dict = {"steps": int(steps) if isinstance(steps, int) else 0}
    for field, attribute in (("failure_error", "max_tracking_error"),
                             ("error_scale", "error_scale")):
        value = getattr(base, attribute, None)
        out[field] = None if value is None else np.array(value, dtype=float)
    return out


def run_episode(env, policy, seed: int, options: dict | None = None,
                callback: Callable[[int, object], None] | None = None, *,
                true_state: bool = False) -> EpisodeRecord:
    """Roll out ``policy`` (anything with stable-baselines3's ``predict``) on ``env``.

    ``callback(step, diagnostics)``, if given, is called after each ``predict`` and before
    the ``env.step`` that applies it (``step`` = 0, 1, …; ``diagnostics`` is the policy's
    ``diagnostics()`` — e.g. :class:`controllers.mpc.MPCStep` — or None for policies without
    one).  The figures use it to look at the MPC's cost over the set estimate.

    ``true_state=True`` is the evaluation side's privilege for an *oracle*
    (:class:`controllers.oracle.OracleMPCPolicy`, the leaderboard's ``oracle`` family, and
    nothing else): before each ``predict`` the loop hands the simulator's state from the
    ``info`` of ``reset``/``step`` to ``policy.set_true_state(x)``.  The policy never sees
    ``info`` otherwise, and the leaderboard sets this flag for the registry's ``oracle``
    entries only (never for an agent or a user's ``--policy``).
    """
    if true_state and not callable(getattr(policy, "set_true_state", None)):
        raise ValueError(f"true_state=True needs a policy with set_true_state (an oracle), "
                         f"got {type(policy).__name__}")
    obs, info = env.reset(seed=seed, options=options)
    rows: dict[str, list] = {k: [] for k in ("meas", "true", "torque", "action", "reward",
                                             "compute", "cost")}
    diagnostics = getattr(policy, "diagnostics", None)
    start = True
    termination = ""
    while True:
        if true_state:
            policy.set_true_state(_true_state(info))
        tic = time.perf_counter()
        action, _ = policy.predict(obs, state=None, episode_start=np.array([start]),
                                   deterministic=True)
        rows["compute"].append(time.perf_counter() - tic)
        start = False
        diag = diagnostics() if callable(diagnostics) else None
        rows["cost"].append(np.nan if diag is None else diag.cost)
        if callback is not None:
            callback(len(rows["reward"]), diag)
        obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
        rows["meas"].append(np.asarray(obs[:3], dtype=float) - info["reference"])
        rows["true"].append(info["tracking_error"])
        rows["torque"].append(info["torque"])
        rows["action"].append(np.clip(action, -1, 1))
        rows["reward"].append(reward)
        if terminated or truncated:
            termination = info.get("termination", "") if terminated else ""
            break
    diag = diagnostics() if callable(diagnostics) else None
    return EpisodeRecord(
        measured_error=np.array(rows["meas"]),
        true_error=np.array(rows["true"]),
        torque=np.array(rows["torque"]),
        action=np.array(rows["action"], dtype=float),
        reward=np.array(rows["reward"]),
        compute=np.array(rows["compute"]),
        cost=np.array(rows["cost"], dtype=float),
        termination=termination,
        inconsistencies=int(getattr(diag, "inconsistencies", 0)) if diag is not None else 0,
        **_episode_constants(env),
    )


def episode_metrics(rec: EpisodeRecord) -> dict:
    """Scalar metrics of one episode (SI units; RMSE by eq. 40)."""
    torque = rec.torque
    steps = np.diff(np.vstack([np.zeros((1, torque.shape[1])), torque]), axis=0)
    return {
        "rmse_measured": np.sqrt(np.mean(rec.measured_error**2, axis=0)).tolist(),
        "rmse_true": np.sqrt(np.mean(rec.true_error**2, axis=0)).tolist(),
        "max_abs_u": float(np.max(np.abs(torque))),
        "tv_u": float(np.sum(np.abs(steps))),
        "saturation": float(np.mean(np.any(np.abs(rec.action) >= 1.0 - 1e-9, axis=1))),
        "return": float(np.sum(rec.reward)),
        "length": int(len(rec.reward)),
        "failed": bool(rec.termination != ""),
        "termination": rec.termination,
        "mean_cost": float(np.nanmean(rec.cost)) if np.any(np.isfinite(rec.cost)) else None,
        "median_compute": float(np.median(rec.compute)),
        "inconsistencies": rec.inconsistencies,
    }


def error_norm(error, error_scale) -> np.ndarray:
    """(T,) the scaled error norm ``sqrt(mean_i (e_i / s_i)^2)`` of errors (T, 3) [m, m,
    rad] with the per-axis scale ``s`` (3,): the per-step quantity the settling band and
    ``experiments.error_time`` use."""
    scaled = np.asarray(error, dtype=float).reshape(-1, 3) / np.asarray(error_scale, float)
    return np.sqrt(np.mean(scaled**2, axis=1))


def _phase_rmse(error: np.ndarray, length: int, fill: np.ndarray) -> list[float]:
    """Per-axis RMSE over ``length`` steps of which ``error`` (k, 3) ran; the steps a failed
    episode did not run count as ``fill`` (3,)."""
    missing = length - len(error)
    total = np.sum(error**2, axis=0) + missing * fill**2
    return np.sqrt(total / length).tolist()


def phase_metrics(rec: EpisodeRecord, settling_steps: int = SETTLING_STEPS,
                  band=SETTLING_BAND) -> dict:
    """The episode split at ``settling_steps``: the true RMSE of the transient (steps 1 …
    ``settling_steps``) and of the tracking phase (every later step of a complete episode),
    per axis [m, m, rad], and the settling step.

    A failed (terminated) episode counts every step it did not run as an error of
    ``rec.failure_error`` on every axis — the env's ``max_tracking_error``, the largest error
    a step of an episode that goes on can have — so a failure never scores better than
    finishing from the same state could: finishing adds at most that error per step.  An
    episode that fails within the transient has the tracking-phase RMSE ``failure_error``.

    ``settling_step`` is the first step ``k`` (0 = already at the start) after which the
    scaled error norm ``sqrt(mean_i (e_i / error_scale_i)^2)`` stays within ``band`` to the
    end of the episode; None (JSON null) for an episode that failed or is outside the band at
    its last step.

    Needs ``rec.steps``, ``rec.failure_error`` and ``rec.error_scale`` (set by
    :func:`run_episode` from the env); raises ``ValueError`` without them.
    """
    if rec.steps <= settling_steps or rec.failure_error is None or rec.error_scale is None:
        raise ValueError(f"phase_metrics needs the episode's steps (> settling_steps="
                         f"{settling_steps}), failure_error and error_scale; got steps="
                         f"{rec.steps}, failure_error={rec.failure_error}, error_scale="
                         f"{rec.error_scale}")
    err = np.asarray(rec.true_error, dtype=float)
    fill = np.asarray(rec.failure_error, dtype=float)
    failed = rec.termination != ""
    outside = np.flatnonzero(error_norm(err, rec.error_scale) > band)
    last = int(outside[-1]) + 1 if len(outside) else 0
    settled = None if failed or last == len(err) else last
    return {
        "rmse_transient": _phase_rmse(err[:settling_steps], settling_steps, fill),
        "rmse_tracking": _phase_rmse(err[settling_steps:], rec.steps - settling_steps, fill),
        "settling_step": settled,
    }


def progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar on stderr, or a silent stand-in when disabled or tqdm is missing."""
    if enabled and total:
        try:
            from tqdm import tqdm

            return tqdm(total=total, desc=desc, unit="run", file=sys.stderr)
        except ImportError:  # tqdm comes with the rl extra
            pass

    class _Silent:
        def update(self, _n=1):
            pass

        def close(self):
            pass

    return _Silent()


# ----------------------------------------------------------------------------- containment
# Privileged evaluation (the policy never sees it): after every ``env.step`` the true state
# ``x_t = (info["true_pose"], info["true_velocity"])`` is compared with the box
# ``[lower, upper]`` the policy's filter reports for that step (``policy.diagnostics(0)``
# after ``predict`` on the observation of ``x_t``).
class TrueStateRecorder(gym.Wrapper):
    """Records the true state ``(info["true_pose"], info["true_velocity"])`` after each step."""

    def __init__(self, env) -> None:
        super().__init__(env)
        self.states: list[np.ndarray] = []

    def reset(self, **kwargs):
        self.states = []
        return self.env.reset(**kwargs)

    def step(self, action):
        out = self.env.step(action)
        info = out[-1]
        self.states.append(np.concatenate([info["true_pose"], info["true_velocity"]]))
        return out


def containment_episode(env, policy, seed: int, options: dict | None = None) -> dict:
    """Run one episode (``experiments.evaluation.run_episode``) and compare the policy's box
    with the true state at every step.

    ``policy`` must have ``predict`` and ``diagnostics(row)`` returning an object with
    ``lower`` and ``upper`` (6,) (``MPCPolicy``).  The box the policy reports after ``predict``
    on the observation of ``x_t`` is compared with ``x_t`` for ``t = 1 … T-1`` (the prior box
    of ``t = 0`` is not a filter output; after the last step nothing is predicted).  Returns
    ``record`` (the ``EpisodeRecord``), ``inside (T-1, 6)`` bool, ``excess (T-1, 6)``
    (distance outside the box, 0 inside), ``half_width (T-1, 6)``, ``true_error (T, 3)`` and
    ``termination``.
    """
    recorder = TrueStateRecorder(env)
    boxes = []  # the box reported after each predict (copies: the filter updates in place)
    in_set = []  # exact membership of the state in the filter's set, tested at the step

    def record_box(step, diag):
        boxes.append((np.array(diag.lower, dtype=float), np.array(diag.upper, dtype=float)))
        contains = getattr(diag, "contains", None)
        if contains is not None:
            # The recorder holds the state this observation measured (none yet at t = 0,
            # whose prior set is not a filter output and is dropped below).
            in_set.append(bool(contains(np.asarray(recorder.states[-1], dtype=float)))
                          if recorder.states else True)

    record = run_episode(recorder, policy, seed=seed, options=options, callback=record_box)
    states = np.array(recorder.states[:-1])
    lower = np.array([b[0] for b in boxes[1:]])
    upper = np.array([b[1] for b in boxes[1:]])
    return {
        "record": record,
        "in_set": np.array(in_set[1:], dtype=bool) if in_set else None,
        "inside": (states >= lower) & (states <= upper),
        "excess": np.maximum(lower - states, 0.0) + np.maximum(states - upper, 0.0),
        "half_width": 0.5 * (upper - lower),
        "true_error": record.true_error,
        "termination": record.termination,
    }


def containment_fractions(inside: np.ndarray) -> dict:
    """Per-axis, whole-pose and whole-state fractions of the steps in ``inside (T, 6)``."""
    inside = np.asarray(inside, dtype=bool)
    return {
        "state_per_axis": inside.mean(axis=0).tolist(),
        "pose": float(inside[:, :POSE_DIM].all(axis=1).mean()),
        "state": float(inside.all(axis=1).mean()),
    }
