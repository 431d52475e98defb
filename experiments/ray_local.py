"""The driver's side of a Ray backend that needs no Ray: checking an ``--address`` before
``ray.init`` would wait for minutes, and making a local Ray instance die with its driver."""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["CONNECT_TIMEOUT_S", "address_problem", "check_address", "reap_local_ray_with_driver"]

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


#: Seconds an explicit Ray address has to accept a connection and answer the handshake
#: (:func:`check_address`); read at each call.
CONNECT_TIMEOUT_S = 5.0
#: HTTP/2's client connection preface and an empty SETTINGS frame (RFC 9113, section 3.4).
#: Ray's GCS (``host:6379``) and its client server (``ray://host:10001``) are gRPC servers:
#: they answer with a SETTINGS frame of their own, anything else does not.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
_H2_SETTINGS = 4  # frame type (RFC 9113, section 6.5)
_H2_FRAME_HEADER = 9  # bytes
_HINT = "start one with `ray start --head`, or drop --address for a local instance"


def _host_port(address: str) -> tuple[str, int]:
    """``host:port``, ``ray://host:port`` or ``[v6]:port`` -> (host, port)."""
    target = address.removeprefix("ray://").rstrip("/")
    host, sep, port = target.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 2**16:
        raise ConnectionError(f"Ray address {address!r}: expected host:port (port 1-65535), "
                              "ray://host:port or auto")
    return host, int(port)


def _answers_grpc(sock, deadline: float) -> bool:
    """Whether the server on ``sock`` answers HTTP/2's preface with a SETTINGS frame before
    ``deadline`` (``time.monotonic()``)."""
    import time

    sock.sendall(_H2_PREFACE)
    head = b""
    while len(head) < _H2_FRAME_HEADER:
        sock.settimeout(max(deadline - time.monotonic(), 1e-3))
        chunk = sock.recv(_H2_FRAME_HEADER - len(head))
        if not chunk:  # closed on us
            return False
        head += chunk
    return head[3] == _H2_SETTINGS


def _auto_address() -> str:
    """What ``ray.init(address="auto")`` joins (``RAY_ADDRESS``, the cluster ``ray start``
    recorded, a running GCS), found by Ray itself; ``ConnectionError`` if there is none."""
    try:
        from ray._private.services import canonicalize_bootstrap_address_or_die
    except ImportError:  # no Ray, or one that moved it: ray.init will say
        return "auto"
    try:
        return canonicalize_bootstrap_address_or_die("auto")
    except (ConnectionError, ValueError) as exc:
        raise ConnectionError(f"no running Ray cluster found ({exc}); {_HINT}") from None


def check_address(address: str | None, timeout: float | None = None) -> None:
    """Raise ``ConnectionError`` unless a Ray cluster answers at ``address`` (``host:port``,
    ``ray://host:port``, or ``auto``, resolved as Ray does) within ``timeout`` seconds
    (default :data:`CONNECT_TIMEOUT_S`): nothing listening, a port that does not connect in
    time, and a listener that is not Ray (no gRPC handshake) are told apart.  ``ray.init``
    would wait for minutes, or forever.  ``None`` and ``"local"`` (a new local instance)
    pass."""
    import socket
    import time

    if address is None or address == "local":
        return
    timeout = CONNECT_TIMEOUT_S if timeout is None else timeout
    target = _auto_address() if address == "auto" else address
    if target == "auto":
        return
    host, port = _host_port(target)
    deadline = time.monotonic() + timeout
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except (OSError, ValueError) as exc:  # refused, unreachable, timed out, a bad name
        raise ConnectionError(f"no Ray cluster answers at {target} ({exc}); {_HINT}") from None
    with sock:
        try:
            ray = _answers_grpc(sock, deadline)
        except OSError:
            ray = False
    if not ray:
        raise ConnectionError(
            f"something listens at {target} but is not a Ray cluster (no gRPC handshake "
            f"within {timeout:g} s); Ray's GCS listens on host:6379, its client server on "
            "ray://host:10001 (not the dashboard's port)")


def address_problem(address: str | None) -> str | None:
    """What is wrong with the Ray cluster a ``--backend ray`` command would join — its
    ``--address``, else ``RAY_ADDRESS`` — as an error naming where the address came from;
    None if it answers (or a new local instance will be started)."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        return "--backend ray needs Ray (pip install 'pkm-track[dist]')"
    source = f"--address {address}"
    if address is None:
        address = os.environ.get("RAY_ADDRESS") or None
        source = f"RAY_ADDRESS={address}"
    try:
        check_address(address)
    except ConnectionError as exc:
        return f"{source}: {exc}"
    return None
