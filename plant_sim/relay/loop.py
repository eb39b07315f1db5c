"""The relay's socket loop: two UDP sockets and one ``select()`` around an `Impairer`.

::

    service (udpout) --> LISTEN [relay] FORWARD --> vehicle (udpin)
    service          <-- LISTEN [relay]         <-- vehicle

It listens on one socket for the service (and remembers the address of the latest datagram
from it, so a restarted service is found again) and talks to the vehicle from a second socket
bound to an ephemeral port on the listen address's interface, so the vehicle's replies come back
to the relay, which sends them on to the service. What to send and when is the `Impairer`'s; the
loop reads, stamps each datagram with the monotonic clock, sends what falls due and counts the
sends.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import sys
import threading
import time
from dataclasses import asdict
from typing import Any

from plant_sim.relay.config import DIRECTIONS, TO_SERVICE, TO_VEHICLE, RelayConfig
from plant_sim.relay.impair import DirectionCounts, Impairer, Log

__all__ = ["Address", "Relay", "parse_address"]

MAX_WAIT = 0.05  # [s] longest single wait, so a stop request is seen promptly
MAX_DRAIN = 256  # [-] datagrams read from one socket per wake-up
MAX_DATAGRAM = 65535  # [bytes]

Address = tuple[str, int]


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


def stderr_line(line: str) -> None:
    """Write ``line`` to stderr at once (the relay's event log)."""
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
        self._impairer = Impairer(self.config, log=log if log is not None else stderr_line)
        self.forward = parse_address(f"{forward[0]}:{forward[1]}")  # numeric, as replies come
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
        self._counts = self._impairer.counts
        self.counts: dict[str, DirectionCounts] = dict(zip(DIRECTIONS, self._counts, strict=True))
        self._closed = False

    # Public API -----------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> None:
        """Relay until ``stop`` is set or the configured duration has passed, then close."""
        stop = stop if stop is not None else threading.Event()
        start = time.monotonic()
        self._impairer.start(start)
        end = math.inf if self.config.duration is None else start + self.config.duration
        socks = [self._service_sock, self._vehicle_sock]
        try:
            while not stop.is_set():
                now = time.monotonic()
                if now >= end:
                    break
                wake = min(end, now + MAX_WAIT, self._impairer.next_wakeup())
                try:
                    readable, _, _ = select.select(socks, [], [], max(0.0, wake - now))
                except InterruptedError:  # a signal: look at ``stop`` again
                    continue
                for sock in readable:
                    self._drain(sock)
                for direction, data in self._impairer.poll(time.monotonic()):
                    self._send(direction, data)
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
        self._impairer.discard()
        for sock in (self._service_sock, self._vehicle_sock):
            with contextlib.suppress(OSError):
                sock.close()

    def __enter__(self) -> Relay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Receiving and sending ------------------------------------------------------------------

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
                self._impairer.receive(TO_VEHICLE, data, now)
            elif (str(addr[0]), int(addr[1])) == self.forward:
                self._impairer.receive(TO_SERVICE, data, now)
            # Anything else reaching the vehicle-side socket is not the vehicle's: ignored.

    def _send(self, direction: int, data: bytes) -> None:
        counts = self._counts[direction]
        if direction == TO_VEHICLE:
            sock, dest = self._vehicle_sock, self.forward
        elif self.service_address is not None:
            sock, dest = self._service_sock, self.service_address
        else:
            counts.unroutable += 1
            return
        try:
            sock.sendto(data, dest)
        except OSError:  # a full buffer or an earlier ICMP error: the datagram is lost
            counts.send_errors += 1
            return
        counts.forwarded += 1
