"""The command-line convention of every ``python -m experiments.<command>`` (``docs/cli.md``).

One module so that every command spells and reads its arguments the same way:

* ``--seeds`` is always a *list* of seeds: ``0-19``, ``0,3,5`` or ``0-4,10`` (one seed:
  ``7-7``); a count of episodes is ``--episodes N``.  A bare ``--seeds 20`` — the count of
  earlier versions — is refused with a message pointing at ``--episodes 20``.
* lists (``--tracks``, ``--entries``, ``--experiments``, ...) are comma-separated, one word:
  ``--tracks paper,heldout``; the space-separated form is refused with the comma form.
* tracks are named as on the leaderboard: ``paper``, ``heldout``, ``mismatch``.
* ``--out`` is always a folder; a default output resolves against the repository root (never
  the working directory), an explicit relative ``--out`` against the working directory.
* ``--progress/--no-progress`` (tqdm bars on stderr, on by default), ``--backend``,
  ``--workers`` and the other execution options of :mod:`experiments.campaign`.
* results go to stdout, diagnostics to stderr; every command ends by printing the absolute
  paths of what it wrote (:func:`report_outputs`).

A new command adopts it in a few lines::

    parser = argparse.ArgumentParser(...)
    cli.add_seeds(parser, default="0-4")
    cli.add_tracks(parser)
    cli.add_out(parser, default="results/user/mystudy")
    cli.add_progress(parser)
    cli.add_execution(parser)
    args = parser.parse_args(argv)
    execution = cli.execution_options(parser, args)

This module imports nothing heavy (``--help`` of every command prints in well under 2 s).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from controllers import COMPILED_MODULES
from experiments.nocli import no_command_line
from experiments.tracks import TRACKS

__all__ = ["REPO_ROOT", "TRACK_NAMES", "add_entries", "add_episodes", "add_execution",
           "add_list", "add_out", "add_progress", "add_removed", "add_seeds", "add_tracks",
           "announce_compilation", "check_out_folder", "cold_kernel_cache", "cold_modules",
           "execution_options",
           "finite_number", "int_at_least", "no_command_line", "parse_seeds",
           "policy_kwargs_json", "repo_path",
           "report_outputs"]

#: The repository root (the folder holding ``experiments/``): default outputs and inputs
#: (``results/...``) resolve against it, wherever the command is run from.
REPO_ROOT = Path(__file__).resolve().parents[1]
#: The tracks of every command, named as on the leaderboard (:mod:`experiments.tracks`).
TRACK_NAMES = tuple(TRACKS)
#: Former names of tracks: refused with the current one.
OLD_TRACK_NAMES = {"random": "heldout"}


def int_at_least(name: str, minimum: int = 1) -> Callable[[str], int]:
    """An ``argparse`` type: an integer of at least ``minimum``, with an error naming ``name``
    (e.g. ``"--episodes"``)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be >= {minimum}, got {value}")
        return value

    return parse


