"""What the guidance session knows of its vehicle, and how it judges what the vehicle sends.

:class:`VehicleView` keeps the vehicle's arming and liveness (its HEARTBEAT), its latest state
in the reference's frame (shifted by the EKF origin's offset for a profile that needs one), and
for each tick whether that state is fresh. :class:`RestartDetector` tells a restarted vehicle
(its clock went back) from stragglers, replays and forgeries. Both are sans IO: times are the
service's monotonic clock [s].
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, replace

from protocol.types import VesselState
from service.core.geodesy import ne_offset

__all__ = [
    "VEHICLE_RESTART_CONFIRM",
    "VEHICLE_RESTART_STATES",
    "Arrival",
    "RestartDetector",
    "VehicleView",
]

# The vehicle's clock went back (it restarted, or the latest state was a forgery from the
# future) once this many states in a row are older than the latest and keep to one clock ...
VEHICLE_RESTART_STATES = 5  # [-]
VEHICLE_RESTART_CONFIRM = 0.15  # [s] wall ... for this long at least (a burst is a forgery)


@dataclass(slots=True)
class RestartDetector:
    """Tells a restarted vehicle from a straggler, a replay or a forged state from the future.

    One old state is dropped. A restarted vehicle sends nothing but states on its new clock,
    which never goes back, and so does one whose latest state came from a forger (which would
    otherwise stall lockstep): `VEHICLE_RESTART_STATES` states in a row older than the latest,
    each newer than the one before, over `VEHICLE_RESTART_CONFIRM` of wall time at least.
    """

    count: int = 0  # states in a row on the older clock
    last: float = -math.inf  # the latest of them, vehicle clock [s]
    since: float = math.nan  # when the first of them came, wall [s]

    def observe(self, time_s: float, latest: float | None, now: float) -> bool:
        """A state at vehicle time ``time_s`` arrived at ``now``; True once it is a restart."""
        if latest is None or time_s >= latest:
            self.reset()
            return False
        if self.count == 0 or time_s < self.last:
            self.count, self.since = 0, now
        self.count += 1
        self.last = time_s
        return self.count >= VEHICLE_RESTART_STATES and now - self.since >= VEHICLE_RESTART_CONFIRM

    def reset(self) -> None:
        """Back to no streak."""
        self.count, self.last, self.since = 0, -math.inf, math.nan


class Arrival(enum.Enum):
    """What a state that arrived is to the session."""

    NEW = "newer than the latest"
    REPEATED = "the latest again (a lockstep vehicle waiting for its answer)"
    REJECTED = "older than the latest, or a duplicate in real time"


class VehicleView:
    """The vehicle as the session sees it (module notes).

    Parameters
    ----------
    origin : (float, float) or None
        [deg] the reference's geodetic origin, for a profile whose frame starts at an EKF
        origin; None: the vehicle's frame is the reference's.
    needs_origin : bool
        The profile's frame starts at an EKF origin: no state is passed on before it is known.
    """

    def __init__(self, *, origin: tuple[float, float] | None, needs_origin: bool) -> None:
        self.origin = origin if needs_origin else None
        # [m] north, east of the vehicle's frame origin from the reference's; None: not known
        self.offset: tuple[float, float] | None = None if self.origin else (0.0, 0.0)
        self.armed = False
        self.heard_at = -math.inf  # [s, wall] its latest HEARTBEAT
        self.state: VesselState | None = None  # the latest accepted state
        self.received = math.nan  # [s, wall] when it came
        self.used_time = -math.inf  # [s, vehicle] the latest state a tracking tick used
        self.without_state = 0  # ticks in a row without a fresh state
        self.restart = RestartDetector()
        self.restarted_from = (math.nan, math.nan)  # [s] its clock before and after
        self.unhealthy = ""  # its position sources it says are unhealthy ("" none)
        self.unhealthy_since = math.nan  # [s, vehicle] its latest state's time when they became

    def heard(self, armed: bool, now: float) -> bool:
        """Its HEARTBEAT at ``now``; True if its arming changed."""
        changed = armed != self.armed
        self.armed, self.heard_at = armed, now
        return changed

    def silent(self, now: float, timeout: float) -> bool:
        """Whether its HEARTBEAT is ``timeout`` [s] old at ``now``: the very sum the session
        wakes at (``heard_at + timeout``), so that a wake-up at it always finds it lost."""
        return now >= self.heard_at + timeout

    def set_origin(self, latitude: float, longitude: float, log: logging.Logger) -> None:
        """Its frame origin [deg] (GPS_GLOBAL_ORIGIN): the offset onto the reference's frame,
        logged when it changes; ignored where the reference's frame is the vehicle's."""
        if self.origin is None:
            return
        offset = ne_offset(self.origin, (latitude, longitude))
        if offset != self.offset:
            self.offset = offset
            log.info("EKF origin %.7f, %.7f deg: %.3f m north, %.3f m east of the reference's "
                     "origin", latitude, longitude, *offset)  # fmt: skip

    def framed(self, state: VesselState) -> VesselState | None:
        """``state`` in the reference's frame; None while the vehicle's frame is not known."""
        if self.offset is None:
            return None
        if self.offset == (0.0, 0.0):
            return state
        return replace(state, x=state.x + self.offset[0], y=state.y + self.offset[1])

    @property
    def latest_time(self) -> float | None:
        """[s, vehicle] the latest accepted state's time; None: no state yet."""
        return self.state.time_s if self.state is not None else None

    def clock_went_back(self, vehicle_time: float) -> bool:
        """TIMESYNC says its clock is now ``vehicle_time`` [s], behind its latest state: note
        the restart; False if it has no state to have gone back from."""
        if self.state is None:
            return False
        self.restarted_from = (self.state.time_s, vehicle_time)
        return True

    def restarts_with(self, state: VesselState, now: float) -> bool:
        """Whether ``state`` (arrived at ``now``) shows the vehicle's clock went back."""
        latest = self.latest_time
        if not self.restart.observe(state.time_s, latest, now):
            return False
        self.restarted_from = (latest if latest is not None else math.nan, state.time_s)
        return True

    def accept(self, state: VesselState, now: float, *, realtime: bool) -> Arrival:
        """Judge ``state`` against the latest; a new one becomes the latest."""
        latest = self.latest_time
        if latest is not None and (state.time_s < latest or (realtime and state.time_s == latest)):
            return Arrival.REJECTED  # out of order or duplicated on the link
        if latest is not None and state.time_s == latest:
            return Arrival.REPEATED
        self.state, self.received = state, now
        if self.unhealthy and math.isnan(self.unhealthy_since):  # said before any state
            self.unhealthy_since = state.time_s
        return Arrival.NEW

    def position_health(self, unhealthy: str) -> bool:
        """The vehicle says which position sources are unhealthy (""); True on a change."""
        if unhealthy == self.unhealthy:
            return False
        if unhealthy and not self.unhealthy:
            latest = self.latest_time
            self.unhealthy_since = latest if latest is not None else math.nan
        self.unhealthy = unhealthy
        return True

    def unpositioned(self, timeout: float) -> bool:
        """Whether its position source has been unhealthy for ``timeout`` [s] of its clock
        (counted from the first state after it said so, if it had none then)."""
        latest = self.latest_time
        if not self.unhealthy or latest is None or math.isnan(self.unhealthy_since):
            return False
        return latest - self.unhealthy_since >= timeout

    def tick(self) -> bool:
        """A tick on the latest state: whether it is fresh (newer than the one the latest
        tracking tick used); counts ticks without one."""
        assert self.state is not None
        fresh = self.state.time_s > self.used_time
        self.without_state = 0 if fresh else self.without_state + 1
        return fresh

    def forget(self) -> None:
        """A new vehicle process: its old clock's states are gone."""
        self.state, self.used_time = None, -math.inf
        self.restart.reset()
