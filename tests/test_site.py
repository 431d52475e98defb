"""The documentation site and its leaderboard page (issue 29, items 2-4).

Quick: the generator's HTML (:mod:`experiments.leaderboard.web`) holds exactly the numbers of
``results/leaderboard.json``, in the board's rank order, its floors apart, and a field the
board does not have today becomes a column by itself.

Slow (``-m slow``): ``mkdocs build --strict`` into a temporary folder, served on 127.0.0.1 by
``http.server`` in a thread and driven by headless Chromium (Debian's ``chromium`` through
Playwright, which downloads no browser): no console error, no request to another host, every
image loads, sorting by score gives the board's rank order, the family and track filters
hide the rest, and the numbers shown equal the JSON's.
"""

from __future__ import annotations

import copy
import functools
import http.server
import json
import os
import shutil
import subprocess
import sys
import threading
from html.parser import HTMLParser
from pathlib import Path

import pytest

from experiments.cli import REPO_ROOT
from experiments.leaderboard import web

BOARD_PATH = REPO_ROOT / "results" / "leaderboard.json"
CHROMIUM = Path("/usr/bin/chromium")


@functools.cache
def committed_board() -> dict:
    return json.loads(BOARD_PATH.read_text())


def expected_order(rows: dict, overall: bool = False) -> tuple[list[str], list[str]]:
    """(ranked, floors) as the board defines them, independently of the generator: the rows'
    ``rank`` where the board has one; else the headline (the tracking-phase RMSE of schema
    3, the true RMSE of schema 2; the IQM for the overall table), ties by name, the oracle
    rows apart."""
    if any("rank" in r for r in rows.values()):
        ranked = sorted((e for e in rows if rows[e].get("rank") is not None),
                        key=lambda e: (rows[e]["rank"], e))
    elif overall:
        ranked = sorted(rows, key=lambda e: (-rows[e]["iqm"], e))
    else:
        headline = ("rmse_tracking_scaled" if all("rmse_tracking_scaled" in r
                                                  for r in rows.values()) else
                    "rmse_true_scaled")
        ranked = sorted((e for e in rows if rows[e].get("family") != "oracle"),
                        key=lambda e: (rows[e][headline], e))
    return ranked, sorted(set(rows) - set(ranked))


def json_value(row: dict, key: str):
    """The JSON value a cell of column ``key`` shows (``name[i]``: element i; ``containment``:
    its last element, the whole state)."""
    if key.endswith("]"):
        name, index = key[:-1].split("[")
        return row[name][int(index)]
    if key == "containment":
        return row[key][-1] if row.get(key) else None
    return row.get(key)


class Cells(HTMLParser):
    """Every table cell of the generator's HTML: ``(track, kind, entry, key, data-value,
    data-lo, data-hi)``, and each table's entries in order."""

    def __init__(self) -> None:
        super().__init__()
        self.cells, self.orders, self.headers = [], {}, {}
        self.table = self.entry = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.table = (a["data-track"], a["data-kind"])
            self.orders[self.table] = []
            self.headers[self.table] = []
        elif tag == "th" and self.table:
            self.headers[self.table].append(a["data-key"])
        elif tag == "tr" and "data-entry" in a:
            self.entry = a["data-entry"]
            self.orders[self.table].append(self.entry)
        elif tag == "td" and self.entry:
            self.cells.append((*self.table, self.entry, a["data-key"], a["data-value"],
                               a.get("data-lo"), a.get("data-hi")))


def parse(html: str) -> Cells:
    cells = Cells()
    cells.feed(html)
    return cells


def rows_of_table(board: dict, track: str) -> dict:
    if track == "overall":
        return board["overall"]
    return {**board.get("floors", {}).get(track, {}), **board["tracks"][track]}


def check_cells(board: dict, cells) -> int:
    """Every numeric cell equals its JSON value exactly (and its interval the JSON's
    ``_ci``); returns how many numbers were compared."""
    compared = 0
    for track, _, entry, key, value, lo, hi in cells:
        if key in ("entry", "family", "rank"):
            continue
        row = rows_of_table(board, track)[entry]
        expected = json_value(row, key)
        if expected is None:
            assert value == "", (track, entry, key, value)
            continue
        assert float(value) == expected, (track, entry, key, value, expected)
        compared += 1
        ci = row.get(f"{key}_ci") if "[" not in key else None
        if ci:
            assert [float(lo), float(hi)] == ci, (track, entry, key)
            compared += 2
    return compared


