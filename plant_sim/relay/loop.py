"""A fault-injecting UDP relay in user space, for links where the kernel has no ``netem``.

The relay sits between the guidance service and the vehicle::

    service (udpout) --> LISTEN [relay] FORWARD --> vehicle (udpin)
    service          <-- LISTEN [relay]         <-- vehicle

It listens on one socket for the service (and remembers the address of the latest datagram
from it, so a restarted service is found again) and talks to the vehicle from a second socket
bound to an ephemeral port on the listen address's interface, so the vehicle's replies come back
to the relay, which sends them on to the service.

Impairments
-----------
Each direction (``to_vehicle``: service to vehicle, ``to_service``: vehicle to service) has its
own `Impairments` and its own random stream (a `numpy.random.Generator` spawned from the seed),
and every received datagram takes the same number of draws whatever happens to it, so a
direction's decisions depend only on the seed and the datagram's index in that direction. In the
order they are applied:

``outage``
    Every datagram received (either direction) while an outage window is open is dropped.
    Windows are ``(start, duration)`` [s] on the relay clock, which starts with the relay or,
    by default, with the first datagram. Datagrams already scheduled when a window opens are
    still sent. Before ``impair_after`` on the same clock, datagrams that no outage drops pass
    unimpaired (a clean start, e.g. for arming, then a lossy link).
``loss``
    Probability that a datagram is dropped.
``corrupt``
    Probability that one random bit of the datagram is flipped.
``delay``, ``jitter``
    The datagram is sent ``delay + U(-jitter, +jitter)`` seconds after it arrived (never
    earlier than on arrival); a jitter larger than the interval between datagrams reorders them
    (not counted as ``reordered``).
``duplicate``
    Probability that a second copy is sent right after the first.
``reorder``
    Probability that a datagram is held back and sent right after the next datagram of its
    direction (an adjacent swap, counted in ``reordered``); if none follows within
    `REORDER_HOLD`, it goes out alone.

Scheduled sends wait in a heap ordered by due time and arrival (equal due times keep their
order); one ``select()`` loop waits for datagrams and for the next due send.

Command line
------------
``python -m plant_sim relay --listen 127.0.0.1:PORT_A --forward 127.0.0.1:PORT_B [--loss P]
[--delay MS] [--jitter MS] [--duplicate P] [--reorder P] [--corrupt P]
[--outage START:DURATION ...] [--outage-from {first-packet,start}] [--impair-after S]
[--seed N] [--duration S] [--stats FILE]``. Each impairment takes one value for both
directions or two separated by a comma, ``TO_VEHICLE,TO_SERVICE``. It stops after
``--duration`` or on SIGINT/SIGTERM, prints the counts per direction and writes them to
``--stats`` as JSON. Bad options: one line, exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import math
import select
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.config.arguments import UsageError, output_file

__all__ = [
    "DIRECTIONS",
    "OUTAGE_FROM",
    "REORDER_HOLD",
    "DirectionCounts",
    "Impairments",
    "Outage",
    "Relay",
    "RelayConfig",
    "add_arguments",
    "config_from_args",
    "main_relay",
    "parse_address",
]

DIRECTIONS = ("to_vehicle", "to_service")
TO_VEHICLE, TO_SERVICE = 0, 1  # indices into DIRECTIONS
OUTAGE_FROM = ("first-packet", "start")
REORDER_HOLD = 0.1  # [s] longest a datagram waits for a later one to overtake it
MAX_WAIT = 0.05  # [s] longest single wait, so a stop request is seen promptly
MAX_DRAIN = 256  # [-] datagrams read from one socket per wake-up
MAX_DATAGRAM = 65535  # [bytes]
DRAWS = 6  # [-] random numbers taken per received datagram (fixed, see the module docstring)
MS_PER_S = 1000.0  # [ms/s]

Address = tuple[str, int]
Log = Callable[[str], None]


@dataclass(frozen=True, slots=True)
class Impairments:
    """What happens to the datagrams of one direction.

    Attributes
    ----------
    loss, duplicate, reorder, corrupt : float
        Probabilities per datagram [-], in [0, 1].
    delay : float
        Added one-way delay [s], >= 0.
    jitter : float
        Half-width of the uniform spread added to ``delay`` [s], >= 0.
    """

    loss: float = 0.0  # [-]
    delay: float = 0.0  # [s]
    jitter: float = 0.0  # [s]
    duplicate: float = 0.0  # [-]
    reorder: float = 0.0  # [-]
    corrupt: float = 0.0  # [-]

    def validate(self, where: str = "") -> None:
        """Raise ValueError naming the first invalid field (prefixed by ``where``)."""
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{where}{name}: expected a probability in [0, 1], got {value}")
        for name in ("delay", "jitter"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{where}{name}: expected a finite time >= 0 s, got {value}")

    def describe(self) -> str:
        """A short text of the non-zero impairments ("none" if there are none)."""
        parts = []
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            value = getattr(self, name)
            if value:
                parts.append(f"{name} {value:g}")
        if self.delay or self.jitter:
            parts.append(f"delay {self.delay * MS_PER_S:g}+-{self.jitter * MS_PER_S:g} ms")
        return ", ".join(parts) or "none"


@dataclass(frozen=True, slots=True)
class Outage:
    """A window in which every datagram is dropped: ``[start, start + duration)`` [s]."""

    start: float  # [s] after the relay's clock origin
    duration: float  # [s]

    def validate(self) -> None:
        """Raise ValueError if the window is not finite, starts before 0 or is empty."""
        if not (math.isfinite(self.start) and self.start >= 0.0):
            raise ValueError(f"outage start: expected a finite time >= 0 s, got {self.start}")
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f"outage duration: expected a finite time > 0 s, got {self.duration}")

    def covers(self, t: float) -> bool:
        """True if relay time ``t`` [s] falls in the window."""
        return self.start <= t < self.start + self.duration

    @classmethod
    def parse(cls, text: str) -> Outage:
        """Read ``START:DURATION`` [s]; raise ValueError with a one-line reason."""
        start, sep, duration = text.partition(":")
        if not sep:
            raise ValueError(f"expected START:DURATION in seconds, got {text!r}")
        try:
            outage = cls(float(start), float(duration))
        except ValueError:
            raise ValueError(f"expected START:DURATION in seconds, got {text!r}") from None
        outage.validate()
        return outage


@dataclass(frozen=True, slots=True)
class RelayConfig:
    """Impairments, outages and clock of a relay (addresses are given to `Relay`).

    Attributes
    ----------
    to_vehicle, to_service : Impairments
        Per direction.
    outages : tuple of Outage
        Windows in which both directions drop everything.
    outage_from : str
        Origin of the relay clock (outages and ``impair_after``): ``"first-packet"`` (the
        first datagram received, either direction) or ``"start"`` (when `Relay.run` starts).
    impair_after : float
        Relay-clock time before which datagrams pass unimpaired (outages still apply) [s]: a
        clean start, then a lossy link.
    seed : int
        Seed of the random streams (>= 0).
    duration : float or None
        Wall time after which `Relay.run` returns [s]; None: until stopped.
    """

    to_vehicle: Impairments = field(default_factory=Impairments)
    to_service: Impairments = field(default_factory=Impairments)
    outages: tuple[Outage, ...] = ()
    outage_from: str = "first-packet"
    impair_after: float = 0.0  # [s]
    seed: int = 0
    duration: float | None = None  # [s]

    @classmethod
    def symmetric(cls, impairments: Impairments | None = None, **kwargs: Any) -> RelayConfig:
        """The same impairments both ways; other fields as keywords."""
        imp = impairments if impairments is not None else Impairments()
        return cls(to_vehicle=imp, to_service=imp, **kwargs)

    def impairments(self, direction: int) -> Impairments:
        """The impairments of ``DIRECTIONS[direction]``."""
        return self.to_vehicle if direction == TO_VEHICLE else self.to_service

    def validate(self) -> None:
        """Raise ValueError naming the first invalid field."""
        self.to_vehicle.validate("to_vehicle.")
        self.to_service.validate("to_service.")
        for outage in self.outages:
            outage.validate()
        if self.outage_from not in OUTAGE_FROM:
            raise ValueError(
                f"outage_from: expected one of {OUTAGE_FROM}, got {self.outage_from!r}"
            )
        if not (math.isfinite(self.impair_after) and self.impair_after >= 0.0):
            raise ValueError(
                f"impair_after: expected a finite time >= 0 s, got {self.impair_after}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")
        if self.duration is not None and not (self.duration > 0.0):
            raise ValueError(f"duration: expected a time > 0 s, got {self.duration}")

    def cli_args(self) -> list[str]:
        """The ``python -m plant_sim relay`` options that give this configuration (without
        ``--listen``, ``--forward`` and ``--stats``)."""
        out: list[str] = []
        for name in ("loss", "delay", "jitter", "duplicate", "reorder", "corrupt"):
            scale = MS_PER_S if name in ("delay", "jitter") else 1.0  # the CLI takes ms
            a = getattr(self.to_vehicle, name) * scale
            b = getattr(self.to_service, name) * scale
            if a or b:
                out += [f"--{name}", f"{a!r}" if a == b else f"{a!r},{b!r}"]
        if self.outages:
            out += ["--outage", *(f"{o.start!r}:{o.duration!r}" for o in self.outages)]
        if self.impair_after:
            out += ["--impair-after", repr(self.impair_after)]
        out += ["--outage-from", self.outage_from, "--seed", str(self.seed)]
        if self.duration is not None:
            out += ["--duration", repr(self.duration)]
        return out


@dataclass
class DirectionCounts:
    """What one direction did with its datagrams.

    ``received - dropped + duplicated == forwarded + send_errors + unroutable + pending`` at all
    times (``pending``: scheduled or held, not yet sent; at stop they are discarded and counted
    in ``discarded_at_stop``).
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


