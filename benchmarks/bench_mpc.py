"""Timing of one complete MPC control step: ``python benchmarks/bench_mpc.py``.

One step = filter time and data update, model update (linear-like decomposition and exact
discretisation), square-root MPC and point selection, i.e. one ``MPCPolicy.predict`` call on
a ``PKMTrack-v1`` observation.  Prints the median (and 90th percentile) over an episode for
the selections ``center`` (point estimate), ``vertices`` and ``optimal``, both algorithms
(incremental in the default model form) and both backends (``auto``: compiled kernels of
``controllers/kernels.py``; ``numpy``: the reference path), the model update alone (the
nominal model's ``discretize`` if it has one, else ``pkm_env.lsu.discretize``; timed in a
tight loop, so "rest" = step - model update is an upper estimate of the controller's share),
and, on the same problems, the exact box selection by ``controllers.mpc.bvls`` beside
``scipy.optimize.lsq_linear(method="bvls")``.
Targets: full step at most 100 µs, goal 50 µs; the torque-constrained step at most 2x the
unconstrained one; the constrained-zonotope filter update at most 100 µs; the moving-horizon
estimator's step (``controllers.mhe``, one LP per step) at most 5 ms, beside the set
filter's in the same run (last tables).
"""

from __future__ import annotations

import argparse
import time

from experiments.threads import one_thread_default

one_thread_default()  # before numpy

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import lsq_linear  # noqa: E402

import pkm_env  # noqa: E402,F401
from controllers.mpc import bvls  # noqa: E402
from controllers.policies import MPCPolicy  # noqa: E402
from experiments import cli  # noqa: E402
from pkm_env.lsu import discretize  # noqa: E402
from pkm_env.robot import PKMRobot, RobotParams  # noqa: E402

CONFIGS = (
    ("positional", "point", None),
    ("positional", "set", "vertices"),
    ("positional", "set", "optimal"),
    ("incremental", "point", None),
    ("incremental", "set", "vertices"),
    ("incremental", "set", "optimal"),
)


