"""Run one policy for one episode and measure it: the one rollout of Table 1, the figures,
training evaluations and the leaderboard."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["EpisodeRecord", "run_episode", "episode_metrics", "progress_bar"]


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


def run_episode(env, policy, seed: int, options: dict | None = None,
                callback: Callable[[int, object], None] | None = None) -> EpisodeRecord:
    """Roll out ``policy`` (anything with stable-baselines3's ``predict``) on ``env``.

    ``callback(step, diagnostics)``, if given, is called after each ``predict`` and before
    the ``env.step`` that applies it (``step`` = 0, 1, …; ``diagnostics`` is the policy's
    ``diagnostics()`` — e.g. :class:`controllers.mpc.MPCStep` — or None for policies without
    one).  The figures use it to look at the MPC's cost over the set estimate.
    """
    obs, _ = env.reset(seed=seed, options=options)
    rows: dict[str, list] = {k: [] for k in ("meas", "true", "torque", "action", "reward",
                                             "compute", "cost")}
    diagnostics = getattr(policy, "diagnostics", None)
    start = True
    termination = ""
    while True:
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


if __name__ == "__main__":
    from experiments.nocli import no_command_line

    no_command_line("experiments.evaluation")
