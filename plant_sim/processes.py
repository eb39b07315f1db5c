"""Supervising the SITL's processes: start and wait until ready, watch, stop, reap.

The one home of how the runners (`plant_sim.sitl`, `plant_sim.ardupilot.sitl`), the benchmarks
and the tests handle child processes. A child says it is listening with ``--ready-fd`` and that
its run has ended with ``--done-fd`` (a word on an inherited pipe, never its log); it is stopped
with SIGINT, then SIGTERM, then SIGKILL, each after a grace period.
"""

from __future__ import annotations

import os
import random
import select
import signal
import socket
import subprocess
import time
from typing import Any

from service.config.arguments import READY

__all__ = [
    "POLL",
    "READY_TIMEOUT",
    "STOP_GRACE",
    "SitlError",
    "ended",
    "free_udp_port",
    "start_ready",
    "stop",
]

POLL = 0.01  # [s] how often a supervisor looks at its children
STOP_GRACE = 5.0  # [s] after SIGINT before SIGTERM, and after SIGTERM before SIGKILL
READY_TIMEOUT = 20.0  # [s] for a child to open its link (imports, config, bind)
_FIRST_UNPRIVILEGED = 1024  # [-] ports below need privileges
_PORT_SPAN = 12000  # [-] ports drawn from, just below the ephemeral range
_PORT_TRIES = 64  # [-] draws before leaving it to the kernel


class SitlError(RuntimeError):
    """A SITL process failed (the message says which and how)."""


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free on ``host`` now (`free_port`)."""
    return free_port(host, socket.SOCK_DGRAM)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` now (`free_port`): a zenoh endpoint's."""
    return free_port(host, socket.SOCK_STREAM)


def free_port(host: str, kind: int) -> int:
    """A port of socket type ``kind`` free on ``host`` now, drawn below the kernel's
    ephemeral range.

    Not ``bind(0)``: that port comes from the ephemeral range, where every socket that sends
    without binding (a ``udpout:`` link, a DNS query) gets its own; released for the child that
    will bind it, it can be handed to one of those first ("Address already in use", seen with
    two test workers; a TCP client's socket likewise). Below the range only another picker can
    take it.
    """
    low = _ephemeral_low()
    pick = random.SystemRandom()
    for _ in range(_PORT_TRIES):
        port = pick.randrange(max(_FIRST_UNPRIVILEGED, low - _PORT_SPAN), low)
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, kind) as s:  # all taken: the kernel's
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _ephemeral_low() -> int:
    """The first port of the kernel's ephemeral range (Linux; the IANA 49152 elsewhere)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range", encoding="ascii") as fh:
            return int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152


def start_ready(
    cmd: list[str],
    log: Any,
    env: dict[str, str],
    what: str,
    timeout: float = READY_TIMEOUT,
    pass_fds: tuple[int, ...] = (),
) -> subprocess.Popen[bytes]:
    """Start ``cmd`` with ``--ready-fd`` on a pipe and wait until it writes ``ready`` (it is
    listening), or raise `SitlError` if it exits or stays silent for ``timeout`` [s].
    ``pass_fds``: further descriptors the child inherits."""
    r, w = os.pipe()
    try:
        proc = subprocess.Popen(
            [*cmd, "--ready-fd", str(w)], stdout=log, stderr=subprocess.STDOUT, env=env,
            pass_fds=(w, *pass_fds),
        )  # fmt: skip
    finally:
        os.close(w)
    try:
        deadline = time.perf_counter() + timeout
        got = b""
        while READY not in got:
            left = deadline - time.perf_counter()
            if left <= 0.0:
                proc.kill()
                raise SitlError(f"the {what} did not start within {timeout:g} s")
            readable, _, _ = select.select([r], [], [], min(left, POLL))
            if readable:
                chunk = os.read(r, 64)
                if not chunk:  # closed without a word: it exited
                    proc.wait(timeout)
                    raise SitlError(f"the {what} exited with status {proc.returncode}")
                got += chunk
    finally:
        os.close(r)
    return proc


def ended(done: int) -> bool:
    """Whether a child wrote ``done`` on its end-of-run pipe (``--done-fd``), or closed it."""
    readable, _, _ = select.select([done], [], [], 0.0)
    return bool(readable)


def stop(
    proc: subprocess.Popen[bytes], first: int = signal.SIGINT, grace: float = STOP_GRACE
) -> int:
    """Stop ``proc`` (``first``, then SIGTERM, each given ``grace`` [s], then SIGKILL) and reap
    it; its exit status (at once if it has exited already)."""
    if proc.poll() is not None:
        return proc.returncode
    for sig in dict.fromkeys((first, signal.SIGTERM)):
        proc.send_signal(sig)
        try:
            return proc.wait(grace)
        except subprocess.TimeoutExpired:
            continue
    proc.kill()
    return proc.wait()
