"""Our own SITL vehicle (``python -m plant_sim serve``): state in ODOMETRY, the force as a
GUIDANCE_FORCE_SETPOINT of the project's dialect (:mod:`protocol.dialect`), preceded, when the
service allocates (``guidance.actuators``), by the actuators' commands in a
GUIDANCE_ACTUATOR_SETPOINT of the same seq."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from protocol.constants import MsgId
from protocol.mapping import (
    decode_odometry,
    decode_reading,
    encode_actuator_setpoint,
    encode_force_setpoint,
)
from service.core.actuation import AllocatedCommands
from service.events import Actuate, Event, Ignored, ReadingReceived, StateReceived
from service.options import VehicleTraits
from service.vehicles.codec import NO_EVENTS, Decoder, VehicleCodec

SITL_TRAITS = VehicleTraits(name="SITL vessel", state_streams=((MsgId.ODOMETRY, "ODOMETRY"),))


class SitlVehicleCodec(VehicleCodec):
    """ODOMETRY to `StateReceived` (to `ReadingReceived` with ``readings``); `Actuate` to
    GUIDANCE_FORCE_SETPOINT (a resend reuses the message already packed)."""

    traits = SITL_TRAITS

    _last: tuple[int, tuple[Any, ...]] | None = None  # (seq, messages) of the latest setpoint

    def state_decoders(self) -> dict[str, Decoder]:
        if self.readings:  # the service estimates the state from what the vehicle measures
            return {"ODOMETRY": lambda msg: (ReadingReceived(decode_reading(msg)),)}
        return {"ODOMETRY": lambda msg: (StateReceived(decode_odometry(msg)),)}

    def decode_foreign(self, msg: Any, kind: str) -> Sequence[Event]:
        if kind == "ODOMETRY":  # another vehicle's state, or a forger's: never used
            source = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
            return (Ignored("ODOMETRY from another system ignored", source),)
        return NO_EVENTS

    def encode_actuate(self, output: Actuate) -> Sequence[Any]:
        sp = output.setpoint
        if self._last is not None and self._last[0] == sp.seq:
            return self._last[1]
        system, component = self.target
        to = {"target_system": system, "target_component": component}
        msgs: tuple[Any, ...] = (encode_force_setpoint(self.mav, sp, **to),)
        if isinstance(output.command, AllocatedCommands):  # the commands first: they pair
            commands = output.command.setpoint(sp.time_s, sp.seq)
            msgs = (encode_actuator_setpoint(self.mav, commands, **to), *msgs)
        self._last = (sp.seq, msgs)
        return msgs
