"""Timing of the simulator, of the LSU model build, and of the JIT.

Prints microseconds per RK4 control period (``PKMRobot.step`` at the default substeps) and per
``discretize`` call (``A_t, B_t`` at one state), for one state and per state of a batch, through
the validated Python wrappers and as direct calls of the compiled kernels
(``pkm_env.kernels_machine.rk4_into``, ``kernels_lsu.discretize_one``: what compiled callers
pay); then the JIT costs, each in a fresh interpreter: ``import pkm_env``, the cold compile of
every kernel (``pkm_env.kernels_warmup.warmup()`` with an empty numba cache) and the warm-cache
load (the same with the cache just written)::

    python benchmarks/bench_robot.py --repeat 7 [--blas-threads 1] [--no-jit]
    python benchmarks/bench_robot.py --integration-error   # RK4 against DOP853 (docs/model.md)

The kernels are single-threaded; OpenBLAS (used by the numpy parts) should run with one thread
on a shared machine, so the thread count in force is printed and can be set with
``--blas-threads``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

from experiments.threads import THREAD_VARS  # its package defaults to one thread


def _states(robot, n: int, seed: int = 0):
    """``n`` states in the workspace with representative velocities (0.3 m/s, 0.5 rad/s)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        pose = rng.uniform(-1, 1, 3) * [0.1, 0.1, 0.3]
        if robot.in_workspace(pose):
            out.append(pose)
    vel = rng.uniform(-1, 1, (n, 3)) * [0.3, 0.3, 0.5]
    return np.concatenate([np.array(out), vel], axis=-1)


def _time(fun, repeat: int, min_time: float) -> float:
    """Median seconds per call of ``fun`` over ``repeat`` rounds of at least ``min_time``."""
    fun()  # warm up
    calls = 1
    while True:
        start = time.perf_counter()
        for _ in range(calls):
            fun()
        if time.perf_counter() - start >= min_time:
            break
        calls *= 2
    rounds = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(calls):
            fun()
        rounds.append((time.perf_counter() - start) / calls)
    return statistics.median(rounds)


_JIT_SCRIPT = """
import time
start = time.perf_counter()
import pkm_env
imported = time.perf_counter()
from pkm_env.kernels_warmup import warmup
warmup()
print(imported - start, time.perf_counter() - imported)
"""


def jit_costs(runs: int = 2) -> tuple[float, list[float], list[float]]:
    """(import time, cold compile times, warm-cache load times) [s], each in a new process."""
    cold, warm, imports = [], [], []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "NUMBA_CACHE_DIR": cache}
            for into in (cold, warm):
                out = subprocess.run([sys.executable, "-c", _JIT_SCRIPT], env=env, check=True,
                                     capture_output=True, text=True).stdout.split()
                imports.append(float(out[0]))
                into.append(float(out[1]))
    return min(imports), cold, warm


