"""MkDocs hooks of the documentation site (``mkdocs.yml``: ``hooks``).

* The leaderboard page ``board.md`` is generated at build time from
  ``results/leaderboard.json`` (:mod:`experiments.leaderboard.web`), with its script and style
  sheet as ``assets/board.{js,css}``.
* The pages link the repository as they do on a forge (``../results/x.png``,
  ``../experiments/cli.py``): every such link that leaves ``docs/`` is resolved against the
  repository, its target copied into the site under ``repo/`` (a Markdown file becomes a
  page, any other file is copied as is) and the link rewritten to it, so that the same
  Markdown reads right in the repository and in the site, and nothing links off-line.
"""

from __future__ import annotations

import json
import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File

from experiments.leaderboard import web

REPO = Path(__file__).resolve().parents[2]
#: Where copies of repository files live in the site.
PREFIX = "repo/"
#: A Markdown link or image target: ``](target)`` (no spaces, optional title dropped).
LINK = re.compile(r"(\]\()([^)\s#]+)(#[^)\s]*)?(\s+\"[^\"]*\")?(\))")
#: Links left alone: absolute URLs, e-mail, site-absolute paths.
EXTERNAL = re.compile(r"^([a-z][a-z0-9+.-]*:|/)", re.I)

BOARD_INTRO = """---
hide:
  - navigation
  - toc
---

# The leaderboard

Every entry of the committed board (`results/leaderboard.json`), generated when the site is
built (`python -m experiments.leaderboard.web` writes the same page on its own).  Click a
column header to sort by it (again to reverse), choose a track or a family to filter, open
an entry's name for what it is and where its numbers come from.  Intervals are 95 %
bootstrap intervals over the *n* runs.  The rank is by the scaled *tracking-phase* true RMSE
(the steps after the first 50); the score is 100 × the reference's / the entry's; the
*oracle* rows, fed the true state, are each track's floor and are not ranked; *gap closed* is
the share of the reference-to-floor gap an entry closes.  How the board is made:
[How the board works](leaderboard.md); what it says: [Results and discussion](results.md).

"""


def _repo_path(src_uri: str) -> str:
    """The repository path of a page or file of the site."""
    return src_uri[len(PREFIX):] if src_uri.startswith(PREFIX) else f"docs/{src_uri}"


def _resolve(page_repo_path: str, target: str) -> str | None:
    """The repository path a relative link of a page points to, if it leaves ``docs/`` and
    exists (a folder: its README.md)."""
    if EXTERNAL.match(target):
        return None
    path = posixpath.normpath(posixpath.join(posixpath.dirname(page_repo_path), target))
    if path.startswith("../") or path.startswith("docs/") or path == "docs":
        return None
    full = REPO / path
    if full.is_dir() and (full / "README.md").is_file():
        return f"{path}/README.md"
    return path if full.is_file() else None


def _links_out(repo_path: str, text: str) -> set[str]:
    return {p for m in LINK.finditer(text) if (p := _resolve(repo_path, m.group(2)))}


def on_files(files, config):
    """Add the generated board page and its assets, then every repository file a page links
    to outside ``docs/`` (and, for Markdown files, what they link to in turn)."""
    board = json.loads((REPO / "results/leaderboard.json").read_text())
    figures = "".join(f"![{caption}](../results/{rel})\n\n" for rel, caption in web.FIGURES
                      if (REPO / "results" / rel).is_file())
    content = f"{BOARD_INTRO}{web.fragment(board)}\n\n## Figures\n\n{figures}"
    files.append(File.generated(config, "board.md", content=content))
    for asset in web.ASSETS:
        files.append(File.generated(config, f"assets/{asset.name}", abs_src_path=str(asset)))

    pending = set()
    for f in files:
        if f.src_uri.endswith(".md"):
            text = content if f.src_uri == "board.md" else Path(f.abs_src_path).read_text()
            pending |= _links_out(_repo_path(f.src_uri), text)
    done: set[str] = set()
    while pending:
        path = pending.pop()
        if path in done:
            continue
        done.add(path)
        files.append(File.generated(config, PREFIX + path, abs_src_path=str(REPO / path)))
        if path.endswith(".md"):
            pending |= _links_out(path, (REPO / path).read_text()) - done
    return files


def on_page_markdown(markdown, page, config, files):
    """Rewrite the links that leave ``docs/`` to the copies under ``repo/``."""
    here = page.file.src_uri
    repo_path = _repo_path(here)

    def rewrite(m: re.Match) -> str:
        path = _resolve(repo_path, m.group(2))
        if path is None:
            if here.startswith(PREFIX) and not EXTERNAL.match(m.group(2)):
                # A repository page's link into docs/: the page of the site.
                target = posixpath.normpath(posixpath.join(posixpath.dirname(repo_path),
                                                           m.group(2)))
                if target.startswith("docs/"):
                    new = posixpath.relpath(target[len("docs/"):], posixpath.dirname(here))
                    return f"{m.group(1)}{new}{m.group(3) or ''}{m.group(4) or ''})"
            return m.group(0)
        new = posixpath.relpath(PREFIX + path, posixpath.dirname(here) or ".")
        return f"{m.group(1)}{new}{m.group(3) or ''}{m.group(4) or ''})"

    return LINK.sub(rewrite, markdown)
