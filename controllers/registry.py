"""One registry of the built-in policies, by name (in the style of Gymnasium's and
safe-control-gym's ``register``/``make``).

    from controllers import registry

    policy = registry.make("mpc-incremental-set-point", env, seed=0)  # the reference MPC
    registry.spec("mpc-incremental-point").name   # an old name: 'mpc-incremental-set-point'
    [s.name for s in registry.entries("classical")]

Every entry is ``factory(env, seed, **kwargs) -> policy`` with stable-baselines3's
``predict`` (:class:`controllers.policies.Policy`); ``seed`` is the episode's seed (only
:class:`~controllers.baselines.RandomPolicy` draws from it), ``kwargs`` go to the policy's
constructor (e.g. ``process_scale`` of the Kalman entries).  Factories import lazily, so that
importing this module is cheap.

MPC entries are named ``mpc-<algorithm>-<filter>-<estimate or selection>`` — the name
:attr:`controllers.policies.MPCPolicy.name` gives the same configuration — e.g.
``mpc-incremental-set-point`` (the reference policy, Table 1's Exp. 3) or
``mpc-positional-set-vertices`` (Exp. 2).  The names the leaderboard used before this grammar
stay valid as aliases (:func:`aliases`): :func:`spec` and :func:`make` accept them.

This module imports nothing from ``experiments`` (layering: ``pkm_env`` ← ``controllers`` ←
``experiments``).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

from controllers.families import ORACLE, REGISTRY_IDS

__all__ = ["ORACLE", "PolicySpec", "register", "spec", "canonical_name", "make",
           "entries", "is_oracle", "names", "aliases"]

# The families (ids, labels, colours) are one table: controllers.families.

#: A registered name or alias: lower-case words joined by ``-`` (digits and ``.`` allowed).
_NAME = re.compile(r"[a-z0-9][a-z0-9.]*(-[a-z0-9.]+)*")


@dataclass(frozen=True)
class PolicySpec:
    """A registered policy: its canonical ``name``, ``factory(env, seed, **kwargs)``, one of
    :data:`controllers.families.REGISTRY_IDS`, a one-line ``description``, the older names it
    answers to, and whether the default leaderboard runs it (``board``; False: a research
    entry, run when named with ``--entries``)."""

    name: str
    factory: Callable
    family: str
    description: str
    aliases: tuple[str, ...] = ()
    board: bool = True

    def make(self, env, seed: int = 0, **kwargs):
        """The policy for ``env`` (a ``PKMTrack`` environment, possibly wrapped): see
        :func:`make`."""
        return self.factory(env, seed, **kwargs)


_SPECS: dict[str, PolicySpec] = {}  # canonical name -> spec, in registration order
_NAMES: dict[str, str] = {}  # every name and alias -> canonical name


def register(name: str, factory: Callable, *, family: str, description: str,
             aliases=(), board: bool = True) -> PolicySpec:
    """Register ``factory(env, seed, **kwargs)`` under ``name`` (and ``aliases``);
    ``board=False`` keeps it off the default leaderboard (a research entry).

    Raises ``ValueError`` if a name is malformed or already taken (as a name or an alias), if
    ``family`` is not one of :data:`~controllers.families.REGISTRY_IDS`, or if ``factory`` is
    not callable.
    """
    aliases = (aliases,) if isinstance(aliases, str) else tuple(aliases)
    for value in (name, *aliases):
        if not isinstance(value, str) or not _NAME.fullmatch(value):
            raise ValueError(f"name must be lower-case words joined by '-', got {value!r}")
        if value in _NAMES:
            raise ValueError(f"name {value!r} is already registered (as "
                             f"{'an alias of ' if _NAMES[value] != value else ''}"
                             f"{_NAMES[value]!r})")
    if len(set(aliases)) != len(aliases) or name in aliases:
        raise ValueError(f"aliases of {name!r} must be distinct from it and from each other, "
                         f"got {aliases!r}")
    if family not in REGISTRY_IDS:
        raise ValueError(f"family must be one of {', '.join(REGISTRY_IDS)}, got {family!r}")
    if not callable(factory):
        raise ValueError(f"factory must be callable, got {type(factory).__name__}")
    if not isinstance(description, str) or not description:
        raise ValueError(f"description must be a non-empty string, got {description!r}")
    if not isinstance(board, bool):
        raise ValueError(f"board must be True or False, got {board!r}")
    entry = PolicySpec(name, factory, family, description, aliases, board)
    _SPECS[name] = entry
    _NAMES.update({value: name for value in (name, *aliases)})
    return entry


def canonical_name(name: str) -> str:
    """The registered name of ``name`` (itself or the entry it is an alias of); ``ValueError``
    listing the known names if there is none."""
    try:
        return _NAMES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(_SPECS)} (and the "
                         f"aliases {', '.join(aliases())})") from None


def spec(name: str) -> PolicySpec:
    """The :class:`PolicySpec` of a registered name or alias (``ValueError`` otherwise)."""
    return _SPECS[canonical_name(name)]


def make(name: str, env, seed: int = 0, **kwargs):
    """Build the registered policy ``name`` (or an alias) for ``env``.

    Parameters
    ----------
    name : a registered name or alias (:func:`names`, :func:`aliases`).
    env : a ``PKMTrack`` environment; model-based policies read its nominal model only.
    seed : the episode's seed (the random floor's generator; the MPC's ``random:m``
        selection).
    kwargs : passed to the policy's constructor over the entry's own settings.

    Returns an object with stable-baselines3's ``predict``.
    """
    return spec(name).make(env, seed, **kwargs)


def entries(family: str | None = None) -> tuple[PolicySpec, ...]:
    """Every registered spec in registration order, or those of one ``family``."""
    if family is not None and family not in REGISTRY_IDS:
        raise ValueError(f"family must be one of {', '.join(REGISTRY_IDS)}, got {family!r}")
    return tuple(s for s in _SPECS.values() if family in (None, s.family))


def is_oracle(name: str) -> bool:
    """Whether ``name`` is a registered entry of the privileged :data:`ORACLE` family (any
    other name, registered or not, is not)."""
    try:
        return spec(name).family == ORACLE
    except ValueError:
        return False


def names() -> tuple[str, ...]:
    """The canonical names, in registration order."""
    return tuple(_SPECS)


def aliases() -> dict[str, str]:
    """Old name -> canonical name, for every alias."""
    return {alias: name for alias, name in _NAMES.items() if alias != name}


# ----------------------------------------------------------------------------- built-ins
def _mpc(weights: str | None = None, **settings) -> Callable:
    """``weights``: the name of an ``MPCWeights`` preset (built when the policy is, so that
    importing the registry stays cheap)."""
    def factory(env, seed, **kwargs):
        from controllers.mpc import MPCWeights
        from controllers.policies import MPCPolicy

        preset = {} if weights is None else {"weights": getattr(MPCWeights, weights)()}
        return MPCPolicy.from_env(env, seed=seed, **{**settings, **preset, **kwargs})

    return factory


def _baseline(cls_name: str, **settings) -> Callable:
    def factory(env, seed, **kwargs):
        from controllers import baselines

        cls = getattr(baselines, cls_name)
        # The random floor draws from the episode's seed; nothing else takes one.
        own = {"seed": seed} if cls_name == "RandomPolicy" else {}
        return cls.from_env(env, **{**settings, **own, **kwargs})

    return factory


def _oracle(true_model: bool) -> Callable:
    def factory(env, seed, **kwargs):
        from controllers.oracle import OracleMPCPolicy, true_model_of
        from controllers.policies import nominal_model_of

        model = true_model_of(env) if true_model else nominal_model_of(env)
        return OracleMPCPolicy(model, seed=seed, **kwargs)

    return factory


def _mhe(constraints: str | None) -> Callable:
    """The incremental MPC fed :class:`controllers.mhe.MovingHorizonEstimator`'s point."""
    def factory(env, seed, **kwargs):
        from controllers.mhe import MovingHorizonEstimator
        from controllers.policies import MPCPolicy, nominal_model_of

        estimator = MovingHorizonEstimator(nominal_model_of(env))
        return MPCPolicy.from_env(env, seed=seed, estimator=estimator, constraints=constraints,
                                  **kwargs)

    return factory


