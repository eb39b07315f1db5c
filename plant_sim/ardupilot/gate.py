"""Hold ArduPilot's clock for the guidance service: lockstep of all three, not just two.

ArduPilot's JSON backend waits for the physics' reply before its clock moves on, so the
physics can hold it. Without a hold, ArduPilot is in lockstep with the physics only: its clock
runs on (by the speedup) while the service reads a state and answers, and the force acts
tens of ms of ArduPilot's time late (docs/ardupilot.md, "The clock in the SITL"). With the hold,
the service reports each tick's state time (ArduPilot's ``time_boot_ms``) on an inherited pipe,
and the physics does not step past ``last tick + horizon`` until the next report: ArduPilot
waits for the service at every tick, and the run's result no longer depends on how busy the
machine is.

The horizon is a control period plus how late the next state may come (one stream interval
and one ArduPilot loop): far enough that ArduPilot sends the state the next tick needs, near
enough that the answer is applied within a few ms. A report that does not come within
``timeout`` (wall) lets one frame through (counted), so a silent service slows the run and
never hangs it. Before the first report (EKF start, arming) nothing is held.

The wire is 8-byte little-endian doubles, one per tick (``pack_tick``); the pipe is local
and written only by the supervisor that created it.
"""

from __future__ import annotations

import math
import os
import select
import struct
import time
from dataclasses import dataclass

TICK = struct.Struct("<d")  # [s] the state time of one guidance tick
DEFAULT_TIMEOUT = 0.5  # [s, wall] a hold longer than this lets one frame through
READ_SIZE = 4096  # [bytes] a pipe read: many ticks at once


def pack_tick(t: float) -> bytes:
    """The pipe's record of a tick on the state of time ``t`` [s, ArduPilot's clock]."""
    return TICK.pack(t)


@dataclass
class GateCounters:
    """What the hold did (for the physics' report)."""

    ticks: int = 0  # tick reports read
    holds: int = 0  # frames that waited for a report
    timeouts: int = 0  # holds that ran out (a frame let through without its tick)
    held_s: float = 0.0  # [s, wall] spent waiting


class TickGate:
    """Hold frames beyond ``last tick + horizon`` until the service reports its next tick.

    Parameters
    ----------
    fd : int
        Read end of the pipe the ticks come on (closed by `close`).
    horizon : float
        [s] of ArduPilot's time a frame may end after the latest tick's state.
    timeout : float
        [s, wall] longest hold of one frame.
    """

    def __init__(self, fd: int, horizon: float, timeout: float = DEFAULT_TIMEOUT) -> None:
        if not (math.isfinite(horizon) and horizon > 0.0):
            raise ValueError(f"tick horizon: expected a positive time in seconds, got {horizon}")
        self.fd = fd
        self.horizon = horizon
        self.timeout = timeout
        self.latest = -math.inf  # [s] state time of the latest tick reported
        self.open = True  # False once the writer closed its end: nothing is held after
        self.counters = GateCounters()
        self._partial = b""

    def hold(self, t_next: float) -> None:
        """Return once a frame ending at ``t_next`` [s] may be stepped (or the hold ran out).

        The pipe is read only when the latest tick known does not already allow the frame: a
        system call less on most frames (800 a second of ArduPilot's time)."""
        if not self.open or t_next <= self.latest + self.horizon:
            return
        self.poll()
        if self.latest == -math.inf or t_next <= self.latest + self.horizon:
            return
        self.counters.holds += 1
        start = time.monotonic()
        deadline = start + self.timeout
        while self.open and t_next > self.latest + self.horizon:
            left = deadline - time.monotonic()
            if left <= 0.0:
                self.counters.timeouts += 1
                break
            self._read(left)
        self.counters.held_s += time.monotonic() - start

    def poll(self) -> None:
        """Take the tick reports already in the pipe, without waiting."""
        self._read(0.0)

    def _read(self, wait: float) -> None:
        """Take every tick report in the pipe, waiting up to ``wait`` [s] for the first."""
        if not self.open:
            return
        readable, _, _ = select.select([self.fd], [], [], wait)
        if not readable:
            return
        data = os.read(self.fd, READ_SIZE)
        if not data:
            self.open = False
            return
        data = self._partial + data
        whole = len(data) - len(data) % TICK.size
        self._partial = data[whole:]
        for (t,) in TICK.iter_unpack(data[:whole]):
            self.counters.ticks += 1
            if math.isfinite(t) and t > self.latest:
                self.latest = t

    def close(self) -> None:
        """Close the read end (idempotent)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
            self.open = False
