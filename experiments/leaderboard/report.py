"""The board as Markdown (the overall aggregate, then one table per track with its floors,
ranked by the scaled tracking-phase RMSE, whose score says the same) and as a figure;
writing ``leaderboard.json``, ``.md`` and ``.png`` together."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from controllers import families as family_table
from experiments.evaluation import SETTLING_BAND, SETTLING_STEPS
from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic
from experiments.leaderboard.entries import (
    REFERENCE,
    TRACKS,
    family_of,
    find_entry,
)
from experiments.leaderboard.summary import (
    COMMITTED,
    ERROR_SCALE,
    HEADLINE,
    TS,
    floor_order,
    rank_order,
    row_order,
    rows_of,
    tracks_of,
)

#: The table's columns, after the rank and the entry (the headline, the scaled tracking-phase
#: RMSE, stays the first number: the rank's metric).
_COLUMNS = ("family", "tracking [95 % CI]", "score [95 % CI]", "gap closed",
            "whole episode [95 % CI]", "transient", "settling [s]", "n", "per seed",
            "tracking RMSE x, y, φ", "true RMSE x, y, φ", "measured RMSE x, y, φ",
            "return IQM [95 % CI]", "max abs(u)", "TV(u)", "saturation", "in box", "failures",
            "compute [µs]", "episodes")


def reference_label(board: dict) -> str:
    """The name the board gives the reference policy: its canonical name, or the old one a
    board written before the naming grammar uses."""
    sections = [*board["tracks"].values(), *board.get("reference", {}).values()]
    for rows in sections:
        name = find_entry(rows, REFERENCE)
        if name is not None:
            return name
    return REFERENCE


def _legend(board: dict) -> list[str]:
    """The paragraph under the title: what every column means."""
    ref = reference_label(board)
    scale = ", ".join(f"{1e3 * s:g}" for s in ERROR_SCALE)
    return [
        "Produced by `python -m experiments.leaderboard`.  Rows are ranked by the *scaled "
        "tracking-phase* true RMSE (*tracking*): the true RMSE over the steps after the first "
        f"{SETTLING_STEPS} ({SETTLING_STEPS * TS:g} s, the transient from the initial offset), "
        f"the mean over the axes of RMSE / error_scale (error_scale = {scale} mm, mm, mrad, the "
        "env's reward scale).  A failed episode counts every step it did not run as an error "
        "of max_tracking_error on every axis.  *score* = 100 × (tracking of "
        f"`{ref}` on the track) / (the entry's tracking): 100 = `{ref}`, higher is better, the "
        "same order as the rank.  The **floor** rows (family *oracle*) are privileged: the "
        "constrained reference MPC fed the simulator's true state instead of an estimate (and, "
        "`-true-model`, the simulated masses); they are never ranked.  *gap closed* = (tracking "
        "of the reference − the entry's) / (the reference's − the floor's): 0 = the reference, "
        "1 = the floor.  *whole episode* = the scaled true RMSE over all steps (the headline "
        f"before pkm-track 0.3); *transient* = the same over the first {SETTLING_STEPS} steps; "
        "*settling* = the median over episodes of the time after which the true error stays "
        f"within the band {SETTLING_BAND:g} of the scaled error norm, sqrt(mean over axes of "
        "(error / error_scale)²), to the end (– if the median episode never does).  "
        "Intervals are 95 % percentile-bootstrap "
        "intervals over *n* runs, rliable's unit: an agent's runs are its training seeds "
        "(each scored by the mean over its evaluation episodes; per seed = those means), a "
        "controller's are its noise seeds (one episode each); the score's interval is the "
        "tracking interval, mapped.  *Overall* = the IQM over runs × tracks of the per-run "
        "scores, with rliable's stratified bootstrap (runs resampled within each track), for "
        "the ranked entries on every track.  RMSE per axis in mm, mm, mrad; measured RMSE is "
        "paper eq. (40); return IQM = the IQM of the runs' mean returns; max |u| and TV(u) in "
        "N·m; saturation = share of steps with a drive at its limit; in box = share of steps "
        "with the whole true state inside the filter's box (MPC entries; privileged "
        "evaluation, `experiments.containment`; for a Kalman filter the box of the uniform "
        "density with its variances); episodes = evaluation episodes summarised.  Under each "
        "track, *neighbours in rank* gives the paired difference of the tracking RMSE between "
        "controllers next to each other (per noise seed): an interval holding 0 means the "
        "board cannot order them.", ""]


def _fmt_ci(value, ci, digits: int) -> str:
    """``value [lo, hi]`` with ``digits`` decimals, ``–`` for a missing value or bound."""
    if value is None:
        return "–"
    if not ci or None in ci:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def _fmt_sig(value, ci) -> str:
    """``value [lo, hi]`` to 3 significant digits (a floor is 100x below the others)."""
    return f"{value:.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"


def _row(rank, name: str, s: dict) -> str:
    """One line of a track's table (``rank``: a number, or ``floor`` for an oracle)."""
    per_seed = s.get("rmse_tracking_scaled_per_variant", {})
    seeds = " / ".join(f"{v:.4f}" for v in per_seed.values()) if len(per_seed) > 1 else "–"
    box = s.get("containment")
    in_box = "–" if box is None else f"{100 * box[-1]:.1f} %"
    gap = s.get("gap_closed")
    settling = s.get("settling_time_s")
    cells = [
        str(rank), name, s.get("family") or family(name),
        _fmt_sig(s["rmse_tracking_scaled"], s["rmse_tracking_scaled_ci"]),
        _fmt_ci(s.get("score"), s.get("score_ci"), 1),
        "–" if gap is None else f"{100 * gap:.0f} %",
        _fmt_ci(s["rmse_true_scaled"], s["rmse_true_scaled_ci"], 4),
        f"{s['rmse_transient_scaled']:.4f}", "–" if settling is None else f"{settling:.2f}",
        str(s.get("n", "–")), seeds,
        _fmt3(s["rmse_tracking_mm"]), _fmt3(s["rmse_true_mm"]), _fmt3(s["rmse_measured_mm"]),
        _fmt_ci(s["return_iqm"], s["return_iqm_ci"], 1), f"{s['max_abs_u']:.3g}",
        f"{s['tv_u']:.3g}", f"{100 * s['saturation']:.0f} %", in_box,
        f"{100 * s['failure_rate']:.0f} %", f"{s['median_compute_us']:.0f}",
        str(s.get("episodes", s.get("runs", "–"))),
    ]
    return "| " + " | ".join(cells) + " |"


