"""The board of a user's ``--policy``: its output folder, the guard against replacing a
larger board, the committed entries shown beside the user's row, and the check that the
policy left the committed results alone."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

from experiments.leaderboard.entries import REFERENCE, USER, find_entry, split_policy_spec
from experiments.leaderboard.summary import rank_order

__all__ = ["NEAREST", "board_episodes", "changes", "nearest_committed", "output_name",
           "planned_episodes", "snapshot"]

#: Committed entries shown on each side of a user's row, per track (the union over tracks
#: is shown on every track, so that the figure and the overall table compare like with like).
NEAREST = 2
#: Characters of the readable part of a ``--policy`` folder name.
NAME_CHARS = 80


def _readable(spec: str) -> str:
    """A short name of one spec: an existing path by its last two parts (``sac`` and
    ``PKMTrackRandomError-v0_1``), a factory by its file or module and name."""
    path = Path(spec)
    if path.exists():
        return "-".join(path.resolve().parts[-2:])
    try:
        where, attr = split_policy_spec(spec)
    except ValueError:
        return spec
    return f"{Path(where).stem if where.endswith('.py') else where}-{attr}"


def _identity(spec: str) -> str:
    """What tells two specs apart: an existing path or a policy file resolved (the same
    policy from any working directory), a module spec as given."""
    if Path(spec).exists():
        return str(Path(spec).resolve())
    try:
        where, attr = split_policy_spec(spec)
    except ValueError:
        return spec
    return f"{Path(where).resolve()}:{attr}" if where.endswith(".py") else spec


def output_name(specs: list[str], options: str = "") -> str:
    """The folder name of a ``--policy`` board: the specs' readable names and 8 hex digits of
    SHA-256 over what identifies them and their keyword arguments, so that two policies
    never share a folder (two runs both named ``PKMTrackRandomError-v0_1``, one file name in
    two folders, other ``--policy-kwargs``) and one policy always finds its own again (its
    cached records resume)."""
    readable = "+".join(re.sub(r"[^A-Za-z0-9_.-]+", "-", _readable(s)).strip("-")
                        for s in specs)[:NAME_CHARS] or "policy"
    digest = hashlib.sha256(json.dumps([[_identity(s) for s in specs], options]).encode())
    return f"{readable}_{digest.hexdigest()[:8]}"


def board_episodes(path: Path) -> int | None:
    """Episodes summarised by the board at ``path`` (every row of every track), or None if
    there is no readable board there."""
    try:
        board = json.loads(Path(path).read_text())
        return sum(int(row["episodes"]) for rows in board["tracks"].values()
                   for row in rows.values())
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def planned_episodes(tracks: list[str], episodes: int, entries: list[str],
                     agents: dict[str, list], policies: list[str]) -> int:
    """Episodes of a board run: per track and seed, one per built-in entry and policy and
    one per run of an agent."""
    per_seed = sum(len(agents[e]) if e in agents else 1 for e in entries) + len(policies)
    return len(tracks) * episodes * per_seed


def nearest_committed(committed: dict, board: dict, tracks: list[str],
                      per_side: int = NEAREST) -> dict[str, dict]:
    """``{track: {name: committed row}}``: the committed entries ranked next to a user's row
    (``per_side`` above and below it on each track, by the board's own
    :func:`~experiments.leaderboard.summary.rank_order`), the union over tracks copied for
    every track where the committed board has them.  The reference (copied anyway), the
    board's own entries and rows of another layout than the reference's are left out."""
    names: set[str] = set()
    sections = {t: committed.get("tracks", {}).get(t) for t in tracks}
    sections = {t: s for t, s in sections.items() if isinstance(s, dict)}
    for track, section in sections.items():
        ref = find_entry(section, REFERENCE)
        fields = set(section[ref]) if ref is not None else None
        rows = {n: r for n, r in section.items() if n != ref and isinstance(r, dict)
                and (fields is None or set(r) == fields) and n not in board["tracks"][track]}
        for user in (e for e in board["tracks"][track] if e.startswith(USER)):
            merged = {**rows, user: board["tracks"][track][user]}
            try:
                order = rank_order(merged)
            except (KeyError, TypeError):  # a committed board of another metric
                return {}
            if user not in order:
                continue
            k = order.index(user)
            names.update(order[max(0, k - per_side):k] + order[k + 1:k + 1 + per_side])
    return {t: {n: s[n] for n in sorted(names) if n in s} for t, s in sections.items()
            if any(n in s for n in names)}


# ----------------------------------------------------------------------------- results/
def snapshot(root: Path, exclude: list[Path] = ()) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (relative path -> hex digest) outside the
    ``exclude`` folders: what a ``--policy`` run must leave as it found it."""
    root = Path(root)
    if not root.is_dir():
        return {}
    skip = [Path(p).resolve() for p in exclude]
    digests = {}
    for path in sorted(root.rglob("*")):
        resolved = path.resolve()
        if not path.is_file() or any(resolved.is_relative_to(s) for s in skip):
            continue
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                h.update(block)
        digests[path.relative_to(root).as_posix()] = h.hexdigest()
    return digests


def changes(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """``"<path> (modified|added|deleted)"`` for every file that differs between two
    :func:`snapshot` s."""
    out = [f"{p} (modified)" for p in sorted(before) if p in after and after[p] != before[p]]
    out += [f"{p} (added)" for p in sorted(set(after) - set(before))]
    out += [f"{p} (deleted)" for p in sorted(set(before) - set(after))]
    return out
