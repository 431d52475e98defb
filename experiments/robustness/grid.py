"""The knobs of the robustness study and their default grid.

Each knob breaks one assumption of the paper's method on the *simulated* machine only (the
nominal model every policy knows stays the paper's): the masses, the friction, a payload
picked up mid-episode, an external wrench, the noise bounds, measurement outliers beyond
the bound, the speed of the reference and a measurement delay.  One more is no broken
assumption but a task setting: ``declared_delay``, a measurement delay the nominal model
declares (``PKMTrack-v1``'s ``declare_delay``), which the model-based policies compensate
(``docs/model.md`` section 17).  A level of a knob is a set
of ``PKMTrack-v1`` keyword arguments (:meth:`Knob.env_kwargs`); its nominal level is the
default task, the same episodes for every knob (run once, shared).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from controllers.families import LEARNED
from pkm_env import DEFAULT_ERROR_SCALE
from pkm_env.task import TaskConfig

#: Radius of gyration of a payload about the TCP [m]: the payload's inertia is
#: ``mass * PAYLOAD_GYRATION**2`` (the platform's own is 0.01 kg·m² for 0.9 kg: ~0.105 m).
PAYLOAD_GYRATION = 0.1
#: Moment per unit force of the external wrench [N·m / N]: the wrench acts 2 cm off the TCP.
WRENCH_ARM = 0.02
#: Size of an outlier in multiples of the measurement-noise bound ``r``.
OUTLIER_SIZE = 10.0
#: Default threshold of the tolerated ranges on the scaled tracking-phase true RMSE (the
#: board's headline): the scaled RMS of the measurement noise itself — U(-r, r) has the
#: standard deviation r / √3 per axis, and the mean over the axes of (r_i / √3) / error_scale_i
#: is 0.0962 with the defaults (0.58 mm, 0.58 mm, 0.58 mrad).  A policy inside it tracks
#: better than reading the sensor would.  0.1 before 0.3, on the whole-episode RMSE (where the
#: initial offset weighed in); the 0.3 study's cells show no gap to put it in instead: their
#: means spread evenly from 0.004 (the MHE, nominal) through 0.05-0.15 (most knobs at their
#: second level) to 9 (failures), so the threshold is a physical line, not a valley.
THRESHOLD = float(math.fsum(r / math.sqrt(3) / s for r, s in
                            zip(TaskConfig().r, DEFAULT_ERROR_SCALE, strict=True)) / 3)
#: First noise seed of the study's episodes: disjoint from training (0-999 999 offsets below
#: 900 000) and from the leaderboard (10 000-30 999).
SEED0 = 40_000


@functools.cache
def _default(argument: str) -> float:
    """The default task's level of a knob: ``TaskConfig``'s default of the argument it sets
    (the amplitude of a vector argument, the wrench)."""
    value = getattr(TaskConfig(), argument)
    return float(np.max(np.abs(value))) if np.ndim(value) else float(value)


@dataclass(frozen=True)
class Knob:
    """One broken assumption, keyed by the ``PKMTrack-v1`` argument its level sets
    (``argument``; ``declared_delay`` sets ``delay`` and declares it): its levels (the
    nominal one among them, ordered), label and unit, and how a level becomes environment
    arguments.  The nominal level is ``TaskConfig``'s default of ``argument``."""

    name: str
    label: str
    unit: str
    levels: tuple[float, ...]
    argument: str = ""

    def __post_init__(self) -> None:
        if not self.argument:
            object.__setattr__(self, "argument", self.name)

    @property
    def nominal(self) -> float:
        return _default(self.argument)

    def env_kwargs(self, level: float) -> dict:
        """The ``PKMTrack-v1`` keyword arguments of ``level``; ``{}`` at the nominal level."""
        if level == self.nominal:
            return {}
        return _KWARGS[self.name](level)


_KWARGS = {
    "mass_mismatch": lambda v: {"mass_mismatch": v},
    "friction_mismatch": lambda v: {"friction_mismatch": v},
    "payload_mass": lambda v: {"payload_mass": v, "payload_inertia": v * PAYLOAD_GYRATION**2},
    "wrench": lambda v: {"wrench": (v, v, v * WRENCH_ARM), "wrench_profile": "random"},
    "noise_scale": lambda v: {"noise_scale": v},
    "outlier_probability": lambda v: {"outlier_probability": v, "outlier_size": OUTLIER_SIZE},
    "speed": lambda v: {"speed": v},
    "delay": lambda v: {"delay": int(v)},
    "declared_delay": lambda v: {"delay": int(v), "declare_delay": True},
}

