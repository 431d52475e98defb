"""Which machine reproduces Table 1?  ``python -m experiments.machine_study``.

Runs Exp. 1 (positional, point) and Exp. 3 (incremental, point) with the paper's controller
settings on variants of the default machine — every mass and inertia scaled, the platform
inertia set separately, the sample period changed — and prints the measured-RMSE ratios
ours/paper.  ``docs/model.md`` (section 7) discusses the result.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401
from controllers.mpc import MPCWeights
from controllers.policies import MPCPolicy
from experiments.evaluation import episode_metrics, run_episode
from experiments.table1 import PAPER_RMSE, UNCONSTRAINED_TORQUE
from pkm_env.robot import RobotParams

#: (mass scale of the default machine, platform inertia [kg·m²] or None, Ts [s]).
VARIANTS = (
    (1 / 3, None, 0.01),
    (1.0, None, 0.01),
    (1.0, 0.1, 0.01),
    (1.0, 0.2, 0.01),
    (5 / 3, 0.1, 0.01),
    (10 / 3, None, 0.01),
    (10.0, None, 0.01),
    (100 / 3, None, 0.01),
    (1.0, None, 0.005),
    (10 / 3, None, 0.005),
)


def ratios(scale: float, platform_inertia: float | None, Ts: float, seed: int = 0):
    params = RobotParams(torque_limit=UNCONSTRAINED_TORQUE).scaled_masses(scale)
    if platform_inertia is not None:
        params = params.replace(platform_inertia=platform_inertia)
    steps = int(round(7.0 / Ts))
    out = {}
    for name, algorithm in (("Exp.1", "positional"), ("Exp.3", "incremental")):
        env = gym.make("PKMTrack-v0", robot_params=params, Ts=Ts, max_episode_steps=steps)
        policy = MPCPolicy.from_env(env, algorithm=algorithm, weights=MPCWeights.paper())
        m = episode_metrics(run_episode(env, policy, seed=seed))
        out[name] = np.array(m["rmse_measured"]) / np.array(PAPER_RMSE[name])
        out[name + " failed"] = m["failed"]
    return params, out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print("| mass scale | platform mass [kg] | platform inertia [kg·m²] | Ts [ms] "
          "| Exp. 1 ratio x, y, φ | Exp. 3 ratio x, y, φ |")
    print("|---|---|---|---|---|---|")
    for scale, inertia, Ts in VARIANTS:
        params, out = ratios(scale, inertia, Ts, args.seed)
        cells = []
        for name in ("Exp.1", "Exp.3"):
            text = ", ".join(f"{v:.2f}" for v in out[name])
            cells.append(text + (" (failed)" if out[name + " failed"] else ""))
        print(f"| {scale:.2f} | {params.platform_mass:.2f} | {params.platform_inertia:.3g} | "
              f"{1e3 * Ts:.0f} | {cells[0]} | {cells[1]} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