def _pairs_table(board: dict, track: str) -> list[str]:
    """Neighbours in rank on one track: the paired tracking difference and its interval."""
    pairs = board.get("pairs", {}).get(track) or []
    if not pairs:
        return []
    lines = ["Neighbours in rank (controllers, paired over the noise seeds): tracking of the "
             "better minus the worse, 95 % interval; *ordered* if the interval excludes 0.", "",
             "| better | worse | difference [95 % CI] | ordered |", "|---|---|---|---|"]
    lines += [f"| {p['better']} | {p['worse']} | {_fmt_sig(p['difference'], p['ci'])} | "
              f"{'yes' if p['ci'][1] < 0 else 'no'} |" for p in pairs]
    return [*lines, ""]


def _track_table(board: dict, track: str) -> list[str]:
    """The section of one track: its settings, its floors, its entries ranked by the
    headline, and the paired differences of neighbours in rank."""
    entries = rows_of(board, track)
    env_id, kwargs, seed0 = TRACKS[track]
    settings = "".join(f", {k}={v}" for k, v in kwargs.items())
    lines = [f"## Track `{track}`", "",
             f"`{env_id}`{settings}; evaluation seeds from {seed0}.", "",
             "| # | entry | " + " | ".join(_COLUMNS) + " |",
             "|---" * (len(_COLUMNS) + 2) + "|"]
    lines += [_row("floor", name, entries[name]) for name in floor_order(entries)]
    lines += [_row(rank, name, entries[name])
              for rank, name in enumerate(rank_order(entries), 1)]
    return [*lines, "", *_pairs_table(board, track)]