def finite_number(error: str, minimum: float = 0.0, strict: bool = False
                  ) -> Callable[[str], float]:
    """An ``argparse`` type: a finite number ``>= minimum`` (``> minimum`` if ``strict``);
    anything else is refused with ``"<error>, got '<text>'"``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not (math.isfinite(value) and (value > minimum if strict else value >= minimum)):
            raise argparse.ArgumentTypeError(f"{error}, got {text!r}")
        return value

    return parse


# ----------------------------------------------------------------------------- seeds
def parse_seeds(text: str, flag: str = "--seeds", count_flag: str | None = "--episodes"
                ) -> list[int]:
    """``"0-19"``, ``"0,3,5"`` or ``"0-4,10"`` -> the seeds in order; ``ValueError`` naming
    ``flag`` otherwise.  A bare integer (``"20"``, the count of earlier versions) is refused
    with a pointer to ``count_flag`` (or to ``N-N`` for one seed)."""
    text = text.strip()
    if re.fullmatch(r"\d+", text):
        hint = f"; for a count use {count_flag} {text}" if count_flag else ""
        raise ValueError(f"{flag} takes a list such as 0-19 or 0,3,5 (one seed: "
                         f"{text}-{text}){hint}")
    seeds: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if match is None:
            raise ValueError(f"{flag} {text!r}: expected a list such as 0-19 or 0,3,5 "
                             f"(non-negative integers), got {part!r}")
        lo = int(match.group(1))
        hi = int(match.group(2)) if match.group(2) is not None else lo
        if hi < lo:
            raise ValueError(f"{flag} {text!r}: range {part!r} runs backwards")
        seeds += range(lo, hi + 1)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{flag} {text!r}: a seed is repeated")
    return seeds


class _OneToken(argparse.Action):
    """Store one comma-separated word; several words (the space-separated lists of earlier
    versions) are refused with the comma form."""

    def __init__(self, *args, convert: Callable[[str], object] = str, **kwargs):
        self.convert = convert
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if isinstance(values, list):
            if len(values) != 1:
                parser.error(f"{option_string} takes one comma-separated list, e.g. "
                             f"{option_string} {','.join(values)}")
            values = values[0]
        try:
            setattr(namespace, self.dest, self.convert(values))
        except (ValueError, argparse.ArgumentTypeError) as exc:
            parser.error(str(exc))


class _OneTokenFormat:
    """Help formatting that shows a one-word list option as ``--tracks A,B`` (not argparse's
    ``A,B [A,B ...]`` of the ``nargs="+"`` that catches space-separated lists)."""

    def _format_args(self, action, default_metavar):
        if isinstance(action, _OneToken):
            return self._metavar_formatter(action, default_metavar)(1)[0]
        return super()._format_args(action, default_metavar)


def _one_token_help(parser: argparse.ArgumentParser) -> None:
    if not issubclass(parser.formatter_class, _OneTokenFormat):
        parser.formatter_class = type("Formatter", (_OneTokenFormat, parser.formatter_class),
                                      {})


def add_seeds(parser: argparse.ArgumentParser, default: str | None, *,
              count_flag: str | None = "--episodes", help: str | None = None) -> None:  # noqa: A002 - argparse's name
    """``--seeds LIST`` (``args.seeds``: a list of ints, or None when absent and ``default``
    is None); ``count_flag`` is what an old count is pointed at."""
    text = f"seeds, e.g. 0-19 or 0,3,5{f' (default {default})' if default else ''}"
    _one_token_help(parser)
    parser.add_argument("--seeds", nargs="+", action=_OneToken, metavar="LIST",
                        convert=lambda t: parse_seeds(t, "--seeds", count_flag),
                        default=None if default is None else parse_seeds(default),
                        help=help or text)


def add_episodes(parser: argparse.ArgumentParser, default: int | None, minimum: int = 1,
                 help: str | None = None) -> None:  # noqa: A002 - argparse's name
    """``--episodes N``: a count of episodes (noise seeds)."""
    parser.add_argument("--episodes", type=int_at_least("--episodes", minimum), default=default,
                        metavar="N", help=help or f"episodes (default {default})")


def add_removed(parser: argparse.ArgumentParser, flag: str, message: str,
                nargs: str | int | None = "?") -> None:
    """An option of an earlier version: hidden, and refused with ``message``."""

    class Removed(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            parser.error(f"{option_string} was removed: {message}")

    parser.add_argument(flag, nargs=nargs, action=Removed, help=argparse.SUPPRESS)


# ----------------------------------------------------------------------------- lists
def _comma_list(flag: str, choices: Sequence[str] | None, renamed: dict[str, str] | None,
                convert: Callable[[str], str] | None) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        names = [name.strip() for name in text.split(",") if name.strip()]
        if not names:
            raise ValueError(f"{flag} is empty")
        out = []
        for name in names:
            if renamed and name in renamed:
                raise ValueError(f"{flag}: {name!r} is called {renamed[name]!r} now")
            if convert is not None:
                name = convert(name)
            elif choices is not None and name not in choices:
                raise ValueError(f"{flag}: unknown name {name!r}; choose from "
                                 f"{', '.join(choices)}")
            out.append(name)
        if len(set(out)) != len(out):
            raise ValueError(f"{flag} names an item twice: {text!r}")
        return out

    return parse


def add_list(parser, flag: str, default: Sequence[str] | None, *,
             choices: Sequence[str] | None = None, renamed: dict[str, str] | None = None,
             convert: Callable[[str], str] | None = None, help: str | None = None,  # noqa: A002 - argparse's name
             metavar: str = "A,B") -> None:
    """A comma-separated list option (``args.<flag>``: a list of str, or ``default``);
    ``choices`` checks each name (``convert`` instead maps and checks it, raising
    ``ValueError``); ``renamed`` maps former names to their current ones."""
    parse = _comma_list(flag, choices, renamed, convert)
    _one_token_help(parser)
    extra = f"; from {', '.join(choices)}" if choices else ""
    shown = f" (default {','.join(default)})" if default else ""
    parser.add_argument(flag, nargs="+", action=_OneToken, convert=parse, metavar=metavar,
                        default=None if default is None else list(default),
                        help=(help or "comma-separated") + extra + shown)


def add_tracks(parser, default: Sequence[str] = TRACK_NAMES,
               choices: Sequence[str] = TRACK_NAMES, help: str | None = None) -> None:  # noqa: A002 - argparse's name
    """``--tracks paper,heldout,mismatch`` (the leaderboard's names)."""
    add_list(parser, "--tracks", default, choices=choices, renamed=OLD_TRACK_NAMES,
             help=help or "comma-separated tracks")


def add_entries(parser, default: Sequence[str] | None = None, help: str | None = None,  # noqa: A002 - argparse's name
                convert: Callable[[str], str] | None = None) -> None:
    """``--entries a,b`` (policy names of the registry; ``convert`` checks and maps each,
    else the command checks them)."""
    add_list(parser, "--entries", default, convert=convert,
             help=help or "comma-separated entries")


def policy_kwargs_json(parser, text: str) -> str:
    """``--policy-kwargs`` (a JSON object) as canonical JSON, ``""`` for none; anything else
    is a ``parser.error`` naming the flag."""
    import json

    try:
        kwargs = json.loads(text)
    except ValueError as exc:
        parser.error(f"--policy-kwargs is not JSON: {exc}")
    if not isinstance(kwargs, dict):
        parser.error(f"--policy-kwargs must be a JSON object, got {text!r}")
    return json.dumps(kwargs, sort_keys=True, separators=(",", ":")) if kwargs else ""


# ----------------------------------------------------------------------------- outputs
def repo_path(path: str | Path) -> Path:
    """``path`` resolved against the repository root when relative (a default output or
    input such as ``results/leaderboard.json``): the same file from any working directory."""
    path = Path(path)
    return path if path.is_absolute() else REPO_ROOT / path


def add_out(parser, default: str | Path | None, help: str | None = None) -> None:  # noqa: A002 - argparse's name
    """``--out DIR``, always a folder.  The default (relative to the repository root) is
    ``args.out`` as an absolute path; an explicit relative ``--out`` is the working
    directory's.  ``default=None``: print only unless ``--out`` is given."""
    shown = "print only" if default is None else f"<repository>/{default}"
    parser.add_argument("--out", type=Path, default=None if default is None
                        else repo_path(default), metavar="DIR",
                        help=(help or "output folder") + f" (default: {shown})")


def check_out_folder(parser, out: Path | None, files: Iterable[str] = ()) -> None:
    """``--out`` must be a folder (or not exist yet), and none of the ``files`` it will hold
    may be a directory: checked before any work."""
    if out is None:
        return
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} exists and is not a directory (--out is always a folder)")
    for name in files:
        if (out / name).is_dir():
            parser.error(f"--out: {out / name} is a directory")


