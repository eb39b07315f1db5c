"""Supervising the SITL's processes: start and wait until ready, watch, stop, reap.

The one home of how the runners (`plant_sim.sitl`, `plant_sim.ardupilot.sitl`), the benchmarks
and the tests handle child processes. A child says it is listening with ``--ready-fd`` and that
its run has ended with ``--done-fd`` (a word on an inherited pipe, never its log); it is stopped
with SIGINT, then SIGTERM, then SIGKILL, each after a grace period.
"""

from __future__ import annotations

import os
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


class SitlError(RuntimeError):
    """A SITL process failed (the message says which and how)."""


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free on ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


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
