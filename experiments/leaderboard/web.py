"""The leaderboard as a web page: static HTML from ``leaderboard.json``, no server, no CDN.

    python -m experiments.leaderboard.web                       # -> results/user/board/
    python -m experiments.leaderboard.web --board results/leaderboard.json --out board

writes ``index.html``, ``board.js``, ``board.css`` and the board's figures (the PNG beside
the JSON) into ``--out``; open ``index.html`` in any browser, offline.  The documentation
site builds the same tables into its page ``board/`` (``docs/hooks/site.py`` calls
:func:`fragment`).

One table for the overall aggregate and one per track, each sortable by every column (click
a header; again to reverse), filterable by family and track; every interval is shown, every
entry's description and provenance (the board's commit, the budget, the seeds, an agent's
training set-up) open under its name.  The columns are not a fixed list: every number of a
row is a column (:func:`columns`), so a field added to the board appears without a change
here.  Rows are in the board's rank order — a row's ``rank`` field when the board has one,
else :func:`~experiments.leaderboard.summary.rank_order` — and the rows without a rank (the
privileged floors) are a table of their own below the ranked ones.

Each cell carries its exact JSON value in ``data-value`` (``data-lo``/``data-hi`` for an
interval): the numbers a test compares with the board, and the keys the page sorts by.
"""

from __future__ import annotations

import argparse
import html
import json
import math
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path

from controllers import families
from experiments import cli

__all__ = ["ASSETS", "Column", "columns", "fmt", "fragment", "main", "page", "tables",
           "write_site"]

#: The page's script and style sheet (package data): copied beside the page.
ASSETS = (Path(__file__).with_name("board.js"), Path(__file__).with_name("board.css"))
#: Header labels of the fields a board has today; any other field is labelled by its name.
LABELS = {
    "rank": "#", "entry": "entry", "family": "family", "score": "score",
    "iqm": "overall score IQM", "n": "n", "episodes": "episodes",
    "rmse_true_scaled": "scaled true RMSE", "rmse_tracking_scaled": "scaled tracking RMSE",
    "rmse_transient_scaled": "scaled transient RMSE", "settling_time_s": "settling [s]",
    "settled": "settled", "gap_closed": "gap closed", "rmse_true_mm": "true RMSE",
    "rmse_tracking_mm": "tracking RMSE", "rmse_measured_mm": "measured RMSE",
    "return_iqm": "return IQM", "return_mean": "mean return", "max_abs_u": "max |u| [N·m]",
    "tv_u": "TV(u) [N·m]", "saturation": "saturation", "containment": "in box",
    "failure_rate": "failures", "median_compute_us": "compute [µs]",
}
#: Fields shown first, in this order; every other column follows in the board's order.
FIRST = ("rank", "entry", "family", "score", "iqm", "gap_closed", "rmse_tracking_scaled",
         "rmse_true_scaled", "rmse_transient_scaled", "settling_time_s", "settled", "n",
         "rmse_tracking_mm", "rmse_true_mm", "rmse_measured_mm", "return_iqm", "max_abs_u",
         "tv_u", "saturation", "containment", "failure_rate", "median_compute_us", "episodes")
#: Fields sorted best-first when descending (higher is better); every other number sorts
#: ascending on the first click (lower is better: RMSE, effort, failures, time).
HIGHER_IS_BETTER = frozenset({"score", "iqm", "gap_closed", "return_iqm", "return_mean",
                              "settled", "containment"})
#: Fields that are shares in [0, 1], shown in per cent.
SHARES = frozenset({"saturation", "failure_rate", "settled", "gap_closed", "containment"})
#: Per-axis fields (length 3, x, y, φ): one column per axis, in mm, mm, mrad.
AXES = (("x", "mm"), ("y", "mm"), ("φ", "mrad"))
#: Fields of a row never shown as columns: lists per run or variant (in the details),
#: intervals (shown with their value) and the row's bookkeeping.
NOT_COLUMNS = frozenset({"variants", "tracks", "unit", "rank"})


