"""The SITL vehicle's MAVLink codec: received messages to the session's events, its outputs to
messages (:mod:`plant_sim.session`). No socket, no clock."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from plant_sim import session as vs
from protocol import mapping
from protocol.mavlink import dialect
from protocol.signing import rejection_of
from protocol.types import GeodeticOrigin, MessageRejected
from service.reporting import Reports

AUTOPILOT_COMPONENT = dialect.MAV_COMP_ID_AUTOPILOT1


class SitlVehicleLink:
    """Decodes for and encodes from a :class:`~plant_sim.session.VehicleSession`.

    Parameters
    ----------
    mav : dialect.MAVLink
        The link's encoder, with this vehicle's ids (and signing, if set).
    sysid : int
        This vehicle's system id: setpoints come from a component of it.
    origin : GeodeticOrigin
        Where local (0, 0) is, for GLOBAL_POSITION_INT.
    reports : Reports
        Where encoding problems are counted.
    """

    def __init__(self, mav: Any, sysid: int, origin: GeodeticOrigin, reports: Reports) -> None:
        self.mav = mav
        self.sysid = sysid
        self.origin = origin
        self.reports = reports
        # Frames rejected by signing so far (for SYS_STATUS); set by the loop that owns the link.
        self.signature_rejections: Callable[[], int] = lambda: 0
        self._decoders: dict[str, Callable[[Any], vs.Event | None]] = {
            "GUIDANCE_FORCE_SETPOINT": self._setpoint,
            "GUIDANCE_ACTUATOR_SETPOINT": self._setpoint,
            "HEARTBEAT": lambda msg: vs.PeerHeartbeat(msg.get_srcSystem()),
            "COMMAND_LONG": self._command,
            "TIMESYNC": lambda msg: vs.TimesyncRequest(msg.ts1) if msg.tc1 == 0 else None,
        }
        self._encoders: dict[type, Callable[[Any], Sequence[Any]]] = {
            vs.SendState: lambda out: (mapping.encode_odometry(self.mav, out.state),),
            vs.SendReading: lambda out: (
                mapping.encode_reading(self.mav, out.reading, estimator_type=out.source),
            ),
            vs.SendGcs: self._gcs,
            vs.SendHeartbeat: self._heartbeat,
            vs.SendAck: lambda out: (
                self.mav.command_ack_encode(out.command, out.result, 0, 0, *out.reply_to),
            ),
            vs.SendTimesync: lambda out: (self.mav.timesync_encode(out.tc1, out.ts1),),
            vs.SendText: lambda out: (
                self.mav.statustext_encode(out.severity, out.text.encode("ascii", "replace")),
            ),
        }

    def decode(self, msg: Any) -> vs.Event | None:
        """The session's event for one received message (None: nothing for it)."""
        kind = msg.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):  # corrupt, or not our dialect
            return self._rejected(msg, kind)
        decoder = self._decoders.get(kind)
        return None if decoder is None else decoder(msg)

    def _setpoint(self, msg: Any) -> vs.Event:
        if msg.get_srcSystem() != self.sysid:
            # Guidance runs on board, as a component of this system (without signing a forger
            # cannot be told apart, but another system is refused outright).
            return vs.Rejected(
                "setpoint rejected: source",
                f"from system {msg.get_srcSystem()}, expected this vehicle's own system "
                f"{self.sysid}",
                setpoint=True,
            )
        own = {"own_system": self.sysid, "own_component": AUTOPILOT_COMPONENT}
        try:
            if msg.get_type() == "GUIDANCE_ACTUATOR_SETPOINT":
                return vs.ActuatorsReceived(mapping.decode_actuator_setpoint(msg, **own))
            return vs.SetpointReceived(mapping.decode_force_setpoint(msg, **own))
        except MessageRejected as exc:
            return vs.Rejected(f"setpoint rejected: {exc.field}", str(exc), setpoint=True)

    def _command(self, msg: Any) -> vs.Event | None:
        if msg.target_system != self.sysid or msg.target_component not in (0, AUTOPILOT_COMPONENT):
            return None
        reply_to = (msg.get_srcSystem(), msg.get_srcComponent())
        return vs.CommandReceived(msg.command, msg.param1, msg.param2, reply_to)

    def _rejected(self, msg: Any, kind: str) -> vs.Event:
        rejected = rejection_of(msg)
        if rejected is None:
            return vs.Rejected("message rejected", kind)
        sysid, compid = rejected.source
        return vs.Rejected(
            f"signing rejected {rejected.kind.value}",
            rejected.detail,
            announce=f"signing rejected {rejected.kind.value} from {sysid}/{compid}",
        )

    def encode(self, out: vs.Output) -> Sequence[Any]:
        """The messages for one of the session's outputs."""
        try:
            return self._encoders[type(out)](out)
        except MessageRejected as exc:  # e.g. a diverging loop: keep running, the peer fails safe
            self.reports.add(f"state not sent ({exc.field})", exc)
            return ()

    def _heartbeat(self, out: vs.SendHeartbeat) -> Sequence[Any]:
        base = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | dialect.MAV_MODE_FLAG_GUIDED_ENABLED
        if out.armed:
            base |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
        status = dialect.MAV_STATE_ACTIVE if out.armed else dialect.MAV_STATE_STANDBY
        return (
            self.mav.heartbeat_encode(
                dialect.MAV_TYPE_SURFACE_BOAT, dialect.MAV_AUTOPILOT_GENERIC, base, 0, status
            ),
        )

    def _gcs(self, out: vs.SendGcs) -> Sequence[Any]:
        mav, st = self.mav, out.state
        sensors = 0
        return (
            mapping.encode_attitude(mav, st),
            mapping.encode_local_position_ned(mav, st),
            mapping.encode_global_position_int(mav, st, self.origin),
            mav.sys_status_encode(
                sensors, sensors, sensors, 0, 0, -1, -1, 0,
                min(65535, out.rejected), min(65535, self.signature_rejections()), 0, 0, 0,
            ),
        )  # fmt: skip
