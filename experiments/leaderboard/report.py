"""The board as Markdown (the overall aggregate, then one table per track, ranked by the
scaled true RMSE, whose score says the same) and as a figure; writing ``leaderboard.json``,
``.md`` and ``.png`` together."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic
from experiments.leaderboard.entries import (
    FAMILY_ORDER,
    REFERENCE,
    TRACKS,
    family_of,
    find_entry,
)
from experiments.leaderboard.summary import (
    COMMITTED,
    ERROR_SCALE,
    rank_order,
    rows_of,
    tracks_of,
)

#: The table's columns, after the rank and the entry (the scaled RMSE stays the first number:
#: the rank's metric).
_COLUMNS = ("family", "scaled [95 % CI]", "score [95 % CI]", "n", "per seed",
            "true RMSE x, y, φ", "measured RMSE x, y, φ", "return IQM [95 % CI]", "max abs(u)",
            "TV(u)", "saturation", "in box", "failures", "compute [µs]", "episodes")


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
    return [
        "Produced by `python -m experiments.leaderboard`.  Rows are ranked by the *scaled* "
        "true RMSE, the mean over the axes of RMSE / error_scale "
        f"(error_scale = {', '.join(f'{1e3 * s:g}' for s in ERROR_SCALE)} mm, mm, mrad, "
        "the env's reward scale); *score* = 100 × (scaled RMSE of "
        f"`{ref}` on the track) / (the entry's scaled RMSE): 100 = `{ref}`, higher is "
        "better, the same order as the rank.  Intervals are 95 % percentile-bootstrap "
        "intervals over *n* runs, rliable's unit: an agent's runs are its training seeds "
        "(each scored by the mean over its evaluation episodes; per seed = those means), a "
        "controller's are its noise seeds (one episode each); the score's interval is the "
        "RMSE's, mapped.  *Overall* = the IQM over runs × tracks of the per-run scores, with "
        "rliable's stratified bootstrap (runs resampled within each track), for the entries "
        "on every track.  True RMSE per axis in mm, mm, mrad; measured RMSE is paper "
        "eq. (40); return IQM = the IQM of the runs' mean returns; max |u| and TV(u) in N·m; "
        "saturation = share of steps with a drive at its limit; in box = share of steps with "
        "the whole true state inside the filter's box (MPC entries; privileged evaluation, "
        "`experiments.containment`; for a Kalman filter the box of the uniform density with "
        "its variances); episodes = evaluation episodes summarised.", ""]


def _fmt_ci(value, ci, digits: int) -> str:
    """``value [lo, hi]`` with ``digits`` decimals, ``–`` for a missing value or bound."""
    if value is None:
        return "–"
    if not ci or None in ci:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def _row(rank: int, name: str, s: dict) -> str:
    """One line of a track's table (a row copied from an older board may lack fields)."""
    per_seed = s.get("rmse_true_scaled_per_variant", {})
    seeds = " / ".join(f"{v:.4f}" for v in per_seed.values()) if len(per_seed) > 1 else "–"
    box = s.get("containment")
    in_box = "–" if box is None else f"{100 * box[-1]:.1f} %"
    cells = [
        str(rank), name, s.get("family") or family(name),
        _fmt_ci(s["rmse_true_scaled"], s["rmse_true_scaled_ci"], 4),
        _fmt_ci(s.get("score"), s.get("score_ci"), 1), str(s.get("n", "–")), seeds,
        _fmt3(s["rmse_true_mm"]), _fmt3(s["rmse_measured_mm"]),
        _fmt_ci(s["return_iqm"], s["return_iqm_ci"], 1), f"{s['max_abs_u']:.3g}",
        f"{s['tv_u']:.3g}", f"{100 * s['saturation']:.0f} %", in_box,
        f"{100 * s['failure_rate']:.0f} %", f"{s['median_compute_us']:.0f}",
        str(s.get("episodes", s.get("runs", "–"))),
    ]
    return "| " + " | ".join(cells) + " |"


def _track_table(board: dict, track: str) -> list[str]:
    """The section of one track: its settings and its entries ranked by scaled RMSE."""
    entries = rows_of(board, track)
    env_id, kwargs, seed0 = TRACKS[track]
    settings = "".join(f", {k}={v}" for k, v in kwargs.items())
    lines = [f"## Track `{track}`", "",
             f"`{env_id}`{settings}; evaluation seeds from {seed0}.", "",
             "| # | entry | " + " | ".join(_COLUMNS) + " |",
             "|---" * (len(_COLUMNS) + 2) + "|"]
    lines += [_row(rank, name, entries[name])
              for rank, name in enumerate(rank_order(entries), 1)]
    return [*lines, ""]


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
    order = {f: k for k, f in enumerate(FAMILY_ORDER)}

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


def _fmt3(v) -> str:
    return ", ".join(f"{x:.3f}" for x in v)


#: Colours of the figure, one per family of entries (:data:`~experiments.leaderboard.
#: entries.FAMILY_ORDER`).
FAMILIES = dict(zip(FAMILY_ORDER, ("C0", "C2", "0.5", "C3", "C1", "C5", "C4", "C6"),
                    strict=True))


def family(entry: str) -> str:
    """The family label of an entry by its name (a key of :data:`FAMILIES`); a summary's
    ``family`` field, read from an agent's metadata, takes precedence where present."""
    return family_of(entry.removesuffix(f" {COMMITTED}"))


def _family_of_row(name: str, summary: dict) -> str:
    """A row's family in the figure: the summary's, else by name; an unknown one (a newer
    board) is drawn as ``user``'s."""
    fam = summary.get("family") or family(name)
    return fam if fam in FAMILIES else FAMILY_ORDER[-1]


def plot(board: dict):
    """The board as a matplotlib figure (one panel per track, rows in rank order, one colour
    per family with a legend, the 95 % intervals as bars); the caller saves it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = tracks_of(board)
    rows = max(len(rows_of(board, t)) for t in tracks)
    fig, axes = plt.subplots(1, len(tracks), figsize=(5 * len(tracks), 0.35 * rows + 1.5),
                             squeeze=False)
    handles: dict = {}
    for ax, track in zip(axes[0], tracks, strict=True):
        entries = rows_of(board, track)
        order = rank_order(entries)[::-1]
        means = np.array([entries[e]["rmse_true_scaled"] for e in order])
        ci = np.array([entries[e]["rmse_true_scaled_ci"] for e in order])
        y = np.arange(len(order))
        for k, name in enumerate(order):
            fam = _family_of_row(name, entries[name])
            handles[fam] = ax.errorbar(
                means[k], y[k], xerr=[[means[k] - ci[k, 0]], [ci[k, 1] - means[k]]], fmt="o",
                capsize=3, color=FAMILIES[fam])
        ax.set_yticks(y, order, fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("scaled true RMSE: mean over axes of RMSE / error_scale (log)")
        ax.set_title(f"track {track}")
        ax.grid(alpha=0.3, which="both")
    names = [f for f in FAMILIES if f in handles]
    fig.legend([handles[f] for f in names], names, loc="lower center", ncol=len(names),
               fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.3 / fig.get_figheight(), 1, 1))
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


if __name__ == "__main__":
    from experiments.nocli import no_command_line

    no_command_line("experiments.leaderboard.report", "python -m experiments.leaderboard")
