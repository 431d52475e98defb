"""JIT hygiene: compile (or load from numba's on-disk cache) every kernel of
:data:`controllers.COMPILED_MODULES` — the environment's, the control step's, the constrained
QP's, the constrained zonotope's, the moving-horizon estimator's and the observer's — before
forking workers.

A module of its own because it drives the policies and the observer, which import the
kernels: kept beside them, it would close an import cycle.
"""

from __future__ import annotations

import numpy as np

from controllers import kernels
from controllers.constrained import constrained_plan
from controllers.mhe import MovingHorizonEstimator
from controllers.observer import OBSERVER_FILTERS, FilterObserver, ObserverLayout
from controllers.policies import MPCPolicy
from pkm_env.env import PKMTrackEnv
from pkm_env.kernels_warmup import warmup as _env_warmup

__all__ = ["warmup"]

#: Control steps of each warm-up policy: enough for the zonotope to exceed its generator
#: budget (order reduction) and for every kernel's signature to be met.
_STEPS = 6


def _estimators() -> None:
    """The zonotope, the moving-horizon estimator and the observers, stepped enough for every
    kernel's signature (the zonotope's order reduction and exact membership included)."""
    env = PKMTrackEnv()
    obs, _ = env.reset(seed=0)
    model = env.nominal_model
    policies = [MPCPolicy(model, filter="zonotope", estimate="set"),
                MPCPolicy(model, filter="zonotope"),
                MPCPolicy(model, estimator=MovingHorizonEstimator(model))]
    observers = [FilterObserver(model, ObserverLayout.from_env(env), name)
                 for name in OBSERVER_FILTERS]
    for step in range(_STEPS):
        for policy in policies:
            policy.predict(obs)
        for observer in observers:
            observer(obs[None], np.full(1, step == 0))
        obs, *_ = env.step(np.zeros(4, dtype=np.float32))
    diagnostics = policies[0].diagnostics()
    diagnostics.contains(diagnostics.point)


def _constrained_qp() -> None:
    nx, nu, ny, N = 6, 4, 3, 10
    B = np.zeros((nx, nu))
    B[ny:] = np.eye(ny, nu)
    for mode in (kernels.POSITIONAL, kernels.MODEL, kernels.PRINTED):
        constrained_plan(np.eye(nx), B, np.ascontiguousarray(np.eye(ny, nx)),
                         np.full((N, ny), 0.1), np.zeros(ny), np.zeros(nx), np.zeros(nu),
                         mode, np.ones(ny), np.full(nu, 1e-3), np.zeros(nx), 1e-3)


def warmup(with_vector: bool = True, progress=None) -> None:
    """Compile (or load from the on-disk cache) every kernel with the packages' signatures.

    Call once in a parent process before forking workers, so that they do not each compile
    or load (a cold zonotope update took 21.7 s after the two partial warm-ups).
    ``with_vector=False`` skips what only the vector environment uses
    (:func:`pkm_env.kernels_warmup.warmup`).  ``progress(done, total, name)``, if given, is
    called after each of the :data:`STEPS` (what a cold-cache notice reports).
    """
    steps = [("the environment", lambda: _env_warmup(with_vector)),
             ("the control step", kernels.warmup), ("the constrained QP", _constrained_qp),
             ("the estimators and observers", _estimators)]
    for done, (name, step) in enumerate(steps, 1):
        step()
        if progress is not None:
            progress(done, len(steps), name)


#: The warm-up's steps, in order (``warmup``'s ``progress`` names them).
STEPS = ("the environment", "the control step", "the constrained QP",
         "the estimators and observers")
