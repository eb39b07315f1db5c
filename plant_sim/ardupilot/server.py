"""The UDP loop between ArduPilot's JSON backend and :class:`OmniBoatPhysics`.

Binds ``127.0.0.1:9002`` by default (instance ``-I N`` of ArduPilot sends to 9002 + 10 N) and
answers each servo packet to the address it came from. Anything else that arrives is counted
by reason and reported once per reason through :mod:`logging`; no datagram stops the loop.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from plant_sim.ardupilot.extnav import ExternalNav
from plant_sim.ardupilot.gate import GateCounters, TickGate
from plant_sim.ardupilot.json_backend import BadDatagram, build_reply, parse_servo_packet
from plant_sim.ardupilot.physics import OmniBoatPhysics
from service.timing import percentiles_ms

log = logging.getLogger(__name__)

RECEIVE_TIMEOUT = 0.2  # [s] socket timeout, so a stop request is seen promptly
MAX_DATAGRAM = 2048  # [bytes] larger than any servo packet; longer ones are truncated, rejected


@dataclass
class ServerReport:
    """What a run of :class:`PhysicsServer` did."""

    frames: int  # physics steps
    resends: int  # re-sent servo packets answered without stepping
    bad_datagrams: dict[str, int]  # count per reason
    sim_time: float  # [s] physics time reached
    wall_time: float  # [s] from the first servo packet to the end
    peers: int  # distinct addresses that sent valid servo packets
    gate: GateCounters | None = None  # the hold for the service's ticks (None: no hold)
    # [s] of ArduPilot's time from a tick's state to the first frame with the motor PWM it
    # changed (with the hold: the delay the loop sees)
    delays: list[float] = field(default_factory=list)

    def delay_figures(self) -> dict[str, float | int | None]:
        """p50, p99 and max of `delays` [ms], and how many."""
        return {"count": len(self.delays), **percentiles_ms(np.asarray(self.delays))}

    def figures(self) -> dict[str, Any]:
        """Everything, for ``--stats``."""
        return {
            "frames": self.frames,
            "resends": self.resends,
            "bad_datagrams": self.bad_datagrams,
            "sim_time_s": self.sim_time,
            "wall_time_s": self.wall_time,
            "speed_x_realtime": self.speed,
            "peers": self.peers,
            "hold": None if self.gate is None else asdict(self.gate),
            "tick_to_thrust": self.delay_figures(),
        }

    @property
    def speed(self) -> float:
        """Physics time over wall time since the first packet (0 before two packets)."""
        return self.sim_time / self.wall_time if self.wall_time > 0 else 0.0

    def line(self) -> str:
        """One line for the log."""
        bad = sum(self.bad_datagrams.values())
        d = self.delay_figures()
        delay = (
            ""
            if d["count"] == 0
            else f"; from a tick's state to the thrust p50 {d['p50_ms']:.2f} ms, "
            f"p99 {d['p99_ms']:.2f} ms, max {d['max_ms']:.2f} ms"
        )
        return (
            f"{self.frames} frames, {self.sim_time:.2f} s of physics in {self.wall_time:.2f} s "
            f"wall ({self.speed:.1f}x), {self.resends} re-sends answered, {bad} bad datagrams, "
            f"{self.peers} ArduPilot address(es)"
            + (
                ""
                if self.gate is None
                else f"; held {self.gate.holds} frames for the service's ticks "
                f"({self.gate.held_s:.2f} s wall, {self.gate.timeouts} let through on time-out)"
            )
            + delay
        )


class PhysicsServer:
    """Serve ``physics`` on a UDP socket until :meth:`stop` or ``duration`` of physics time.

    Parameters
    ----------
    physics : OmniBoatPhysics
        The vessel.
    host, port : str, int
        Address to bind (port 0: any free port; see :attr:`address`).
    duration : float, optional
        [s] of physics time after which :meth:`serve` returns.
    quaternion : bool
        Send the attitude as a quaternion instead of Euler angles.
    gate : TickGate, optional
        Hold ArduPilot's clock for the service's ticks (:mod:`plant_sim.ardupilot.gate`).
    extnav : ExternalNav, optional
        The lab's motion capture to ArduPilot's ExternalNav, polled after each physics step
        (:mod:`plant_sim.ardupilot.extnav`).
    """

    def __init__(
        self,
        physics: OmniBoatPhysics,
        host: str = "127.0.0.1",
        port: int = 9002,
        *,
        duration: float | None = None,
        quaternion: bool = False,
        gate: TickGate | None = None,
        extnav: ExternalNav | None = None,
    ) -> None:
        self.physics = physics
        self.gate = gate
        self.extnav = extnav
        self.duration = duration
        self.quaternion = quaternion
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.settimeout(RECEIVE_TIMEOUT)
        self.address: tuple[str, int] = self.sock.getsockname()
        self._stop = threading.Event()
        self.bad: Counter[str] = Counter()
        self._peers: set[tuple[str, int]] = set()
        self._first_packet_wall: float | None = None
        self._send_errors: Counter[str] = Counter()
        self.delays: list[float] = []  # [s] see ServerReport.delays
        self._seen_change: float | None = None
        self._delay_tick = -math.inf

    def stop(self) -> None:
        """Ask :meth:`serve` to return (from another thread or a signal handler)."""
        self._stop.set()

    def serve(self) -> ServerReport:
        """Answer servo packets until stopped; returns what was done."""
        try:
            while not self._stop.is_set():
                if self.duration is not None and self.physics.t >= self.duration - 1e-9:
                    break
                try:
                    data, sender = self.sock.recvfrom(MAX_DATAGRAM)
                except TimeoutError:
                    continue
                except OSError as exc:  # e.g. ICMP port unreachable surfacing on Linux
                    self._count_bad(f"receive error: {exc.strerror or exc}")
                    continue
                self.handle(data, sender)
        finally:
            self.sock.close()
            if self.gate is not None:
                self.gate.close()
            if self.extnav is not None:
                self.extnav.close()
        return self.report()

    def handle(self, data: bytes, sender: tuple[str, int]) -> None:
        """One datagram: reply to a servo packet, count anything else."""
        try:
            packet = parse_servo_packet(data)
        except BadDatagram as exc:
            self._count_bad(exc.reason, sender)
            return
        if self._first_packet_wall is None:
            self._first_packet_wall = time.monotonic()
        if sender not in self._peers:
            self._peers.add(sender)
            log.info("servo packets from %s:%d at %d Hz", sender[0], sender[1], packet.frame_rate)
        if self.gate is not None:
            self.gate.hold(self.physics.t + 1.0 / packet.frame_rate)
        state = self.physics.on_packet(packet)
        if self.extnav is not None:
            self.extnav.poll(self.physics.t, self.physics.x)
        changed = self.physics.pwm_changed_at
        if self.gate is not None and changed is not None and changed != self._seen_change:
            self._seen_change = changed
            self.gate.poll()  # the tick that changed it was reported before ArduPilot read it
            if self.gate.latest > self._delay_tick:  # the first change since that tick
                self._delay_tick = self.gate.latest
                self.delays.append(changed - self.gate.latest)
        try:
            reply = build_reply(state, quaternion=self.quaternion)
        except ValueError as exc:
            self._count_bad(f"state not finite, no reply ({exc})")
            return
        try:
            self.sock.sendto(reply, sender)
        except OSError as exc:
            key = f"send failed: {exc.strerror or exc}"
            if not self._send_errors[key]:
                log.warning("%s (to %s:%d); continuing", key, sender[0], sender[1])
            self._send_errors[key] += 1

    def _count_bad(self, reason: str, sender: tuple[str, int] | None = None) -> None:
        if not self.bad[reason]:
            where = f" from {sender[0]}:{sender[1]}" if sender else ""
            log.warning("ignored a datagram%s: %s (reported once per reason)", where, reason)
        self.bad[reason] += 1

    def report(self) -> ServerReport:
        """The figures so far."""
        wall = (
            0.0 if self._first_packet_wall is None else time.monotonic() - self._first_packet_wall
        )
        c = self.physics.counters
        return ServerReport(
            frames=c.frames,
            resends=c.resends,
            bad_datagrams=dict(self.bad),
            sim_time=self.physics.t,
            wall_time=wall,
            peers=len(self._peers),
            gate=None if self.gate is None else self.gate.counters,
            delays=list(self.delays),
        )