class Column:
    """One column of a table: a row field, or one element of a per-axis field."""

    def __init__(self, key: str, index: int | None = None, label: str | None = None) -> None:
        self.key, self.index = key, index
        base = LABELS.get(key, key.replace("_", " "))
        self.label = label or (base if index is None else f"{base} {AXES[index][0]} "
                               f"[{AXES[index][1]}]")
        self.id = key if index is None else f"{key}[{index}]"
        self.numeric = key not in ("entry", "family")
        self.descending = key in HIGHER_IS_BETTER

    def value(self, row: dict):
        """The cell's JSON value (None when the row lacks it): for ``containment`` its last
        element, the share of steps with the whole state in the box."""
        value = row.get(self.key)
        if self.key == "containment" and isinstance(value, list):
            return value[-1] if value else None
        if self.index is not None:
            return value[self.index] if isinstance(value, list) else None
        return value

    def interval(self, row: dict):
        """``[lo, hi]`` of the cell when the row has ``<key>_ci``, else None."""
        ci = row.get(f"{self.key}_ci") if self.index is None else None
        return ci if isinstance(ci, list) and len(ci) == 2 else None


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _column_keys(row: dict) -> list[tuple[str, int | None]]:
    """The columns one row offers: its scalar numbers (and ``containment``), one column per
    axis of its 3-element lists; not its intervals, per-run lists or dicts."""
    keys = []
    for key, value in row.items():
        if key in NOT_COLUMNS or key.endswith(("_ci", "_per_run", "_per_variant")):
            continue
        if key == "containment" or _is_number(value) or value is None:
            keys.append((key, None))
        elif isinstance(value, list) and len(value) == len(AXES) and all(map(_is_number, value)):
            keys += [(key, i) for i in range(len(AXES))]
    return keys


def columns(rows: Iterable[dict]) -> list[Column]:
    """Every column of a table whose rows are ``rows``: the entry, its family, then every
    field any row has (:data:`FIRST` first, the others in the order of the board)."""
    found: dict[tuple[str, int | None], None] = {}
    for row in rows:
        found.update(dict.fromkeys(_column_keys(row)))
    rank = {key: i for i, key in enumerate(FIRST)}
    order = sorted(found, key=lambda k: (rank.get(k[0], len(FIRST)), list(found).index(k)))
    return [Column("entry"), Column("family"), *(Column(k, i) for k, i in order)]


def fmt(value, share: bool = False) -> str:
    """A value as the page shows it: ``–`` for none, shares in per cent, 4 significant
    digits otherwise (trailing zeros kept: 113.0, 1.000)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{100 * value:.1f} %" if share else f"{value:#.4g}".replace(".e", "e").rstrip(".")
    return str(value)


def _attr(value) -> str:
    """``data-value`` of a cell: the exact JSON value (``repr`` of a float round-trips)."""
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


# ----------------------------------------------------------------------------- the rows
def _ordered(rows: dict, key) -> tuple[dict, dict]:
    """``(ranked, floors)`` of a table's rows, each in rank order.  With ``rank`` fields (the
    board's own order) the rows without one are the floors; a board without them ranks by
    ``key`` (best first, ties by name) and its floors are the rows of the unranked families
    (``controllers.families.UNRANKED``)."""
    if any("rank" in s for s in rows.values()):
        ranked = sorted((e for e in rows if rows[e].get("rank") is not None),
                        key=lambda e: (rows[e]["rank"], e))
    else:
        ranked = sorted((e for e in rows if rows[e].get("family") not in families.UNRANKED),
                        key=lambda e: (key(rows[e]), e))
    score = {e: rows[e].get("score") for e in rows}
    floors = sorted((e for e in rows if e not in ranked),
                    key=lambda e: (score[e] is None, -(score[e] or 0.0), e))
    return {e: rows[e] for e in ranked}, {e: rows[e] for e in floors}


def _best_score(row: dict) -> tuple:
    """Sort key of a track's row on a board without ranks: the score, highest first (the
    score is the rank's own metric mapped, ties by name), rows without one last."""
    score = row.get("score")
    return (score is None, -(score or 0.0))


