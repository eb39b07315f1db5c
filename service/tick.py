"""One control tick of the guidance session: what it sees, the trigger it fires, what it sends.

The session (:mod:`service.session`) calls `Ticker.trigger` when its schedule says a tick is
due, fires the trigger it returns (:mod:`service.phases`), then `Ticker.send` runs what the new
phase sends: the law on the latest state (the node's control maths, predicted to the moment the
force acts once the clocks are synced and keep time), zero force, or nothing. The tick's timing
and the status come from here too. Sans IO: times are passed in.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from protocol.types import (
    ForceSetpoint,
    GuidanceStatus,
    GuidanceStatusFlags,
    MessageRejected,
    VesselState,
)
from service.estimation import Estimation
from service.events import Actuate, Output, Ticked
from service.node import GuidanceNode, TickOutput
from service.options import ServiceOptions
from service.phases import CONNECTED, TICK_SENDS, Phase, Sends, Trigger, tick_trigger
from service.reporting import Reports
from service.schedule import Schedule, TickDue
from service.timesync import ClockSync
from service.timing import TickTiming, TimingLog
from service.vehicle_view import VehicleView

__all__ = ["SCALED", "UNSENDABLE", "Counters", "Ticker"]

SCALED = "force beyond what the vehicle applies"  # the reports' kinds
UNSENDABLE = "setpoint not sendable, sent zero force instead"


@dataclass(slots=True)
class Counters:
    """What the session counted since it started."""

    ticks: int = 0  # ticks that sent a setpoint
    overruns: int = 0  # deadlines missed (real time)
    rejected: int = 0  # messages refused (decoding, validation, signing, older states)
    rejected_signature: int = 0  # of those, by MAVLink 2 signing
    failsafe_events: int = 0  # times tracking fell into failsafe
    resends: int = 0  # lockstep answers sent again for a repeated state

    def count_rejected(self, signature: bool = False) -> None:
        """One message refused (``signature``: by MAVLink 2 signing)."""
        self.rejected += 1
        self.rejected_signature += signature


class Ticker:
    """The tick's work for a session (module notes); the parts are the session's."""

    def __init__(
        self,
        node: GuidanceNode,
        vehicle: VehicleView,
        schedule: Schedule,
        clock: ClockSync,
        options: ServiceOptions,
        counters: Counters,
        timing: TimingLog,
        reports: Reports,
        estimation: Estimation | None = None,
    ) -> None:
        self.node, self.vehicle, self.schedule, self.clock = node, vehicle, schedule, clock
        self.estimation = estimation
        self.options, self.counters, self.timing, self.reports = options, counters, timing, reports
        self.start_at = math.nan  # [s, node clock] where a reference that starts now starts
        self._fresh = False
        self._times: tuple[float | None, float | None] = (None, None)

    def trigger(self, due: TickDue, phase: Phase) -> Trigger | None:
        """What this tick sees in ``phase``: the trigger to fire (None: none)."""
        self.counters.overruns += due.missed
        vehicle, estimation = self.vehicle, self.estimation
        if vehicle.state is None or phase is Phase.NO_VEHICLE:
            return None
        self._fresh = vehicle.tick()
        self._times = self.sample_and_act_times(due.wake) if due.realtime else (None, None)
        sampled_at = self._times[0]
        self.start_at = due.node_now if sampled_at is None else sampled_at
        return tick_trigger(
            phase,
            fresh=self._fresh,
            ready=(vehicle.armed or not self.options.arm)
            and (estimation is None or estimation.ready),  # something measured to start from
            stale=vehicle.without_state >= self.options.state_timeout_ticks,
            unmeasured=estimation is not None and estimation.unmeasured(due.node_now),
            unpositioned=vehicle.unpositioned(self.options.position_timeout),
        )

    def send(self, due: TickDue, phase: Phase) -> list[Output]:
        """What the tick sends in ``phase`` (after its trigger fired), and its timing."""
        vehicle, node, state = self.vehicle, self.node, self.vehicle.state
        sends = TICK_SENDS[phase]
        if state is None or phase is Phase.NO_VEHICLE:
            sends = Sends.NOTHING
        sampled_at, act_at = self._times
        if self.estimation is not None and state is not None:
            x = self.estimation.estimate(due.node_now)
            if x is None:  # nothing measured yet: zero force (a lockstep vehicle steps on it)
                sends = Sends.NOTHING if sends is Sends.NOTHING else Sends.ZERO
            else:  # the estimate at the tick, for the state the vehicle's clock said last
                state = VesselState.of(state.time_s, x)
        if sends is Sends.LAW:
            assert state is not None
            vehicle.used_time = state.time_s
            # An estimate is new at every tick: the observer moves on with it.
            fresh = self._fresh or self.estimation is not None
            out = node.track(state, due.node_now, fresh=fresh, armed=vehicle.armed,
                             sampled_at=sampled_at, act_at=act_at)  # fmt: skip
        elif sends is Sends.ZERO or (sends is Sends.ZERO_ONCE_STARTED and node.started):
            assert state is not None
            out = node.hold(state, due.node_now, act_at)
        else:
            self.schedule.answered(None, due.wake)
            return []
        if self.estimation is not None:
            tau = out.step.tau if out.step is not None else (0.0, 0.0, 0.0)
            self.estimation.acted(tau, node.b_hat, self._next_tick(due))
        return self._emit(out, due)

    def _next_tick(self, due: TickDue) -> float:
        """When the next tick is due [s, node clock]: the schedule's next deadline in real
        time, a period on in lockstep."""
        if due.realtime:
            wake = self.schedule.next_wakeup()
            if math.isfinite(wake) and wake > due.node_now:
                return wake
        return due.node_now + self.node.config.period

    def _emit(self, out: TickOutput, due: TickDue) -> list[Output]:
        """A tick's setpoint, said once when the vehicle applies less, its timing recorded. A
        force no vehicle can be sent (not finite, absurd) is replaced by zero, said once."""
        try:
            out.setpoint.validate()
        except MessageRejected as exc:
            self.reports.add(UNSENDABLE, exc)
            sp = out.setpoint
            zero = ForceSetpoint.zero_failsafe(sp.time_s, sp.state_time_s, sp.seq)
            out = dataclasses.replace(out, setpoint=zero, command=None, scaled=False)
        actuate = Actuate(out.setpoint, command=out.command)
        self.schedule.answered(actuate, due.wake)
        self.counters.ticks += 1
        if out.scaled and out.step is not None:
            asked, got = out.step.tau_requested, out.step.tau
            self.reports.add(SCALED, "({:.2f} N, {:.2f} N, {:.2f} N m) scaled down to ({:.2f} N,"
                             " {:.2f} N, {:.2f} N m)".format(*asked, *got))  # fmt: skip
        age, to_act = self.age_and_time_to_act(due.wake)
        timing = TickTiming(
            wake=due.wake, deadline=due.deadline, lateness=due.lateness, jitter=due.jitter,
            state_age=age, missed=due.missed, overruns=self.counters.overruns,
            time_to_act=to_act,
        )  # fmt: skip
        self.timing.record(timing)
        return [actuate, Ticked(out, due.node_now, timing)]

    def sample_and_act_times(self, now: float) -> tuple[float | None, float | None]:
        """On our clock [s]: when the latest state was sampled, and when a setpoint sent now
        will act (it acts on arrival); None in lockstep, until the clocks are synced
        (TIMESYNC), and while the vehicle's clock does not keep ours."""
        clock, state = self.clock, self.vehicle.state
        if not self.schedule.realtime or state is None or not clock.synced:
            return None, None
        if not clock.keeps_time:
            return None, None
        if self.estimation is not None:  # the estimate is at the tick
            return now, now + clock.one_way
        return clock.to_local(state.time_s), now + clock.one_way

    def age_and_time_to_act(self, now: float) -> tuple[float, float]:
        """[s] the latest state's age at ``now`` (since it was sampled once the clocks are
        synced, since it came before; 0 in lockstep, where the node clock is its time; with an
        estimator, since the newest reading it accepted was taken) and from ``now`` to the
        moment a setpoint acts (NaN unsynced, 0 in lockstep)."""
        if self.vehicle.state is None:
            return math.nan, math.nan
        if not self.schedule.realtime:
            return 0.0, 0.0
        sampled_at, act_at = self.sample_and_act_times(now)
        to_act = math.nan if act_at is None else act_at - now
        newest = self.estimation.newest_reading if self.estimation is not None else None
        if newest is not None:  # the estimate is the tick's: the age of what it last took in
            return max(0.0, now - newest), to_act
        if sampled_at is None or act_at is None:
            return max(0.0, now - self.vehicle.received), math.nan
        return max(0.0, now - sampled_at), to_act

    def status(self, now: float, phase: Phase, peer: tuple[str | None, int, int]) -> GuidanceStatus:
        """The GUIDANCE_STATUS as of ``now`` [s, wall] in ``phase``; ``peer``: the link's peer
        address, changes and drops."""
        flags = GuidanceStatusFlags(0)
        for on, flag in (
            (self.vehicle.armed, GuidanceStatusFlags.ARMED),
            (phase in CONNECTED, GuidanceStatusFlags.VEHICLE_CONNECTED),
            (phase is Phase.TRACKING, GuidanceStatusFlags.STATE_VALID),
            (self.node.saturated, GuidanceStatusFlags.SATURATED),
        ):
            if on:
                flags |= flag
        age, to_act = self.age_and_time_to_act(now)
        (ex, ey, epsi), (bx, by, bz), c = self.node.eta_e, self.node.b_hat, self.counters
        realtime = self.schedule.realtime
        return GuidanceStatus(
            time_s=self.schedule.node_now(now), mode=phase.mode, flags=flags, err_x=ex,
            err_y=ey, err_psi=epsi, bhat_surge=bx, bhat_sway=by, bhat_yaw=bz,
            overruns=c.overruns, state_age=age, ticks=c.ticks, rejected=c.rejected,
            rejected_signature=c.rejected_signature, time_to_act=to_act, peer=peer[0],
            clock_offset=self.clock.offset if realtime else math.nan, peer_changes=peer[1],
            peer_dropped=peer[2],
        )  # fmt: skip
