"""The board's tracks, written once: every study and command that runs "a track" reads them.

``TRACKS[name] = (env id, env keyword arguments, first evaluation seed)``.  Training uses
seeds 0-2 (plus their sub-environment offsets) and evaluates at 900 000+: disjoint from these.
"""

from __future__ import annotations

__all__ = ["TRACKS"]

TRACKS = {
    "paper": ("PKMTrack-v1", {}, 20_000),
    "heldout": ("PKMTrackRandom-v1", {}, 10_000),  # called "random" before the CLI convention
    "mismatch": ("PKMTrack-v1", {"mass_mismatch": 1.2}, 30_000),
}
