"""``--check``: recompute a subset of a committed board's episodes, every summary and the
Markdown, and list every difference.

A board written before the naming grammar of :mod:`controllers.registry` holds the old
entry names; they are aliases, so its episodes are recomputed with the same policies and
compared under the names the board uses (nothing is renamed).  A board of an older
:data:`~experiments.leaderboard.summary.SCHEMA` (other summaries, another score) fails with
that said first; its episodes are still compared, which is what a regeneration reuses.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from experiments import campaign
from experiments.episodes import DETERMINISTIC, EpisodeJob, is_int
from experiments.leaderboard import records as episode_records
from experiments.leaderboard.entries import TRACKS, USER, canonical, is_builtin
from experiments.leaderboard.records import EPISODE_FIELDS, board_job
from experiments.leaderboard.report import format_markdown
from experiments.leaderboard.summary import SCHEMA, add_scores, assemble, score_anchors_of

#: Differences ``--check`` prints (it counts all of them).
MAX_DIFFS = 40
#: Characters of a value a difference line shows (a whole section would bury the others).
MAX_VALUE_CHARS = 120


def _short(value) -> str:
    """``repr(value)``, cut to :data:`MAX_VALUE_CHARS`."""
    text = repr(value)
    return text if len(text) <= MAX_VALUE_CHARS else text[:MAX_VALUE_CHARS - 3] + "..."


def _compare(path: str, old, new, rtol: float, diffs: list[str]) -> None:
    """Append to ``diffs`` every place where the JSON values ``old`` and ``new`` differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new)):
            if key not in new:
                diffs.append(f"{path}.{key}: in the committed file, not recomputed")
            elif key not in old:
                diffs.append(f"{path}.{key}: recomputed, missing from the committed file")
            else:
                _compare(f"{path}.{key}", old[key], new[key], rtol, diffs)
    elif isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for k, (a, b) in enumerate(zip(old, new, strict=True)):
            _compare(f"{path}[{k}]", a, b, rtol, diffs)
    elif _is_number(old) and _is_number(new) and bool not in (type(old), type(new)):
        if not math.isclose(old, new, rel_tol=rtol, abs_tol=1e-12):
            diffs.append(f"{path}: committed {old} recomputed {new}")
    elif old != new or type(old) is not type(new):
        diffs.append(f"{path}: committed {_short(old)} recomputed {_short(new)}")


def _is_number(v) -> bool:
    return isinstance(v, int | float)


