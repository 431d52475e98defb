"""The driver's side of a Ray backend that needs no Ray: checking an ``--address`` before
``ray.init`` would wait for minutes, and making a local Ray instance die with its driver."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from experiments.nocli import no_command_line

__all__ = ["CONNECT_TIMEOUT_S", "check_address", "reap_local_ray_with_driver"]

#: The reaper of a local Ray instance (:func:`reap_local_ray_with_driver`): a process of its
#: own that records the driver's descendants while the driver lives, then kills them.
_REAPER = r"""
import os, signal, sys, time
driver = int(sys.argv[1])
me = os.getpid()
def stat(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[1]), fields[19]  # parent pid, start time
    except (OSError, IndexError, ValueError):
        return None
def descendants():
    table = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != me:
            info = stat(int(entry))
            if info is not None:
                table[int(entry)] = info
    found, frontier = {}, {driver}
    while frontier:
        frontier = {p for p, (ppid, _) in table.items() if ppid in frontier and p not in found}
        found.update({p: table[p][1] for p in frontier})
    return found
born = stat(driver)
seen = {}
while born is not None and stat(driver) is not None and stat(driver)[1] == born[1]:
    seen.update(descendants())
    time.sleep(1.0)
time.sleep(1.0)  # a driver that exited normally has stopped Ray by now
for _ in range(3):
    for pid, started in list(seen.items()):
        info = stat(pid)
        if info is not None and info[1] == started:  # the same process, not a reused pid
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
    time.sleep(0.5)
"""


def reap_local_ray_with_driver() -> None:
    """Make the local Ray instance that this driver just started die with it, even by
    ``kill -9``: Ray's GCS and raylet notice a dead driver, but its dashboard and
    runtime-env agents (children of the raylet, renamed ``ray::DashboardAgent`` …) did not.
    A small reaper process (its own session, so that a Ctrl-C of the driver's terminal does
    not stop it) records the driver's descendants every second while the driver lives and
    kills those still alive once it is gone.  Linux only (it reads ``/proc``)."""
    if not sys.platform.startswith("linux") or not Path("/proc/self/stat").exists():
        return
    import subprocess

    subprocess.Popen([sys.executable, "-c", _REAPER, str(os.getpid())],
                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)


#: Seconds to wait for a TCP connection to an explicit Ray ``--address`` before giving up.
CONNECT_TIMEOUT_S = 5.0


def check_address(address: str | None, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Raise ``ConnectionError`` if nothing accepts a TCP connection at a ``host:port`` or
    ``ray://host:port`` address within ``timeout`` seconds (``ray.init`` would wait for
    minutes); ``None`` and ``"auto"`` are left to Ray."""
    if address is None or address in ("auto", "local"):
        return
    import socket

    target = address.removeprefix("ray://").rstrip("/")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        raise ConnectionError(f"Ray address {address!r}: expected host:port, "
                              "ray://host:port or auto")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(f"no Ray cluster answers at {address} ({exc}); start one with "
                              "`ray start --head`, or drop --address for a local instance"
                              ) from None


if __name__ == "__main__":
    no_command_line("experiments.ray_local")
