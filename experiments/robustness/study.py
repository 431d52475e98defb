"""The episodes of the robustness study, their records, and what they add up to.

A study runs every entry on every level of every knob (:mod:`experiments.robustness.grid`)
over the same noise seeds, on the paper's reference.  The nominal level of every knob is the
default task: its episodes run once and are shared.  Each cell (entry, knob, level) is
summarised as a leaderboard entry on a track is (:func:`experiments.leaderboard.summary.
summarize`: intervals over runs — an agent's training seeds, a controller's noise seeds),
plus its failures and the set filter's recoveries.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from experiments import episodes
from experiments.episodes import EpisodeJob
from experiments.leaderboard import (
    HEADLINE,
    REFERENCE,
    agent_summary,
    family_of,
    is_builtin,
    make_policy,
    summarize,
)
from experiments.robustness.grid import CONTROLLERS, GRID, LEARNED_FAMILIES, SEED0, Knob

#: The environment of every episode (the paper's reference, Table 1's track).
ENV_ID = "PKMTrack-v1"
#: The knob name of the shared nominal episodes.
NOMINAL = "nominal"
#: Version of ``robustness.json``.  2: every curve, tolerated range and answer on the
#: board's headline, the scaled tracking-phase RMSE (schema 1: the whole-episode RMSE).
SCHEMA = 2
#: The metric of the curves, the tolerated ranges and the answers: the board's headline.
METRIC = HEADLINE


def level_text(level: float) -> str:
    """A level as it appears in keys and tables (``1.2``, ``0.01``, ``2``)."""
    return f"{level:g}"


def cell_name(knob: str, level: float) -> str:
    """The cell of a knob's level in job keys (``mass-1.2``; ``nominal`` for the shared
    default task)."""
    return NOMINAL if knob == NOMINAL else f"{knob}-{level_text(level)}"


def study_job(entry: str, variant: str, knob: str, level: float, seed: int) -> EpisodeJob:
    """One episode of the study (an :class:`~experiments.episodes.EpisodeJob`): entry,
    variant (an agent's run folder, ``""`` for a built-in entry), knob and level
    (``nominal``/0 for the shared default task), noise seed."""
    kwargs = {} if knob == NOMINAL else GRID[knob].env_kwargs(level)
    return EpisodeJob(entry, variant, ENV_ID, kwargs, seed, cell_name(knob, level))


def cells(grid: dict[str, tuple[float, ...]]) -> list[tuple[str, float]]:
    """The (knob, level) cells of a grid: the shared nominal cell first, then every
    off-nominal level of every knob."""
    out = [(NOMINAL, 0.0)]
    for name, levels in grid.items():
        out += [(name, v) for v in levels if v != GRID[name].nominal]
    return out


def build_jobs(entries: list[str], grid: dict[str, tuple[float, ...]], episodes: int,
               agents: dict[str, list[Path]], episodes_per_run: int) -> list[EpisodeJob]:
    """Every episode: a built-in entry on ``episodes`` noise seeds per cell, each run of an
    agent on ``episodes_per_run`` of the same seeds."""
    jobs = []
    for knob, level in cells(grid):
        for entry in entries:
            if entry in agents:
                jobs += [study_job(entry, run.name, knob, level, SEED0 + s)
                         for run in agents[entry] for s in range(episodes_per_run)]
            else:
                jobs += [study_job(entry, "", knob, level, SEED0 + s)
                         for s in range(episodes)]
    return jobs


def run_job(job: EpisodeJob, agent_dir: str) -> dict:
    """Run one episode (in a worker) and return its record (:mod:`experiments.episodes`)."""
    return episodes.run_job(job, functools.partial(make_policy, agent_dir=Path(agent_dir)))


#: A record's validation: the one of every study.
validate_record = episodes.validate_record


# ----------------------------------------------------------------------------- entries
def best_agents(board: dict, agents: dict[str, list[Path]],
                families=LEARNED_FAMILIES) -> dict[str, str]:
    """The best committed agent of each learned family: by the overall IQM score of the
    committed ``board`` (``leaderboard.json``), among the folders of ``agents``; a family
    with no agent on the board is left out."""
    overall = board.get("overall", {})
    best: dict[str, tuple[float, str]] = {}
    for name, row in overall.items():
        fam = row.get("family", "")
        if isinstance(row, dict) and name in agents and fam in families and (
                fam not in best or row["iqm"] > best[fam][0]):
            best[fam] = (row["iqm"], name)
    return {fam: best[fam][1] for fam in families if fam in best}


def default_entries(board: dict, agents: dict[str, list[Path]]) -> list[str]:
    """The entries of a default study: :data:`~experiments.robustness.grid.CONTROLLERS` and
    the best committed agent of each learned family (:func:`best_agents`)."""
    return [*CONTROLLERS, *best_agents(board, agents).values()]


def families(entries: list[str], agents: dict[str, list[Path]]) -> dict[str, str]:
    """Each entry's family label (an agent's from its runs' metadata)."""
    return {e: agent_summary(e, agents[e])["family"] if e in agents else family_of(e)
            for e in entries}


# ----------------------------------------------------------------------------- summary
def summarize_study(jobs: list[EpisodeJob], records: dict[str, dict],
                    grid: dict[str, tuple[float, ...]], fams: dict[str, str],
                    threshold: float) -> dict:
    """``robustness.json`` of the records: per knob, level and entry a summary (the
    leaderboard's, plus ``recoveries``: mean filter recoveries per episode, and
    ``failures``), the tolerated range per entry and knob, and the report's answers."""
    by_cell: dict[tuple, list[dict]] = {}
    for job in jobs:
        by_cell.setdefault((job.cell, job.entry), []).append(records[job.key])

    def summary(entry: str, rs: list[dict]) -> dict:
        s = summarize(rs, family=fams[entry], learned=not is_builtin(entry))
        s["failures"] = int(sum(r["failed"] for r in rs))
        s["terminations"] = sorted({r["termination"] for r in rs if r["failed"]})
        s["recoveries"] = float(np.mean([r["inconsistencies"] for r in rs]))
        return s

    knobs: dict = {}
    for name, levels in grid.items():
        knob = GRID[name]
        table: dict = {}
        for level in levels:
            cell = {}
            for entry in fams:
                cell_of = NOMINAL if level == knob.nominal else cell_name(name, level)
                rs = by_cell.get((cell_of, entry))
                if rs:
                    cell[entry] = summary(entry, rs)
            table[level_text(level)] = cell
        knobs[name] = {"label": knob.label, "unit": knob.unit, "nominal": knob.nominal,
                       "levels": list(levels), "kwargs": {level_text(v): knob.env_kwargs(v)
                                                          for v in levels},
                       "cells": table}
    study = {"schema": SCHEMA, "env_id": ENV_ID, "threshold": threshold, "families": fams,
             "knobs": knobs}
    study["tolerated"] = {name: {e: tolerated(study, name, e) for e in fams} for name in knobs}
    study["answers"] = answers(study)
    return study


def curve(study: dict, knob: str, entry: str) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                       np.ndarray]:
    """(levels, mean :data:`METRIC`, 95 % intervals (k, 2), failures) of one entry on one
    knob, over the levels where it ran."""
    k = study["knobs"][knob]
    rows = [(float(v), k["cells"][level_text(v)][entry]) for v in k["levels"]
            if entry in k["cells"][level_text(v)]]
    return (np.array([v for v, _ in rows]),
            np.array([s[METRIC] for _, s in rows]),
            np.array([s[METRIC + "_ci"] for _, s in rows]).reshape(-1, 2),
            np.array([s["failures"] for _, s in rows]))


