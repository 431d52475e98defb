"""What a library module says when run as ``python -m`` (a leaf module: every module may
import it without an import cycle).

A module of :mod:`experiments` is a command when it has an ``if __name__ == "__main__":``
block; any other module run as ``python -m experiments.<module>`` would run nothing and exit
0 in silence.  Importing the package calls :func:`refuse_library_main` instead, which says in
one line that the module has no command line: no library module carries a guard of its own.
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["no_command_line", "refuse_library_main"]

#: The package folder: ``python -m experiments.a.b`` names the file ``a/b.py`` under it.
_PACKAGE = Path(__file__).resolve().parent


def no_command_line(module: str, instead: str | None = None) -> None:
    """For a library module run as ``python -m``: say in one line that it has no command
    line (and which command to run ``instead``), exit 2."""
    hint = f"run {instead}" if instead else "the commands are listed in docs/cli.md"
    print(f"{module} is a library module and has no command line; {hint}", file=sys.stderr)
    raise SystemExit(2)


def refuse_library_main() -> None:
    """If this interpreter is locating ``python -m experiments.<module>`` (``sys.argv[0]`` is
    ``"-m"`` until the module is found) and that module has no ``__main__`` block, say so
    (:func:`no_command_line`, pointing at its package's command when it has one), exit 2."""
    argv = getattr(sys, "orig_argv", [])
    if sys.argv[:1] != ["-m"] or "-m" not in argv[:-1]:
        return
    target = argv[argv.index("-m") + 1]
    parts = target.split(".")
    if parts[0] != "experiments" or len(parts) < 2:
        return
    source = _PACKAGE.joinpath(*parts[1:]).with_suffix(".py")
    if not source.is_file() or '__name__ == "__main__"' in source.read_text(encoding="utf-8"):
        return  # a package (its __main__ runs) or a command: runpy goes on
    package = ".".join(parts[:-1])
    has_command = len(parts) > 2 and (source.parent / "__main__.py").is_file()
    no_command_line(target, f"python -m {package}" if has_command else None)
