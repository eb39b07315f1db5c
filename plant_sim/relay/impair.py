"""The relay's impairment decisions, sans-IO: given a datagram and the time, what to send and when.

No sockets and no clock: the caller passes the time (``now`` [s], any monotonic clock) to
`Impairer.receive` when a datagram arrives and to `Impairer.poll`, which hands back the
datagrams now due, in send order; `Impairer.next_wakeup` says when the next one falls due. The
socket loop (`plant_sim.relay.loop`) is one such caller, a test on a fake clock another.

Each direction has its own random stream (a `numpy.random.Generator` spawned from the seed),
and every received datagram takes `DRAWS` draws whatever happens to it, so a direction's
decisions depend only on the seed and the datagram's index in that direction. Scheduled sends
wait in a heap ordered by due time and arrival (equal due times keep their order).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from plant_sim.relay.config import DIRECTIONS, Outage, RelayConfig

__all__ = ["DRAWS", "REORDER_HOLD", "DirectionCounts", "Impairer"]

REORDER_HOLD = 0.1  # [s] longest a datagram waits for a later one to overtake it
DRAWS = 6  # [-] random numbers taken per received datagram (fixed, see the module docstring)

Log = Callable[[str], None]


class _Held(NamedTuple):
    """A datagram held back to be reordered."""

    data: bytes
    copies: int  # 2: it was duplicated
    release_at: float  # [s] when it goes out alone if nothing comes after it


@dataclass
class DirectionCounts:
    """What one direction did with its datagrams.

    ``received - dropped + duplicated == forwarded + send_errors + unroutable + pending`` at all
    times (``pending``: scheduled or held, not yet sent; at stop they are discarded and counted
    in ``discarded_at_stop``). `Impairer` counts the decisions; the caller that sends counts
    ``forwarded``, ``send_errors`` and ``unroutable``.
    """

    received: int = 0
    forwarded: int = 0  # datagrams sent on, duplicates included
    dropped: int = 0  # lost (``loss``) or in an outage
    dropped_outage: int = 0  # of which in an outage
    duplicated: int = 0
    corrupted: int = 0
    reordered: int = 0  # sent right after a datagram that arrived later
    send_errors: int = 0
    unroutable: int = 0  # to the service before its address was known
    discarded_at_stop: int = 0


def _ignore(line: str) -> None:
    pass


class Impairer:
    """The impairments of both directions of a relay, on a clock its caller passes in.

    Parameters
    ----------
    config : RelayConfig
        Impairments, outages, clock origin and seed (validated here).
    log : callable, optional
        Receives event lines (outages opening and closing); default: discarded.

    Attributes
    ----------
    counts : tuple of DirectionCounts
        Per direction, indexed like `DIRECTIONS`.

    Raises
    ------
    ValueError
        If the configuration is invalid.
    """

    def __init__(self, config: RelayConfig, *, log: Log | None = None) -> None:
        config.validate()
        self.config = config
        self._log: Log = log if log is not None else _ignore
        self.counts = (DirectionCounts(), DirectionCounts())
        streams = np.random.SeedSequence(config.seed).spawn(len(DIRECTIONS))
        self._rngs = tuple(np.random.default_rng(s) for s in streams)
        # Scheduled sends: (due [s], arrival order, direction, datagram).
        self._heap: list[tuple[float, int, int, bytes]] = []
        self._order = 0
        # Per direction, a datagram held back for reordering: (datagram, copies, expiry [s]).
        self._held: list[_Held | None] = [None, None]  # per direction, held for reordering
        self._origin: float | None = None  # relay clock origin [s, caller's clock]
        self._outage_open: Outage | None = None

    def start(self, now: float) -> None:
        """The relay starts at ``now`` [s]: the clock origin, if ``outage_from`` is "start"."""
        if self.config.outage_from == "start":
            self._origin = now

    def receive(self, direction: int, data: bytes, now: float) -> None:
        """Decide the fate of ``data``, received for ``DIRECTIONS[direction]`` at ``now`` [s]."""
        counts = self.counts[direction]
        imp = self.config.impairments(direction)
        counts.received += 1
        u = self._rngs[direction].random(DRAWS)  # the same draws whatever happens next
        t = self._clock(now)
        if self._in_outage(t):
            counts.dropped += 1
            counts.dropped_outage += 1
            return
        if t < self.config.impair_after:
            self._schedule(direction, data, 1, now)
            return
        if u[0] < imp.loss:
            counts.dropped += 1
            return
        if u[1] < imp.corrupt and data:
            bit = min(int(u[2] * len(data) * 8), len(data) * 8 - 1)
            raw = bytearray(data)
            raw[bit // 8] ^= 1 << (bit % 8)
            data = bytes(raw)
            counts.corrupted += 1
        due = now + max(0.0, imp.delay + imp.jitter * (2.0 * u[3] - 1.0))  # [s]
        copies = 1
        if u[4] < imp.duplicate:
            copies = 2
            counts.duplicated += 1
        held = self._held[direction]
        if held is None and u[5] < imp.reorder:
            self._held[direction] = _Held(data=data, copies=copies, release_at=now + REORDER_HOLD)
            return
        self._schedule(direction, data, copies, due)
        if held is not None:  # the held one goes right after this later datagram
            self._held[direction] = None
            self._schedule(direction, held.data, held.copies, due)
            counts.reordered += 1

    def poll(self, now: float) -> list[tuple[int, bytes]]:
        """The datagrams due by ``now`` [s], in send order, as ``(direction, datagram)``.

        A datagram held for reordering whose hold has expired is released first (to go out
        alone). The caller sends them and counts the outcome in `counts`.
        """
        for direction, held in enumerate(self._held):
            if held is not None and now >= held.release_at:
                self._held[direction] = None
                self._schedule(direction, held.data, held.copies, now)
        due: list[tuple[int, bytes]] = []
        while self._heap and self._heap[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._heap)
            due.append((direction, data))
        return due

    def next_wakeup(self) -> float:
        """When [s] the next datagram falls due or a hold expires; infinity if none."""
        due = self._heap[0][0] if self._heap else math.inf
        for held in self._held:
            if held is not None:
                due = min(due, held.release_at)
        return due

    def discard(self) -> None:
        """Drop everything scheduled or held, counted in ``discarded_at_stop`` (at stop)."""
        for _, _, direction, _ in self._heap:
            self.counts[direction].discarded_at_stop += 1
        self._heap.clear()
        for direction, held in enumerate(self._held):
            if held is not None:
                self.counts[direction].discarded_at_stop += held.copies
        self._held = [None, None]

    def _clock(self, now: float) -> float:
        """Relay-clock time of ``now`` [s] (the first call may set the origin)."""
        if self._origin is None:
            self._origin = now
        return now - self._origin

    def _in_outage(self, t: float) -> bool:
        if not self.config.outages:
            return False
        current = next((o for o in self.config.outages if o.covers(t)), None)
        if current is not self._outage_open:
            if current is not None:
                self._log(
                    f"plant_sim relay: outage from t={current.start:g} s for "
                    f"{current.duration:g} s (relay clock)"
                )
            else:
                self._log(f"plant_sim relay: outage over at t={t:.3f} s (relay clock)")
            self._outage_open = current
        return current is not None

    def _schedule(self, direction: int, data: bytes, copies: int, due: float) -> None:
        for _ in range(copies):
            heapq.heappush(self._heap, (due, self._order, direction, data))
            self._order += 1