def tolerated(study: dict, knob: str, entry: str) -> list[float] | None:
    """The range ``[low, high]`` of levels around the nominal one over which ``entry``
    stays below the threshold with no failed episode (contiguous from the nominal level
    outwards); None if it misses already at the nominal level."""
    levels, scaled, _, failures = curve(study, knob, entry)
    ok = (scaled <= study["threshold"]) & (failures == 0)
    nominal = study["knobs"][knob]["nominal"]
    i0 = int(np.flatnonzero(levels == nominal)[0]) if np.any(levels == nominal) else None
    if i0 is None or not ok[i0]:
        return None
    lo = hi = i0
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    while hi < len(levels) - 1 and ok[hi + 1]:
        hi += 1
    return [float(levels[lo]), float(levels[hi])]


def _crossing(levels: np.ndarray, values: np.ndarray, target: float) -> float | None:
    """The first level (linear interpolation between grid levels) where ``values`` reaches
    ``target``; None if it never does on the grid."""
    for i in range(1, len(levels)):
        if values[i] >= target:
            a, b = values[i - 1], values[i]
            return float(levels[i - 1] + (target - a) / (b - a) * (levels[i] - levels[i - 1]))
    return None


def answers(study: dict) -> dict:
    """The three questions of the report, answered from the summaries (None where the grid
    does not contain the knob or the entries)."""
    fams, knobs = study["families"], study["knobs"]
    out: dict = {}
    if "mass_mismatch" in knobs and REFERENCE in fams:
        out["mass_learned_beats_reference"] = _mass_answer(study)
    if "outlier_probability" in knobs and REFERENCE in fams:
        out["outliers_reference_doubles"] = _outliers_answer(study)
    if "delay" in knobs and 1.0 in knobs["delay"]["levels"]:
        out["delay_1_cost"] = _delay_answer(study)
    return out


