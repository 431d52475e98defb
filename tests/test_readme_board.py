"""The README's numbers are the committed results' own: its headline board is
``headline_table`` of ``results/leaderboard.json`` and its Table 1 the committed table's rows,
character for character (a regenerated board without the README updated fails here)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from experiments.leaderboard.report import headline_table

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def test_the_readme_headline_is_the_committed_boards():
    board = json.loads((REPO / "results" / "leaderboard.json").read_text())
    block = re.search(r"<!-- headline:start -->\n(.*?)\n<!-- headline:end -->", README, re.S)
    assert block is not None, "README.md lacks the headline markers"
    assert block.group(1) == headline_table(board)


def test_the_readme_table1_rows_are_the_committed_ones():
    committed = (REPO / "results" / "table1.md").read_text().splitlines()
    rows = [line for line in README.splitlines() if re.match(r"\| Exp\.\d", line)]
    assert len(rows) == 8
    for row in rows:
        assert row in committed, row


@pytest.mark.parametrize("limit", [250])
def test_the_readme_is_short(limit):
    assert len(README.splitlines()) <= limit
