"""The SITL vehicle on a MAVLink link: it looks like an autopilot to the guidance service and to
any ground station.

It sends HEARTBEAT (MAV_TYPE_SURFACE_BOAT) at 1 Hz, ODOMETRY at the scenario's state rate, and
ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT and SYS_STATUS at the ground-station rate. It
arms and disarms on COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (answering COMMAND_ACK) and applies
GUIDANCE_FORCE_SETPOINTs addressed to it (see :mod:`plant_sim.vehicle` for the rules).

Two clocks:

* real time (default): simulated time is the monotonic clock since start; the plant is
  integrated up to the arrival of each setpoint, so a setpoint acts from the moment it arrives;
* lockstep: simulated time advances one control period per setpoint computed from the current
  state (``state_time_usec`` equal to the current time), so a run goes as fast as the loop turns
  and is deterministic. The current ODOMETRY is re-sent every 50 ms of wall time while no such
  setpoint arrives, so a lost packet costs a little time, not the run.

It answers TIMESYNC requests with its own clock, the one ODOMETRY's ``time_usec`` is stamped with
(simulated time: the wall clock since start in real time), so the service can tell how old a
state is and when its setpoint will act; and it honours MAV_CMD_SET_MESSAGE_INTERVAL for ODOMETRY
(the service asks for one state per control tick).

Its link follows one peer (`protocol.peer`): the address whose HEARTBEAT comes from this
vehicle's system and the guidance component (``ServeSettings.guidance_component``).

With a signing key (``ServeSettings.signing_key``) everything sent is signed and only frames
signed with the key are accepted (:mod:`protocol.signing`): anything else is dropped before it
is handled, counted (``--stats`` ``signing``, SYS_STATUS ``errors_comm`` and ``errors_count1``)
and reported once per kind on stderr and as a STATUSTEXT.
"""

from __future__ import annotations

import contextlib
import json
import logging
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim import session as vs
from plant_sim.codec import AUTOPILOT_COMPONENT, SitlVehicleLink
from plant_sim.recorder import VehicleRecord
from plant_sim.scenario import Scenario
from plant_sim.session import LOCKSTEP_RESEND, VehicleSession
from plant_sim.vehicle import SimulatedVessel, record_columns
from protocol.mavlink import GUIDANCE_COMPONENT, dialect, open_link, peer_binding
from protocol.peer import DEFAULT_PEER_TIMEOUT, PeerRule, format_address
from protocol.signing import enable_signing, signature_counts
from protocol.types import GeodeticOrigin
from service.reporting import milestone
from service.telemetry.session import SessionSettings
from service.timing import percentiles_ms

__all__ = ["AUTOPILOT_COMPONENT", "LOCKSTEP_RESEND", "ServeSettings", "VehicleServer"]

RECEIVE_SLICE = 0.005  # [s] wall time spent receiving before the loop goes on
MAX_WAIT = 0.05  # [s] longest single wait, so a stop request is seen promptly
NO_FD_POLL = 0.01  # [s] polling interval on a link without a file descriptor

log = logging.getLogger("plant_sim")


@dataclass(frozen=True)
class ServeSettings:
    """How the vehicle runs."""

    connection: str
    sysid: int = 1
    lockstep: bool = False
    out_dir: Path | None = None
    duration: float | None = None  # [s] simulated; None = the scenario's
    stats_path: Path | None = None  # JSON figures written on stop
    telemetry: SessionSettings | None = None  # zenoh session for the truth; None: off
    telemetry_decimation: int = 1  # publish every N-th tick
    signing_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 key; None: off
    # The peer rule (`protocol.peer`): a listening link follows the address whose HEARTBEAT
    # comes from this vehicle's system and this component, the guidance service's.
    guidance_component: int = GUIDANCE_COMPONENT
    peer_timeout: float = DEFAULT_PEER_TIMEOUT  # [s] silence before another may take over


