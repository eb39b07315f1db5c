"""What the guidance session is told: the service's options and the vehicle profile's traits."""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.constants import MsgId
from service.node import DEFAULT_STATE_TIMEOUT_TICKS
from service.timing import DEFAULT_TIMING_CAPACITY

__all__ = [
    "DEFAULT_HEARTBEAT_TIMEOUT",
    "DEFAULT_STATUS_RATE",
    "ServiceOptions",
    "VehicleTraits",
]

DEFAULT_STATUS_RATE = 2.0  # [Hz] GUIDANCE_STATUS rate, wall clock
# [s] vehicle lost after this long without its HEARTBEAT (also the link's peer timeout)
DEFAULT_HEARTBEAT_TIMEOUT = 3.0
DEFAULT_POSITION_TIMEOUT = 2.0  # [s] an unhealthy position source is coasted through this long


@dataclass(frozen=True, slots=True)
class VehicleTraits:
    """What a kind of vehicle needs from the session (declared by its profile).

    Attributes
    ----------
    name : str
        For reports ("our SITL vehicle", "ArduPilot Rover").
    state_streams : tuple of (MsgId, str)
        Messages (and names) that carry the state, asked for at the control rate in real time.
    streams_in_lockstep : bool
        The vehicle streams the state on its own clock in lockstep too (an autopilot), so the
        streams are asked for then as well; ours sends one state per tick instead.
    mode : int or None
        Custom mode the vehicle must be in before arming (ArduPilot Rover MANUAL is 0); None: any.
    mode_name : str
        Its name, for reports.
    needs_origin : bool
        Its local frame starts where it was at its first GPS fix (an EKF origin): the session
        asks for GPS_GLOBAL_ORIGIN and maps that frame onto the reference's
        (``simulation.origin``) before it passes any state on.
    health_streams : tuple of (MsgId, str, float)
        Messages (names and rates [Hz]) that say whether its position sources are healthy
        (ArduPilot's SYS_STATUS), asked for once configuring.
    """

    name: str = "vehicle"
    state_streams: tuple[tuple[MsgId, str], ...] = ((MsgId.ODOMETRY, "ODOMETRY"),)
    streams_in_lockstep: bool = False
    mode: int | None = None
    mode_name: str = ""
    needs_origin: bool = False
    health_streams: tuple[tuple[MsgId, str, float], ...] = ()


@dataclass(frozen=True, slots=True)
class ServiceOptions:
    """Behaviour of the service.

    Attributes
    ----------
    arm : bool
        Arm the vehicle after its first HEARTBEAT.
    lockstep : bool
        Tick on the vehicle's clock, once per new state a period on, instead of on a timer.
    state_timeout_ticks : int
        Ticks without a new valid state before the session fails safe.
    status_rate : float
        GUIDANCE_STATUS rate [Hz, wall clock]; 0 sends none.
    heartbeat_timeout : float
        Time without the vehicle's HEARTBEAT after which it counts as lost [s].
    position_timeout : float
        Time [s, the vehicle's clock] the vehicle may say its position source is unhealthy (an
        autopilot dead-reckoning through a motion-capture outage) before the session fails
        safe; it resumes once the source is healthy again.
    timing_capacity : int
        Ticks of timing figures kept.
    """

    arm: bool = True
    lockstep: bool = False
    state_timeout_ticks: int = DEFAULT_STATE_TIMEOUT_TICKS
    status_rate: float = DEFAULT_STATUS_RATE
    heartbeat_timeout: float = DEFAULT_HEARTBEAT_TIMEOUT
    position_timeout: float = DEFAULT_POSITION_TIMEOUT
    timing_capacity: int = DEFAULT_TIMING_CAPACITY

    def validate(self) -> None:
        """Raise ValueError naming the first invalid option."""
        if self.state_timeout_ticks < 1:
            raise ValueError(f"state_timeout_ticks must be >= 1, got {self.state_timeout_ticks}")
        if not (math.isfinite(self.status_rate) and self.status_rate >= 0.0):
            raise ValueError(f"status_rate must be finite and >= 0 Hz, got {self.status_rate}")
        if not (math.isfinite(self.heartbeat_timeout) and self.heartbeat_timeout > 0.0):
            raise ValueError(
                f"heartbeat_timeout must be finite and > 0 s, got {self.heartbeat_timeout}"
            )
        if not self.position_timeout > 0.0:
            raise ValueError(f"position_timeout must be > 0 s, got {self.position_timeout}")
