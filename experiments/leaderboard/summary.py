"""Statistics of the board: one summary per entry and track from its episodes (intervals
over the right unit), the score, the overall aggregate over tracks, and the board itself
from the records.

The unit of every interval is the *run*, rliable's unit: one track is one task, and a run's
score on it is the mean over its evaluation episodes.  A learned entry's runs are its
training seeds (a percentile bootstrap over the per-run means: the spread between seeds sets
the interval); a controller has no training randomness, its runs are the noise seeds of its
episodes (one episode each).
"""

from __future__ import annotations

import numpy as np

from controllers.families import UNRANKED
from experiments.episodes import EpisodeJob
from experiments.leaderboard.entries import (
    REFERENCE,
    TRACKS,
    USER,
    family_of,
    find_entry,
    is_builtin,
)
from experiments.leaderboard.records import EPISODE_FIELDS
from experiments.stats import iqm, stratified_bootstrap
from pkm_env import DEFAULT_ERROR_SCALE
from pkm_env.task import TaskConfig

#: Per-axis scale of the headline metric: the env's default ``error_scale`` (x, y [m], φ [rad]),
#: the same scale its reward uses.  The mean over axes of RMSE_i / ERROR_SCALE_i is
#: dimensionless: no metric here averages metres with radians.
ERROR_SCALE = DEFAULT_ERROR_SCALE
#: Suffix of the reference rows a ``--policy`` board copies from the committed board.
COMMITTED = "(committed)"
#: Version of the board's JSON.  1 (no ``schema`` field): intervals over episodes within
#: seeds, the D4RL score of the return.  2: intervals over runs with their ``n``, the score
#: of the scaled RMSE, families, the ``overall`` section.  3: the rank and the score by the
#: tracking-phase RMSE (:func:`experiments.evaluation.phase_metrics`), the transient and the
#: settling time, the privileged ``oracle`` rows as each track's ``floors`` (never ranked),
#: each entry's ``gap_closed``, the paired differences of neighbours in rank (``pairs``).
SCHEMA = 3
#: The headline metric of a summary: the scaled tracking-phase true RMSE.
HEADLINE = "rmse_tracking_scaled"
#: The oracle whose headline is a track's floor: the reference's own (constrained) MPC fed
#: the true state, with the nominal model every other entry has.
FLOOR = "oracle-mpc-incremental-constrained"
#: The sample period of every track [s] (the env's default ``Ts``): settling steps to seconds.
TS = TaskConfig().Ts
#: ``unit`` of a summary: what its ``n`` counts and its intervals resample.
RUN_UNITS = {True: "training run", False: "episode"}


def run_matrix(episodes: list[dict], values, learned: bool) -> np.ndarray:
    """``values`` (``values[i]`` of ``episodes[i]``) as a (runs, episodes per run) matrix.

    ``learned``: runs are the variants (an agent's training seeds, sorted), columns their
    evaluation seeds (sorted; every variant must have been evaluated on the same seeds).
    Otherwise (a controller, a user's policy) every episode is a run: ``(episodes, 1)``,
    sorted by seed.
    """
    if not learned:
        order = sorted(range(len(episodes)),
                       key=lambda i: (episodes[i]["seed"], episodes[i]["variant"]))
        return np.asarray(values, dtype=float)[order][:, None]
    by_variant: dict[str, dict[int, float]] = {}
    for ep, v in zip(episodes, values, strict=True):
        by_variant.setdefault(ep["variant"], {})[ep["seed"]] = v
    seeds = sorted(next(iter(by_variant.values())))
    for variant, cells in by_variant.items():
        if sorted(cells) != seeds:
            raise ValueError(f"episodes: variant {variant!r} was evaluated on seeds "
                             f"{sorted(cells)}, the others on {seeds}: no (runs, episodes) "
                             "matrix")
    return np.array([[by_variant[v][k] for k in seeds] for v in sorted(by_variant)],
                    dtype=float)


def run_means(episodes: list[dict], values, learned: bool) -> np.ndarray:
    """(runs,) score of each run: the mean of ``values`` over its episodes
    (:func:`run_matrix`)."""
    return run_matrix(episodes, values, learned).mean(axis=1)