# ----------------------------------------------------------------------------- quick
def test_the_generated_tables_hold_exactly_the_boards_numbers():
    board = committed_board()
    cells = parse(web.fragment(board))
    compared = check_cells(board, cells.cells)
    # Every track's rows and the overall table, each row with its headline numbers.
    n_rows = sum(len(board["tracks"][t]) for t in board["tracks"]) + len(board["overall"])
    assert compared > 10 * n_rows
    for (track, kind), order in cells.orders.items():
        ranked, floors = expected_order(rows_of_table(board, track), track == "overall")
        assert order == (ranked if kind == "ranked" else floors), (track, kind)
    tables = {track for track, _ in cells.orders}
    assert tables == {"overall", *board["tracks"]}
    headers = cells.headers[("paper", "ranked")]
    for key in ("score", "rmse_true_scaled", "rmse_true_mm[0]", "rmse_true_mm[2]",
                "failure_rate", "tv_u", "containment"):
        assert key in headers, key


def test_a_new_field_becomes_a_column_and_rankless_rows_are_floors():
    """The next board (a rank field, a new headline, an oracle floor, a gap-closed
    share) needs no change of the generator."""
    board = copy.deepcopy(committed_board())
    rows = board["tracks"]["paper"]
    names = sorted(rows, key=lambda e: rows[e]["rmse_true_scaled"])
    floor = names[-1]
    for rank, name in enumerate(reversed(names[:-1]), 1):  # a rank order of its own
        rows[name].update(rank=rank, settling_time_s=0.01 * rank, gap_closed=0.5,
                          rmse_tracking_scaled=0.1 * rank, rmse_tracking_scaled_ci=[0, 1])
    rows[floor]["family"] = "oracle"  # no rank: a floor
    cells = parse(web.fragment(board))
    assert cells.orders[("paper", "ranked")] == list(reversed(names[:-1]))
    assert cells.orders[("paper", "floors")] == [floor]
    headers = cells.headers[("paper", "ranked")]
    assert {"settling_time_s", "gap_closed", "rmse_tracking_scaled"} <= set(headers)
    assert headers.index("rmse_tracking_scaled") < headers.index("rmse_true_scaled")
    check_cells(board, cells.cells)
    html = web.fragment(board)
    assert "50.0 %" in html and "Floors (privileged, unranked)" in html


def test_a_board_without_ranks_keeps_its_oracle_rows_apart():
    """Schema 3 as written: no rank field, the oracle rows among the track's rows; the
    ranked ones in score order, the oracle ones as floors."""
    board = copy.deepcopy(committed_board())
    rows = board["tracks"]["heldout"]
    oracles = sorted(e for e in rows if rows[e]["family"] == "oracle")
    assert oracles, "the committed board has oracle rows"
    cells = parse(web.fragment(board))
    ranked, floors = expected_order(rows)
    assert sorted(floors) == oracles and not set(oracles) & set(ranked)
    assert cells.orders[("heldout", "ranked")] == ranked
    assert sorted(cells.orders[("heldout", "floors")]) == oracles


def test_the_command_writes_a_standalone_page(tmp_path, capsys):
    out = tmp_path / "board"
    assert web.main(["--out", str(out)]) == 0
    written = {p.name for p in out.iterdir()}
    assert {"index.html", "board.js", "board.css", "leaderboard.png"} <= written
    assert f"wrote {out / 'index.html'}" in capsys.readouterr().out
    page = (out / "index.html").read_text()
    assert '<script src="board.js"></script>' in page and "http" not in page.split(
        "<body>")[0]
    check_cells(committed_board(), parse(page).cells)