def _sections(board: dict) -> list[tuple[str, dict, dict]]:
    """``(table id, ranked rows, floor rows)`` of the overall table and of every track, each
    dict of rows in rank order."""
    from experiments.leaderboard.summary import tracks_of

    sections = []
    if board.get("overall"):
        sections.append(("overall", *_ordered(board["overall"], lambda r: -r["iqm"])))
    for track in tracks_of(board):
        floors = (board.get("floors") or {}).get(track)  # a board that keeps them apart
        rows = {**(floors if isinstance(floors, dict) else {}), **board["tracks"][track]}
        sections.append((track, *_ordered(rows, _best_score)))
    return sections


def _seeds(board: dict, track: str, name: str) -> str:
    """The evaluation seeds of an entry's episodes on a track, as ranges."""
    episodes = board.get("episodes", {}).get(track, {}).get(name) or []
    seeds = sorted({r["seed"] for r in episodes if isinstance(r.get("seed"), int)})
    ranges, start = [], None
    for i, seed in enumerate(seeds):
        start = seed if start is None else start
        if i + 1 == len(seeds) or seeds[i + 1] != seed + 1:
            ranges.append(f"{start}" if start == seed else f"{start}–{seed}")
            start = None
    return ", ".join(ranges) or "–"


def _details(board: dict, track: str, name: str, row: dict) -> str:
    """The expansion of an entry: what it is and where its numbers come from."""
    meta = board.get("meta", {})
    items = []
    description = (meta.get("descriptions") or {}).get(name)
    if description:
        items.append(("what", description))
    commit = meta.get("git_commit", "unknown")
    items.append(("board commit", commit + (" (dirty)" if meta.get("git_dirty") else "")))
    agent = (meta.get("agents") or {}).get(name)
    for key, value in (agent or {}).items():
        if key == "timesteps":
            key, value = "budget [steps]", ", ".join(f"{t:.3g}" for t in value)
        items.append((key, value if isinstance(value, str) else json.dumps(value)))
    if "n" in row:
        unit = row.get("unit", "run")
        items.append(("n", f"{row['n']} × {unit}"))
    if track != "overall":
        items.append(("evaluation seeds", _seeds(board, track, name)))
        variants = [v for v in row.get("variants", []) if v]
        if variants:
            items.append(("training runs", ", ".join(variants)))
        per_run = row.get("rmse_true_scaled_per_run")
        if per_run and len(per_run) <= 10:
            items.append(("scaled RMSE per run", ", ".join(f"{v:.4f}" for v in per_run)))
        box = row.get("containment")
        if isinstance(box, list) and box:
            labels = ("x", "y", "φ", "ẋ", "ẏ", "φ̇", "pose", "all")
            items.append(("in box per state", ", ".join(
                f"{labels[i] if i < len(labels) else i} {100 * v:.1f} %"
                for i, v in enumerate(box))))
    else:
        items.append(("tracks", ", ".join(row.get("tracks", []))))
    body = "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(str(v))}</dd>"
                   for k, v in items)
    return f"<dl class=\"pkm-details\">{body}</dl>"


def _cell(column: Column, row: dict) -> str:
    value = column.value(row)
    share = column.key in SHARES
    attrs = f' data-key="{html.escape(column.id)}" data-value="{html.escape(_attr(value))}"'
    text = html.escape(fmt(value, share))
    ci = column.interval(row)
    if ci is not None and value is not None:
        attrs += f' data-lo="{_attr(ci[0])}" data-hi="{_attr(ci[1])}"'
        text += (f' <span class="pkm-ci">[{html.escape(fmt(ci[0], share))}, '
                 f'{html.escape(fmt(ci[1], share))}]</span>')
    return f"<td{attrs}>{text}</td>"