def summarize(episodes: list[dict], *, family: str | None = None,
              learned: bool | None = None) -> dict:
    """Aggregate one entry on one track from its episodes (``EPISODE_FIELDS`` suffice).

    ``learned``: whether the variants are training runs (None: if there are several).
    The 95 % intervals are percentile bootstraps over the runs (:func:`run_means`) — of the
    mean scaled RMSE and of the IQM of the per-run mean returns; ``n`` is the number of runs
    they resample, ``unit`` what a run is.
    """
    if not episodes:
        raise ValueError("episodes: none to summarize")
    variants = sorted({r["variant"] for r in episodes})
    learned = len(variants) > 1 if learned is None else bool(learned)
    returns = np.array([r["return"] for r in episodes], dtype=float)
    per_run_return = run_means(episodes, returns, learned)
    settled = np.array([np.inf if r["settling_step"] is None else r["settling_step"]
                        for r in episodes], dtype=float)
    median_settling = float(np.median(settled))
    return {
        "family": family if family is not None else "",
        "episodes": len(episodes),
        "n": len(run_means(episodes, returns, learned)),
        "unit": RUN_UNITS[learned],
        "variants": variants,
        **_scaled_columns(episodes, "rmse_tracking", learned, variants),
        **_scaled_columns(episodes, "rmse_true", learned, variants),
        "rmse_transient_scaled": float(_scaled(episodes, "rmse_transient").mean()),
        # The median over episodes; one that never settled counts as never (None: the
        # median episode did not settle).
        "settling_time_s": TS * median_settling if np.isfinite(median_settling) else None,
        "settled": float(np.mean(np.isfinite(settled))),
        "rmse_measured_mm": (1e3 * np.array([r["rmse_measured"] for r in episodes])
                             .mean(axis=0)).tolist(),
        "return_iqm": iqm(per_run_return),
        "return_iqm_ci": list(stratified_bootstrap(per_run_return, iqm)),
        "return_mean": float(returns.mean()),
        "max_abs_u": float(max(r["max_abs_u"] for r in episodes)),
        "tv_u": float(np.mean([r["tv_u"] for r in episodes])),
        "saturation": float(np.mean([r["saturation"] for r in episodes])),
        # Mean over episodes of the per-episode shares (None: the policy reports no box).
        "containment": (np.mean([r["containment"] for r in episodes], axis=0).tolist()
                        if all(r["containment"] for r in episodes) else None),
        "failure_rate": float(np.mean([r["failed"] for r in episodes])),
        "median_compute_us": 1e6 * float(np.median([r["median_compute"] for r in episodes])),
    }


def _scaled(episodes: list[dict], field: str) -> np.ndarray:
    """(episodes,) the mean over axes of ``field`` (3,) / :data:`ERROR_SCALE`."""
    return (np.array([r[field] for r in episodes]) / np.asarray(ERROR_SCALE)).mean(axis=1)


def _scaled_columns(episodes: list[dict], field: str, learned: bool, variants: list) -> dict:
    """``<field>_mm`` (the per-axis mean [mm, mm, mrad]), ``<field>_scaled`` (the mean over
    runs of the scaled value), its ``_ci`` (percentile bootstrap over the runs), ``_per_run``
    and ``_per_variant``."""
    per_episode = _scaled(episodes, field)
    scaled = run_means(episodes, per_episode, learned)  # (n,)
    per_variant = run_means(episodes, per_episode, learned=True)  # (variants,)
    return {
        f"{field}_mm": (1e3 * np.array([r[field] for r in episodes]).mean(axis=0)).tolist(),
        f"{field}_scaled": float(scaled.mean()),
        f"{field}_scaled_ci": list(stratified_bootstrap(scaled, np.mean)),
        f"{field}_scaled_per_run": scaled.tolist(),
        f"{field}_scaled_per_variant": dict(zip(variants, per_variant.tolist(), strict=True)),
    }


def tracks_of(board: dict) -> list[str]:
    """The board's tracks in :data:`TRACKS` order (a JSON file returns its keys sorted)."""
    return [t for t in TRACKS if t in board["tracks"]]


def rows_of(board: dict, track: str) -> dict:
    """The summaries of one track, with the reference copied from the committed board."""
    rows = dict(board["tracks"][track])
    for name, summary in board.get("reference", {}).get(track, {}).items():
        rows[f"{name} {COMMITTED}"] = summary
    return rows


def is_floor(summary: dict) -> bool:
    """Whether a summary is a privileged ``oracle`` row (a floor, never ranked)."""
    return summary.get("family") in UNRANKED


def rank_order(rows: dict) -> list[str]:
    """The names of the ranked ``rows`` (every row but the oracles') in rank order: by the
    headline, the scaled tracking-phase RMSE, then by name."""
    return sorted((e for e in rows if not is_floor(rows[e])),
                  key=lambda e: (rows[e][HEADLINE], e))


def row_order(board: dict) -> list[str]:
    """Every ranked entry of the board in one order for all tracks (the figure's rows): by
    the overall IQM (best first), then the entries missing from it by their best rank on any
    track."""
    ranks: dict[str, int] = {}
    for track in tracks_of(board):
        for k, name in enumerate(rank_order(rows_of(board, track))):
            ranks[name] = min(k, ranks.get(name, k))
    scores = board.get("overall") or {}
    return sorted(ranks, key=lambda e: (e not in scores, -scores.get(e, {}).get("iqm", 0.0),
                                        ranks[e], e))