def report_outputs(paths: Iterable[str | Path], stream=None) -> None:
    """Print ``wrote <absolute path>`` for every output (stdout by default): the last lines
    of every command that writes files."""
    stream = sys.stdout if stream is None else stream
    for path in paths:
        print(f"wrote {Path(path).resolve()}", file=stream)
    stream.flush()


# ----------------------------------------------------------------------------- progress
def add_progress(parser) -> None:
    """``--progress/--no-progress``: tqdm bars on stderr (default on)."""
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                        help="progress bars on stderr (default: on)")


def add_execution(parser, workers: int = 1) -> None:
    """``--backend``, ``--address``, ``--workers``, ... of :mod:`experiments.campaign`."""
    from experiments.campaign import add_backend_arguments

    add_backend_arguments(parser, workers=workers)


def execution_options(parser, args) -> dict:
    """The checked execution options (:func:`experiments.campaign.backend_options`)."""
    from experiments.campaign import backend_options

    return backend_options(parser, args)


# ----------------------------------------------------------------------------- numba cache
#: The source files whose compiled kernels numba caches on disk (``cache=True``): those of
#: ``controllers.COMPILED_MODULES``, the one list (the warm-up's too).
KERNEL_MODULES = tuple(name.replace(".", "/") + ".py" for name in COMPILED_MODULES)


def cold_kernel_cache() -> bool:
    """Whether numba will compile the kernels (rather than load them from its on-disk cache):
    a kernels module without an index file (``*.nbi``) newer than its source.  Cheap: a few
    ``stat`` calls, nothing is imported."""
    if os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
        return False
    return any(_cold(rel) for rel in KERNEL_MODULES)


def _cold(rel: str) -> bool:
    """Whether the module at ``rel`` (a :data:`KERNEL_MODULES` path) lacks an index file
    (``*.nbi``) newer than its source in numba's cache."""
    if os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
        return False
    source = REPO_ROOT / rel
    if not source.is_file():
        return False
    cache_dir = os.environ.get("NUMBA_CACHE_DIR")
    where = [source.parent / "__pycache__"]
    if cache_dir:
        where = [p for p in Path(cache_dir).rglob("*") if p.is_dir()] + [Path(cache_dir)]
    mtime = source.stat().st_mtime
    return not any(index.stat().st_mtime >= mtime for folder in where
                   for index in folder.glob(f"{source.stem}.*.nbi"))


def cold_modules() -> list[str]:
    """The :data:`KERNEL_MODULES` whose compiled kernels are not in numba's on-disk cache."""
    return [rel for rel in KERNEL_MODULES if _cold(rel)]


def announce_compilation(warmup=None) -> None:
    """When numba's cache is cold (the first run would sit at 0 % otherwise): say how many
    modules must compile, then compile them here, before any worker starts, with a line per
    warm-up step and the seconds it took (``warmup(progress=...)``, default
    :func:`controllers.kernels_warmup.warmup`), so that the workers load instead of each
    compiling."""
    cold = cold_modules()
    if not cold:
        return
    print(f"compiling the kernels of {len(cold)} of {len(KERNEL_MODULES)} modules (once per "
          "machine; numba caches them on disk)", file=sys.stderr, flush=True)
    if warmup is None:
        from controllers.kernels_warmup import warmup
    tic = [time.perf_counter()]

    def progress(done: int, total: int, name: str) -> None:
        now = time.perf_counter()
        print(f"  compiled {done}/{total}: {name} ({now - tic[0]:.0f} s)", file=sys.stderr,
              flush=True)
        tic[0] = now

    warmup(progress=progress)