#: The default grid: every knob, by the environment argument it sets, with its levels (the
#: nominal one included).
GRID: dict[str, Knob] = {k.name: k for k in (
    Knob("mass_mismatch", "mass and inertia of the machine (× nominal)", "×",
         (0.8, 1.0, 1.2, 1.35, 1.5)),
    Knob("friction_mismatch", "viscous drive friction (× nominal)", "×", (0.5, 1.0, 2.0, 4.0)),
    Knob("payload_mass", "payload picked up at t = 3.5 s", "kg", (0.0, 0.25, 0.5, 1.0)),
    Knob("wrench", f"band-limited random wrench (|F| per axis, moment {WRENCH_ARM} m × F)",
         "N", (0.0, 0.25, 0.5, 1.0)),
    Knob("noise_scale", "process and measurement noise bounds (× rho, r)", "×",
         (0.5, 1.0, 2.0, 4.0)),
    Knob("outlier_probability", f"outlier probability per step (size {OUTLIER_SIZE:g} r)", "",
         (0.0, 0.001, 0.003, 0.01, 0.03, 0.1)),
    Knob("speed", "reference speed (× the paper's path)", "×", (0.5, 1.0, 1.5, 2.0)),
    Knob("delay", "measurement delay", "periods", (0.0, 1.0, 2.0, 3.0)),
    Knob("declared_delay", "measurement delay declared by the nominal model", "periods",
         (0.0, 1.0, 2.0, 3.0), argument="delay"),
)}
#: The names the knobs had before pkm-track 0.4 -> their names now (the env argument).
RENAMED = {"mass": "mass_mismatch", "friction": "friction_mismatch", "payload": "payload_mass",
           "noise": "noise_scale", "outliers": "outlier_probability"}

#: The built-in entries of a default study: the reference, the constrained reference, the
#: reference with its filter's outlier gate, Exp. 1, the sound-filter entries, the tuned
#: Kalman MPC and the tuned classical controllers.  The best committed agent of each learned
#: family is added (:func:`experiments.robustness.study.default_entries`).
CONTROLLERS = (
    "mpc-incremental-set-point",
    "mpc-incremental-set-point-constrained",
    "mpc-incremental-set-point-gated",
    "mpc-positional-set-point",
    "mpc-incremental-sound-point",
    "mpc-incremental-adaptive-point-constrained",
    "mpc-incremental-mhe-point-constrained",
    "mpc-incremental-kalman-tuned-point",
    "computed-torque-tuned",
    "task-space-pd",
)
#: Families whose best committed agent (overall IQM on the committed board) a default study
#: includes: every learned one.
LEARNED_FAMILIES = LEARNED


def parse_grid(text: str) -> dict[str, tuple[float, ...]]:
    """``--grid`` text ``knob=l1:l2:...;knob=...`` as levels per knob (each must contain
    the knob's nominal level: the study is anchored there).  Raises ``ValueError`` naming
    the problem."""
    grid: dict[str, tuple[float, ...]] = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        name, sep, values = part.partition("=")
        name = name.strip()
        if name in RENAMED:
            raise ValueError(f"--grid: the knob {name!r} is now {RENAMED[name]!r}, the "
                             f"environment argument it sets")
        if not sep or name not in GRID:
            raise ValueError(f"--grid: {part!r} is not knob=level:level:... with a knob of "
                             f"{', '.join(GRID)}")
        try:
            # + 0.0: -0 is the level 0 (one key, one cell), not a level of its own.
            levels = tuple(sorted({float(v) + 0.0 for v in values.split(":") if v.strip()}))
        except ValueError:
            raise ValueError(f"--grid: the levels of {name} must be numbers, got "
                             f"{values!r}") from None
        if not all(math.isfinite(v) for v in levels):
            raise ValueError(f"--grid: the levels of {name} must be finite numbers, got "
                             f"{values!r}")
        if GRID[name].nominal not in levels:
            raise ValueError(f"--grid: the levels of {name} must include its nominal level "
                             f"{GRID[name].nominal:g}, got {values!r}")
        if name in ("delay", "declared_delay") and any(v != int(v) for v in levels):
            raise ValueError(f"--grid: {name} levels are whole periods, got {values!r}")
        if name in grid:
            raise ValueError(f"--grid names {name} twice")
        grid[name] = levels
    return grid
