"""Every Python block of the README and of ``docs/*.md`` runs as written (issue 29, item 8).

Each ```` ```python ```` block is pasted line by line into :class:`code.InteractiveConsole`,
the REPL's own semantics: a block that only runs as a script (a statement right after an
indented block without the blank line the REPL needs, a blank line inside a function body)
fails here as it fails for a reader who pastes it.  The blocks of one file share one
namespace, in order, as a reader running a page top to bottom would.  Each file runs in a
fresh interpreter whose working directory is a temporary folder.

A block that is deliberately not runnable (a synopsis, a training run of hours) is preceded
by the line ``<!-- no-run: <why> -->``; the reason is required.  The README's shell commands
are run by ``tests/test_readme.py``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.cli import REPO_ROOT

#: The marker of a block that is not run, with its reason: ``<!-- no-run: reason -->``.
NO_RUN = re.compile(r"<!--\s*no-run:\s*(\S[^>]*?)\s*-->\s*$")
#: A fenced Python block (its opening fence at the start of a line, optionally indented).
BLOCK = re.compile(r"^(?P<indent>[ \t]*)```python[^\n]*\n(?P<code>.*?)^(?P=indent)```",
                   re.M | re.S)

#: Runs the blocks of one file (JSON on stdin) in one REPL namespace; one JSON line out per
#: block: the REPL's error output, empty when the block ran.
DRIVER = r"""
import code, json, sys

class Console(code.InteractiveConsole):
    def write(self, data):
        self.errors.append(data)

console = Console(locals={"__name__": "__main__"})
for block in json.load(sys.stdin):
    console.errors = []
    more = False
    for line in block.splitlines():
        more = console.push(line)
        if console.errors:
            break
    if more and not console.errors:
        console.push("")  # the blank line that ends the last compound statement
    print("BLOCK " + json.dumps("".join(console.errors)), flush=True)
"""


def markdown_files() -> list[Path]:
    return [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]


def python_blocks(text: str) -> list[tuple[int, str, str | None]]:
    """``(line, code, reason not to run or None)`` of every Python block of a Markdown
    text, the code dedented by the fence's indentation."""
    blocks = []
    for m in BLOCK.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        before = text[:m.start()].rstrip("\n").rsplit("\n", 1)[-1]
        reason = NO_RUN.search(before)
        indent = len(m.group("indent"))
        code = "".join(x[indent:] if x[:indent].isspace() else x
                       for x in m.group("code").splitlines(keepends=True))
        blocks.append((line, code, reason.group(1) if reason else None))
    return blocks


def run_blocks(blocks: list[str], cwd: Path, timeout: float = 600) -> list[str]:
    """The REPL's error output of each block, run in order in one fresh interpreter."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(REPO_ROOT), "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, "-c", DRIVER], input=json.dumps(blocks), cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=timeout, check=False)
    out = [json.loads(x[len("BLOCK "):]) for x in done.stdout.splitlines()
           if x.startswith("BLOCK ")]
    assert done.returncode == 0 and len(out) == len(blocks), done.stderr[-3000:]
    return out


FILES = [p for p in markdown_files() if python_blocks(p.read_text())]


def test_the_blocks_are_found():
    readme = python_blocks((REPO_ROOT / "README.md").read_text())
    assert len(readme) >= 2 and all(reason is None for _, _, reason in readme)
    assert any("MPCPolicy" in code for _, code, _ in readme)
    api = python_blocks((REPO_ROOT / "docs" / "api" / "index.md").read_text())
    assert any("MPCWeights" in code for _, code, _ in api)  # the Public API block moved
    indented = python_blocks("* item\n\n    ```python\n    x = 1\n    ```\n")
    assert indented == [(3, "x = 1\n", None)]
    marked = python_blocks("<!-- no-run: needs a GPU -->\n```python\nimport x\n```\n")
    assert marked[0][2] == "needs a GPU"


def test_the_repl_check_catches_what_a_script_would_not():
    """The check is the REPL's: a loop followed by a statement without a blank line runs as
    a script but is a SyntaxError when pasted; the same with the blank line passes."""
    pasted = "for i in range(2):\n    x = i\nprint(x)\n"
    fixed = "for i in range(2):\n    x = i\n\nprint(x)\n"
    errors = run_blocks([pasted, fixed, "raise ValueError('boom')\n"], REPO_ROOT)
    assert "SyntaxError" in errors[0] and errors[1] == "" and "boom" in errors[2]


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_every_python_block_runs_as_pasted(path, tmp_path):
    blocks = python_blocks(path.read_text())
    runnable = [(line, code) for line, code, reason in blocks if reason is None]
    errors = run_blocks([code for _, code in runnable], tmp_path)
    failed = [f"{path.name}:{line}:\n{err}" for (line, _), err in zip(runnable, errors,
                                                                      strict=True) if err]
    assert not failed, "\n".join(failed)
