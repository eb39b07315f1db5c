"""The guidance session's phases and every transition between them, in one table.

In the manner of h11's ``_state.py``: the phases are named, a transition is a row of
`TRANSITIONS` (from a phase, on a trigger, to a phase, with the effects the session carries out),
and a trigger that has no row in a phase changes nothing. The session (:mod:`service.session`)
is the only one that fires triggers; what a tick sends in each phase is `TICK_SENDS`.

Phases
------
NO_VEHICLE
    No HEARTBEAT of the target yet. Nothing is sent but our HEARTBEAT.
CONFIGURING
    The vehicle is connected: its mode, arming and state streams are asked for. The reference
    starts (or, after a restart, tracking resumes) at the first tick with a valid state while the
    vehicle is armed (or arming is left to others). Before the reference has started a tick
    sends nothing; after, zero force.
TRACKING
    The law runs on fresh state.
FAILSAFE
    Tracking, but no fresh state for ``state_timeout_ticks`` ticks: zero force, flagged failsafe;
    the observer is frozen. A fresh state resumes tracking from the estimate held.
VEHICLE_LOST
    No HEARTBEAT for ``heartbeat_timeout``: zero force, flagged failsafe, the observer frozen;
    its HEARTBEAT back is a new connection.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from protocol.types import GuidanceMode

__all__ = [
    "CONNECTED",
    "TICK_SENDS",
    "TRANSITIONS",
    "Effect",
    "Phase",
    "Sends",
    "Transition",
    "Trigger",
    "tick_trigger",
]


class Phase(enum.Enum):
    """Where the session is with its vehicle (module notes)."""

    NO_VEHICLE = "no vehicle"
    CONFIGURING = "configuring"
    TRACKING = "tracking"
    FAILSAFE = "failsafe"
    VEHICLE_LOST = "vehicle lost"

    @property
    def mode(self) -> GuidanceMode:
        """The mode GUIDANCE_STATUS reports in this phase."""
        return _MODES[self]


_MODES = {
    Phase.NO_VEHICLE: GuidanceMode.WAITING_FOR_VEHICLE,
    Phase.CONFIGURING: GuidanceMode.WAITING_FOR_STATE,
    Phase.TRACKING: GuidanceMode.TRACKING,
    Phase.FAILSAFE: GuidanceMode.FAILSAFE,
    Phase.VEHICLE_LOST: GuidanceMode.FAILSAFE,
}


class Trigger(enum.Enum):
    """What moves the session from one phase to another."""

    HEARTBEAT = "the vehicle's HEARTBEAT"
    READY = "a valid state while the vehicle is armed (or arming is left to others)"
    STALE = "no fresh state for the state timeout"
    UNMEASURED = "no sensor reading accepted for the estimator's gap limit"
    UNPOSITIONED = "the vehicle says its position source is unhealthy, for the position timeout"
    FRESH = "a fresh state"
    SILENT = "no HEARTBEAT for the heartbeat timeout"
    RESTARTED = "the vehicle's clock went back: a new vehicle process"


class Effect(enum.Enum):
    """What the session does on a transition (`service.session.GuidanceSession` carries each
    out)."""

    CONNECTED = "log the connection (milestone vehicle_connected)"
    CONFIGURE = "ask for the vehicle's mode, arming, state streams and frame origin"
    TRACK = "start the reference, or resume from the estimate held (milestone tracking)"
    FAILSAFE = "count a failsafe, say so (milestone failsafe), freeze the observer"
    RESUME = "say tracking resumed (milestone tracking_resumed)"
    LOST = "say the vehicle is lost (milestone vehicle_lost), freeze the observer"
    RESTART = "forget the old clock and states, arm again (milestone vehicle_restarted)"


class Sends(enum.Enum):
    """What a tick sends."""

    NOTHING = "nothing"
    ZERO_ONCE_STARTED = "nothing before the reference started, zero force after"
    LAW = "the law's force"
    ZERO = "zero force, flagged failsafe"


CONNECTED = frozenset((Phase.CONFIGURING, Phase.TRACKING, Phase.FAILSAFE))  # heard, in time

TICK_SENDS = {
    Phase.NO_VEHICLE: Sends.NOTHING,
    Phase.CONFIGURING: Sends.ZERO_ONCE_STARTED,
    Phase.TRACKING: Sends.LAW,
    Phase.FAILSAFE: Sends.ZERO,
    Phase.VEHICLE_LOST: Sends.ZERO,
}


@dataclass(frozen=True, slots=True)
class Transition:
    """One row of the table: in ``source``, ``trigger`` leads to ``target`` with ``effects``
    (carried out in order)."""

    source: Phase
    trigger: Trigger
    target: Phase
    effects: tuple[Effect, ...]


_P, _T, _E = Phase, Trigger, Effect

TRANSITIONS: dict[tuple[Phase, Trigger], Transition] = {
    (t.source, t.trigger): t
    for t in (
        Transition(_P.NO_VEHICLE, _T.HEARTBEAT, _P.CONFIGURING, (_E.CONNECTED, _E.CONFIGURE)),
        Transition(_P.NO_VEHICLE, _T.RESTARTED, _P.NO_VEHICLE, (_E.RESTART,)),
        Transition(_P.CONFIGURING, _T.READY, _P.TRACKING, (_E.TRACK,)),
        Transition(_P.CONFIGURING, _T.SILENT, _P.VEHICLE_LOST, (_E.LOST,)),
        Transition(_P.CONFIGURING, _T.RESTARTED, _P.CONFIGURING, (_E.RESTART,)),
        Transition(_P.TRACKING, _T.STALE, _P.FAILSAFE, (_E.FAILSAFE,)),
        Transition(_P.TRACKING, _T.UNMEASURED, _P.FAILSAFE, (_E.FAILSAFE,)),
        Transition(_P.TRACKING, _T.UNPOSITIONED, _P.FAILSAFE, (_E.FAILSAFE,)),
        Transition(_P.TRACKING, _T.SILENT, _P.VEHICLE_LOST, (_E.LOST,)),
        Transition(_P.TRACKING, _T.RESTARTED, _P.CONFIGURING, (_E.RESTART,)),
        Transition(_P.FAILSAFE, _T.FRESH, _P.TRACKING, (_E.RESUME,)),
        Transition(_P.FAILSAFE, _T.SILENT, _P.VEHICLE_LOST, (_E.LOST,)),
        Transition(_P.FAILSAFE, _T.RESTARTED, _P.CONFIGURING, (_E.RESTART,)),
        Transition(_P.VEHICLE_LOST, _T.HEARTBEAT, _P.CONFIGURING, (_E.CONNECTED,)),
        Transition(_P.VEHICLE_LOST, _T.RESTARTED, _P.VEHICLE_LOST, (_E.RESTART,)),
    )
}


def tick_trigger(
    phase: Phase,
    *,
    fresh: bool,
    stale: bool,
    ready: bool,
    unmeasured: bool = False,
    unpositioned: bool = False,
) -> Trigger | None:
    """What a tick fires in ``phase``: ``ready`` (a valid state while the vehicle is armed, or
    arming is left to others) starts tracking; ``stale`` (no fresh state for the state timeout),
    ``unmeasured`` (with an estimator: no reading accepted for its gap limit) or
    ``unpositioned`` (the vehicle says its position source is unhealthy, for the position
    timeout) fails tracking safe; ``fresh`` (a state newer than the last tick's, measured, and
    positioned) resumes it."""
    if phase is Phase.CONFIGURING and ready:
        return Trigger.READY
    if phase is Phase.TRACKING and stale:
        return Trigger.STALE
    if phase is Phase.TRACKING and unmeasured:
        return Trigger.UNMEASURED
    if phase is Phase.TRACKING and unpositioned:
        return Trigger.UNPOSITIONED
    if phase is Phase.FAILSAFE and fresh and not unmeasured and not unpositioned:
        return Trigger.FRESH
    return None
