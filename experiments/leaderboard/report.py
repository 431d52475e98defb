"""The board as Markdown (one table per track, sorted by the mean true RMSE) and as a figure;
writing ``leaderboard.json``, ``.md`` and ``.png`` together."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from controllers import registry
from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic
from experiments.leaderboard.entries import (
    AGENT_NAMES,
    REFERENCE,
    SCORE_ZERO,
    TRACKS,
    USER,
    canonical,
    find_entry,
    is_builtin,
)
from experiments.leaderboard.summary import COMMITTED, ERROR_SCALE, rows_of, tracks_of

#: The table's columns, after the rank and the entry.
_COLUMNS = ("true RMSE x, y, φ", "scaled [95 % CI]", "per seed", "score", "measured RMSE x, y, φ",
            "return IQM [95 % CI]", "max abs(u)", "TV(u)", "saturation", "in box", "failures",
            "compute [µs]", "runs")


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
    return [
        "Produced by `python -m experiments.leaderboard`.  True-output RMSE per axis "
        "(mm, mm, mrad); *scaled* = the mean over the axes of RMSE / error_scale "
        f"(error_scale = {', '.join(f'{1e3 * s:g}' for s in ERROR_SCALE)} mm, mm, mrad, "
        "the env's reward scale), with a 95 % stratified-bootstrap interval (rliable's "
        "convention: resampling training seeds for agents, noise seeds for "
        "controllers); per seed = the scaled RMSE of each training seed of an agent; "
        f"score = 100 (R - R_zero) / (R_ref - R_zero) of the mean return R (D4RL's "
        f"normalisation: 0 = `{SCORE_ZERO}`, 100 = `{reference_label(board)}`); "
        "measured RMSE is paper eq. (40); return IQM with its 95 % interval; max |u| and "
        "TV(u) in N·m; saturation = share of steps with a drive at its limit; in box = share "
        "of steps with the whole true state inside the filter's box (MPC entries; "
        "privileged evaluation, `experiments.containment`; for a Kalman filter the box of "
        "the uniform density with its variances).", ""]


def _row(rank: int, name: str, s: dict) -> str:
    """One line of a track's table."""
    lo, hi = s["rmse_true_scaled_ci"]
    rlo, rhi = s["return_iqm_ci"]
    per_seed = s.get("rmse_true_scaled_per_variant", {})
    seeds = " / ".join(f"{v:.4f}" for v in per_seed.values()) if len(per_seed) > 1 else "–"
    score = "–" if s.get("score") is None else f"{s['score']:.1f}"
    box = s.get("containment")
    in_box = "–" if box is None else f"{100 * box[-1]:.1f} %"
    return (
        f"| {rank} | {name} | {_fmt3(s['rmse_true_mm'])} | "
        f"{s['rmse_true_scaled']:.4f} [{lo:.4f}, {hi:.4f}] | {seeds} | {score} | "
        f"{_fmt3(s['rmse_measured_mm'])} | {s['return_iqm']:.1f} [{rlo:.1f}, {rhi:.1f}] | "
        f"{s['max_abs_u']:.3g} | {s['tv_u']:.3g} | {100 * s['saturation']:.0f} % | "
        f"{in_box} | "
        f"{100 * s['failure_rate']:.0f} % | {s['median_compute_us']:.0f} | {s['runs']} |"
    )


def _track_table(board: dict, track: str) -> list[str]:
    """The section of one track: its settings and its entries ranked by scaled RMSE."""
    entries = rows_of(board, track)
    env_id, kwargs, seed0 = TRACKS[track]
    settings = "".join(f", {k}={v}" for k, v in kwargs.items())
    lines = [f"## Track `{track}`", "",
             f"`{env_id}`{settings}; evaluation seeds from {seed0}.", "",
             "| # | entry | " + " | ".join(_COLUMNS) + " |",
             "|---" * (len(_COLUMNS) + 2) + "|"]
    order = sorted(entries, key=lambda e: (entries[e]["rmse_true_scaled"], e))
    lines += [_row(rank, name, entries[name]) for rank, name in enumerate(order, 1)]
    return [*lines, ""]


def format_markdown(board: dict) -> str:
    """``leaderboard.md``: the legend, then one table per track."""
    lines = ["# PKMTrack leaderboard", "", *_legend(board)]
    if board.get("reference"):
        lines += [f"Rows marked *{COMMITTED}* are copied from the committed board, not "
                  "recomputed.", ""]
    for track in tracks_of(board):
        lines += _track_table(board, track)
    return "\n".join(lines)


def _fmt3(v) -> str:
    return ", ".join(f"{x:.3f}" for x in v)


#: Colours of the figure, one per family of entries.
FAMILIES = {"set-filter MPC": "C0", "Kalman MPC": "C1", "classical": "C2", "learned": "C3",
            "trivial": "0.5", "user": "C4"}
#: The figure's family of each registry family (:data:`controllers.registry.FAMILIES`).
_FIGURE_FAMILY = {"classical": "classical", "floor": "trivial"}


def family(entry: str) -> str:
    """The family of an entry in the figure (a key of :data:`FAMILIES`)."""
    entry = entry.removesuffix(f" {COMMITTED}")
    if entry.startswith(USER):
        return "user"
    if entry in AGENT_NAMES:
        return "learned"
    if is_builtin(entry):
        kind = registry.spec(entry).family
        if kind == "mpc":
            return "Kalman MPC" if "kalman" in canonical(entry) else "set-filter MPC"
        return _FIGURE_FAMILY.get(kind, "learned")
    return "classical"


def plot(board: dict):
    """The board as a matplotlib figure (one panel per track, one colour per family, the
    95 % intervals as bars); the caller saves it."""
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
        order = sorted(entries, key=lambda e: (entries[e]["rmse_true_scaled"], e))[::-1]
        means = np.array([entries[e]["rmse_true_scaled"] for e in order])
        ci = np.array([entries[e]["rmse_true_scaled_ci"] for e in order])
        y = np.arange(len(order))
        for k, name in enumerate(order):
            fam = family(name)
            handles[fam] = ax.errorbar(
                means[k], y[k], xerr=[[means[k] - ci[k, 0]], [ci[k, 1] - means[k]]], fmt="o",
                capsize=3, color=FAMILIES[fam])
        ax.set_yticks(y, order, fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("mean over axes of true RMSE / error_scale (log)")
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
