"""Provenance of a result: package versions, the git commit and whether the tree was dirty,
the machine.  Written into every JSON the studies produce, so a number can be traced to the
code that made it (committed results are regenerated only from a clean commit)."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata as _metadata
from pathlib import Path

__all__ = ["versions", "git_commit", "git_dirty", "machine", "metadata"]

_REPO = Path(__file__).resolve().parent
#: Distributions whose versions are recorded when installed (read from the installed
#: metadata: nothing is imported, so torch costs nothing here).
_DISTRIBUTIONS = {"numpy": "numpy", "scipy": "scipy", "gymnasium": "gymnasium",
                  "numba": "numba", "stable_baselines3": "stable-baselines3", "torch": "torch"}


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(["git", *args], capture_output=True, text=True, cwd=_REPO,
                              timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def versions() -> dict[str, str]:
    """Python and the installed versions of the packages a result depends on."""
    found = {"python": platform.python_version()}
    for key, dist in _DISTRIBUTIONS.items():
        try:
            found[key] = _metadata.version(dist)
        except _metadata.PackageNotFoundError:
            continue
    import pkm_env  # the code that ran, which need not be the installed distribution

    found["pkm_track"] = pkm_env.__version__
    return found


def git_commit() -> str:
    """The 40-hex commit of the source tree, or ``"unknown"`` outside a git checkout."""
    commit = _git("rev-parse", "HEAD")
    return commit if commit else "unknown"


def git_dirty() -> bool | None:
    """True if tracked files outside ``results/`` differ from the commit, None when git cannot
    tell.  ``results/`` holds outputs, not code: regenerating Table 1 there must not make the
    figures and the leaderboard that follow it in the same session look uncommitted."""
    status = _git("status", "--porcelain", "--untracked-files=no", "--", ":(top)",
                  ":(top,exclude)results")
    return None if status is None else bool(status)


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.machine(),
            "cpus": os.cpu_count()}


def metadata() -> dict:
    """``{"versions", "git_commit", "git_dirty", "machine"}`` for a result file."""
    return {"versions": versions(), "git_commit": git_commit(), "git_dirty": git_dirty(),
            "machine": machine()}