def _around(line: str, at: int) -> str:
    """The part of a long ``line`` around column ``at`` (where two lines first differ)."""
    start = max(0, at - MAX_VALUE_CHARS // 3)
    part = line[start:start + MAX_VALUE_CHARS]
    return ("..." if start else "") + part + ("..." if start + MAX_VALUE_CHARS < len(line)
                                              else "")


def _first_difference(a: str, b: str) -> int:
    return next((k for k, (x, y) in enumerate(zip(a, b, strict=False)) if x != y),
                min(len(a), len(b)))


def compare_markdown(old: str, new: str) -> list[str]:
    """Lines of the committed Markdown ``old`` that differ from the recomputed ``new`` (long
    lines shown around their first difference)."""
    old_lines, new_lines = old.rstrip("\n").splitlines(), new.rstrip("\n").splitlines()
    diffs = []
    for k, (a, b) in enumerate(zip(old_lines, new_lines, strict=False), 1):
        if a != b:
            at = _first_difference(a, b)
            diffs.append(f"leaderboard.md line {k}: committed {_around(a, at)!r} recomputed "
                         f"{_around(b, at)!r}")
    if len(old_lines) != len(new_lines):
        diffs.append(f"leaderboard.md: {len(old_lines)} lines committed, {len(new_lines)} "
                     "recomputed")
    return diffs


def committed_jobs(committed: dict) -> tuple[list[EpisodeJob], list[str]]:
    """Every episode a committed board must hold (from its summaries' variants and its
    ``episodes_per_seed``), and the structural problems found on the way."""
    tracks, episodes = committed.get("tracks"), committed.get("episodes")
    n = committed.get("meta", {}).get("episodes_per_seed") if isinstance(
        committed.get("meta"), dict) else None
    if not isinstance(tracks, dict) or not isinstance(episodes, dict) or not tracks:
        return [], ["the committed file has no 'tracks' and 'episodes' sections"]
    if not is_int(n) or n < 1:
        return [], [f"the committed meta.episodes_per_seed is {n!r}, not a positive integer"]
    jobs: list[EpisodeJob] = []
    problems: list[str] = []
    present = set(tracks) | set(episodes)  # in TRACKS order: JSON keys come back sorted
    for track in [t for t in TRACKS if t in present] + sorted(present - set(TRACKS)):
        if track not in TRACKS:
            problems.append(f"track {track!r}: not a track of this leaderboard")
            continue
        jobs += _track_jobs(committed, track, n, problems)
    return jobs, problems


def _track_jobs(committed: dict, track: str, n: int, problems: list[str]) -> list[EpisodeJob]:
    """The episodes of one track of a committed board (``n`` seeds per entry and variant);
    appends to ``problems`` what is missing or inconsistent."""
    summaries = committed["tracks"].get(track, {})
    eps = committed["episodes"].get(track, {})
    users = committed["meta"].get("user_policies") or {}
    seed0 = TRACKS[track][2]
    jobs = []
    seen: dict[str, str] = {}
    for entry in sorted(set(summaries) | set(eps)):
        if canonical(entry) in seen:  # e.g. an old name beside its new one
            problems.append(f"{entry}/{track}: the same entry as "
                            f"{seen[canonical(entry)]}/{track}")
        seen.setdefault(canonical(entry), entry)
        if entry not in eps:
            problems.append(f"{entry}/{track}: summarised, but its episodes are missing")
        if entry not in summaries:
            problems.append(f"{entry}/{track}: episodes without a summary")
            continue
        variants = summaries[entry].get("variants") if isinstance(
            summaries[entry], dict) else None
        if not isinstance(variants, list) or not variants:
            problems.append(f"{entry}/{track}: summary without variants")
            continue
        options = (users.get(entry) or {}).get("options", "") if entry.startswith(USER) else ""
        jobs += [board_job(entry, v, track, s, options) for v in variants
                 for s in range(seed0, seed0 + n)]
    return jobs
def _stored_episodes(committed: dict) -> dict[str, dict]:
    """The committed ``episodes`` section by job key (malformed items skipped)."""
    stored: dict[str, dict] = {}
    for es in committed["episodes"].values():
        for rs in es.values() if isinstance(es, dict) else ():
            for r in rs if isinstance(rs, list) else ():
                if isinstance(r, dict) and isinstance(r.get("job"), str):
                    stored[r["job"]] = r
    return stored


def _merge(expected: list[EpisodeJob], stored: dict[str, dict],
           diffs: list[str]) -> dict[str, dict]:
    """The committed episodes of ``expected`` by key, appending to ``diffs`` the missing,
    malformed and unaccounted-for ones."""
    merged: dict[str, dict] = {}
    malformed = []
    for job in expected:
        old = stored.get(job.key)
        if old is None:
            diffs.append(f"{job.key}: missing from the committed episodes")
        elif set(old) != set(EPISODE_FIELDS):
            malformed.append(job.key)
        else:  # which episode it is comes from the job, never from the file
            merged[job.key] = {**old, "job": job.key, "variant": job.variant, "seed": job.seed}
    if malformed:
        fields = sorted(set(EPISODE_FIELDS) ^ set(stored[malformed[0]]))
        diffs.append(f"{len(malformed)} committed episode(s), e.g. {malformed[0]}, differ from "
                     f"the episode format in field(s) {', '.join(fields)} (a board from an "
                     "older version? regenerate it)")
    extra = set(stored) - {j.key for j in expected}
    diffs += [f"{key}: a committed episode no summary accounts for" for key in sorted(extra)]
    return merged


def _episode_diffs(jobs: list[EpisodeJob], stored: dict[str, dict], recomputed: dict[str, dict],
                   rtol: float) -> list[str]:
    """The recomputed episodes' :data:`DETERMINISTIC` fields that differ from the committed."""
    diffs = []
    for job in jobs:
        old = stored.get(job.key)
        if old is None:
            diffs.append(f"{job.key}: not in the committed leaderboard")
            continue
        new = recomputed[job.key]
        for key in DETERMINISTIC:
            if old.get(key) is None and new.get(key) is None:  # e.g. an unsettled episode
                continue
            try:
                a, b = np.asarray(old.get(key), dtype=float), np.asarray(new.get(key), dtype=float)
                same = a.shape == b.shape and np.allclose(a, b, rtol=rtol, atol=1e-12)
            except (TypeError, ValueError):
                same = False
            if not same:
                diffs.append(f"{job.key}: {key} committed {old.get(key)} recomputed "
                             f"{new.get(key)}")
    return diffs


def schema_problem(committed: dict) -> str | None:
    """Why the committed board's summaries cannot agree with this version's (its ``schema``
    is not :data:`SCHEMA`), or None."""
    schema = committed.get("schema")
    if schema == SCHEMA:
        return None
    found = "no 'schema' field (schema 1)" if schema is None else f"schema {schema!r}"
    return (f"schema: the committed board has {found}, this version writes schema {SCHEMA} "
            "(ranked by the scaled tracking-phase RMSE, with the oracle floors, the "
            "transient, the settling time and the gap closed): its summaries and Markdown "
            "cannot agree, and its episodes lack the tracking-phase fields; regenerate it "
            "(python -m experiments.leaderboard --out results)")


def _summary_diffs(committed: dict, committed_md: str | None, board: dict,
                   rtol: float) -> list[str]:
    """Every summary number, anchor, overall row and Markdown line of the committed board
    that differs from ``board``, recomputed from its episodes."""
    diffs: list[str] = []
    _compare("tracks", committed["tracks"], board["tracks"], rtol, diffs)
    _compare("episodes", committed["episodes"], board["episodes"], rtol, diffs)
    for section in ("score_anchors", "pairs", "overall"):
        _compare(section, committed.get(section), board[section], rtol, diffs)
    if committed_md is None:
        diffs.append("leaderboard.md: missing")
    else:
        diffs += compare_markdown(committed_md, format_markdown(board))
    return diffs


def check(committed: dict, committed_md: str | None, jobs: list[EpisodeJob],
          records: dict[str, dict], rtol: float,
          families: dict[str, str] | None = None) -> list[str]:
    """Differences between a committed board and its recomputation (empty if they agree).

    ``jobs``/``records`` are the recomputed episodes (a subset of the board); ``families``
    the agents' families (from their runs' metadata; :func:`~experiments.leaderboard.
    summary.assemble`).  Fails on: a board of another :data:`SCHEMA` (said first); a
    recomputed episode that differs from (or is absent in) the committed ``episodes``;
    any episode, entry or track the committed summaries imply but the file lacks; any
    number of the summaries, anchors or overall section that differs from those recomputed
    from the episodes; any line of ``leaderboard.md`` that differs from the Markdown of the
    recomputed board; no episode recomputed.  (Once the recomputed episodes agree with the
    committed ones within ``rtol``, the summaries are recomputed from the committed
    episodes, so that the Markdown, which rounds, must agree character for character.)  A
    field of an episode that is not recomputed and that no summary uses (``length``) is
    verified only by recomputing it: ``--check-episodes`` up to ``episodes_per_seed``
    recomputes everything.
    """
    if not jobs:
        return ["no episode was recomputed: nothing checked"]
    schema = schema_problem(committed)
    expected, diffs = committed_jobs(committed)
    if schema is not None:
        diffs.insert(0, schema)
    if not expected:
        return diffs
    stored = _stored_episodes(committed)
    merged = _merge(expected, stored, diffs)
    diffs += _episode_diffs(jobs, stored, records, rtol)
    if len(diffs) > (schema is not None):
        return diffs
    try:
        board = assemble(expected, merged, families)
    except (KeyError, TypeError, ValueError) as exc:
        return [*diffs, f"the committed episodes cannot be summarised: {exc!r}"]
    if "reference" in committed:  # copied rows of a --policy board: shown, not recomputed
        board["reference"] = committed["reference"]
    # What each entry is (the Markdown's last section) is metadata, not a number of the
    # episodes: the committed descriptions are rendered as they are.
    descriptions = committed.get("meta", {}).get("descriptions")
    if descriptions:
        board["meta"] = {"descriptions": descriptions}
    add_scores(board, score_anchors_of(committed, list(committed["tracks"])))
    return diffs + _summary_diffs(committed, committed_md, board, rtol)


# ----------------------------------------------------------------------------- the driver
def _read_board(json_path: Path) -> dict:
    """The committed board at ``json_path``; ``ValueError`` if it is not a JSON object."""
    try:
        committed = json.loads(json_path.read_text())
    except OSError as exc:
        raise ValueError(str(exc)) from None
    if not isinstance(committed, dict):
        raise ValueError("not a JSON object")
    return committed


def _jobs_to_recompute(expected: list[EpisodeJob], tracks: list[str], entries: list[str] | None,
                       agent_dir: Path, agents: dict, per_group: int,
                       problems: list[str]) -> list[EpisodeJob]:
    """The first ``per_group`` seeds of every entry, track and variant on the board (within
    ``tracks`` and ``entries``, canonical names or None for all): every policy is exercised.
    Appends to ``problems`` the entries that cannot be recomputed here."""
    first: dict[tuple, list[EpisodeJob]] = {}
    for job in expected:
        first.setdefault((job.entry, job.cell, job.variant), []).append(job)
    jobs = []
    for (entry, track, _), group in first.items():
        if track not in tracks or (entries is not None and canonical(entry) not in entries):
            continue
        if not is_builtin(entry) and entry not in agents and not entry.startswith(USER):
            problems.append(f"{entry}/{track}: cannot be recomputed (not a built-in entry, "
                            f"no agent under {agent_dir})")
            continue
        if entry in agents and group[0].variant not in {p.name for p in agents[entry]}:
            problems.append(f"{entry}/{track}: cannot be recomputed (no run "
                            f"{agent_dir / entry / group[0].variant})")
            continue
        jobs += group[:per_group]
    return jobs


def _agent_run_problems(committed: dict, tracks: list[str], agent_dir: Path,
                        agents: dict) -> list[str]:
    """An agent's board row covers all its training runs: the runs it aggregates must be
    those under ``agent_dir``."""
    problems = []
    section = committed.get("tracks") if isinstance(committed.get("tracks"), dict) else {}
    for entry, runs in agents.items():
        for track in tracks:
            rows = section.get(track)
            summary = rows.get(entry) if isinstance(rows, dict) else None
            if isinstance(summary, dict) and sorted(summary.get("variants") or []) != sorted(
                    p.name for p in runs):
                problems.append(f"{entry}/{track}: the board aggregates runs "
                                f"{summary.get('variants')}, {agent_dir / entry} holds "
                                f"{[p.name for p in runs]}")
    return problems


def run_check(json_path: Path, *, tracks: list[str], entries: list[str] | None,
              agent_dir: Path, agents: dict, families: dict[str, str] | None = None,
              check_episodes: int = 1, rtol: float = 1e-7, progress: bool = True,
              **execution) -> int:
    """``--check`` of the board at ``json_path`` (and the ``.md`` beside it): 0 if it
    agrees with its recomputation, else 1 after printing the differences.

    ``entries`` are canonical names (None: every entry on the board); ``families`` the
    agents' (:func:`check`); ``execution`` goes to
    :func:`~experiments.leaderboard.records.run_jobs` (the backend options).
    """
    if not json_path.is_file():
        print(f"--check: {json_path} does not exist", file=sys.stderr)
        return 1
    try:
        committed = _read_board(json_path)
    except ValueError as exc:
        print(f"--check FAILED: {json_path} cannot be read: {exc}")
        return 1
    md_path = json_path.with_suffix(".md")
    committed_md = md_path.read_text() if md_path.is_file() else None
    expected, problems = committed_jobs(committed)
    jobs = _jobs_to_recompute(expected, tracks, entries, agent_dir, agents, check_episodes,
                              problems)
    problems += _agent_run_problems(committed, tracks, agent_dir, agents)
    recomputed = {}
    if jobs and not problems:
        with tempfile.TemporaryDirectory(prefix="leaderboard-check-") as scratch:
            try:
                recomputed = episode_records.run_jobs(jobs, Path(scratch), agent_dir,
                                                      progress=progress, **execution)
            except campaign.CampaignFailed as exc:
                print(f"--check FAILED: {exc}", file=sys.stderr)
                return 1
    diffs = problems or check(committed, committed_md, jobs, recomputed, rtol, families)
    if diffs:
        print(f"--check FAILED: {len(diffs)} difference(s) against {json_path}:")
        print("\n".join(f"  {d}" for d in diffs[:MAX_DIFFS]))
        if len(diffs) > MAX_DIFFS:
            print(f"  ... and {len(diffs) - MAX_DIFFS} more")
        return 1
    print(f"--check passed: {len(jobs)} episodes agree with {json_path}, and every summary "
          f"number of {json_path.name} and {md_path.name} agrees with its episodes")
    return 0