def test_the_command_refuses_a_file_that_is_not_a_board(tmp_path, capsys):
    bad = tmp_path / "x.json"
    bad.write_text("[1, 2]")
    with pytest.raises(SystemExit) as exc:
        web.main(["--board", str(bad), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2 and "is not a leaderboard" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- slow
@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The built site served on 127.0.0.1: its base URL."""
    if not CHROMIUM.exists():
        _missing("/usr/bin/chromium", "apt-get install chromium")
    out = tmp_path_factory.mktemp("site")
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(out)],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=600,
                          check=False)
    assert done.returncode == 0, done.stderr[-4000:]
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert size <= 15e6, f"site of {size / 1e6:.1f} MB"
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    handler = functools.partial(Quiet, directory=str(out))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()
    shutil.rmtree(out, ignore_errors=True)


def _missing(what: str, how: str):
    """Skip on a developer's machine without ``what``; fail in CI, which installs it."""
    if os.environ.get("CI"):
        pytest.fail(f"no {what}: .ci/run installs it ({how})")
    pytest.skip(f"needs {what}: {how}")


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright", 'pip install -e ".[docs]"')
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        yield b
        b.close()


def open_page(browser, url):
    """A page loaded until the network is idle, with its console errors, page errors and
    the URLs it requested."""
    page = browser.new_page()
    seen = {"errors": [], "requests": []}
    page.on("console", lambda m: seen["errors"].append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: seen["errors"].append(str(e)))
    page.on("request", lambda r: seen["requests"].append(r.url))
    page.goto(url, wait_until="networkidle")
    return page, seen


IMAGES = "imgs => imgs.map(i => [i.getAttribute('src'), i.complete && i.naturalWidth > 0])"
ROWS = ("(table) => Array.from(table.querySelectorAll('tbody tr'))"
        ".filter(r => !r.hidden).map(r => r.dataset.entry)")
CELLS = """() => Array.from(document.querySelectorAll('table.pkm-board-table')).flatMap(t =>
  Array.from(t.querySelectorAll('tbody tr')).flatMap(r => Array.from(r.cells).map(c =>
    [t.dataset.track, t.dataset.kind, r.dataset.entry, c.dataset.key, c.dataset.value,
     c.dataset.lo || null, c.dataset.hi || null, c.innerText])))"""


@pytest.mark.slow
@pytest.mark.parametrize("path", ["board.html", "index.html", "results.html",
                                  "robustness-results.html", "environment.html",
                                  "api/controllers.html", "video.html"])
def test_a_page_loads_offline_without_errors_and_every_image_loads(site, browser, path):
    page, seen = open_page(browser, f"{site}/{path}")
    try:
        assert not seen["errors"], seen["errors"]
        foreign = [u for u in seen["requests"] if not u.startswith(site)]
        assert not foreign, foreign
        images = page.eval_on_selector_all("img", IMAGES)
        assert all(ok for _, ok in images), images
        if path in ("board.html", "results.html", "robustness-results.html"):
            assert len(images) >= 2, images
    finally:
        page.close()


@pytest.mark.slow
def test_sorting_filtering_and_the_numbers_of_the_board_page(site, browser):
    board = committed_board()
    page, seen = open_page(browser, f"{site}/board.html")
    try:
        # Sorting by score (by the IQM overall) gives the board's rank order; again reverses.
        for track in ["overall", *board["tracks"]]:
            table = page.locator(f'table[data-track="{track}"][data-kind="ranked"]')
            key = "iqm" if track == "overall" else "score"
            ranked, _ = expected_order(rows_of_table(board, track), track == "overall")
            header = table.locator(f'th[data-key="{key}"]')
            header.click()
            assert table.evaluate(ROWS) == ranked, track
            assert header.get_attribute("aria-sort") == "descending"
            header.click()  # ascending: the lowest first, ties still in rank order
            rows = rows_of_table(board, track)
            assert table.evaluate(ROWS) == sorted(ranked, key=lambda e: rows[e][key]), track
            if track != "overall":  # an ascending column: its values never decrease
                table.locator('th[data-key="rmse_true_scaled"]').click()
                values = table.evaluate(
                    "t => Array.from(t.querySelectorAll('tbody tr')).map(r => parseFloat("
                    "r.querySelector('td[data-key=\"rmse_true_scaled\"]').dataset.value))")
                assert values == sorted(values) and len(values) == len(ranked), track
        # The numbers shown are the JSON's, and the text is the generator's format of them.
        cells = page.evaluate(CELLS)
        assert check_cells(board, [c[:7] for c in cells]) > 1000
        for _, _, entry, key, value, _, _, text in cells:
            if value and key not in ("entry", "family", "rank"):
                share = key.split("[")[0] in web.SHARES
                assert text.split(" [")[0] == web.fmt(json.loads(value), share), (entry, key, text)
        # The family filter hides every other family, in every table; "all" shows them.
        page.select_option("#pkm-family", "MPC")
        families = page.eval_on_selector_all(
            "table.pkm-board-table tbody tr",
            "rs => rs.map(r => [r.dataset.family, !r.hidden && r.offsetParent !== null])")
        assert any(shown for _, shown in families)
        assert all(shown == (family == "MPC") for family, shown in families), families
        page.select_option("#pkm-family", "")
        # The track filter shows one section.
        page.select_option("#pkm-track", "paper")
        sections = page.eval_on_selector_all(
            "section.pkm-section", "ss => ss.map(s => [s.dataset.track, !s.hidden])")
        assert [t for t, shown in sections if shown] == ["paper"], sections
        # An entry's details open on click, with its description and provenance.
        row = page.locator('section[data-track="paper"] tr[data-entry="ppo"] summary')
        row.click()
        details = page.locator('section[data-track="paper"] tr[data-entry="ppo"] dl')
        assert details.is_visible()
        text = details.inner_text()
        assert board["meta"]["git_commit"] in text and "budget" in text
        assert not seen["errors"], seen["errors"]
    finally:
        page.close()
