"""The study as Markdown (the summary of tolerated ranges, the three answers, one table per
knob) and as one figure per knob; writing them all together."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from controllers import families
from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic
from experiments.robustness.study import METRIC, curve, level_text


def _range(r: list[float] | None, unit: str) -> str:
    if r is None:
        return "–"
    lo, hi = (level_text(v) for v in r)
    return f"{lo}{unit}" if lo == hi else f"{lo}–{hi}{unit}"


def _answers(study: dict) -> list[str]:
    a = study["answers"]
    lines = ["## Answers", ""]
    mass = a.get("mass_learned_beats_reference", "absent")
    if mass is None:
        top = max(study["knobs"]["mass_mismatch"]["levels"])
        lines.append(f"* **Mass mismatch at which a learned policy first beats the reference:** "
                     f"none on the grid (up to ×{top:g}).")
    elif mass != "absent":
        parts = [f"{e['entry']} {e['scaled']:.4f} [{e['ci'][0]:.4f}, {e['ci'][1]:.4f}] vs "
                 f"{e['reference']:.4f} [{e['reference_ci'][0]:.4f}, "
                 f"{e['reference_ci'][1]:.4f}]" + (" (intervals apart)" if e["separated"]
                                                     else " (intervals overlap)")
                 for e in mass["entries"]]
        lines.append(f"* **Mass mismatch at which a learned policy first beats the reference:** "
                     f"×{mass['level']:g}: " + "; ".join(parts) + ".")
    out = a.get("outliers_reference_doubles")
    if out:
        cross = out["interpolated_rate"]
        lines.append(
            "* **Outlier rate the reference's set filter tolerates before its RMSE doubles:** "
            f"nominal {out['nominal']:.4f}; at most {out['largest_rate_below_double']:g} per "
            "step on the grid" + (f", doubling at ≈ {cross:.3g} (interpolated)." if cross
                                   is not None else ", never doubling on the grid."))
    delay = a.get("delay_1_cost")
    if delay:
        parts = [f"{fam}: ×{row['ratio']:.2f} ({row['entry']}, {row['nominal']:.4f} → "
                 f"{row['delay_1']:.4f}" + (f", {row['failures']} failed" if row["failures"]
                                           else "") + ")"
                 for fam, row in delay["families"].items()]
        lines.append("* **What a one-step delay costs each family** (its best entry at delay 1, "
                     "ratio of the scaled tracking-phase RMSE to no delay): "
                     + "; ".join(parts) + ".")
    return lines + [""]


def _summary_table(study: dict) -> list[str]:
    knobs = list(study["knobs"])
    lines = ["## Tolerated ranges", "",
             f"Levels around the nominal one over which an entry stays at or below the scaled "
             f"tracking-phase true RMSE {study['threshold']:g} (the board's headline) with no "
             "failed episode.", "",
             "| entry | family | " + " | ".join(knobs) + " |",
             "|---|---|" + "---|" * len(knobs)]
    for entry, fam in study["families"].items():
        cells = [_range(study["tolerated"][k][entry], study["knobs"][k]["unit"]
                        if study["knobs"][k]["unit"] in ("×",) else "") for k in knobs]
        lines.append(f"| {entry} | {fam} | " + " | ".join(cells) + " |")
    return lines + [""]


def _knob_table(study: dict, name: str) -> list[str]:
    k = study["knobs"][name]
    levels = [level_text(v) for v in k["levels"]]
    unit = f" [{k['unit']}]" if k["unit"] and k["unit"] != "×" else ""
    lines = [f"## Knob `{name}`: {k['label']}{unit}", "",
             "Scaled tracking-phase true RMSE [95 % CI over runs]; `F` failed episodes, `R` filter "
             "recoveries per episode.", "",
             "| entry | " + " | ".join(levels) + " |", "|---|" + "---|" * len(levels)]
    for entry in study["families"]:
        row = []
        for v in levels:
            s = k["cells"][v].get(entry)
            if s is None:
                row.append("–")
                continue
            text = (f"{s[METRIC]:.4f} [{s[METRIC + '_ci'][0]:.4f}, "
                    f"{s[METRIC + '_ci'][1]:.4f}]")
            if s["failures"]:
                text += f" F{s['failures']}/{s['episodes']}"
            if s["recoveries"]:
                text += f" R{s['recoveries']:.1f}"
            row.append(text)
        lines.append(f"| {entry} | " + " | ".join(row) + " |")
    return lines + [""]


def format_markdown(study: dict) -> str:
    """The study as Markdown."""
    meta = study.get("meta", {})
    lines = ["# PKMTrack robustness study", "",
             f"Produced by `python -m experiments.robustness` on `{study['env_id']}` (the "
             "paper's reference); every knob changes the simulated machine or measurement "
             "only, never the nominal model the policies use.  Scaled tracking-phase true RMSE "
             "(the leaderboard's headline): the mean over axes of RMSE / error_scale over the "
             "steps after the transient.  Controllers: "
             f"{study.get('episodes', '?')} noise seeds per level; agents: every committed "
             f"run × {study.get('episodes_per_run', '?')} seeds (intervals over runs).", ""]
    if meta:
        ran = (f"; this run: {meta['episodes_run']} episodes in {meta['wall_time_s']:.0f} s "
               f"with {meta.get('workers')} worker(s), {meta['episodes_read_back']} read back "
               "from its records" if "episodes_run" in meta else "")
        lines += [f"Commit `{meta.get('git_commit', '?')[:12]}`"
                  + (" (dirty)" if meta.get("git_dirty") else "")
                  + f", {meta.get('jobs', '?')} episodes{ran}.", ""]
    lines += _answers(study) + _summary_table(study)
    for name in study["knobs"]:
        lines += _knob_table(study, name)
    return "\n".join(lines).rstrip() + "\n"


def shade(colour, k: int, n: int) -> tuple[float, float, float]:
    """The ``k``-th of ``n`` shades of a family's ``colour``, from darker to lighter (one
    colour per entry, the family still readable)."""
    from matplotlib.colors import to_rgb

    rgb = np.asarray(to_rgb(colour))
    t = 0.0 if n < 2 else -0.5 + k / (n - 1)  # -0.5 (dark) ... 0.5 (light)
    mixed = rgb * (1 + t) if t < 0 else rgb + (1 - rgb) * t
    return tuple(float(c) for c in np.clip(mixed, 0, 1))


def plot_knob(study: dict, name: str):
    """One knob: the scaled tracking-phase true RMSE against the level (log axis), one line
    per entry in its family's colour with its 95 % interval, failed levels marked ``x``; the
    threshold dashed.  The caller saves the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    knob = study["knobs"][name]
    fig, ax = plt.subplots(figsize=(8, 6.2))
    # Several entries share a family's colour: line style and marker tell them apart.
    styles = ("-", "--", ":", "-.")
    markers = ("o", "s", "^", "D", "v", "P", "*")
    seen: dict[str, int] = {}
    members = {fam: sum(f == fam for f in study["families"].values())
               for fam in study["families"].values()}
    for entry, fam in study["families"].items():
        levels, mean, ci, failures = curve(study, name, entry)
        if not len(levels):
            continue
        k = seen.get(fam, 0)
        seen[fam] = k + 1
        colour = shade(families.colour(fam), k, members[fam])
        ax.plot(levels, mean, styles[k % len(styles)], marker=markers[k % len(markers)], ms=4,
                color=colour, label=f"{entry} ({fam})")
        ax.fill_between(levels, ci[:, 0], ci[:, 1], color=colour, alpha=0.12, lw=0)
        bad = failures > 0
        if bad.any():
            ax.plot(levels[bad], mean[bad], "x", ms=9, mew=2, color=colour)
    ax.axhline(study["threshold"], color="k", lw=0.8, ls="--")
    ax.axvline(knob["nominal"], color="k", lw=0.5, alpha=0.4)
    ax.set_yscale("log")
    unit = f" [{knob['unit']}]" if knob["unit"] else ""
    ax.set_xlabel(f"{knob['label']}{unit}")
    ax.set_ylabel("scaled tracking-phase true RMSE (log)")
    ax.set_title(f"knob {name}: x = a level with failed episodes; dashed = threshold")
    ax.grid(alpha=0.3, which="both")
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=7,
               frameon=False)
    fig.tight_layout(rect=(0, 0.22, 1, 1))
    return fig


def write_study(study: dict, out: Path) -> tuple[str, list[Path]]:
    """Write robustness.json, robustness.md and robustness_<knob>.png into ``out`` as one
    atomic output; returns the Markdown and the paths written."""
    md = format_markdown(study)
    names = ["robustness.json", "robustness.md"]
    with_png = importlib.util.find_spec("matplotlib") is not None
    if with_png:
        names += [f"robustness_{name}.png" for name in study["knobs"]]
    else:
        print("matplotlib not installed: no figures", file=sys.stderr)
    paths = [out / n for n in names]
    with atomic_outputs(*paths) as temps:
        write_json_atomic(temps[0], study)
        temps[1].write_text(md)
        if with_png:
            import matplotlib.pyplot as plt

            for tmp, name in zip(temps[2:], study["knobs"], strict=True):
                fig = plot_knob(study, name)
                try:
                    save_figure_atomic(fig, tmp, format="png", dpi=100)
                finally:
                    plt.close(fig)
    return md, paths


__all__ = ["format_markdown", "plot_knob", "write_study"]