def _adaptive(constraints: str | None) -> Callable:
    """The incremental MPC fed :class:`controllers.adaptive.MassScaleEstimator`: the set
    filter and the MPC on the nominal model with its masses scaled by the estimate."""
    def factory(env, seed, **kwargs):
        from controllers.adaptive import MassScaleEstimator
        from controllers.policies import MPCPolicy, nominal_model_of

        estimator = MassScaleEstimator(nominal_model_of(env))
        return MPCPolicy.from_env(env, seed=seed, estimator=estimator, constraints=constraints,
                                  **kwargs)

    return factory


def _register_mpc(algorithm: str, estimator: str, estimate: str, description: str,
                  old: str | None, incremental_form: str = "model",
                  constraints: str | None = None, outlier_gate: bool = False,
                  smooth: bool = False, board: bool = True) -> None:
    """One MPC entry: ``estimate`` is ``"point"`` or a selection of the set estimate;
    ``constraints="torque"`` adds the suffix ``-constrained``, ``smooth`` (the weights of
    ``MPCWeights.smooth()``) ``-smooth``, ``outlier_gate`` ``-gated``."""
    settings = {"algorithm": algorithm, "filter": estimator}
    if estimate != "point":
        settings |= {"estimate": "set", "selection": estimate}
    if incremental_form != "model":
        settings["incremental_form"] = incremental_form
    if constraints is not None:
        settings["constraints"] = constraints
    if outlier_gate:
        settings["outlier_gate"] = True
    if smooth:
        settings["weights"] = "smooth"
    form = "-printed" if incremental_form == "printed" else ""
    limited = ("-constrained" if constraints else "") + ("-smooth" if smooth else "") + (
        "-gated" if outlier_gate else "")
    register(f"mpc-{algorithm}{form}-{estimator}-{estimate}{limited}", _mpc(**settings),
             family="mpc", description=description, aliases=() if old is None else (old,),
             board=board)


