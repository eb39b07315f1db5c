"""What every MAVLink vehicle's codec shares; a profile adds its state and its actuation.

The codec is the translation between pymavlink messages and the session's typed events and
outputs (:mod:`service.session`). It has no socket and no clock: ``decode`` takes a message and
returns events, ``encode`` takes an output and returns messages.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from protocol.mapping import encode_guidance_status
from protocol.mavlink import dialect
from protocol.signing import rejection_of
from protocol.types import MessageRejected
from service.core.thrusters import ThrusterFrame
from service.reporting import Reports
from service.session import (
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
    VehicleTraits,
)

NO_EVENTS: tuple[Event, ...] = ()
NO_MESSAGES: tuple[Any, ...] = ()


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
    frame : ThrusterFrame, optional
        The boat's thrusters, for profiles that command them (unused by a force profile).
    origin : (float, float), optional
        [deg] latitude, longitude of the reference frame's origin, for profiles whose local
        frame starts elsewhere (unused by ours).
    reports : Reports, optional
        Where the codec counts what it could not encode as asked (the session's `Reports`).

    Subclasses set `traits` and implement `decode_state` (messages that carry the state) and
    `encode_actuate` (a setpoint on the wire).
    """

    traits = VehicleTraits()

    def __init__(
        self,
        mav: Any,
        target: tuple[int, int],
        own: tuple[int, int],
        *,
        frame: ThrusterFrame | None = None,
        origin: tuple[float, float] | None = None,
        reports: Reports | None = None,
    ) -> None:
        self.mav = mav
        self.target = target
        self.own = own
        # Where encoding problems are counted (the session's, so they show in its errors).
        self.reports = reports if reports is not None else Reports(logging.getLogger("guidance"))

    # Decoding -------------------------------------------------------------------------------

    def decode(self, msg: Any) -> Sequence[Event]:
        """The session's events for one received message (often none)."""
        kind = msg.get_type()
        if kind == "PEER_DROPPED":  # not from the peer: counted by the link's peer rule
            return NO_EVENTS
        if kind == "BAD_DATA":
            rejection = rejection_of(msg)
            if rejection is not None:
                kind = f"signing rejected {rejection.kind.value}"
                return (Rejected(kind, rejection.detail, signature=True),)
            return (Rejected("corrupt MAVLink data", str(getattr(msg, "reason", "bad frame"))),)
        if kind.startswith("UNKNOWN_"):  # not in our dialect (e.g. an autopilot's own): counted
            return (Ignored("unknown message id ignored", kind.removeprefix("UNKNOWN_")),)
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.target:
            return self.decode_foreign(msg, kind)
        if kind == "HEARTBEAT":
            armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
            return (VehicleHeartbeat(armed, msg.custom_mode),)
        if kind == "COMMAND_ACK":
            return self._decode_ack(msg)
        if kind == "TIMESYNC":
            return (TimesyncReceived(msg.tc1, msg.ts1),)
        if kind == "STATUSTEXT":
            return (VehicleText(msg.severity, str(msg.text).rstrip("\x00")),)
        try:
            return self.decode_state(msg, kind)
        except MessageRejected as exc:
            return (Rejected(f"rejected {exc.field}", exc.problem),)

    def decode_foreign(self, msg: Any, kind: str) -> Sequence[Event]:
        """A message from another system or component: reported if it claims to be state."""
        return NO_EVENTS

    def decode_state(self, msg: Any, kind: str) -> Sequence[Event]:
        """Events for a message of the target that is none of the common kinds."""
        return NO_EVENTS

    def _decode_ack(self, msg: Any) -> Sequence[Event]:
        target = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        if target[0] not in (0, self.own[0]) or target[1] not in (0, self.own[1]):
            return NO_EVENTS
        return (CommandAck(msg.command, msg.result, result_name(msg.result)),)

    # Encoding -------------------------------------------------------------------------------

    def encode(self, output: Output) -> Sequence[Any]:
        """The messages that carry ``output`` (none for a `Ticked`, which is for the hooks).

        Raises
        ------
        protocol.types.MessageRejected
            For a status that cannot go on the wire (the loop reports it).
        """
        mav = self.mav
        if isinstance(output, Actuate):
            return self.encode_actuate(output)
        if isinstance(output, Ticked):
            return NO_MESSAGES
        if isinstance(output, Heartbeat):
            return (
                mav.heartbeat_encode(
                    dialect.MAV_TYPE_ONBOARD_CONTROLLER,
                    dialect.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    output.system_status,
                ),
            )
        if isinstance(output, Status):
            return (encode_guidance_status(mav, output.status),)
        if isinstance(output, Announce):
            return (mav.statustext_encode(output.severity, output.text.encode("ascii", "replace")),)
        if isinstance(output, Command):
            return (
                mav.command_long_encode(
                    self.target[0], self.target[1], output.command, output.confirmation,
                    *output.params,
                ),
            )  # fmt: skip
        if isinstance(output, TimesyncSend):
            return (mav.timesync_encode(output.tc1, output.ts1),)
        raise TypeError(f"no encoding for {type(output).__name__}")

    def encode_actuate(self, output: Actuate) -> Sequence[Any]:
        """The messages that apply a setpoint."""
        raise NotImplementedError
