"""Where a campaign's driver keeps its records (:func:`experiments.campaign.run_campaign`):
one JSON file per job (:class:`JsonStore`), or a dict (:class:`MemoryStore`)."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path, PurePosixPath
from typing import Any, Protocol

__all__ = ["Store", "PathStore", "JsonStore", "MemoryStore", "key_path", "set_aside"]


class Store(Protocol):
    """Where the driver keeps records: ``load`` returns ``None`` for a missing record and
    raises ``ValueError`` for an unreadable one; ``save`` must be atomic; ``set_aside`` moves
    an invalid record out of the way (nothing is deleted) and returns where it went."""

    def load(self, job) -> Any | None: ...

    def save(self, job, record) -> None: ...

    def set_aside(self, job) -> str: ...

    def discard_partial(self, job) -> None: ...

    def where(self, job) -> str: ...


def set_aside(path: Path) -> Path:
    """Rename ``path`` (file or directory) to ``<name>.invalid`` (``.invalid-1``, ... if
    taken) beside it; returns the new path."""
    aside, k = path.with_name(path.name + ".invalid"), 1
    while aside.exists():
        aside, k = path.with_name(f"{path.name}.invalid-{k}"), k + 1
    os.replace(path, aside)
    return aside


def key_path(key: str) -> PurePosixPath:
    """The relative path of a job's record: the key's ``/``-separated segments, escaped so
    that every key stays inside the store and two keys never share a path (``%`` -> ``%25``;
    an empty segment -> ``%``; ``.`` and ``..`` -> ``%2E``, ``%2E%2E``).  Plain keys such as
    ``mpc-positional-set-point/paper/run-20000`` map to themselves."""
    if not isinstance(key, str) or not key:
        raise ValueError(f"a job key must be a non-empty string, got {key!r}")
    special = {"": "%", ".": "%2E", "..": "%2E%2E"}
    parts = [segment.replace("%", "%25") for segment in key.split("/")]
    return PurePosixPath(*(special.get(part, part) for part in parts))


class PathStore:
    """A store with one file or folder per job below ``root`` (subclasses say which:
    :meth:`path`, :meth:`load`, :meth:`save`, :meth:`discard_partial`)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, job) -> Path:  # pragma: no cover - abstract
        raise NotImplementedError

    def where(self, job) -> str:
        return str(self.path(job))

    def set_aside(self, job) -> str:
        return str(set_aside(self.path(job)))


class JsonStore(PathStore):
    """One JSON file per job, ``<root>/<key>.json``, written atomically."""

    def path(self, job) -> Path:
        return self.root / f"{key_path(job.key)}.json"

    def load(self, job):
        path = self.path(job)
        if not path.exists():
            return None
        if not path.is_file():
            raise ValueError(f"{path} is not a file")
        try:
            record = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ValueError(f"{path} is not readable JSON: {exc}") from exc
        if record is None:
            raise ValueError(f"{path} holds null")
        return record

    def save(self, job, record) -> None:
        from experiments.io import write_json_atomic

        write_json_atomic(self.path(job), record)

    def discard_partial(self, job) -> None:
        """Delete the temporaries a killed writer left for this job's record (the
        ``.<name>.*.tmp`` files of :func:`experiments.io.write_json_atomic`): never a record."""
        path = self.path(job)
        if path.parent.is_dir():
            for tmp in path.parent.glob(f".{path.name}.*.tmp"):
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()


class MemoryStore:
    """Records in a dict (nothing survives the process): for studies that print only."""

    def __init__(self):
        self.records: dict[str, Any] = {}

    def where(self, job) -> str:
        return f"memory:{job.key}"

    def load(self, job):
        return self.records.get(job.key)

    def save(self, job, record) -> None:
        self.records[job.key] = record

    def set_aside(self, job) -> str:
        self.records.pop(job.key, None)
        return "nowhere (memory)"

    def discard_partial(self, job) -> None:
        """Nothing is half-written in memory."""