def _table(board: dict, track: str, rows: dict, cols: list[Column], floors: bool) -> str:
    head = ['<th data-key="rank" data-type="number">#</th>'] + [
        f'<th data-key="{html.escape(c.id)}" data-type="{"number" if c.numeric else "text"}"'
        f'{" data-descending" if c.descending else ""}'
        f' title="{html.escape(c.id)}">{html.escape(c.label)}</th>' for c in cols]
    body = []
    for index, (name, row) in enumerate(rows.items()):
        family = row.get("family") or ""
        rank = "" if floors else str(row.get("rank", index + 1))
        cells = [f'<td data-key="rank" data-value="{rank}">{rank or "–"}</td>']
        for column in cols:
            if column.key == "entry":
                cells.append(f'<td data-key="entry" data-value="{html.escape(name)}">'
                             f"<details><summary>{html.escape(name)}</summary>"
                             f"{_details(board, track, name, row)}</details></td>")
            elif column.key == "family":
                cells.append(f'<td data-key="family" data-value="{html.escape(family)}">'
                             f"{html.escape(family)}</td>")
            else:
                cells.append(_cell(column, row))
        description = (board.get("meta", {}).get("descriptions") or {}).get(name, "")
        body.append(f'<tr data-entry="{html.escape(name)}" data-family="{html.escape(family)}"'
                    f' data-index="{index}" title="{html.escape(description)}">'
                    + "".join(cells) + "</tr>")
    kind = "floors" if floors else "ranked"
    return (f'<div class="pkm-scroll"><table class="pkm-board-table" data-track="{track}" '
            f'data-kind="{kind}"><thead><tr>{"".join(head)}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>')


def _caption(track: str) -> str:
    if track == "overall":
        return ("The IQM over runs × tracks of the per-run scores, for the entries on every "
                "track, with rliable's stratified bootstrap interval.")
    from experiments.leaderboard.entries import TRACKS

    if track not in TRACKS:
        return ""
    env_id, kwargs, seed0 = TRACKS[track]
    settings = "".join(f", {k}={v}" for k, v in kwargs.items())
    return f"<code>{env_id}</code>{html.escape(settings)}; evaluation seeds from {seed0}."


def tables(board: dict) -> str:
    """The tables of the board as one HTML ``<div>`` per section (overall, then the tracks),
    each with its ranked rows and, below them, its floors."""
    out = []
    for track, ranked, floors in _sections(board):
        cols = columns([*ranked.values(), *floors.values()])
        title = "Overall" if track == "overall" else f"Track <code>{track}</code>"
        part = [f'<section class="pkm-section" data-track="{track}">',
                f'<h2 id="board-{track}">{title}</h2>', f"<p>{_caption(track)}</p>",
                _table(board, track, ranked, cols, floors=False)]
        if floors:
            part += [f'<h3 id="board-{track}-floors">Floors (privileged, unranked)</h3>',
                     _table(board, track, floors, cols, floors=True)]
        out.append("".join(part) + "</section>")
    return "".join(out)


def _families(board: dict) -> list[str]:
    found = {s.get("family") or "" for _, ranked, floors in _sections(board)
             for s in [*ranked.values(), *floors.values()]}
    order = {f: i for i, f in enumerate(families.LABELS)}
    return sorted(found - {""}, key=lambda f: (order.get(f, len(order)), f))


def _controls(board: dict) -> str:
    families = "".join(f'<option value="{html.escape(f)}">{html.escape(f)}</option>'
                       for f in _families(board))
    tracks = "".join(f'<option value="{t}">{t}</option>' for t, _, _ in _sections(board))
    return ('<form class="pkm-controls" onsubmit="return false">'
            '<label>Track <select id="pkm-track"><option value="">all</option>'
            f"{tracks}</select></label> "
            '<label>Family <select id="pkm-family"><option value="">all</option>'
            f"{families}</select></label></form>")


