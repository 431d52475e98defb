"""What a library module says when run as ``python -m`` (a leaf module: every module may
import it without an import cycle)."""

from __future__ import annotations

import sys

__all__ = ["no_command_line"]


def no_command_line(module: str, instead: str | None = None) -> None:
    """For a library module run as ``python -m``: say in one line that it has no command
    line (and which command to run ``instead``), exit 2."""
    hint = f"run {instead}" if instead else "the commands are listed in docs/cli.md"
    print(f"{module} is a library module and has no command line; {hint}", file=sys.stderr)
    raise SystemExit(2)


if __name__ == "__main__":
    no_command_line("experiments.nocli")
