"""When the guidance session ticks: on its own deadlines (real time) or on the vehicle's clock
(lockstep), two objects behind one interface.

Both are sans IO: times are passed in (the service's monotonic clock [s]). The session hands
every accepted state to `Schedule.on_state`, calls `Schedule.poll` each time it is polled, and
runs a tick whenever either returns a `TickDue`; it wakes at `Schedule.next_wakeup`.

Real time (`RealtimeSchedule`): tick ``k`` is due at ``start + k T``; a tick that comes more than
a period late counts the deadlines it skipped and the schedule jumps to the next future one. A
fresh state within `EARLY_TICK_WINDOW` of the deadline is used at once (the tick comes early,
never sooner than `EARLY_TICK_SPACING` periods after the previous one), and the phase lock
(`service.timesync.PhaseLock`) nudges the schedule so that ticks come just after the states.
The node clock is ours.

Lockstep (`LockstepSchedule`): the node clock is the vehicle's (``VesselState.time_s``); a new
state a control period on ticks at once. A vehicle that repeats its state while it waits for the
answer is answered again (`Resend`) once the answer is `LOCKSTEP_RESEND_AFTER` old, or ticked
again if no answer went out (the tick sent nothing, e.g. while waiting for arming).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Protocol

from protocol.types import VesselState
from service.events import Actuate
from service.timesync import PhaseLock

__all__ = [
    "EARLY_TICK_SPACING",
    "EARLY_TICK_WINDOW",
    "LOCKSTEP_PERIOD_SLACK",
    "LOCKSTEP_RESEND_AFTER",
    "LockstepSchedule",
    "RealtimeSchedule",
    "Resend",
    "Schedule",
    "TickDue",
]

# [s] a fresh state this close before the tick's deadline is used at once: the tick comes early
# rather than leave the state waiting (the deadlines keep the fixed rate) ...
EARLY_TICK_WINDOW = 1.0e-3
EARLY_TICK_SPACING = 0.5  # [periods] ... but never sooner than this after the previous tick
LOCKSTEP_PERIOD_SLACK = 0.25  # [periods] a state this much short of a period on still ticks
LOCKSTEP_RESEND_AFTER = 0.04  # [s] wall: a repeated, answered state older than this is re-answered


@dataclass(frozen=True, slots=True)
class TickDue:
    """A tick to run now."""

    node_now: float  # [s] the node clock: ours in real time, the state's in lockstep
    wake: float  # [s, wall] when it runs
    deadline: float  # [s, wall] when it was due
    jitter: float  # [s] from the previous tick, less a period (NaN: none before, or lockstep)
    missed: int  # deadlines skipped since the previous tick
    realtime: bool  # on our clock: the state's sample time and the force's act time apply

    @property
    def lateness(self) -> float:
        """[s] after its deadline."""
        return self.wake - self.deadline


@dataclass(frozen=True, slots=True)
class Resend:
    """Send the latest answer again (lockstep: the vehicle repeated its state)."""

    actuate: Actuate


class Schedule(Protocol):
    """The interface of both schedules (module notes)."""

    realtime: bool

    def start(self, now: float) -> None: ...

    def on_state(self, state: VesselState, repeated: bool, now: float) -> TickDue | Resend | None:
        """An accepted state (``repeated``: the same time as the latest) arrived at ``now``."""
        ...

    def poll(self, now: float) -> TickDue | None: ...

    def next_wakeup(self) -> float: ...

    def early_tick_due(self, now: float) -> bool: ...

    def node_now(self, wall: float) -> float: ...

    def answered(self, actuate: Actuate | None, now: float) -> None:
        """The tick at ``now`` sent ``actuate`` (None: it sent nothing)."""
        ...

    def restart(self) -> None:
        """The vehicle restarted: forget what was answered."""
        ...


class RealtimeSchedule:
    """Deadlines on our clock, the phase locked to the state stream (module notes)."""

    realtime = True

    def __init__(self, period: float, phase: PhaseLock, log: logging.Logger | None = None) -> None:
        self.period = period
        self.phase = phase
        self.log = log if log is not None else logging.getLogger("guidance")
        self._start = math.nan  # [s] tick k is due at start + k T
        self._k = 0
        self._last_wake = math.nan
        self._fresh = False  # a state arrived since the last tick

    def start(self, now: float) -> None:
        self._start = now
        self._k = 0
        self._last_wake = math.nan

    def on_state(self, state: VesselState, repeated: bool, now: float) -> TickDue | Resend | None:
        if repeated:
            return None
        self._fresh = True
        if not math.isnan(self._start):
            follows = self.phase.follows_us
            self._start += self.phase.on_arrival(now, self._start, self.period)
            if self.phase.follows_us and not follows:
                self.log.info("the vehicle's states answer our ticks (a simulator stepping on our "
                              "setpoints): the tick keeps its own phase")  # fmt: skip
        return None

    def poll(self, now: float) -> TickDue | None:
        if math.isnan(self._start) or not (now >= self._deadline(self._k) or self._early(now)):
            return None
        self._fresh = False
        deadline = self._deadline(self._k)
        # Index of the next deadline strictly after now; the ones between are skipped.
        k_next = max(self._k + 1, math.floor((now - self._start) / self.period) + 1)
        while self._deadline(k_next) <= now:
            k_next += 1
        missed = k_next - self._k - 1
        self._k = k_next
        jitter = now - self._last_wake - self.period
        self._last_wake = now
        return TickDue(
            node_now=now, wake=now, deadline=deadline, jitter=jitter, missed=missed, realtime=True
        )

    def next_wakeup(self) -> float:
        return math.inf if math.isnan(self._start) else self._deadline(self._k)

    def early_tick_due(self, now: float) -> bool:
        return self._early(now)

    def node_now(self, wall: float) -> float:
        return wall

    def answered(self, actuate: Actuate | None, now: float) -> None:
        pass

    def restart(self) -> None:
        pass

    def _deadline(self, k: int) -> float:
        return self._start + k * self.period

    def _early(self, now: float) -> bool:
        """A fresh state is in, the deadline is less than `EARLY_TICK_WINDOW` away, and the
        previous tick was at least `EARLY_TICK_SPACING` periods ago."""
        return (
            self._fresh
            and self._deadline(self._k) - now <= EARLY_TICK_WINDOW
            and not now - self._last_wake < EARLY_TICK_SPACING * self.period
        )


class LockstepSchedule:
    """A tick per new state a period on, on the vehicle's clock (module notes)."""

    realtime = False

    def __init__(self, period: float) -> None:
        self.period = period
        self._vehicle_time = 0.0  # [s] the node clock: the latest state's time
        self._ticked = -math.inf  # [s] vehicle time of the latest tick
        self._answer: Actuate | None = None  # what answered the latest state
        self._answer_sent = -math.inf  # [s, wall]

    def start(self, now: float) -> None:
        pass

    def on_state(self, state: VesselState, repeated: bool, now: float) -> TickDue | Resend | None:
        if repeated:  # the vehicle repeats its state while it waits for our answer
            if self._answer is None:
                return self._due(state, now)
            if now - self._answer_sent > LOCKSTEP_RESEND_AFTER:
                self._answer_sent = now
                return Resend(dataclasses.replace(self._answer, resend=True))
            return None
        self._vehicle_time = state.time_s
        self._answer = None
        # A vehicle that streams faster than the control rate (an autopilot) is ticked once a
        # period on its clock; ours sends one state a period, each ticked.
        if state.time_s - self._ticked >= (1.0 - LOCKSTEP_PERIOD_SLACK) * self.period:
            return self._due(state, now)
        return None

    def poll(self, now: float) -> TickDue | None:
        return None

    def next_wakeup(self) -> float:
        return math.inf

    def early_tick_due(self, now: float) -> bool:
        return False

    def node_now(self, wall: float) -> float:
        return self._vehicle_time

    @property
    def answer(self) -> Actuate | None:
        """What answered the latest state (None: nothing yet)."""
        return self._answer

    def answered(self, actuate: Actuate | None, now: float) -> None:
        if actuate is not None:
            self._ticked = actuate.setpoint.state_time_s
            self._answer = actuate
            self._answer_sent = now

    def restart(self) -> None:
        self._ticked = -math.inf
        self._answer = None

    def _due(self, state: VesselState, now: float) -> TickDue:
        return TickDue(
            node_now=state.time_s, wake=now, deadline=now, jitter=math.nan, missed=0, realtime=False
        )