def integration_error(samples: int = 40, seed: int = 0) -> None:
    """Error of one period of RK4 against DOP853 (rtol 1e-12) at representative states:
    speed 0.2 m/s, |omega| <= 0.5 rad/s, torques uniform within the torque limit."""
    import numpy as np
    from scipy.integrate import solve_ivp

    from pkm_env.robot import PKMRobot

    robot = PKMRobot()
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < samples:
        pose = np.r_[rng.uniform(-0.08, 0.08, 2), rng.uniform(-0.2, 0.2)]
        if not robot.in_workspace(pose):
            continue
        direction = rng.normal(size=2)
        state = np.r_[pose, 0.2 * direction / np.linalg.norm(direction), rng.uniform(-0.5, 0.5)]
        cases.append((state, rng.uniform(-1, 1, 4) * robot.params.torque_limit))
    print(f"{'Ts':>6} {'substeps':>8}  pose error max (median)   velocity error max (median)")
    for Ts in (0.01, 0.005):
        for substeps in (1, 2, 4):
            pose_err, vel_err = [], []
            for state, u in cases:
                exact = solve_ivp(
                    lambda _t, x, u=u: np.r_[x[3:], robot.acceleration(x[:3], x[3:], u)],
                    (0.0, Ts), state, method="DOP853", rtol=1e-12, atol=1e-14,
                ).y[:, -1]
                err = np.abs(robot.step(state, u, Ts, substeps) - exact)
                pose_err.append(err[:3].max())
                vel_err.append(err[3:].max())
            print(f"{Ts * 1e3:>4.0f}ms {substeps:>8}  {max(pose_err):.1e} "
                  f"({np.median(pose_err):.1e}) m       {max(vel_err):.1e} "
                  f"({np.median(vel_err):.1e}) m/s")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="timing rounds (median is shown)")
    parser.add_argument("--batch", type=int, default=256, help="batch size")
    parser.add_argument("--ts", type=float, default=0.01, help="control period [s]")
    parser.add_argument(
        "--min-time", type=float, default=0.05, help="shortest duration of one round [s]"
    )
    parser.add_argument(
        "--blas-threads", type=int, default=None,
        help="set OPENBLAS/OMP/MKL_NUM_THREADS before numpy loads (default: inherit)",
    )
    parser.add_argument("--no-jit", action="store_true",
                        help="skip the import / compile / cache-load measurements")
    parser.add_argument("--integration-error", action="store_true",
                        help="print the RK4 integration error table instead of timings")
    args = parser.parse_args(argv)
    if args.integration_error:
        integration_error()
        return
    if args.repeat < 1 or args.batch < 1:
        parser.error("--repeat and --batch must be positive")
    if args.blas_threads is not None:
        for name in THREAD_VARS:
            os.environ[name] = str(args.blas_threads)
    # Imported here so that --blas-threads takes effect before BLAS starts its threads.
    import numpy as np

    from pkm_env.kernels_lsu import discretize_one
    from pkm_env.kernels_machine import rk4_into
    from pkm_env.kernels_warmup import warmup
    from pkm_env.lsu import discretize
    from pkm_env.robot import PKMRobot

    warmup()
    robot = PKMRobot()
    consts = robot.kernel_constants
    out = np.empty(6)
    batch = _states(robot, args.batch)
    one = batch[0]
    torque = np.full((args.batch, 4), 0.5 * robot.params.torque_limit)
    rows = [
        ("robot.step (RK4 period)", "1 state",
         _time(lambda: robot.step(one, torque[0], args.ts), args.repeat, args.min_time), 1),
        ("robot.step (RK4 period)", f"batch {args.batch}",
         _time(lambda: robot.step(batch, torque, args.ts), args.repeat, args.min_time),
         args.batch),
        ("discretize (A_t, B_t)", "1 state",
         _time(lambda: discretize(robot, one, args.ts), args.repeat, args.min_time), 1),
        ("discretize (A_t, B_t)", f"batch {args.batch}",
         _time(lambda: discretize(robot, batch, args.ts), args.repeat, args.min_time),
         args.batch),
        ("kernels_machine.rk4_into", "1 state",
         _time(lambda: rk4_into(consts, one, torque[0], args.ts, 1, out), args.repeat,
               args.min_time), 1),
        ("kernels_lsu.discretize_one", "1 state",
         _time(lambda: discretize_one(consts, one, args.ts), args.repeat,
               args.min_time), 1),
    ]
    blas = ", ".join(f"{name}={os.environ.get(name, 'unset')}" for name in THREAD_VARS)
    print(f"Ts = {args.ts * 1e3:g} ms, median of {args.repeat} rounds, {blas}")
    print(f"{'operation':<26}{'input':<12}{'us / call':>12}{'us / state':>12}")
    for name, what, seconds, n in rows:
        print(f"{name:<26}{what:<12}{seconds * 1e6:>12.1f}{seconds * 1e6 / n:>12.2f}")
    if not args.no_jit:
        imported, cold, warm = jit_costs()
        print(f"import pkm_env: {imported:.2f} s; compile every kernel, cold cache: "
              f"{min(cold):.1f}-{max(cold):.1f} s; load them, warm cache: "
              f"{min(warm):.2f}-{max(warm):.2f} s")


if __name__ == "__main__":
    main()