def _mass_answer(study: dict) -> dict | None:
    """The first mass level above nominal at which a learned entry, failing no episode,
    scores better than the reference, and those entries; None if none does."""
    fams, knobs = study["families"], study["knobs"]
    learned = [e for e, f in fams.items() if f in LEARNED_FAMILIES]
    levels, ref, ref_ci, _ = curve(study, "mass_mismatch", REFERENCE)
    first = None
    for lvl in levels[levels >= knobs["mass_mismatch"]["nominal"]]:
        i = int(np.flatnonzero(levels == lvl)[0])
        for entry in learned:
            lv, mean, ci, fail = curve(study, "mass_mismatch", entry)
            j = np.flatnonzero(lv == lvl)
            if len(j) and fail[j[0]] == 0 and mean[j[0]] < ref[i]:
                first = first or {"level": float(lvl), "entries": []}
                first["entries"].append({"entry": entry, "scaled": float(mean[j[0]]),
                                         "ci": ci[j[0]].tolist(),
                                         "reference": float(ref[i]),
                                         "reference_ci": ref_ci[i].tolist(),
                                         "separated": bool(ci[j[0], 1] < ref_ci[i, 0])})
        if first:
            break
    return first


def _outliers_answer(study: dict) -> dict:
    """The outlier rate at which the reference's score doubles."""
    levels, scaled, _, _ = curve(study, "outlier_probability", REFERENCE)
    base = scaled[levels == study["knobs"]["outlier_probability"]["nominal"]][0]
    doubled = [float(v) for v, s in zip(levels, scaled, strict=True) if s <= 2 * base]
    return {"nominal": float(base), "largest_rate_below_double": max(doubled),
            "interpolated_rate": _crossing(levels, scaled, 2 * base)}


def _delay_answer(study: dict) -> dict:
    """What one step of delay costs each entry, and each family's best entry at delay 1."""
    fams, delay = study["families"], study["knobs"]["delay"]
    per_entry = {}
    for entry in fams:
        cell0 = delay["cells"][level_text(delay["nominal"])].get(entry)
        cell1 = delay["cells"][level_text(1.0)].get(entry)
        if cell0 and cell1:
            per_entry[entry] = {"nominal": cell0[METRIC], "delay_1": cell1[METRIC],
                                "ratio": cell1[METRIC] / cell0[METRIC],
                                "failures": cell1["failures"]}
    per_family: dict = {}
    for entry, row in per_entry.items():
        fam = fams[entry]
        if fam not in per_family or row["delay_1"] < per_family[fam]["delay_1"]:
            per_family[fam] = {"entry": entry, **row}  # the family's best at delay 1
    return {"entries": per_entry, "families": per_family}


def committed_best(board_path: Path) -> dict:
    """The committed board (``leaderboard.json``) as a dict, ``{}`` if absent or unreadable
    (a default study then takes no agents but the ones named)."""
    import json

    try:
        board = json.loads(Path(board_path).read_text())
    except (OSError, ValueError):
        return {}
    return board if isinstance(board, dict) else {}


__all__ = ["study_job", "cell_name", "build_jobs", "run_job", "validate_record", "summarize_study",
           "default_entries", "best_agents", "families", "tolerated", "answers", "curve",
           "cells", "level_text", "committed_best", "NOMINAL", "ENV_ID", "Knob"]