def floor_order(rows: dict) -> list[str]:
    """The names of the oracle rows of ``rows``, best first."""
    return sorted((e for e in rows if is_floor(rows[e])), key=lambda e: (rows[e][HEADLINE], e))


# ----------------------------------------------------------------------------- the score
def _anchor(rows: dict) -> dict | None:
    """``{"entry", "rmse_true_scaled"}`` of the reference row among ``rows`` (under its name
    or an alias), or None."""
    name = find_entry(rows, REFERENCE)
    if name is None or HEADLINE not in rows[name]:
        return None
    anchor = {"entry": name, HEADLINE: rows[name][HEADLINE]}
    floors = floor_order(rows)
    if floors:  # the reference's own MPC fed the true state: the first oracle registered
        floor = next((f for f in floors if f == FLOOR), floors[0])
        anchor["floor"] = {"entry": floor, HEADLINE: rows[floor][HEADLINE]}
    return anchor


def score_of(reference: float, scaled: float) -> float | None:
    """``100 × reference / scaled``: the score of a scaled RMSE against the reference's on
    the same track (100 = the reference, higher is better; None for a zero RMSE)."""
    # The ratio first: exactly 1 for the reference itself, so its score is exactly 100.
    return float(100.0 * (reference / scaled)) if scaled > 0 else None


def gap_closed(reference: float, floor: float, scaled: float) -> float | None:
    """The share of the reference-to-floor gap an entry's headline ``scaled`` closes:
    ``(reference - scaled) / (reference - floor)`` — 0 at the reference, 1 at the oracle's
    floor, negative behind the reference (None without a gap)."""
    gap = reference - floor
    return float((reference - scaled) / gap) if gap > 0 else None


def _score(summary: dict, anchor: dict | None) -> None:
    """Set ``score`` and ``score_ci`` of one summary (the headline's interval mapped through
    :func:`score_of`, which reverses it) and its ``gap_closed``."""
    summary["score"], summary["score_ci"], summary["gap_closed"] = None, None, None
    if anchor is None or is_floor(summary):  # a floor is not scored: it is not ranked
        return
    ref = anchor[HEADLINE]
    lo, hi = summary[HEADLINE + "_ci"]
    summary["score"] = score_of(ref, summary[HEADLINE])
    summary["score_ci"] = [score_of(ref, hi), score_of(ref, lo)]
    if "floor" in anchor and not is_floor(summary):
        summary["gap_closed"] = gap_closed(ref, anchor["floor"][HEADLINE], summary[HEADLINE])


def add_scores(board: dict, anchors: dict | None = None) -> None:
    """Give every summary (the copied reference rows too) a ``score`` = 100 × S_ref / S, S its
    scaled true RMSE on that track and S_ref the reference MPC's: the ranking metric itself,
    so that sorting by the score (descending) is the rank order; ``score_ci`` is the
    interval of S mapped the same way.  Then add the ``overall`` section (:func:`overall`).

    The anchor S_ref comes from the board's own rows when the reference is on it, else from
    ``anchors`` (``{track: {"entry", "rmse_true_scaled"}}``, :func:`score_anchors_of` of the
    committed board); anchors are stored in ``board["score_anchors"]``.  Without one the
    score is None.
    """
    board["score_anchors"] = {}
    board["pairs"] = {}
    for track in board["tracks"]:
        rows = rows_of(board, track)
        anchor = _anchor(rows) or (anchors or {}).get(track)
        if anchor is not None:
            board["score_anchors"][track] = anchor
        for summary in rows.values():
            _score(summary, anchor)
        board["pairs"][track] = neighbour_pairs(board, track)
    board["overall"] = overall(board)


def score_anchors_of(board: dict, tracks) -> dict:
    """``{track: {"entry", HEADLINE, "floor"}}`` of a (committed) board of this
    :data:`SCHEMA`, where known: its reference row's headline and its floor, else its stored
    anchor (a ``--policy`` board's)."""
    anchors = {}
    if board.get("schema") != SCHEMA:
        return anchors
    for track in tracks:
        section = board.get("tracks", {}).get(track, {})
        anchor = _anchor(section) if isinstance(section, dict) else None
        stored = board.get("score_anchors", {}).get(track)
        if anchor is None and isinstance(stored, dict) and HEADLINE in stored:
            anchor = stored  # a --policy board: the anchor it took from its committed board
        if anchor is not None:
            anchors[track] = anchor
    return anchors


