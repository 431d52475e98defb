"""Statistics of the board: one summary per entry and track from its episodes (intervals
over the right unit), the normalised score, and the board itself from the records."""

from __future__ import annotations

import numpy as np

from experiments.leaderboard.entries import REFERENCE, SCORE_ZERO, TRACKS, find_entry
from experiments.leaderboard.records import EPISODE_FIELDS, EpisodeJob
from experiments.stats import iqm, stratified_bootstrap
from pkm_env import DEFAULT_ERROR_SCALE

#: Per-axis scale of the headline metric: the env's default ``error_scale`` (x, y [m], φ [rad]),
#: the same scale its reward uses.  The mean over axes of RMSE_i / ERROR_SCALE_i is
#: dimensionless: no metric here averages metres with radians.
ERROR_SCALE = DEFAULT_ERROR_SCALE
#: Suffix of the reference rows a ``--policy`` board copies from the committed board.
COMMITTED = "(committed)"


def score_matrix(episodes: list[dict], values) -> np.ndarray:
    """Scores in rliable's (runs, tasks) layout for :func:`experiments.stats.
    stratified_bootstrap`.

    ``values[i]`` belongs to ``episodes[i]``.  An entry with one variant (a controller: its
    randomness is the measurement noise) gives ``(episodes, 1)`` — runs are the noise seeds.
    An entry with several variants (an agent's training seeds) gives ``(variants, seeds)`` —
    runs are training seeds, the evaluation episodes (shared seeds) are the tasks; every
    variant must have been evaluated on the same seeds.
    """
    by_variant: dict[str, dict[int, float]] = {}
    for ep, v in zip(episodes, values, strict=True):
        by_variant.setdefault(ep["variant"], {})[ep["seed"]] = v
    if len(by_variant) == 1:
        (cells,) = by_variant.values()
        return np.array([cells[k] for k in sorted(cells)])[:, None]
    seeds = sorted(next(iter(by_variant.values())))
    for variant, cells in by_variant.items():
        if sorted(cells) != seeds:
            raise ValueError(f"variant {variant!r} was evaluated on seeds {sorted(cells)}, "
                             f"the others on {seeds}: no (runs, tasks) matrix")
    return np.array([[by_variant[v][k] for k in seeds] for v in sorted(by_variant)])


def summarize(episodes: list[dict]) -> dict:
    """Aggregate one entry on one track from its episodes (``EPISODE_FIELDS`` suffice).

    Intervals are 95 % stratified-bootstrap intervals over the right unit (see
    :func:`score_matrix`): training seeds for agents, noise seeds for controllers.
    """
    if not episodes:
        raise ValueError("summarize: no episodes")
    true = np.array([r["rmse_true"] for r in episodes])  # (episodes, 3) [m, m, rad]
    scaled = (true / np.asarray(ERROR_SCALE)).mean(axis=1)  # dimensionless, per episode
    returns = np.array([r["return"] for r in episodes], dtype=float)
    per_variant: dict[str, list[float]] = {}
    for r, m in zip(episodes, scaled, strict=True):
        per_variant.setdefault(r["variant"], []).append(float(m))
    return {
        "runs": len(episodes),
        "variants": sorted(per_variant),
        "rmse_true_mm": (1e3 * true.mean(axis=0)).tolist(),
        "rmse_true_scaled": float(scaled.mean()),
        "rmse_true_scaled_ci": list(stratified_bootstrap(score_matrix(episodes, scaled),
                                                         np.mean)),
        "rmse_true_scaled_per_variant": {v: float(np.mean(ms))
                                         for v, ms in sorted(per_variant.items())},
        "rmse_measured_mm": (1e3 * np.array([r["rmse_measured"] for r in episodes])
                             .mean(axis=0)).tolist(),
        "return_iqm": iqm(returns),
        "return_iqm_ci": list(stratified_bootstrap(score_matrix(episodes, returns), iqm)),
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


def tracks_of(board: dict) -> list[str]:
    """The board's tracks in :data:`TRACKS` order (a JSON file returns its keys sorted)."""
    return [t for t in TRACKS if t in board["tracks"]]


def rows_of(board: dict, track: str) -> dict:
    """The summaries of one track, with the reference copied from the committed board."""
    rows = dict(board["tracks"][track])
    for name, summary in board.get("reference", {}).get(track, {}).items():
        rows[f"{name} {COMMITTED}"] = summary
    return rows


def _anchor(rows: dict) -> dict | None:
    """``{"zero", "reference"}`` mean returns of the two anchor rows, if both are among
    ``rows`` (under their names or aliases)."""
    zero, reference = find_entry(rows, SCORE_ZERO), find_entry(rows, REFERENCE)
    if zero is None or reference is None:
        return None
    return {"zero": rows[zero]["return_mean"], "reference": rows[reference]["return_mean"]}


def add_scores(board: dict, anchors: dict | None = None) -> None:
    """Give every summary a ``score`` = 100 (R - R_zero) / (R_ref - R_zero), R the mean
    return on that track, R_zero of the zero-torque policy, R_ref of the reference MPC.

    The anchors come from the board's own rows when both are on it, else from ``anchors``
    (``{track: {"zero": R_zero, "reference": R_ref}}``, e.g. of the committed board); they
    are stored in ``board["score_anchors"]``.  Without anchors the score is None.
    """
    board["score_anchors"] = {}
    for track, entries in board["tracks"].items():
        anchor = _anchor(rows_of(board, track))
        if anchor is None:
            anchor = (anchors or {}).get(track)
        if anchor is not None:
            board["score_anchors"][track] = anchor
        span = None if anchor is None else anchor["reference"] - anchor["zero"]
        for summary in entries.values():
            summary["score"] = None if not span else float(
                100.0 * (summary["return_mean"] - anchor["zero"]) / span)


def score_anchors_of(board: dict, tracks) -> dict:
    """``{track: {"zero", "reference"}}`` mean returns of a (committed) board, where known."""
    anchors = {}
    for track in tracks:
        anchor = _anchor(board.get("tracks", {}).get(track, {}))
        if anchor is not None:
            anchors[track] = anchor
        elif track in board.get("score_anchors", {}):
            anchors[track] = board["score_anchors"][track]
    return anchors


def assemble(jobs: list[EpisodeJob], records: dict[str, dict]) -> dict:
    """The board (``tracks`` summaries and the ``episodes`` section) of the jobs' records."""
    episodes: dict = {}
    for job in jobs:
        rec = records[job.key]
        episodes.setdefault(job.track, {}).setdefault(job.entry, []).append(
            {k: rec[k] for k in EPISODE_FIELDS})
    return {"tracks": {t: {e: summarize(rs) for e, rs in es.items()}
                       for t, es in episodes.items()},
            "episodes": episodes}