def _overall_table(board: dict) -> list[str]:
    """The overall section: per entry on every track, the IQM of its per-run scores."""
    rows = board.get("overall") or {}
    if not rows:
        return []
    tracks = ", ".join(f"`{t}`" for t in tracks_of(board))
    lines = ["## Overall (IQM of the score over tracks)", "",
             f"Tracks {tracks}; n = runs per track.", "",
             "| # | entry | family | IQM [95 % CI] | n |", "|---|---|---|---|---|"]
    order = sorted(rows, key=lambda e: (-rows[e]["iqm"], e))
    lines += [f"| {rank} | {name} | {rows[name]['family'] or family(name)} | "
              f"{_fmt_ci(rows[name]['iqm'], rows[name]['iqm_ci'], 1)} | {rows[name]['n']} |"
              for rank, name in enumerate(order, 1)]
    return [*lines, ""]


def _entries_table(board: dict) -> list[str]:
    """The closing section: what every entry is, by family; for an agent, what it was
    trained on (environment, its arguments, the machine) and its budget."""
    descriptions = board.get("meta", {}).get("descriptions") or {}
    if not descriptions:
        return []
    families = {}
    for track in tracks_of(board):
        families.update({name: s.get("family") or family(name)
                         for name, s in rows_of(board, track).items()})
    order = {f: k for k, f in enumerate(family_table.LABELS)}

    def key(name):
        fam = families.get(name) or family(name)
        return order.get(fam, len(order)), name

    lines = ["## Entries", "", "| entry | family | what it is |", "|---|---|---|"]
    lines += [f"| {name} | {families.get(name) or family(name)} | {descriptions[name]} |"
              for name in sorted(descriptions, key=key)]
    return [*lines, ""]


def format_markdown(board: dict) -> str:
    """``leaderboard.md``: the legend, the overall table, one table per track, then what
    every entry is."""
    lines = ["# PKMTrack leaderboard", "", *_legend(board)]
    if board.get("reference"):
        lines += [f"Rows marked *{COMMITTED}* are copied from the committed board, not "
                  "recomputed.", ""]
    lines += _overall_table(board)
    for track in tracks_of(board):
        lines += _track_table(board, track)
    lines += _entries_table(board)
    return "\n".join(lines)


#: Entries the headline table always shows (when on the board) beside the top of the rank.
HEADLINE_ALWAYS = (REFERENCE, "mpc-positional-set-point")


def headline_table(board: dict, top: int = 8) -> str:
    """The README's headline: per track the scaled tracking-phase RMSE of the floor (the
    oracle), of the ``top`` entries of the overall rank, of the reference and Exp. 1 and of
    the best learned entry (each ``value (#rank, gap closed)``), and their overall IQM;
    Markdown."""
    tracks = tracks_of(board)
    overall = board.get("overall") or {}
    order = sorted(overall, key=lambda e: (-overall[e]["iqm"], e))
    learned = [e for e in order if overall[e]["family"] in family_table.LEARNED]
    shown = list(dict.fromkeys([*order[:top], *[e for e in HEADLINE_ALWAYS if e in overall],
                                *learned[:1]]))
    ranks = {t: {e: k for k, e in enumerate(rank_order(rows_of(board, t)), 1)} for t in tracks}
    lines = ["| entry | family | " + " | ".join(f"`{t}`" for t in tracks) + " | overall IQM |",
             "|---|---|" + "---|" * len(tracks) + "---|"]
    floors = [floor_order(rows_of(board, t)) for t in tracks]
    if all(floors):
        name = floors[0][0]
        cells = [f"{rows_of(board, t)[name][HEADLINE]:.2g}" for t in tracks]
        lines.append(f"| *floor: {name}* | oracle | " + " | ".join(cells) + " | – |")
    for name in shown:
        cells = []
        for t in tracks:
            row = rows_of(board, t).get(name)
            gap = None if row is None else row.get("gap_closed")
            closed = "" if gap is None else f", {100 * gap:+.0f} %"
            cells.append("–" if row is None else
                         f"{row[HEADLINE]:.4f} (#{ranks[t][name]}{closed})")
        lines.append(f"| {name} | {overall[name]['family']} | " + " | ".join(cells)
                     + f" | {overall[name]['iqm']:.1f} |")
    return "\n".join(lines)