# ----------------------------------------------------------------------------- overall
def overall_matrix(per_run: list, references: list[float]) -> np.ndarray:
    """(runs, tracks) per-run scores ``100 × S_ref,t / S_run,t`` for
    :func:`experiments.stats.stratified_bootstrap`.

    ``per_run[t]`` are the per-run scaled RMSEs on track t (the same number of runs on every
    track; a controller's runs are its noise seeds, so row k holds the k-th seed of each
    track), ``references[t]`` the reference's scaled RMSE there.
    """
    if len(per_run) != len(references) or not per_run:
        raise ValueError(f"per_run: {len(per_run)} tracks, references: {len(references)}")
    runs = {len(r) for r in per_run}
    if len(runs) != 1:
        raise ValueError(f"per_run: different numbers of runs on the tracks {sorted(runs)}")
    rmse = np.array(per_run, dtype=float).T  # (runs, tracks)
    if not np.all(rmse > 0):
        raise ValueError("per_run: a scaled RMSE is not > 0")
    return 100.0 * np.asarray(references, dtype=float) / rmse


def overall(board: dict) -> dict:
    """Per entry on every track of the board: the IQM over (runs × tracks) of the per-run
    scores, its 95 % interval by rliable's stratified bootstrap (runs resampled within each
    track) and ``n`` (runs per track).  Entries missing from a track, without per-run values
    (a row copied from a schema-1 board) or with different numbers of runs on the tracks are
    left out; without a score anchor on every track the section is empty."""
    tracks = tracks_of(board)
    if not tracks or any(t not in board.get("score_anchors", {}) for t in tracks):
        return {}
    rows = {t: rows_of(board, t) for t in tracks}
    references = [board["score_anchors"][t][HEADLINE] for t in tracks]
    out = {}
    per_run = HEADLINE + "_per_run"
    for name in rows[tracks[0]]:
        summaries = [rows[t].get(name) for t in tracks]
        if any(s is None or per_run not in s or is_floor(s) for s in summaries):
            continue
        try:
            scores = overall_matrix([s[per_run] for s in summaries], references)
        except ValueError:
            continue
        out[name] = {"family": summaries[0].get("family", ""), "iqm": iqm(scores),
                     "iqm_ci": list(stratified_bootstrap(scores, iqm)),
                     "n": int(scores.shape[0]), "tracks": tracks}
    return out


# ----------------------------------------------------------------------------- pairs
def neighbour_pairs(board: dict, track: str) -> list[dict]:
    """The paired difference of the headline between each two neighbours in rank on
    ``track`` whose runs are the same noise seeds (controllers: one episode per seed; a
    learned entry's runs are training seeds, not paired): ``better - worse`` per seed, its
    mean and its 95 % percentile bootstrap interval over the seeds.  An interval that holds 0
    says the board cannot order the two."""
    rows = board["tracks"][track]
    episodes = board.get("episodes", {}).get(track, {})
    paired = [e for e in rank_order(rows) if rows[e].get("unit") == RUN_UNITS[False]
              and e in episodes]
    out = []
    for better, worse in zip(paired, paired[1:], strict=False):
        a, b = (dict(zip(*_seed_values(episodes[e]), strict=True)) for e in (better, worse))
        seeds = sorted(set(a) & set(b))
        if len(seeds) < 2:
            continue
        diff = np.array([a[k] - b[k] for k in seeds])
        out.append({"better": better, "worse": worse, "difference": float(diff.mean()),
                    "ci": list(stratified_bootstrap(diff, np.mean)), "n": len(seeds)})
    return out


def _seed_values(episodes: list[dict]) -> tuple[list[int], list[float]]:
    """(seeds, the scaled tracking-phase RMSE of each) of a controller's episodes."""
    return [r["seed"] for r in episodes], _scaled(episodes, "rmse_tracking").tolist()


# ----------------------------------------------------------------------------- the board
def _is_learned(entry: str) -> bool:
    """An agent (its variants are training runs), not a built-in entry or a user's policy."""
    return not is_builtin(entry) and not entry.startswith(USER)


def assemble(jobs: list[EpisodeJob], records: dict[str, dict],
             families: dict[str, str] | None = None) -> dict:
    """The board (``schema``, ``tracks`` summaries and the ``episodes`` section) of the jobs'
    records.  ``families``: entry -> family label of the agents (from their runs' metadata,
    :func:`~experiments.leaderboard.entries.agent_summary`); any other entry's family comes
    from its name (:func:`~experiments.leaderboard.entries.family_of`)."""
    episodes: dict = {}
    for job in jobs:
        rec = records[job.key]
        episodes.setdefault(job.cell, {}).setdefault(job.entry, []).append(
            {k: rec[k] for k in EPISODE_FIELDS})
    families = families or {}

    def summary(entry: str, rs: list[dict]) -> dict:
        family = families[entry] if entry in families else family_of(entry)
        return summarize(rs, family=family, learned=_is_learned(entry))

    return {"schema": SCHEMA,
            "tracks": {t: {e: summary(e, rs) for e, rs in es.items()}
                       for t, es in episodes.items()},
            "episodes": episodes}
