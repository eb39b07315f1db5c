"""What every MAVLink vehicle's codec shares; a profile adds its state and its actuation.

The codec is the translation between pymavlink messages and the session's typed events and
outputs (:mod:`service.events`). It has no socket, no clock and no state machine: ``decode``
takes a message and returns events, ``encode`` takes an output and returns messages; both
dispatch by a table of message type (or output type) to a method. Decisions (when to ask for
what, what a failed check means) are the session's.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

from protocol.constants import ModeFlag
from protocol.mapping import encode_guidance_status
from protocol.mavlink import dialect
from protocol.signing import rejection_of
from protocol.types import MessageRejected
from service.core.actuation import Actuation, AllocatedActuation, ForceActuation
from service.core.allocation import Allocator
from service.events import (
    Actuate,
    Announce,
    Command,
    CommandAck,
    Event,
    Heartbeat,
    Ignored,
    Output,
    Rejected,
    Status,
    Ticked,
    TimesyncReceived,
    TimesyncSend,
    VehicleHeartbeat,
    VehicleText,
)
from service.options import VehicleTraits
from service.reporting import Reports

NO_EVENTS: tuple[Event, ...] = ()
NO_MESSAGES: tuple[Any, ...] = ()

Decoder = Callable[[Any], Sequence[Event]]


def result_name(result: int) -> str:
    """The MAV_RESULT name of ``result`` (its number if unknown)."""
    entry = dialect.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


class VehicleCodec:
    """The common part of a vehicle profile's codec.

    Parameters
    ----------
    mav : pymavlink MAVLink object
        The link's encoder (``link.mav``), with our ids and, if set, its signing.
    target : (int, int)
        The vehicle's system and component ids.
    own : (int, int)
        Our system and component ids (a COMMAND_ACK for someone else is not ours).
    reports : Reports, optional
        Where the codec counts what it could not decode (the session's `Reports`).
    readings : bool, optional
        The service estimates the state: the vehicle's state messages are sensor readings.

    Subclasses set `traits`, add their state messages to `state_decoders` and implement
    `encode_actuate`; `actuation` builds the profile's model of what the vehicle applies.
    """

    traits = VehicleTraits()

    @classmethod
    def actuation(cls, config: Any) -> Actuation:
        """What this kind of vehicle applies of a force (from the guidance configuration):
        the force, or what the allocation's commands make of it (``guidance.actuators``)."""
        actuators = getattr(config, "actuators", None)
        if actuators is not None:
            return AllocatedActuation(Allocator(actuators, config.period))
        return ForceActuation()

    def __init__(
        self,
        mav: Any,
        target: tuple[int, int],
        own: tuple[int, int],
        *,
        reports: Reports | None = None,
        readings: bool = False,
    ) -> None:
        self.mav = mav
        self.readings = readings
        self.target = target
        self.own = own
        self.reports = reports if reports is not None else Reports(logging.getLogger("guidance"))
        self._common: dict[str, Decoder] = {
            "HEARTBEAT": self._decode_heartbeat,
            "COMMAND_ACK": self._decode_ack,
            "TIMESYNC": self._decode_timesync,
            "STATUSTEXT": self._decode_text,
        }
        self._decoders = {**self._common, **self.state_decoders()}
        self._encoders: dict[type, Callable[[Any], Sequence[Any]]] = {
            Actuate: self.encode_actuate,
            Ticked: lambda _: NO_MESSAGES,
            Heartbeat: self._encode_heartbeat,
            Status: lambda out: (encode_guidance_status(self.mav, out.status),),
            Announce: lambda out: (
                self.mav.statustext_encode(out.severity, out.text.encode("ascii", "replace")),
            ),
            Command: self._encode_command,
            TimesyncSend: lambda out: (self.mav.timesync_encode(out.tc1, out.ts1),),
        }

    def state_decoders(self) -> dict[str, Decoder]:
        """The profile's decoders of the target's state messages, by message type."""
        return {}

    # Decoding -------------------------------------------------------------------------------

    def decode(self, msg: Any) -> Sequence[Event]:
        """The session's events for one received message (often none)."""
        kind = msg.get_type()
        if kind == "PEER_DROPPED":  # not from the peer: counted by the link's peer rule
            return NO_EVENTS
        if kind == "BAD_DATA":
            return (self._rejection(msg),)
        if kind.startswith("UNKNOWN_"):  # not in our dialect (e.g. an autopilot's own): counted
            return (Ignored("unknown message id ignored", kind.removeprefix("UNKNOWN_")),)
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.target:
            return self.decode_foreign(msg, kind)
        decoder = self._decoders.get(kind)
        if decoder is None:
            return NO_EVENTS
        try:
            return decoder(msg)
        except MessageRejected as exc:
            return (Rejected(f"rejected {exc.field}", exc.problem),)

    def decode_foreign(self, msg: Any, kind: str) -> Sequence[Event]:
        """A message from another system or component: reported if it claims to be state."""
        return NO_EVENTS

    def _rejection(self, msg: Any) -> Rejected:
        rejection = rejection_of(msg)
        if rejection is not None:
            kind = f"signing rejected {rejection.kind.value}"
            return Rejected(kind, rejection.detail, signature=True)
        return Rejected("corrupt MAVLink data", str(getattr(msg, "reason", "bad frame")))

    def _decode_heartbeat(self, msg: Any) -> Sequence[Event]:
        armed = bool(msg.base_mode & ModeFlag.SAFETY_ARMED)
        return (VehicleHeartbeat(armed, msg.custom_mode),)

    def _decode_ack(self, msg: Any) -> Sequence[Event]:
        target = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        if target[0] not in (0, self.own[0]) or target[1] not in (0, self.own[1]):
            return NO_EVENTS
        return (CommandAck(msg.command, msg.result, result_name(msg.result)),)

    def _decode_timesync(self, msg: Any) -> Sequence[Event]:
        return (TimesyncReceived(msg.tc1, msg.ts1),)

    def _decode_text(self, msg: Any) -> Sequence[Event]:
        return (VehicleText(msg.severity, str(msg.text).rstrip("\x00")),)

    # Encoding -------------------------------------------------------------------------------

    def encode(self, output: Output) -> Sequence[Any]:
        """The messages that carry ``output`` (none for a `Ticked`, which is for the hooks).

        Raises
        ------
        protocol.types.MessageRejected
            For an output that cannot go on the wire (the loop reports it).
        """
        return self._encoders[type(output)](output)

    def _encode_heartbeat(self, output: Heartbeat) -> Sequence[Any]:
        return (
            self.mav.heartbeat_encode(
                dialect.MAV_TYPE_ONBOARD_CONTROLLER,
                dialect.MAV_AUTOPILOT_INVALID,
                0,
                0,
                output.system_status,
            ),
        )

    def _encode_command(self, output: Command) -> Sequence[Any]:
        system, component = self.target
        return (
            self.mav.command_long_encode(
                system, component, output.command, output.confirmation, *output.params
            ),
        )

    def encode_actuate(self, output: Actuate) -> Sequence[Any]:
        """The messages that apply a setpoint."""
        raise NotImplementedError