def _fmt3(v) -> str:
    return ", ".join(f"{x:.3f}" for x in v)


def family(entry: str) -> str:
    """The family label of an entry by its name (:data:`controllers.families.LABELS`); a summary's
    ``family`` field, read from an agent's metadata, takes precedence where present."""
    return family_of(entry.removesuffix(f" {COMMITTED}"))


def _family_of_row(name: str, summary: dict) -> str:
    """A row's family in the figure: the summary's, else by name; an unknown one (a newer
    board) is drawn as ``user``'s."""
    fam = summary.get("family") or family(name)
    return fam if fam in family_table.LABELS else family_table.USER


def _log_ticks(ax) -> None:
    """Legible log ticks: a label at 1, 2 and 5 of each decade when the axis spans two decades
    or less (a --policy board, a few rows close together), at the decades otherwise; never
    the minor labels matplotlib crowds together."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    lo, hi = ax.get_xlim()
    subs = (1.0, 2.0, 5.0) if np.log10(hi / lo) <= 2 else (1.0,)
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=subs))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())


def plot(board: dict):
    """The board as a matplotlib figure: one panel per track, the headline of every ranked
    entry with its 95 % interval, one colour per family with a legend, the rows in one order
    on every panel (:func:`~experiments.leaderboard.summary.row_order`), each track's floor
    (the oracle) as a dashed line; the caller saves it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = tracks_of(board)
    order = row_order(board)[::-1]  # best at the top
    fig, axes = plt.subplots(1, len(tracks), figsize=(4.2 * len(tracks) + 2.8,
                                                      0.3 * len(order) + 1.8),
                             squeeze=False, sharey=True)
    handles: dict = {}
    y = np.arange(len(order))
    for ax, track in zip(axes[0], tracks, strict=True):
        entries = rows_of(board, track)
        for k, name in enumerate(order):
            if name not in entries:
                continue
            s = entries[name]
            mean, (lo, hi) = s[HEADLINE], s[HEADLINE + "_ci"]
            fam = _family_of_row(name, s)
            handles[fam] = ax.errorbar(mean, y[k], xerr=[[mean - lo], [hi - mean]], fmt="o",
                                       capsize=3, color=family_table.colour(fam))
        for name in floor_order(entries)[:1]:
            handles["oracle"] = ax.axvline(entries[name][HEADLINE], linestyle="--", linewidth=1,
                                           color=family_table.colour(family_table.ORACLE))
        ax.set_xscale("log")
        _log_ticks(ax)
        ax.set_xlabel("scaled tracking-phase true RMSE (log)")
        ax.set_title(f"track {track}")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_yticks(y, order, fontsize=8)
    names = [f for f in family_table.LABELS if f in handles]
    labels = ["oracle (floor, true state)" if f == "oracle" else f for f in names]
    fig.legend([handles[f] for f in names], labels, loc="lower center", ncol=len(names),
               fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.35 / fig.get_figheight(), 1, 1))
    return fig


def write_board(board: dict, out: Path) -> str:
    """Write leaderboard.json, .md and .png into ``out`` as one atomic output (renamed into
    place together once all are complete); returns the Markdown."""
    md = format_markdown(board)
    names = ["leaderboard.json", "leaderboard.md"]
    with_png = importlib.util.find_spec("matplotlib") is not None
    if with_png:
        names.append("leaderboard.png")
    else:
        print("matplotlib not installed: no leaderboard.png", file=sys.stderr)
    with atomic_outputs(*(out / n for n in names)) as temps:
        write_json_atomic(temps[0], board)
        temps[1].write_text(md + "\n")
        if with_png:
            import matplotlib.pyplot as plt

            fig = plot(board)
            try:
                save_figure_atomic(fig, temps[2], format="png", dpi=100)
            finally:
                plt.close(fig)
    return md
