"""Atomic file output: a reader never sees a half-written file, and a failed run never
damages a complete result that was already on disk.

Every writer here writes to a temporary file in the target's directory (same file system, so
the final :func:`os.replace` is atomic) and renames it into place only after the data is
complete and flushed.  :func:`atomic_outputs` does the same for a group of files that form
one output (e.g. the leaderboard's JSON, Markdown and PNG): nothing is renamed until every
member has been written.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["write_text_atomic", "write_json_atomic", "save_figure_atomic", "atomic_outputs"]


def _temporary(path: Path) -> Path:
    """A new empty hidden temporary beside ``path`` (the directory is created if needed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would make results unreadable to other users
    return Path(tmp)


def _write_bytes(tmp: Path, data: bytes) -> None:
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _json_text(data) -> str:
    return json.dumps(data, indent=1, sort_keys=True) + "\n"


@contextlib.contextmanager
def atomic_outputs(*paths: str | Path, allow_empty: bool = False) -> Iterator[list[Path]]:
    """Write several files as one output: all of them appear, or none changes.

    Yields one temporary path per target, in order; write each file there.  When the block
    ends normally every temporary must be non-empty (else ``RuntimeError``: a member was
    forgotten; ``allow_empty`` lifts this) and all are renamed onto their targets.  A target
    that is a directory is refused (``ValueError``) before anything is written.  When the
    block raises, the temporaries are deleted and the targets are left exactly as they were.

        with atomic_outputs(out / "board.json", out / "board.md") as (tmp_json, tmp_md):
            tmp_json.write_text(...)
            tmp_md.write_text(...)
    """
    targets = [Path(p) for p in paths]
    if len(set(map(os.path.abspath, targets))) != len(targets):
        raise ValueError(f"atomic_outputs: the same target appears twice in {targets}")
    for target in targets:
        if target.is_dir():
            raise ValueError(f"cannot write {target}: a directory is in its place")
    temps: list[Path] = []
    try:
        for target in targets:  # one by one: a failure leaves no earlier temporary behind
            temps.append(_temporary(target))
        yield list(temps)
        missing = [str(t) for t, tmp in zip(targets, temps, strict=True)
                   if not tmp.is_file() or (tmp.stat().st_size == 0 and not allow_empty)]
        if missing:
            raise RuntimeError(f"atomic_outputs: nothing was written for {', '.join(missing)}")
        for tmp in temps:
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
        for target, tmp in zip(targets, temps, strict=True):
            os.replace(tmp, target)
    finally:
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_outputs(path, allow_empty=True) as (tmp,):
        _write_bytes(tmp, text.encode("utf-8"))


def write_json_atomic(path: str | Path, data) -> None:
    """Write ``data`` as JSON (indent 1, sorted keys) to ``path`` atomically.

    The data is serialised before anything touches the disk, so an object that JSON cannot
    represent raises ``TypeError`` without leaving a file behind.
    """
    write_text_atomic(path, _json_text(data))


def save_figure_atomic(fig, path: str | Path, **savefig_kwargs) -> None:
    """``fig.savefig(path, ...)`` atomically; the format follows the suffix of ``path``."""
    path = Path(path)
    fmt = savefig_kwargs.pop("format", None) or path.suffix.lstrip(".") or None
    with atomic_outputs(path) as (tmp,):
        fig.savefig(tmp, format=fmt, **savefig_kwargs)
