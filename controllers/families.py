"""The one table of policy families: the registry's id, the board's label, the figures'
colour, and whether its members are learned or ranked.

The registry (:mod:`controllers.registry`) checks an entry's family against the ids; the
leaderboard, its figure, the web board and the robustness study read labels, colours and
the learned families from here.  The table's order is the legend's.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Family", "FAMILIES", "ORACLE", "USER", "REGISTRY_IDS", "LABELS", "LEARNED",
           "UNRANKED", "label", "colour"]


@dataclass(frozen=True)
class Family:
    """A family of policies.

    ``id``: what :func:`controllers.registry.register` takes (``PolicySpec.family``);
    ``label``: the board's name for it (Markdown, JSON, legends); ``colour``: a matplotlib
    colour; ``learned``: its members are trained agents; ``ranked``: its rows take a rank
    (the oracle's are each track's floor, never ranked).
    """

    id: str
    label: str
    colour: str
    learned: bool = False
    ranked: bool = True


#: Every family, in the legend's order.  ``oracle``: privileged entries fed the simulator's
#: true state (:mod:`controllers.oracle`); ``floor``: zero and random torque; ``user``: a
#: user's ``--policy`` on the board (no registry entry has it).
FAMILIES = (
    Family("oracle", "oracle", "k", ranked=False),
    Family("mpc", "MPC", "C0"),
    Family("classical", "classical", "C2"),
    Family("floor", "floor", "0.5"),
    Family("model-free RL", "model-free RL", "C3", learned=True),
    Family("RL with memory", "RL with memory", "C1", learned=True),
    Family("RL with estimator", "RL with estimator", "C5", learned=True),
    Family("residual RL", "residual RL", "C4", learned=True),
    Family("user", "user", "C6"),
)
#: The family whose entries the evaluation hands the true state (and only those).
ORACLE = "oracle"
#: The family of a user's ``--policy`` entry.
USER = "user"
#: The families a registry entry may have.
REGISTRY_IDS = tuple(f.id for f in FAMILIES if f.id != USER)
#: Every label, in the legend's order.
LABELS = tuple(f.label for f in FAMILIES)
#: Labels of the learned families (an agent's family comes from its runs' metadata).
LEARNED = tuple(f.label for f in FAMILIES if f.learned)
#: Labels of the families whose rows are never ranked.
UNRANKED = frozenset(f.label for f in FAMILIES if not f.ranked)

_BY_ID = {f.id: f for f in FAMILIES}
_BY_LABEL = {f.label: f for f in FAMILIES}


def label(family_id: str) -> str:
    """The board's label of a registry family id (``"mpc"`` -> ``"MPC"``); an unknown id is
    returned as it is."""
    found = _BY_ID.get(family_id)
    return found.label if found else family_id


def colour(family_label: str, default: str = "grey") -> str:
    """The figures' colour of a family label, ``default`` for an unknown one."""
    found = _BY_LABEL.get(family_label)
    return found.colour if found else default
