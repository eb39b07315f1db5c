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
import math
import select
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.scenario import Scenario
from plant_sim.truth import SimTruthPublisher
from plant_sim.vehicle import SimulatedVessel
from protocol import mapping
from protocol.mavlink import GUIDANCE_COMPONENT, dialect, open_link, peer_binding
from protocol.peer import DEFAULT_PEER_TIMEOUT, PeerRule, format_address
from protocol.signing import RejectedFrame, enable_signing, rejection_of, signature_counts
from protocol.tlog import TlogWriter
from protocol.types import GeodeticOrigin, MessageRejected
from service.record.timeseries import TimeseriesWriter
from service.telemetry.session import SessionSettings

AUTOPILOT_COMPONENT = dialect.MAV_COMP_ID_AUTOPILOT1
LOCKSTEP_RESEND = 0.05  # [s] wall time before the current state is sent again
HEARTBEAT_PERIOD = 1.0  # [s]
ROUND_TRIP_WINDOW = 2**17  # round trips kept for the figures (about 22 min at 100 Hz)
RECEIVE_SLICE = 0.005  # [s] wall time spent receiving before the loop goes on
MAX_STATE_RATE = 1000.0  # [Hz] fastest ODOMETRY stream a MAV_CMD_SET_MESSAGE_INTERVAL may ask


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
    """The SITL vehicle's MAVLink loop around a :class:`SimulatedVessel`."""

    def __init__(self, scenario: Scenario, settings: ServeSettings) -> None:
        self.scenario = scenario
        self.settings = settings
        self.sysid = settings.sysid
        self.duration = scenario.duration if settings.duration is None else settings.duration
        self.origin = GeodeticOrigin(*scenario.origin)
        self.origin.validate()
        self.writer: TimeseriesWriter | None = None
        self.tlog: TlogWriter | None = None
        if settings.out_dir is not None:
            settings.out_dir.mkdir(parents=True, exist_ok=True)
            self.writer = TimeseriesWriter(settings.out_dir / "timeseries.csv")
            self.tlog = TlogWriter(settings.out_dir / "vehicle.tlog")
        self.truth: SimTruthPublisher | None = None
        if settings.telemetry is not None:
            self.truth = SimTruthPublisher(
                self.sysid,
                settings=settings.telemetry,
                decimation=settings.telemetry_decimation,
                on_problem=self._log,
            ).start()
        sink = self._on_row if (self.writer or self.truth) else None
        self.vessel = SimulatedVessel(scenario, row_sink=sink)
        self.link = open_link(
            settings.connection,
            source_system=self.sysid,
            source_component=AUTOPILOT_COMPONENT,
            peer=PeerRule(self.sysid, settings.guidance_component, settings.peer_timeout),
        )
        self.peer = peer_binding(self.link)  # None on serial and tcp links
        if settings.signing_key is not None:
            enable_signing(self.link, settings.signing_key)
        self._send_errors = 0
        self._reported: set[str] = set()
        # [s] ODOMETRY sent -> setpoint on that state received; the latest ones, bounded
        self.round_trips: deque[float] = deque(maxlen=ROUND_TRIP_WINDOW)
        self._sent_at: dict[int, float] = {}  # state usec -> wall time sent
        self.ticks = 0
        self.loop_wall = 0.0  # [s] wall time from the first setpoint on the current state
        self._first_setpoint_wall: float | None = None
        self._peers: set[int] = set()  # system ids heard from
        self.state_period = 1.0 / scenario.state_rate  # [s] ODOMETRY interval (real time)

    def _on_row(self, row: Sequence[float]) -> None:
        """One control tick's record: to the CSV and, on zenoh, the truth (vessel/N/sim/)."""
        if self.writer is not None:
            self.writer.write_row(row)
        if self.truth is not None:
            self.truth.publish(row[0], row[1:7], row[13:16], tau_applied=row[10:13])

    @staticmethod
    def _log(text: str) -> None:
        print(f"plant_sim: {text}", file=sys.stderr)

    # Link -------------------------------------------------------------------------------

    def _report_once(self, key: str, text: str) -> None:
        if key not in self._reported:
            self._reported.add(key)
            print(f"plant_sim: {text}", file=sys.stderr)

    def send(self, msg: Any) -> None:
        """Send a message; socket errors are counted and reported once, never raised."""
        try:
            self.link.mav.send(msg)
        except OSError as exc:
            self._send_errors += 1
            self._report_once(f"send:{exc.errno}", f"send failed ({exc}); continuing")
            return
        if self.tlog is not None:
            self.tlog.write_message(msg)

    def _receive(self) -> list[Any]:
        """Pending messages, for at most `RECEIVE_SLICE` of wall time (a flood must not stop
        the loop); only frames that passed their CRC are logged (a corrupt one, or one of an id
        outside the dialect, which cannot be checked, would break a reader's .tlog records)."""
        out: list[Any] = []
        deadline = time.monotonic() + RECEIVE_SLICE
        while not out or time.monotonic() < deadline:
            try:
                msg = self.link.recv_msg()
            except OSError as exc:
                self._report_once(f"recv:{exc.errno}", f"receive failed ({exc}); continuing")
                break
            except Exception as exc:  # a parser failure must not stop the vehicle
                self.vessel.counters.messages_rejected += 1
                self._report_once(f"recv:{type(exc).__name__}", f"receive failed ({exc!r})")
                break
            if msg is None:
                break
            if self.tlog is not None and msg.get_msgId() >= 0:  # not BAD_DATA nor UNKNOWN_
                self.tlog.write_message(msg)
            out.append(msg)
        if self.peer is not None and self.peer.events:
            self._on_peer_events()
        return out

    def _on_peer_events(self) -> None:
        """Log each change of peer (and say it in a STATUSTEXT to the new one), and the first
        drop of each kind."""
        assert self.peer is not None
        for event in self.peer.take_events():
            text = event.describe(self.peer.rule)
            if event.kind == "peer":
                self._log(text)
                note = f"MAVLink peer {format_address(event.address)}".encode()
                self.send(self.link.mav.statustext_encode(dialect.MAV_SEVERITY_NOTICE, note))
            else:
                self._log(text)

    def _wait(self, timeout: float) -> None:
        fd = getattr(self.link, "fd", None)
        if fd is None:
            time.sleep(max(0.0, min(timeout, 0.01)))
            return
        try:
            select.select([fd], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            time.sleep(max(0.0, min(timeout, 0.01)))

    # Messages ---------------------------------------------------------------------------

    def send_heartbeat(self) -> None:
        """HEARTBEAT as a surface boat, armed flag from the vessel."""
        base = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | dialect.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.vessel.armed:
            base |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
        state = dialect.MAV_STATE_ACTIVE if self.vessel.armed else dialect.MAV_STATE_STANDBY
        self.send(
            self.link.mav.heartbeat_encode(
                dialect.MAV_TYPE_SURFACE_BOAT, dialect.MAV_AUTOPILOT_GENERIC, base, 0, state
            )
        )

    def send_state(self) -> None:
        """ODOMETRY of the true state."""
        st = self.vessel.state()
        try:
            msg = mapping.encode_odometry(self.link.mav, st)
        except MessageRejected as exc:  # e.g. a diverging loop: keep running, the peer fails safe
            self._report_once(f"state:{exc.field}", f"state not sent ({exc}); continuing")
            return
        self.send(msg)
        self._sent_at[mapping.usec_from_seconds(st.time_s)] = time.perf_counter()
        if len(self._sent_at) > 256:
            for key in sorted(self._sent_at)[:-128]:
                del self._sent_at[key]

    def send_gcs(self) -> None:
        """The messages a ground station needs to show the vessel on its map."""
        st = self.vessel.state()
        mav = self.link.mav
        try:
            position = [
                mapping.encode_attitude(mav, st),
                mapping.encode_local_position_ned(mav, st),
                mapping.encode_global_position_int(mav, st, self.origin),
            ]
        except MessageRejected as exc:
            self._report_once(f"gcs:{exc.field}", f"position not sent ({exc}); continuing")
            position = []
        for msg in position:
            self.send(msg)
        c = self.vessel.counters
        sensors = 0
        self.send(
            mav.sys_status_encode(
                sensors, sensors, sensors, 0, 0, -1, -1, 0,
                min(65535, c.setpoints_rejected + c.messages_rejected),
                min(65535, self.signature_rejections()), 0, 0, 0,
            )
        )  # fmt: skip

    def send_events(self) -> None:
        """Vessel events as STATUSTEXT (and on stderr)."""
        for text in self.vessel.take_events():
            severity = (
                dialect.MAV_SEVERITY_WARNING if "timeout" in text else dialect.MAV_SEVERITY_INFO
            )
            print(f"plant_sim: t={self.vessel.t:.2f} s: {text}", file=sys.stderr)
            self.send(self.link.mav.statustext_encode(severity, text[:50].encode()))

    def handle(self, msg: Any, now: float) -> bool:
        """Handle one received message at simulated time ``now``; True if it was a setpoint
        accepted for the current state (what lockstep waits for)."""
        kind = msg.get_type()
        if kind == "GUIDANCE_FORCE_SETPOINT":
            if msg.get_srcSystem() != self.sysid:
                # Guidance runs on board, as a component of this system (without signing a
                # forger cannot be told apart, but another system is refused outright).
                self.vessel.counters.setpoints_rejected += 1
                self._report_once(
                    "sp:source",
                    f"setpoint rejected: from system {msg.get_srcSystem()}, expected this "
                    f"vehicle's own system {self.sysid}",
                )
                return False
            try:
                sp = mapping.decode_force_setpoint(
                    msg, own_system=self.sysid, own_component=AUTOPILOT_COMPONENT
                )
            except MessageRejected as exc:
                self.vessel.counters.setpoints_rejected += 1
                self._report_once(f"sp:{exc.field}", f"setpoint rejected: {exc}")
                return False
            usec = mapping.usec_from_seconds(sp.state_time_s)
            sent = self._sent_at.pop(usec, None)
            if sent is not None:
                self.round_trips.append(time.perf_counter() - sent)
            current = usec == mapping.usec_from_seconds(self.vessel.t)
            if self.settings.lockstep and not current:
                self.vessel.counters.setpoints_stale_seq += 1
                return False
            accepted = self.vessel.on_setpoint(sp, now)
            if accepted:
                wall = time.perf_counter()
                if self._first_setpoint_wall is None:
                    self._first_setpoint_wall = wall
                self.loop_wall = wall - self._first_setpoint_wall
            return accepted and current
        if kind == "HEARTBEAT" and msg.get_srcSystem() not in self._peers:
            # A new peer: answer at once rather than at the next 1 Hz beat (a udpin link
            # can send only after it has heard from someone).
            self._peers.add(msg.get_srcSystem())
            self.send_heartbeat()
        elif kind == "COMMAND_LONG":
            self._command(msg)
        elif kind == "TIMESYNC":
            self._timesync(msg, now)
        elif kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):  # corrupt, or not our dialect
            self.vessel.counters.messages_rejected += 1
            rejected = rejection_of(msg)
            if rejected is not None:
                self._signature_rejected(rejected)
        return False

    def signature_rejections(self) -> int:
        """Frames rejected by signing since start (0 without a key)."""
        counts = signature_counts(self.link)
        return 0 if counts is None else counts["rejected"]

    def _signature_rejected(self, rejected: RejectedFrame) -> None:
        """Report the first rejection of each kind on stderr and as a STATUSTEXT."""
        key = f"signing:{rejected.kind.name}"
        if key in self._reported:
            return
        self._report_once(
            key, f"signing rejected {rejected.kind.value}: {rejected.detail} (further ones counted)"
        )
        sysid, compid = rejected.source
        text = f"signing rejected {rejected.kind.value} from {sysid}/{compid}"
        self.send(self.link.mav.statustext_encode(dialect.MAV_SEVERITY_WARNING, text.encode()))

    def _command(self, msg: Any) -> None:
        if msg.target_system != self.sysid or msg.target_component not in (
            0,
            AUTOPILOT_COMPONENT,
        ):
            return
        result = dialect.MAV_RESULT_UNSUPPORTED
        if msg.command == dialect.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 in (0.0, 1.0):
                self.vessel.set_armed(msg.param1 == 1.0)
                result = dialect.MAV_RESULT_ACCEPTED
            else:
                result = dialect.MAV_RESULT_DENIED
        elif msg.command == dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_message_interval(msg.param1, msg.param2)
        self.send(
            self.link.mav.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        self.send_heartbeat()

    def _set_message_interval(self, message_id: float, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ODOMETRY, the stream the service asks to pace:
        ``interval_us`` > 0 sets it (at most `MAX_STATE_RATE`), 0 restores the scenario's rate,
        -1 (off) is denied (the vehicle's state is not optional). In lockstep the state goes
        out once per step whatever the interval."""
        if message_id != dialect.MAVLINK_MSG_ID_ODOMETRY:
            return dialect.MAV_RESULT_UNSUPPORTED
        if interval_us == 0.0:
            self.state_period = 1.0 / self.scenario.state_rate
        elif math.isfinite(interval_us) and interval_us >= 1e6 / MAX_STATE_RATE:
            self.state_period = interval_us * 1e-6
        else:
            return dialect.MAV_RESULT_DENIED
        self._log(f"ODOMETRY every {self.state_period * 1e3:g} ms, as the service asked")
        return dialect.MAV_RESULT_ACCEPTED

    def _timesync(self, msg: Any, now: float) -> None:
        """Answer a TIMESYNC request with this vehicle's clock, the one ODOMETRY is stamped
        with (``now`` [s] of simulated time, which is the wall clock since start in real time)."""
        if msg.tc1 != 0:
            return  # an answer, or a request of an autopilot's kind we do not make
        self.send(self.link.mav.timesync_encode(max(1, round(now * 1e9)), msg.ts1))

    # Loops ------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Run until the scenario's duration or ``stop``; outputs are flushed on every exit."""
        try:
            if self.settings.lockstep:
                self._run_lockstep(stop)
            else:
                self._run_realtime(stop)
        finally:
            self.close()

    def figures(self) -> dict[str, Any]:
        """Counters and round-trip percentiles (ODOMETRY sent to the setpoint computed from it
        received) [ms]."""
        rt = np.asarray(self.round_trips) * 1e3
        c = self.vessel.counters
        return {
            "sim_time_s": self.vessel.t,
            "loop_wall_s": self.loop_wall,
            "ticks": self.ticks,
            "round_trip": {
                "count": int(rt.size),
                "p50_ms": float(np.percentile(rt, 50)) if rt.size else None,
                "p99_ms": float(np.percentile(rt, 99)) if rt.size else None,
                "max_ms": float(rt.max()) if rt.size else None,
            },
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
        if self.truth is not None:
            self.truth.close()
        if self.settings.stats_path is not None:
            self.settings.stats_path.write_text(json.dumps(self.figures(), indent=2) + "\n")
        if self.writer is not None:
            self.writer.close()
        if self.tlog is not None:
            self.tlog.close()
        with contextlib.suppress(OSError):
            self.link.close()

    def _run_lockstep(self, stop: threading.Event) -> None:
        period = self.scenario.guidance.period
        last_ticks = round(self.duration / period)
        k = 0
        next_hb = time.monotonic()
        gcs_every = max(1, round(1.0 / (self.scenario.gcs_rate * period)))
        last_sent = -math.inf
        while not stop.is_set():
            wall = time.monotonic()
            if wall >= next_hb:
                self.send_heartbeat()
                next_hb = wall + HEARTBEAT_PERIOD
            if wall - last_sent >= LOCKSTEP_RESEND:
                self.send_state()
                last_sent = wall
            self._wait(min(next_hb, last_sent + LOCKSTEP_RESEND) - time.monotonic())
            advanced = False
            for msg in self._receive():
                if advanced:
                    self.handle(msg, self.vessel.t)  # counts it; time moves once per wait
                    continue
                if self.handle(msg, self.vessel.t):
                    advanced = True
            if not advanced:
                continue
            self.ticks += 1
            if k >= last_ticks:
                self.vessel.finish()
                self.send_events()
                return
            k += 1
            self.vessel.advance(k * period)
            self.send_state()  # first: the controller works while we do the bookkeeping
            last_sent = time.monotonic()
            self.vessel.flush_rows()
            self.send_events()
            if k % gcs_every == 0:
                self.send_gcs()

    def _run_realtime(self, stop: threading.Event) -> None:
        start = time.monotonic()
        gcs_period = 1.0 / self.scenario.gcs_rate
        next_state = next_gcs = next_hb = 0.0
        while not stop.is_set():
            now = time.monotonic() - start
            if now >= self.duration:
                self.vessel.advance(self.duration)
                self.vessel.finish()
                return
            self._wait(min(next_state, next_gcs, next_hb, self.duration) - now)
            for msg in self._receive():
                t_msg = min(time.monotonic() - start, self.duration)
                self.vessel.advance(t_msg)
                self.handle(msg, t_msg)
            now = min(time.monotonic() - start, self.duration)
            self.vessel.advance(now)
            self.vessel.flush_rows()
            if now >= next_state:
                self.send_state()
                self.ticks += 1
                next_state += self.state_period
                if next_state < now:  # fell behind: skip, do not burst
                    next_state = now + self.state_period
            if now >= next_gcs:
                self.send_gcs()
                next_gcs = max(next_gcs + gcs_period, now)
            if now >= next_hb:
                self.send_heartbeat()
                next_hb = max(next_hb + HEARTBEAT_PERIOD, now)
            self.send_events()
