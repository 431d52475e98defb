"""The complexity gate (issue 28): no function above McCabe 10 but the ``@njit`` kernels and
at most six documented exceptions, each marked ``# noqa: C901`` on its ``def`` line."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pkm_env", "controllers", "experiments", "tests", "benchmarks", "examples")
MAX_EXCEPTIONS = 6


def _exempt_functions() -> list[tuple[str, str, bool, str]]:
    """``(file, function, compiled, comment)`` of every ``def`` line carrying ``noqa: C901``."""
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            text = path.read_text()
            if "noqa: C901" not in text:
                continue
            lines = text.splitlines()
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) \
                        and "noqa: C901" in lines[node.lineno - 1]:
                    compiled = any(re.search(r"\b(n?jit)\b", ast.unparse(d))
                                   for d in node.decorator_list)
                    comment = lines[node.lineno - 1].split("noqa: C901", 1)[1]
                    found.append((str(path.relative_to(ROOT)), node.name, compiled, comment))
    return found


def test_the_gate_is_on_at_ten():
    text = (ROOT / "pyproject.toml").read_text()  # no tomllib before Python 3.11
    lint = re.search(r"^\[tool\.ruff\.lint\]\n(.*?)^\[", text, re.M | re.S).group(1)
    assert '"C901"' in re.search(r"^select = \[(.*?)\]", lint, re.M | re.S).group(1)
    mccabe = re.search(r"^\[tool\.ruff\.lint\.mccabe\]\n(.*?)(^\[|\Z)", text,
                       re.M | re.S).group(1)
    assert re.search(r"^max-complexity = 10$", mccabe, re.M)


def test_only_kernels_and_a_few_documented_exceptions_are_exempt():
    exempt = _exempt_functions()
    assert exempt, "no exemption found: the scan is broken"
    exceptions = [(f, name, comment) for f, name, compiled, comment in exempt if not compiled]
    assert all(" - exception: " in comment for _, _, comment in exceptions), exceptions
    assert len(exceptions) <= MAX_EXCEPTIONS, exceptions
    kernels = [(f, name, comment) for f, name, compiled, comment in exempt if compiled]
    assert all("@njit kernel" in comment for _, _, comment in kernels), kernels


@pytest.mark.skipif(shutil.which("ruff", path=str(Path(sys.executable).parent)) is None
                    and shutil.which("ruff") is None, reason="ruff is not installed")
def test_ruff_finds_no_function_above_the_gate():
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    done = subprocess.run([ruff, "check", "--select", "C901", "--output-format", "concise",
                           *PACKAGES], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
