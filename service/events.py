"""What crosses between the guidance session and its codec: typed events in, outputs out.

A vehicle profile's codec (:mod:`service.vehicles`) turns each received message into events
and each output into messages; the session (:mod:`service.session`) sees nothing else of the
link. All are frozen dataclasses, built by keyword.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.constants import MavCmd
from protocol.types import ForceSetpoint, GuidanceStatus, SensorReading, VesselState
from service.core.actuation import AllocatedCommands
from service.core.thrusters import RcOverride
from service.node import TickOutput
from service.timing import TickTiming

__all__ = [
    "Actuate",
    "Announce",
    "Command",
    "CommandAck",
    "Event",
    "Heartbeat",
    "Ignored",
    "OriginReceived",
    "Output",
    "PeerReport",
    "PositionHealth",
    "ReadingReceived",
    "Rejected",
    "StateReceived",
    "Status",
    "Ticked",
    "TimesyncReceived",
    "TimesyncSend",
    "VehicleHeartbeat",
    "VehicleText",
]

# Events in ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleHeartbeat:
    """The target vehicle's HEARTBEAT: armed flag and custom mode."""

    armed: bool
    custom_mode: int = 0


@dataclass(frozen=True, slots=True)
class StateReceived:
    """A decoded, validated state of the target vehicle, in its own local frame."""

    state: VesselState


@dataclass(frozen=True, slots=True)
class ReadingReceived:
    """A decoded, validated sensor reading of the target vehicle (a service with an estimator
    takes its ODOMETRY as readings): what was measured, or only the vehicle's time."""

    reading: SensorReading


@dataclass(frozen=True, slots=True)
class PositionHealth:
    """The vehicle says whether its position sources are healthy (ArduPilot's SYS_STATUS:
    enabled but unhealthy GPS or vision position); ``unhealthy`` names those that are not."""

    unhealthy: str  # "" when all are


@dataclass(frozen=True, slots=True)
class OriginReceived:
    """The vehicle's local frame origin (GPS_GLOBAL_ORIGIN) [deg]."""

    latitude: float
    longitude: float


@dataclass(frozen=True, slots=True)
class CommandAck:
    """A COMMAND_ACK addressed to us (``result_name`` for reports)."""

    command: int
    result: int
    result_name: str = ""


@dataclass(frozen=True, slots=True)
class TimesyncReceived:
    """A TIMESYNC from the vehicle: an answer to ours (``tc1 != 0``) or its own request."""

    tc1: int
    ts1: int


@dataclass(frozen=True, slots=True)
class Rejected:
    """A message that failed decoding, validation or signing: counted as rejected."""

    kind: str
    detail: str
    signature: bool = False


@dataclass(frozen=True, slots=True)
class Ignored:
    """A message not for us (another system's state, an id outside the dialect): reported."""

    kind: str
    detail: str


@dataclass(frozen=True, slots=True)
class VehicleText:
    """A STATUSTEXT from the vehicle (an autopilot's pre-arm failure, a refusal's reason)."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class PeerReport:
    """What the link's peer rule did (`protocol.peer`): a change of peer is announced."""

    text: str
    changed: bool


Event = (
    VehicleHeartbeat
    | StateReceived
    | ReadingReceived
    | OriginReceived
    | PositionHealth
    | CommandAck
    | TimesyncReceived
    | Rejected
    | Ignored
    | VehicleText
    | PeerReport
)

# Outputs -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Actuate:
    """Send a setpoint: its force is the one the vehicle will apply (`service.core.actuation`);
    ``command`` is the profile's own command for it (RC inputs), None to send the force.

    ``resend``: the same one again, for a repeated state; ``failsafe_stop``: the last one, on
    stop.
    """

    setpoint: ForceSetpoint
    command: RcOverride | AllocatedCommands | None = None
    resend: bool = False
    failsafe_stop: bool = False


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Our HEARTBEAT with this MAV_STATE."""

    system_status: int


@dataclass(frozen=True, slots=True)
class Status:
    """A GUIDANCE_STATUS to send (and hand to the status hooks)."""

    status: GuidanceStatus


@dataclass(frozen=True, slots=True)
class Announce:
    """A STATUSTEXT to the vehicle (already logged)."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class Command:
    """A COMMAND_LONG to the vehicle."""

    command: MavCmd
    params: tuple[float, float, float, float, float, float, float]
    confirmation: int = 0
    what: str = "command"


@dataclass(frozen=True, slots=True)
class TimesyncSend:
    """A TIMESYNC: our request (``tc1 == 0``) or our answer to the vehicle's."""

    tc1: int
    ts1: int


@dataclass(frozen=True, slots=True)
class Ticked:
    """A tick produced ``out`` at node time ``now`` (for the tick hooks: telemetry)."""

    out: TickOutput
    now: float
    timing: TickTiming


Output = Actuate | Heartbeat | Status | Announce | Command | TimesyncSend | Ticked