def _provenance(board: dict) -> str:
    meta = board.get("meta", {})
    versions = ", ".join(f"{k} {v}" for k, v in (meta.get("versions") or {}).items())
    machine = meta.get("machine") or {}
    wall = meta.get("wall_time_s")
    parts = [f"commit <code>{html.escape(str(meta.get('git_commit', 'unknown')))}</code>"
             + (" (dirty)" if meta.get("git_dirty") else ""),
             f"schema {board.get('schema', 1)}",
             f"{meta.get('episodes_per_seed', '–')} episodes per seed"]
    if machine:
        parts.append(f"{machine.get('cpus', '?')} CPUs")
    if wall is not None:
        parts.append(f"{wall:.0f} s wall time")
    return (f'<p class="pkm-provenance">Board: {"; ".join(parts)}.  Versions: '
            f"{html.escape(versions)}.</p>")


def fragment(board: dict, figures: Iterable[tuple[str, str]] = ()) -> str:
    """The board as an HTML fragment (controls, provenance, tables, figures) for a page that
    loads ``board.js`` and ``board.css``; ``figures`` are ``(url, caption)`` pairs."""
    figs = "".join(f'<figure class="pkm-figure"><img src="{html.escape(url)}" '
                   f'alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}'
                   "</figcaption></figure>" for url, caption in figures)
    return (f'<div class="pkm-board">{_controls(board)}{_provenance(board)}'
            f"{tables(board)}{figs}</div>")


def page(board: dict, figures: Iterable[tuple[str, str]] = ()) -> str:
    """A standalone HTML page of the board (its script and style sheet beside it)."""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            "<title>PKMTrack leaderboard</title>"
            "<link rel=\"stylesheet\" href=\"board.css\"></head><body>"
            "<h1>PKMTrack leaderboard</h1>"
            f"{fragment(board, figures)}<script src=\"board.js\"></script></body></html>\n")


#: The committed figures the page shows, relative to the board's folder: (path, caption).
FIGURES = (("leaderboard.png", "The board: scaled true RMSE per track, one row per entry"),
           ("agents/learning_curves.png",
            "Learning curves of the committed agents in the board's scaled metric"))


def write_site(board_path: Path, out: Path) -> list[Path]:
    """Write ``index.html``, the assets and the board's figures into ``out``; the paths
    written."""
    board = json.loads(board_path.read_text())
    out.mkdir(parents=True, exist_ok=True)
    written, figures = [], []
    for rel, caption in FIGURES:
        src = board_path.parent / rel
        if src.is_file():
            dest = out / Path(rel).name
            shutil.copyfile(src, dest)
            written.append(dest)
            figures.append((dest.name, caption))
    for asset in ASSETS:
        shutil.copyfile(asset, out / asset.name)
        written.append(out / asset.name)
    index = out / "index.html"
    index.write_text(page(board, figures))
    return [index, *written]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.leaderboard.web",
        description="The leaderboard as a static web page (index.html, board.js, board.css "
                    "and the board's figures), no server needed.")
    parser.add_argument("--board", type=Path, default=cli.repo_path("results/leaderboard.json"),
                        metavar="FILE",
                        help="the board's JSON (default: <repository>/results/leaderboard.json)")
    cli.add_out(parser, "results/user/board")
    args = parser.parse_args(argv)
    if not args.board.is_file():
        parser.error(f"--board {args.board} is not a file")
    try:
        board = json.loads(args.board.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        parser.error(f"--board {args.board} is not JSON: {exc}")
    if not isinstance(board, dict) or not isinstance(board.get("tracks"), dict):
        parser.error(f"--board {args.board} is not a leaderboard (no 'tracks' section)")
    cli.check_out_folder(parser, args.out, ["index.html", "board.js", "board.css"])
    cli.report_outputs(write_site(args.board, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