def _register_builtins() -> None:
    mpc = [
        ("positional", "set", "point", "Exp. 1: positional MPC, point estimate",
         "mpc-positional-point"),
        ("positional", "set", "vertices", "Exp. 2: positional MPC, set estimate (vertices)",
         "mpc-positional-set"),
        ("incremental", "set", "point", "Exp. 3: incremental MPC, point estimate — the "
         "reference policy (MPCPolicy's defaults)", "mpc-incremental-point"),
        ("incremental", "set", "vertices", "Exp. 4: incremental MPC, set estimate (vertices)",
         "mpc-incremental-set"),
        ("positional", "set", "optimal", "positional MPC, set estimate, optimal (BVLS) "
         "selection", "mpc-positional-optimal"),
        ("incremental", "set", "optimal", "incremental MPC, set estimate, optimal (BVLS) "
         "selection", "mpc-incremental-optimal"),
    ]
    for algorithm, filter, estimate, description, old in mpc:
        _register_mpc(algorithm, filter, estimate, description, old)
    _register_mpc("incremental", "set", "point", "Exp. 3 as printed: incremental MPC, point "
                  "estimate, y_t and the estimate difference in eq. (25)",
                  "mpc-incremental-printed-point", incremental_form="printed")
    filters = [
        ("positional", "sound", "positional MPC, sound set filter (rho + model-error bound)",
         "mpc-positional-sound"),
        ("incremental", "sound", "incremental MPC, sound set filter (rho + model-error bound)",
         "mpc-incremental-sound"),
        ("positional", "kalman", "positional MPC with a Kalman filter, Q = diag(rho²/3)",
         "mpc-kalman"),
        ("positional", "kalman-tuned", "positional MPC with a Kalman filter, Q tuned "
         "(docs/tuning.md)", "mpc-kalman-tuned"),
        ("incremental", "kalman", "incremental MPC with a Kalman filter, Q = diag(rho²/3)",
         "mpc-incremental-kalman"),
        ("incremental", "kalman-tuned", "incremental MPC with a Kalman filter, Q tuned "
         "(docs/tuning.md)", "mpc-incremental-kalman-tuned"),
    ]
    for algorithm, filter, description, old in filters:
        _register_mpc(algorithm, filter, "point", description, old)
    # Research entries (off the default board): the constrained zonotope is sound and far
    # tighter in velocity than the sound box, but its point is the paper filter's centre
    # clipped into its hull, which gave the sound box's scores to four digits on every track
    # of the 0.3 board (per episode within 0.6 %) at ~20x its time per episode, and the
    # cheapest point of the set scores 0.51 (docs/model.md, section 12).
    _register_mpc("incremental", "zonotope", "point", "incremental MPC, sound constrained-"
                  "zonotope filter (rho + model-error bound), the paper filter's centre "
                  "clipped into its hull (research: off the default board)", None,
                  board=False)
    _register_mpc("incremental", "zonotope", "optimal", "incremental MPC, sound constrained-"
                  "zonotope filter, the cheapest point of the set (BVLS; research: off the "
                  "default board)", None, board=False)
    for algorithm, what in (("incremental", "the reference"), ("positional", "Exp. 1")):
        _register_mpc(algorithm, "set", "point", f"{what} with every planned torque of the "
                      "horizon within the torque limit (exact box QP, no clip)", None,
                      constraints="torque")
    _register_mpc("incremental", "set", "point", "the constrained reference with Q_du 8x the "
                  "paper's (MPCWeights.smooth): half the torque variation under mismatch",
                  None, constraints="torque", smooth=True)
    _register_mpc("incremental", "set", "point", "the reference with its set filter's outlier "
                  "gate: the first of a run of inconsistent measurements set aside", None,
                  outlier_gate=True)
    register("oracle-mpc-incremental-constrained", _oracle(False), family=ORACLE,
             description="privileged floor: the constrained reference fed the true state "
             "instead of its filter's estimate (nominal model)")
    register("oracle-mpc-incremental-constrained-true-model", _oracle(True), family=ORACLE,
             description="privileged floor: the constrained reference fed the true state and "
             "the simulated machine's true masses")
    register("computed-torque", _baseline("ComputedTorquePolicy"), family="classical",
             description="computed-torque control + Kalman filter, Q = diag(rho²/3)")
    register("computed-torque-tuned", _baseline("ComputedTorquePolicy", process_scale="tuned"),
             family="classical", description="computed-torque control + Kalman filter, Q tuned")
    register("task-space-pd", _baseline("TaskSpacePDPolicy"), family="classical",
             description="task-space PD on filtered measurements, minimum-norm torques")
    register("zero", _baseline("ZeroPolicy"), family="floor",
             description="zero torque (floor)")
    register("random", _baseline("RandomPolicy"), family="floor",
             description="uniform random actions (floor)")
    for constraints, limited in ((None, ""), ("torque", "-constrained")):
        register(f"mpc-incremental-mhe-point{limited}", _mhe(constraints), family="mpc",
                 description=("the " + ("constrained " if constraints else "") + "reference "
                              "fed a minimax moving-horizon estimate (300 measurements, one LP"
                              " per step, controllers.mhe)"))
    for constraints, limited in ((None, ""), ("torque", "-constrained")):
        register(f"mpc-incremental-adaptive-point{limited}", _adaptive(constraints),
                 family="mpc", description=("the " + ("constrained " if constraints else "")
                                            + "reference on the nominal model with its masses"
                                            " scaled by a windowed least-squares estimate "
                                            "(offset-free, controllers.adaptive)"))


_register_builtins()