class VehicleServer:
    """The SITL vehicle's MAVLink loop: a :class:`~plant_sim.session.VehicleSession` on a link.

    The loop waits on the link until the session's next wake-up, decodes what arrived into the
    session's events, and sends (and logs to ``vehicle.tlog``) what the session returns.
    """

    def __init__(self, scenario: Scenario, settings: ServeSettings) -> None:
        self.scenario = scenario
        self.settings = settings
        self.sysid = settings.sysid
        self.duration = scenario.duration if settings.duration is None else settings.duration
        self.origin = GeodeticOrigin(*scenario.origin)
        self.origin.validate()
        self.record = VehicleRecord(
            settings.out_dir, settings.telemetry, self.sysid, settings.telemetry_decimation,
            record_columns(scenario),
        )  # fmt: skip
        self.tlog = self.record.tlog
        self.vessel = SimulatedVessel(scenario, row_sink=self.record.row_sink)
        self.session = VehicleSession(
            scenario, self.vessel, lockstep=settings.lockstep, duration=self.duration
        )
        self.link = open_link(
            settings.connection,
            source_system=self.sysid,
            source_component=AUTOPILOT_COMPONENT,
            peer=PeerRule(self.sysid, settings.guidance_component, settings.peer_timeout),
        )
        self.peer = peer_binding(self.link)  # None on serial and tcp links
        if settings.signing_key is not None:
            enable_signing(self.link, settings.signing_key)
        self.codec = SitlVehicleLink(self.link.mav, self.sysid, self.origin, self.session.reports)
        self.codec.signature_rejections = self.signature_rejections
        self._send_errors = 0

    @property
    def round_trips(self) -> Any:
        """Round trips measured [s]: state sent to the setpoint computed from it received."""
        return self.session.round_trips

    @property
    def ticks(self) -> int:
        """States sent on the schedule (real time) or steps taken (lockstep)."""
        return self.session.ticks

    # Link -------------------------------------------------------------------------------

    def send(self, msg: Any) -> None:
        """Send a message; socket errors are counted and reported once, never raised."""
        try:
            self.link.mav.send(msg)
        except OSError as exc:
            self._send_errors += 1
            self.session.reports.add(f"send failed ({exc.errno})", exc)
            return
        if self.tlog is not None:
            self.tlog.write_message(msg)

    def _receive(self, handle: Callable[[Any], None]) -> int:
        """Handle pending messages, for at most `RECEIVE_SLICE` of wall time (a flood must not
        stop the loop); only frames that passed their CRC are logged (a corrupt one, or one of
        an id outside the dialect, which cannot be checked, would break a reader's records)."""
        n = 0
        deadline = time.monotonic() + RECEIVE_SLICE
        while n == 0 or time.monotonic() < deadline:
            try:
                msg = self.link.recv_msg()
            except OSError as exc:
                self.session.reports.add(f"receive failed ({exc.errno})", exc)
                break
            except Exception as exc:  # a parser failure must not stop the vehicle
                self.vessel.counters.messages_rejected += 1
                self.session.reports.add(f"receive failed ({type(exc).__name__})", repr(exc))
                break
            if msg is None:
                break
            n += 1
            if self.tlog is not None and msg.get_msgId() >= 0:  # not BAD_DATA nor UNKNOWN_
                self.tlog.write_message(msg)
            handle(msg)
        if self.peer is not None and self.peer.events:
            self._on_peer_events()
        return n

    def _on_peer_events(self) -> None:
        """Log each change of peer (and say it in a STATUSTEXT to the new one), and the first
        drop of each kind."""
        assert self.peer is not None
        for event in self.peer.take_events():
            peer = event.kind == "peer"
            extra = milestone("peer", address=format_address(event.address)) if peer else None
            log.info("%s", event.describe(self.peer.rule), extra=extra)
            if peer:
                note = f"MAVLink peer {format_address(event.address)}".encode()
                self.send(self.link.mav.statustext_encode(dialect.MAV_SEVERITY_NOTICE, note))

    def _wait(self, timeout: float) -> None:
        fd = getattr(self.link, "fd", None)
        if fd is None:
            time.sleep(max(0.0, min(timeout, NO_FD_POLL)))
            return
        try:
            select.select([fd], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            time.sleep(max(0.0, min(timeout, NO_FD_POLL)))

    # Decoding and encoding ------------------------------------------------------------------

    def handle(self, msg: Any, now: float) -> bool:
        """Decode one message and hand it to the session at wall ``now``; True if it made the
        lockstep vehicle step (a setpoint accepted for the current state)."""
        event = self.codec.decode(msg)
        if event is None:
            return False
        before = self.session.ticks
        self.session.receive(event, now)
        return self.session.ticks != before

    def signature_rejections(self) -> int:
        """Frames rejected by signing since start (0 without a key)."""
        counts = signature_counts(self.link)
        return 0 if counts is None else counts["rejected"]

    # Loop -------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Run until the scenario's duration or ``stop``; outputs are flushed on every exit."""
        session = self.session
        session.start(time.monotonic())

        def handle(msg: Any) -> None:
            event = self.codec.decode(msg)
            if event is not None:
                session.receive(event, time.monotonic())
                self._send_all(session.take_outputs())  # a lockstep state at once

        try:
            while not stop.is_set() and not session.done:
                self._send_all(session.poll(time.monotonic()))
                if session.done:
                    break
                self._wait(min(session.next_wakeup() - time.monotonic(), MAX_WAIT))
                self._receive(handle)
            self._send_all(session.poll(time.monotonic()))  # the last events
        finally:
            self.close()

    def _send_all(self, outputs: list[vs.Output]) -> None:
        for out in outputs:
            for msg in self.codec.encode(out):
                self.send(msg)

    def figures(self) -> dict[str, Any]:
        """Counters and round-trip percentiles (ODOMETRY sent to the setpoint computed from it
        received) [ms]."""
        rt = np.asarray(self.session.round_trips)
        c = self.vessel.counters
        return {
            "sim_time_s": self.vessel.t,
            "loop_wall_s": self.session.loop_wall,
            "ticks": self.session.ticks,
            "round_trip": {"count": int(rt.size), **percentiles_ms(rt)},
            "setpoints_accepted": c.setpoints_accepted,
            "setpoints_stale": c.setpoints_stale_seq,
            "setpoints_rejected": c.setpoints_rejected,
            "messages_rejected": c.messages_rejected,
            "timeouts": c.timeouts,
            "send_errors": self._send_errors,
            "signing": signature_counts(self.link),
            "peer": None if self.peer is None else self.peer.figures(),
        }

    def close(self) -> None:
        """Flush and close outputs and the link; write the figures if asked."""
        self.vessel.flush_rows()
        self.record.close_truth()
        if self.settings.stats_path is not None:
            self.settings.stats_path.write_text(json.dumps(self.figures(), indent=2) + "\n")
        self.record.close()
        with contextlib.suppress(OSError):
            self.link.close()