def parse_address(text: str, *, allow_port_zero: bool = False) -> Address:
    """Read ``HOST:PORT`` as an IPv4 address; raise ValueError with a one-line reason."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"port {port_text!r} is not an integer") from None
    low = 0 if allow_port_zero else 1
    if not low <= port <= 65535:
        raise ValueError(f"port must be in [{low}, 65535], got {port}")
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ValueError(f"cannot resolve host {host!r} as IPv4: {exc}") from None
    return str(info[0][4][0]), port


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class Relay:
    """A UDP relay between a service and a vehicle that impairs the datagrams it relays.

    Parameters
    ----------
    listen : (str, int)
        Where the service sends [IPv4 host, port]; port 0 picks a free one (see
        `listen_address`).
    forward : (str, int)
        Where the vehicle listens.
    config : RelayConfig, optional
        Impairments, outages, seed and duration; default: a perfect relay.
    log : callable, optional
        Receives event lines (outages opening and closing); default: stderr.

    Attributes
    ----------
    listen_address : (str, int)
        The bound listen address.
    vehicle_side_address : (str, int)
        The address the relay sends to the vehicle from (where the vehicle's replies go).
    service_address : (str, int) or None
        The latest address the service sent from.
    counts : dict of str to DirectionCounts
        Per direction, keyed by `DIRECTIONS`.

    Raises
    ------
    OSError
        If a socket cannot be bound.
    ValueError
        If the configuration is invalid or ``forward`` does not resolve to IPv4.
    """

    def __init__(
        self,
        listen: Address,
        forward: Address,
        config: RelayConfig | None = None,
        *,
        log: Log | None = None,
    ) -> None:
        self.config = config if config is not None else RelayConfig()
        self.config.validate()
        self.forward = parse_address(f"{forward[0]}:{forward[1]}")  # numeric, as replies come
        self._log: Log = log if log is not None else _stderr
        self._service_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._service_sock.bind(listen)
            self._vehicle_sock.bind((listen[0], 0))
        except OSError:
            self._service_sock.close()
            self._vehicle_sock.close()
            raise
        for sock in (self._service_sock, self._vehicle_sock):
            sock.setblocking(False)
        host, port = self._service_sock.getsockname()[:2]
        self.listen_address: Address = (str(host), int(port))
        host, port = self._vehicle_sock.getsockname()[:2]
        self.vehicle_side_address: Address = (str(host), int(port))  # the vehicle's peer
        self.service_address: Address | None = None
        self.counts = {name: DirectionCounts() for name in DIRECTIONS}
        self._counts = (self.counts[DIRECTIONS[0]], self.counts[DIRECTIONS[1]])
        streams = np.random.SeedSequence(self.config.seed).spawn(len(DIRECTIONS))
        self._rngs = tuple(np.random.default_rng(s) for s in streams)
        # Scheduled sends: (due [s, monotonic], arrival order, direction, datagram).
        self._heap: list[tuple[float, int, int, bytes]] = []
        self._order = 0
        # Per direction, a datagram held back for reordering: (datagram, copies, expiry [s]).
        self._held: list[tuple[bytes, int, float] | None] = [None, None]
        self._origin: float | None = None  # outage clock origin [s, monotonic]
        self._outage_open: Outage | None = None
        self._closed = False

    # Public API -----------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> None:
        """Relay until ``stop`` is set or the configured duration has passed, then close."""
        stop = stop if stop is not None else threading.Event()
        start = time.monotonic()
        if self.config.outage_from == "start":
            self._origin = start
        end = math.inf if self.config.duration is None else start + self.config.duration
        socks = [self._service_sock, self._vehicle_sock]
        try:
            while not stop.is_set():
                now = time.monotonic()
                if now >= end:
                    break
                wake = min(end, now + MAX_WAIT, self._next_due())
                try:
                    readable, _, _ = select.select(socks, [], [], max(0.0, wake - now))
                except InterruptedError:  # a signal: look at ``stop`` again
                    continue
                for sock in readable:
                    self._drain(sock)
                now = time.monotonic()
                self._release_expired(now)
                self._send_due(now)
        finally:
            self.close()

    def figures(self) -> dict[str, Any]:
        """The counts per direction and the configuration, JSON-ready."""
        return {
            "listen": f"{self.listen_address[0]}:{self.listen_address[1]}",
            "forward": f"{self.forward[0]}:{self.forward[1]}",
            "seed": self.config.seed,
            "impairments": {
                "to_vehicle": asdict(self.config.to_vehicle),
                "to_service": asdict(self.config.to_service),
            },
            "outages": [asdict(o) for o in self.config.outages],
            "outage_from": self.config.outage_from,
            "impair_after": self.config.impair_after,
            "counts": {name: asdict(c) for name, c in self.counts.items()},
        }

    def summary(self) -> str:
        """One line of counts per direction."""
        parts = []
        for name, c in self.counts.items():
            parts.append(
                f"{name}: received {c.received}, forwarded {c.forwarded}, dropped {c.dropped} "
                f"(outage {c.dropped_outage}), duplicated {c.duplicated}, corrupted "
                f"{c.corrupted}, reordered {c.reordered}"
            )
        return "; ".join(parts)

    def close(self) -> None:
        """Discard what is still scheduled (counted) and close both sockets (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for _, _, direction, _ in self._heap:
            self._counts[direction].discarded_at_stop += 1
        self._heap.clear()
        for direction, held in enumerate(self._held):
            if held is not None:
                self._counts[direction].discarded_at_stop += held[1]
        self._held = [None, None]
        for sock in (self._service_sock, self._vehicle_sock):
            with contextlib.suppress(OSError):
                sock.close()

    def __enter__(self) -> Relay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Receiving ------------------------------------------------------------------------------

    def _drain(self, sock: socket.socket) -> None:
        for _ in range(MAX_DRAIN):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                return
            except OSError:
                # An ICMP error from an earlier send (e.g. the vehicle's port is closed): it
                # is reported once per datagram that provoked it, then the socket reads on.
                continue
            now = time.monotonic()
            if sock is self._service_sock:
                self.service_address = (str(addr[0]), int(addr[1]))
                self._on_datagram(TO_VEHICLE, data, now)
            elif (str(addr[0]), int(addr[1])) == self.forward:
                self._on_datagram(TO_SERVICE, data, now)
            # Anything else reaching the vehicle-side socket is not the vehicle's: ignored.

    def _clock(self, now: float) -> float:
        """Relay-clock time of monotonic time ``now`` [s] (the first call may set the origin)."""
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

    def _on_datagram(self, direction: int, data: bytes, now: float) -> None:
        counts = self._counts[direction]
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
            self._held[direction] = (data, copies, now + REORDER_HOLD)
            return
        self._schedule(direction, data, copies, due)
        if held is not None:  # the held one goes right after this later datagram
            self._held[direction] = None
            self._schedule(direction, held[0], held[1], due)
            counts.reordered += 1

    # Sending --------------------------------------------------------------------------------

    def _schedule(self, direction: int, data: bytes, copies: int, due: float) -> None:
        for _ in range(copies):
            heapq.heappush(self._heap, (due, self._order, direction, data))
            self._order += 1

    def _next_due(self) -> float:
        due = self._heap[0][0] if self._heap else math.inf
        for held in self._held:
            if held is not None:
                due = min(due, held[2])
        return due

    def _release_expired(self, now: float) -> None:
        for direction, held in enumerate(self._held):
            if held is not None and now >= held[2]:
                self._held[direction] = None
                self._schedule(direction, held[0], held[1], now)

    def _send_due(self, now: float) -> None:
        while self._heap and self._heap[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._heap)
            counts = self._counts[direction]
            if direction == TO_VEHICLE:
                sock, dest = self._vehicle_sock, self.forward
            elif self.service_address is not None:
                sock, dest = self._service_sock, self.service_address
            else:
                counts.unroutable += 1
                continue
            try:
                sock.sendto(data, dest)
            except OSError:  # a full buffer or an earlier ICMP error: the datagram is lost
                counts.send_errors += 1
                continue
            counts.forwarded += 1


# Command line -------------------------------------------------------------------------------


def _pair(kind: str) -> Callable[[str], tuple[float, float]]:
    """Parse ``V`` or ``V_TO_VEHICLE,V_TO_SERVICE``: probabilities, or milliseconds >= 0."""

    def parse(text: str) -> tuple[float, float]:
        parts = text.split(",")
        if len(parts) not in (1, 2):
            raise argparse.ArgumentTypeError(f"expected V or TO_VEHICLE,TO_SERVICE, got {text!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        for v in values:
            if kind == "p" and not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}")
            if kind == "ms" and not (math.isfinite(v) and v >= 0.0):
                raise argparse.ArgumentTypeError(f"expected milliseconds >= 0, got {text!r}")
        return (values[0], values[-1])

    return parse


def _outage(text: str) -> Outage:
    try:
        return Outage.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _seconds_or_zero(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}") from None
    if not (value > 0.0):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the relay's options to ``p`` (the ``relay`` subcommand)."""
    both = "; V or TO_VEHICLE,TO_SERVICE"
    p.add_argument("--listen", required=True, metavar="HOST:PORT",
                   help="where the service sends (port 0: a free one)")  # fmt: skip
    p.add_argument("--forward", required=True, metavar="HOST:PORT",
                   help="where the vehicle listens")  # fmt: skip
    p.add_argument("--loss", type=_pair("p"), default=(0.0, 0.0), metavar="P",
                   help="probability a datagram is dropped" + both)  # fmt: skip
    p.add_argument("--delay", type=_pair("ms"), default=(0.0, 0.0), metavar="MS",
                   help="added one-way delay [ms]" + both)  # fmt: skip
    p.add_argument("--jitter", type=_pair("ms"), default=(0.0, 0.0), metavar="MS",
                   help="uniform spread +-MS around the delay [ms]" + both)  # fmt: skip
    p.add_argument("--duplicate", type=_pair("p"), default=(0.0, 0.0), metavar="P",
                   help="probability a datagram is sent twice" + both)  # fmt: skip
    p.add_argument("--reorder", type=_pair("p"), default=(0.0, 0.0), metavar="P",
                   help="probability a datagram is sent after the next one" + both)  # fmt: skip
    p.add_argument("--corrupt", type=_pair("p"), default=(0.0, 0.0), metavar="P",
                   help="probability one bit of a datagram is flipped" + both)  # fmt: skip
    p.add_argument("--outage", type=_outage, nargs="+", action="extend", default=[],
                   metavar="START:DURATION",
                   help="drop everything, both ways, in these windows [s]")  # fmt: skip
    p.add_argument("--outage-from", choices=OUTAGE_FROM, default="first-packet",
                   help="relay clock origin, for outages and --impair-after "
                   "(default %(default)s)")  # fmt: skip
    p.add_argument("--impair-after", type=_seconds_or_zero, default=0.0, metavar="S",
                   help="no impairment before S on the relay clock (default 0)")  # fmt: skip
    p.add_argument("--seed", type=_seed, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument("--duration", type=_seconds, metavar="S", help="stop after S seconds (wall)")
    p.add_argument("--stats", type=Path, metavar="FILE", help="on stop, write the counts (JSON)")


def config_from_args(a: argparse.Namespace) -> RelayConfig:
    """The `RelayConfig` of parsed ``relay`` options (delays converted from ms to s)."""

    def side(i: int) -> Impairments:
        return Impairments(
            loss=a.loss[i],
            delay=a.delay[i] / MS_PER_S,
            jitter=a.jitter[i] / MS_PER_S,
            duplicate=a.duplicate[i],
            reorder=a.reorder[i],
            corrupt=a.corrupt[i],
        )

    return RelayConfig(
        to_vehicle=side(0),
        to_service=side(1),
        outages=tuple(a.outage),
        outage_from=a.outage_from,
        impair_after=a.impair_after,
        seed=a.seed,
        duration=a.duration,
    )


def main_relay(a: argparse.Namespace, stop: threading.Event) -> int:
    """Run the relay of parsed ``relay`` options until ``--duration`` or ``stop``.

    Raises
    ------
    UsageError
        For an address that does not parse or cannot be bound (one line, exit status 2).
    """
    if a.stats is not None:
        output_file(a.stats, "--stats")  # written on stop: fail now, not after the run
    try:
        listen = parse_address(a.listen, allow_port_zero=True)
    except ValueError as exc:
        raise UsageError(f"--listen: {exc}") from None
    try:
        forward = parse_address(a.forward)
    except ValueError as exc:
        raise UsageError(f"--forward: {exc}") from None
    config = config_from_args(a)
    try:
        relay = Relay(listen, forward, config)
    except OSError as exc:
        raise UsageError(f"--listen {a.listen}: cannot bind: {exc}") from None
    host, port = relay.listen_address
    _stderr(
        f"plant_sim relay: listening on {host}:{port}, forwarding to {forward[0]}:{forward[1]}; "
        f"to vehicle: {config.to_vehicle.describe()}; to service: "
        f"{config.to_service.describe()}; outages {len(config.outages)}; seed {config.seed}"
    )
    try:
        relay.run(stop)
    finally:
        if a.stats is not None:
            a.stats.write_text(json.dumps(relay.figures(), indent=2) + "\n", encoding="utf-8")
        _stderr(f"plant_sim relay: stopped; {relay.summary()}")
    return 0