def _median_us(fun, repeat: int = 20) -> float:
    times = []
    for _ in range(repeat):
        tic = time.perf_counter()
        fun()
        times.append(time.perf_counter() - tic)
    return 1e6 * float(np.median(times))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=cli.int_at_least("--steps"), default=700,
                        help="control steps per config")
    parser.add_argument("--solver-samples", type=cli.int_at_least("--solver-samples"), default=50,
                        help="steps at which the box-selection solvers are compared")
    args = parser.parse_args(argv)
    env = gym.make("PKMTrack-v1", robot_params=RobotParams(torque_limit=1e4))
    nominal = env.unwrapped.nominal_model
    robot = PKMRobot(nominal.robot_params)
    # The model update the policy runs: the nominal model's own one-state path if it has one.
    model_update = getattr(nominal, "discretize", None)
    if not callable(model_update):
        def model_update(state):
            return discretize(robot, state, nominal.Ts)
    print(f"{'algorithm':<12}{'estimate':<16}{'backend':<8}{'median µs/step':>15}{'p90':>8}"
          f"{'model upd. µs':>14}{'rest µs':>9}{'bvls µs':>10}{'lsq_linear µs':>15}")
    for algorithm, estimate, selection in CONFIGS:
        for backend in ("auto", "numpy"):
            policy = MPCPolicy.from_env(env, algorithm=algorithm, estimate=estimate,
                                        selection=selection, backend=backend)
            obs, _ = env.reset(seed=0)
            step_times, problems, centers = [], [], []
            every = max(1, args.steps // args.solver_samples)
            for k in range(args.steps):
                tic = time.perf_counter()
                action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
                step_times.append(time.perf_counter() - tic)
                if k % every == 0:
                    diag = policy.diagnostics()
                    problems.append((diag.problem, diag.lower, diag.upper))
                    centers.append(0.5 * (diag.lower + diag.upper))
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
            model = np.median([_median_us(lambda c=c: model_update(c)) for c in centers[:10]])
            rest = 1e6 * np.median(step_times) - model
            label = estimate if selection is None else f"set/{selection}"
            line = (f"{algorithm:<12}{label:<16}{backend:<8}{1e6 * np.median(step_times):>15.0f}"
                    f"{1e6 * np.percentile(step_times, 90):>8.0f}{model:>14.0f}{rest:>9.0f}")
            if selection == "optimal" and backend == "numpy":
                ours = np.median([_median_us(lambda p=p: bvls(p[0].Z, p[0].z0, p[1], p[2]))
                                  for p in problems])
                scipy_ = np.median([_median_us(lambda p=p: lsq_linear(
                    p[0].Z, p[0].z0, bounds=(p[1], p[2]), method="bvls"), repeat=5)
                    for p in problems])
                line += f"{ours:>10.0f}{scipy_:>15.0f}"
            print(line, flush=True)
    constrained_section(args.steps)
    zonotope_section(args.steps)
    mhe_section(args.steps)
    return 0


def constrained_section(steps: int) -> None:
    """The torque-constrained step (``constraints="torque"``) beside the unconstrained one
    on the heavier machine (mass_mismatch=1.2) at the default 1 N·m limit, where the limit
    binds in about half of the steps; both compiled."""
    env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
    print(f"\n{'algorithm':<12}{'constraints':<13}{'median µs':>10}{'mean µs':>9}{'p90':>7}"
          f"{'active':>8}   (mass_mismatch=1.2, torque limit 1 N·m)")
    for algorithm in ("incremental", "positional"):
        for constraints in (None, "torque"):
            policy = MPCPolicy.from_env(env, algorithm=algorithm, constraints=constraints)
            obs, _ = env.reset(seed=0)
            times, active = [], []
            for k in range(steps):
                tic = time.perf_counter()
                action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
                times.append(time.perf_counter() - tic)
                active.append(policy.diagnostics().constraint_active)
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
            t = 1e6 * np.array(times)
            print(f"{algorithm:<12}{str(constraints):<13}{np.median(t):>10.0f}{t.mean():>9.0f}"
                  f"{np.percentile(t, 90):>7.0f}{100 * np.mean(active):>7.0f}%", flush=True)


def zonotope_section(steps: int) -> None:
    """One update (time and data) of the constrained-zonotope filter, the set of
    ``MPCPolicy(filter="zonotope")``, on the data of a reference-MPC episode on every track's
    machine; the model of each step is the LSU model at the filter's point estimate, as in the
    policy (timed apart)."""
    from controllers.model_error import model_error_bound
    from controllers.policies import prior_box
    from controllers.zonotope import ConstrainedZonotopeFilter

    print(f"\n{'machine':<22}{'median µs':>10}{'mean µs':>9}{'p90':>7}{'generators':>12}"
          f"   (ConstrainedZonotopeFilter.update, default budget)")
    for label, kwargs in (("nominal", {}), ("mass_mismatch=1.2", {"mass_mismatch": 1.2})):
        env = gym.make("PKMTrack-v1", **kwargs)
        model = env.unwrapped.nominal_model
        policy = MPCPolicy.from_env(env)
        obs, _ = env.reset(seed=0)
        y, _, _ = model.split(obs)
        lower, upper = prior_box(y, model.r, policy.velocity_bound)
        zf = ConstrainedZonotopeFilter(model.rho, model.r, lower, upper,
                                       model_error_bound(model), velocity_recovery=1 / model.Ts)
        times, sizes = [], []
        for k in range(steps):
            action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
            A, B = model.discretize(zf.center)
            obs, _, terminated, truncated, _ = env.step(action)
            y, _, prev = model.split(obs)
            tic = time.perf_counter()
            zf.update(A, B, prev * model.torque_limit, y)
            times.append(time.perf_counter() - tic)
            sizes.append(zf.n_generators)
            if terminated or truncated:
                break
        t = 1e6 * np.array(times)
        print(f"{label:<22}{np.median(t):>10.1f}{t.mean():>9.1f}{np.percentile(t, 90):>7.0f}"
              f"{np.mean(sizes):>12.1f}", flush=True)


def mhe_section(steps: int, windows=(100, 200, 300, 450)) -> None:
    """The whole control step (``predict``) of the incremental MPC fed the set filter and
    fed the moving-horizon estimator (:mod:`controllers.mhe`) of each window length, on one
    ``paper`` episode."""
    from controllers.mhe import DEFAULT_WINDOW, MovingHorizonEstimator

    env = gym.make("PKMTrack-v1")
    model = env.unwrapped.nominal_model
    print(f"\n{'estimator':<22}{'median µs':>10}{'mean µs':>9}{'p90':>7}"
          f"   (incremental MPC, paper, seed 0)")
    for window in (None, *windows):
        estimator = None if window is None else MovingHorizonEstimator(model, window)
        policy = MPCPolicy.from_env(env, estimator=estimator)
        obs, _ = env.reset(seed=0)
        times = []
        for k in range(steps):
            tic = time.perf_counter()
            action, _ = policy.predict(obs, episode_start=np.array([k == 0]))
            times.append(time.perf_counter() - tic)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        t = 1e6 * np.array(times)
        label = "set" if window is None else f"mhe W={window}" + (
            " (default)" if window == DEFAULT_WINDOW else "")
        print(f"{label:<22}{np.median(t):>10.0f}{t.mean():>9.0f}{np.percentile(t, 90):>7.0f}",
              flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
