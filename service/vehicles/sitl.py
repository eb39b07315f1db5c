"""Our own SITL vehicle (``python -m plant_sim serve``): state in ODOMETRY, the force as a
GUIDANCE_FORCE_SETPOINT of the project's dialect (:mod:`protocol.dialect`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from protocol.mapping import decode_odometry, encode_force_setpoint
from protocol.mavlink import dialect
from protocol.types import ForceSetpoint, MessageRejected
from service.session import Actuate, Event, Ignored, StateReceived, VehicleTraits
from service.vehicles.codec import NO_EVENTS, VehicleCodec

SITL_TRAITS = VehicleTraits(
    name="SITL vessel",
    state_streams=((dialect.MAVLINK_MSG_ID_ODOMETRY, "ODOMETRY"),),
)

UNSENDABLE = "setpoint not sendable, sent failsafe instead"  # the report's kind


class SitlVehicleCodec(VehicleCodec):
    """ODOMETRY to `StateReceived`; `Actuate` to GUIDANCE_FORCE_SETPOINT (a resend reuses the
    message already packed)."""

    traits = SITL_TRAITS

    _last: tuple[int, Any] | None = None  # (seq, message) of the latest setpoint; set on use

    def decode_state(self, msg: Any, kind: str) -> Sequence[Event]:
        if kind == "ODOMETRY":
            return (StateReceived(decode_odometry(msg)),)
        return NO_EVENTS

    def decode_foreign(self, msg: Any, kind: str) -> Sequence[Event]:
        if kind == "ODOMETRY":  # another vehicle's state, or a forger's: never used
            source = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
            return (Ignored("ODOMETRY from another system ignored", source),)
        return NO_EVENTS

    def encode_actuate(self, output: Actuate) -> Sequence[Any]:
        sp = output.setpoint
        assert isinstance(sp, ForceSetpoint)
        if self._last is not None and self._last[0] == sp.seq:
            return (self._last[1],)
        target_system, target_component = self.target
        try:
            msg = encode_force_setpoint(
                self.mav, sp, target_system=target_system, target_component=target_component
            )
        except MessageRejected as exc:
            # A non-finite or absurd force: command zero instead, with the same seq.
            self.reports.add(UNSENDABLE, exc)
            safe = ForceSetpoint.zero_failsafe(sp.time_s, sp.state_time_s, sp.seq)
            msg = encode_force_setpoint(
                self.mav, safe, target_system=target_system, target_component=target_component
            )
        self._last = (sp.seq, msg)
        return (msg,)
