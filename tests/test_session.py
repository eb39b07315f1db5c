"""The guidance session on a fake clock: no sockets, no sleeps, every time chosen by the test.

A small driver plays timed events into :class:`service.session.GuidanceSession` and polls it at
its own `next_wakeup` (and after each event, as the loop does), collecting what it would send.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from protocol.constants import NS_PER_S, MavCmd
from protocol.types import ForceSetpoint, GuidanceMode, VesselState
from service.config.guidance import GuidanceConfig, load_guidance
from service.events import (
    Actuate,
    Command,
    CommandAck,
    Event,
    Heartbeat,
    Output,
    Rejected,
    StateReceived,
    Status,
    Ticked,
    TimesyncReceived,
    TimesyncSend,
    VehicleHeartbeat,
    VehicleText,
)
from service.options import ServiceOptions, VehicleTraits
from service.phases import Phase
from service.schedule import LOCKSTEP_RESEND_AFTER
from service.session import VEHICLE_RESTART_CONFIRM, VEHICLE_RESTART_STATES, GuidanceSession
from service.tick import UNSENDABLE
from service.upkeep import ARM_RETRY_PERIOD
from tests import independent as ind
from tests.conftest import PAPER

T = 0.01  # [s] the paper scenario's control period
LEAD = 0.002  # [s] a state arrives this long before its tick's deadline


@pytest.fixture(scope="module")
def config() -> GuidanceConfig:
    return load_guidance(PAPER)


@dataclass
class Driver:
    """Plays ``(time, event)`` pairs into a session and polls it when it asks to be."""

    session: GuidanceSession
    sent: list[tuple[float, Output]] = field(default_factory=list)
    now: float = 0.0

    def run(self, events: list[tuple[float, Event]], until: float) -> None:
        queue = sorted(events, key=lambda te: te[0])
        i = 0
        while True:
            wake = self.session.next_wakeup()
            t_event = queue[i][0] if i < len(queue) else math.inf
            t = min(wake, t_event)
            if t > until:
                break
            self.now = max(self.now, t)
            if t_event <= wake:
                self.session.receive(queue[i][1], self.now)
                i += 1
            self.sent += [(self.now, out) for out in self.session.poll(self.now)]

    def setpoints(self) -> list[tuple[float, ForceSetpoint, bool]]:
        return [(t, o.setpoint, o.resend) for t, o in self.sent if isinstance(o, Actuate)]  # type: ignore[misc]

    def commands(self, command: int) -> list[tuple[float, Command]]:
        return [(t, o) for t, o in self.sent if isinstance(o, Command) and o.command == command]


def state(t: float, x: float = 0.0, y: float = 0.0, u: float = 0.0) -> VesselState:
    return VesselState(t, x, y, 0.0, u, 0.0, 0.0)


def stream(t0: int, t1: int, **kw: float) -> list[tuple[float, Event]]:
    """States of ticks t0 .. t1-1, each LEAD before its deadline, stamped with its tick time."""
    return [(k * T - LEAD, StateReceived(state(k * T, **kw))) for k in range(max(t0, 1), t1)]


def realtime(config: GuidanceConfig, **options: object) -> Driver:
    opts = {"arm": False, "status_rate": 0.0, **options}
    session = GuidanceSession(config, ServiceOptions(**opts), target=(1, 1))  # type: ignore[arg-type]
    session.start(0.0)
    return Driver(session)


def test_failsafe_comes_exactly_at_the_timeout_tick_and_freezes_the_observer(config, caplog):
    drv = realtime(config)
    n = drv.session.options.state_timeout_ticks
    last_state_tick = 20
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=True))]
    events += stream(1, last_state_tick + 1)
    with caplog.at_level("INFO", logger="guidance"):
        drv.run(events, until=(last_state_tick + n + 5) * T + 0.5 * T)
    # Each change is a named milestone (what --events-fd carries), once.
    milestones = [getattr(r, "event", None) for r in caplog.records]
    assert milestones.count("vehicle_connected") == milestones.count("failsafe") == 1
    sps = drv.setpoints()
    failsafe = [i for i, (_, sp, _) in enumerate(sps) if sp.failsafe]
    # The first setpoint answers the first state (tick 1); tick k uses the state of tick k.
    first_tick = 1
    assert failsafe, "no failsafe"
    assert failsafe[0] == last_state_tick + n - first_tick, "failsafe not at tick N"
    assert all(not sp.failsafe for _, sp, _ in sps[: failsafe[0]])
    # Frozen: the failsafe ticks leave the observer's state alone.
    node = drv.session.node
    beta = node._beta
    drv.run([], until=(last_state_tick + n + 15) * T)
    assert node._beta == beta and drv.session.phase.mode == GuidanceMode.FAILSAFE


def test_resume_restarts_the_observer_from_the_held_estimate_without_a_jump(config):
    drv = realtime(config)
    n = drv.session.options.state_timeout_ticks
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=True))]
    events += stream(1, 31, u=0.1)
    drv.run(events, until=(30 + n + 3) * T + 0.5 * T)
    node = drv.session.node
    assert drv.session.phase.mode == GuidanceMode.FAILSAFE
    b_held = node._b_hat
    t0 = node.reference_start
    assert t0 is not None
    k = 30 + n + 5  # the state comes back, at another velocity
    back = state(k * T, x=0.05, y=-0.02, u=0.3)
    drv.run([(k * T - LEAD, StateReceived(back))], until=k * T + 0.5 * T)
    _, sp, _ = drv.setpoints()[-1]
    assert drv.session.phase.mode == GuidanceMode.TRACKING and not sp.failsafe
    # Expected: eq. 26 in the independent matrix form (paper gains typed in), with the estimate
    # held through the outage (beta = b_hat - K0 M nu gives back b_hat at the new velocity) and
    # the reference at this tick: no jump of K0 M times the velocity change.
    r = config.reference(drv.now - t0)
    expected = ind.law(
        ind.PAPER_C1,
        ind.PAPER_C2,
        np.array([back.x, back.y, back.psi]),
        np.array([back.u, back.v, back.r]),
        ind.Reference(np.array(r.pos), np.array(r.vel), np.array(r.acc)),
        np.array(b_held),
    )
    assert (sp.surge, sp.sway, sp.yaw) == pytest.approx(tuple(expected), rel=1e-9, abs=1e-9)
    assert (sp.context.bhat_surge, sp.context.bhat_sway, sp.context.bhat_yaw) == pytest.approx(
        b_held, rel=1e-6
    )


def test_older_and_repeated_states_are_rejected_and_counted(config):
    drv = realtime(config)
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=True))]
    events += stream(1, 6)
    events += [(0.0555, StateReceived(state(0.03))), (0.0556, StateReceived(state(0.05)))]
    drv.run(events, until=0.07)
    assert drv.session.counters.rejected == 2
    seqs = [sp.seq for _, sp, _ in drv.setpoints()]
    assert seqs == list(range(1, len(seqs) + 1)), "sequence numbers go up by one per setpoint"


def test_arming_is_retried_until_the_vehicle_shows_armed_and_a_denial_is_reported_once(
    config, caplog
):
    drv = realtime(config, arm=True)
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=False))]
    events += [
        (0.1 + 0.5 * i, CommandAck(MavCmd.COMPONENT_ARM_DISARM, 4, "DENIED")) for i in range(3)
    ]
    events += [(1.6, VehicleText(3, "PreArm: Gyros inconsistent"))]
    events += [(1.7, CommandAck(MavCmd.COMPONENT_ARM_DISARM, 4, "DENIED"))]
    events += [(2.2, VehicleHeartbeat(armed=True))]
    with caplog.at_level("WARNING", logger="guidance"):
        drv.run(events, until=4.0)
    arms = drv.commands(MavCmd.COMPONENT_ARM_DISARM)
    times = [t for t, _ in arms]
    assert times[0] == 0.0 and all(t <= 2.2 for t in times), times
    assert [c.confirmation for _, c in arms] == list(range(len(arms)))
    assert all(b - a == pytest.approx(ARM_RETRY_PERIOD) for a, b in itertools.pairwise(times))
    assert len(arms) == 5  # at 0, 0.5, 1, 1.5, 2: then the HEARTBEAT shows it armed
    assert drv.session.errors["arm command DENIED"] == 4
    denied = [r.getMessage() for r in caplog.records if "arm command" in r.getMessage()]
    assert len(denied) == 1


def test_a_profile_mode_is_asked_for_before_arming(config):
    traits = VehicleTraits(name="rover", state_streams=(), mode=0, mode_name="MANUAL")
    session = GuidanceSession(config, ServiceOptions(status_rate=0.0), traits, target=(1, 1))
    session.start(0.0)
    drv = Driver(session)
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=False, custom_mode=4))]
    events += [(1.2, VehicleHeartbeat(armed=False, custom_mode=0))]
    events += [(2.5, VehicleHeartbeat(armed=True, custom_mode=0))]
    drv.run(events, until=3.0)
    modes = [t for t, _ in drv.commands(MavCmd.DO_SET_MODE)]
    arms = [t for t, _ in drv.commands(MavCmd.COMPONENT_ARM_DISARM)]
    assert modes == pytest.approx([0.0, 0.5, 1.0])
    assert arms and min(arms) >= 1.2 and max(arms) <= 2.5


def test_state_streams_are_asked_for_one_at_a_time(config):
    traits = VehicleTraits(state_streams=((32, "LOCAL_POSITION_NED"), (30, "ATTITUDE")))
    session = GuidanceSession(config, ServiceOptions(arm=False, status_rate=0.0), traits)
    session.start(0.0)
    drv = Driver(session)
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=False))]
    events += [(0.7, CommandAck(MavCmd.SET_MESSAGE_INTERVAL, 0, "ACCEPTED"))]
    events += [(0.8, CommandAck(MavCmd.SET_MESSAGE_INTERVAL, 0, "ACCEPTED"))]
    drv.run(events, until=2.0)
    asked = [(t, c.params[0], c.params[1]) for t, c in drv.commands(MavCmd.SET_MESSAGE_INTERVAL)]
    assert asked == [(0.0, 32.0, 1e4), (0.5, 32.0, 1e4), (0.7, 30.0, 1e4)]


@pytest.mark.parametrize("streams_in_lockstep", [True, False])
def test_in_lockstep_streams_are_asked_for_only_of_a_vehicle_that_streams_on_its_clock(
    config, streams_in_lockstep
):
    traits = VehicleTraits(state_streams=((32, "LOCAL_POSITION_NED"),),
                           streams_in_lockstep=streams_in_lockstep)  # fmt: skip
    options = ServiceOptions(arm=False, lockstep=True, status_rate=0.0)
    drv = Driver(GuidanceSession(config, options, traits))
    drv.run([(0.0, VehicleHeartbeat(armed=False))], until=1.9)
    asked = [(t, c.params[0]) for t, c in drv.commands(MavCmd.SET_MESSAGE_INTERVAL)]
    # Retried every 0.5 s while unanswered.
    assert asked == (
        [(0.0, 32.0), (0.5, 32.0), (1.0, 32.0), (1.5, 32.0)] if streams_in_lockstep else []
    )


def test_a_vehicle_restart_is_followed_and_armed_again(config, caplog):
    drv = realtime(config, arm=True)
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=True))]
    events += [(10.0 + k * T, StateReceived(state(100.0 + k * T))) for k in range(5)]
    # A new process: its clock starts again near zero; one state a tick.
    restart_at = 10.1
    n = VEHICLE_RESTART_STATES + 3
    step = max(T, VEHICLE_RESTART_CONFIRM / (VEHICLE_RESTART_STATES - 1))
    events += [(restart_at + k * step, StateReceived(state(0.01 * (k + 1)))) for k in range(n)]
    events += [(restart_at + 0.01, VehicleHeartbeat(armed=False))]
    with caplog.at_level("INFO", logger="guidance"):
        drv.run(events, until=restart_at + n * step)
    restarted = [r for r in caplog.records if getattr(r, "event", None) == "vehicle_restarted"]
    assert len(restarted) == 1
    assert drv.session.counters.rejected == VEHICLE_RESTART_STATES - 1  # the old clock's stragglers
    assert (
        drv.session.vehicle.state is not None
        and drv.session.vehicle.state.time_s == pytest.approx(0.01 * n)
    )
    rearm = [t for t, _ in drv.commands(MavCmd.COMPONENT_ARM_DISARM) if t > restart_at]
    assert rearm, "not armed again"


def test_a_repeated_lockstep_state_is_answered_again_only_after_the_resend_time(config):
    session = GuidanceSession(
        config, ServiceOptions(arm=False, lockstep=True, status_rate=0.0), target=(1, 1)
    )
    drv = Driver(session)
    s1 = StateReceived(state(0.01))
    events: list[tuple[float, Event]] = [(0.0, VehicleHeartbeat(armed=True)), (0.001, s1)]
    events += [(0.001 + 0.5 * LOCKSTEP_RESEND_AFTER, s1), (0.002 + LOCKSTEP_RESEND_AFTER, s1)]
    events += [(0.003 + LOCKSTEP_RESEND_AFTER, StateReceived(state(0.02)))]
    drv.run(events, until=0.1)
    sps = drv.setpoints()
    assert [(sp.seq, sp.state_time_s, resend) for _, sp, resend in sps] == [
        (1, 0.01, False),
        (1, 0.01, True),
        (2, 0.02, False),
    ]
    assert session.counters.resends == 1 and session.counters.ticks == 2


def test_rejections_count_and_report_once(config, caplog):
    session = GuidanceSession(config, ServiceOptions(status_rate=0.0))
    with caplog.at_level("WARNING", logger="guidance"):
        for _ in range(5):
            session.receive(Rejected("rejected ODOMETRY.x", "not finite"), 0.0)
        session.receive(Rejected("signing rejected unsigned", "HEARTBEAT", signature=True), 0.0)
    assert session.counters.rejected == 6 and session.counters.rejected_signature == 1
    assert session.errors == {"rejected ODOMETRY.x": 5, "signing rejected unsigned": 1}
    assert len(caplog.records) == 2


def test_heartbeat_and_status_keep_their_rates_on_the_wall_clock(config):
    session = GuidanceSession(config, ServiceOptions(arm=False, status_rate=2.0))
    drv = Driver(session)
    drv.run([], until=3.0)
    beats = [t for t, o in drv.sent if isinstance(o, Heartbeat)]
    statuses = [t for t, o in drv.sent if isinstance(o, Status)]
    assert beats == pytest.approx([0.0, 1.0, 2.0, 3.0])
    assert statuses == pytest.approx([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])


def _run_with_a_vehicle_clock(
    session: GuidanceSession,
    clock: Callable[[float], float],
    until: float,
    watch: Callable[[float], None] = lambda now: None,
) -> list[tuple[float, Ticked]]:
    """States every period (stamped on ``clock``, 1 ms before they arrive) and TIMESYNC
    answered from ``clock`` over 1 ms each way, until ``until`` [s, ours]; the ticks."""
    beats = round(until) + 1
    events: list[tuple[float, int, Event]] = [
        (float(j), -1 - j, VehicleHeartbeat(armed=True)) for j in range(beats)
    ]
    events += [(k * T - LEAD, k, StateReceived(state(clock(k * T - LEAD - 0.001))))
               for k in range(1, round(until / T))]  # fmt: skip
    heapq.heapify(events)
    ticks: list[tuple[float, Ticked]] = []
    now, n = 0.0, len(events)
    while True:
        t = min(session.next_wakeup(), events[0][0] if events else math.inf)
        if t > until:
            return ticks
        now = max(now, t)
        if events and events[0][0] <= now:
            session.receive(heapq.heappop(events)[2], now)
        watch(now)
        for out in session.poll(now):
            if isinstance(out, TimesyncSend) and out.tc1 == 0:
                n += 1
                answer = TimesyncReceived(round(clock(now + 0.001) * NS_PER_S), out.ts1)
                heapq.heappush(events, (now + 0.002, n, answer))
            elif isinstance(out, Ticked):
                ticks.append((now, out))


def test_a_vehicle_clock_that_does_not_keep_ours_stops_the_prediction_and_says_so_once(
    config, caplog
):
    """A simulator the machine holds back runs slow: on its clock a state's age grows without
    bound, and the prediction would run seconds ahead. Once the skew is known the law runs on
    the state as received (no predicted state, no horizon), said once."""
    drv = realtime(config)
    with caplog.at_level("INFO", logger="guidance"):
        ticks = _run_with_a_vehicle_clock(drv.session, lambda t: 100.0 + 0.7 * t, until=12.0)
    predicted = [t for t, tick in ticks if tick.out.predicted is not None]
    assert predicted and max(predicted) < 6.0, "predicted after the skew was known"
    late = [tick for t, tick in ticks if t > 7.0]
    assert late and all(tick.out.predicted is None for tick in late)
    assert all(tick.out.step is not None for tick in late), "the law kept running"
    milestones = [getattr(r, "event", None) for r in caplog.records]
    assert milestones.count("clock_not_keeping_time") == 1
    assert not drv.session.clock.keeps_time


@pytest.mark.parametrize("jump", [10.0, -10.0], ids=["ahead", "back"])
def test_a_vehicle_clock_that_jumps_is_seen_within_a_second_without_a_spike(config, jump):
    """+-10 s mid-run (a GPS time fix, a SITL's pause, an autopilot's clock reset): the jump is
    seen within a second (a TIMESYNC answer or a state that does not fit; a clock gone back is
    followed as a new one at once, not after the restart detector's 0.15 s of dropped states),
    and tracking goes on without a failsafe and without a step in the force."""
    at = 5.0  # [s] when the vehicle's clock jumps
    seen: list[float] = []

    def clock(t: float) -> float:
        return 100.0 + t + (jump if t >= at else 0.0)

    drv = realtime(config)
    session = drv.session

    def watch(now: float) -> None:
        state = session.vehicle.state
        if not seen and (session.clock.jumps or (state is not None and state.time_s < 50.0)):
            seen.append(now)

    ticks = _run_with_a_vehicle_clock(session, clock, until=9.0, watch=watch)
    assert seen and at <= seen[0] < at + 1.0, f"the jump was seen at {seen}"
    assert session.counters.failsafe_events == 0
    assert session.phase is Phase.TRACKING
    t = np.array([now for now, _ in ticks])
    force = np.array([(tk.out.setpoint.surge, tk.out.setpoint.sway, tk.out.setpoint.yaw)
                      for _, tk in ticks])  # fmt: skip
    step = np.abs(np.diff(force, axis=0)).max(axis=1)
    before = step[(t[1:] > at - 2.0) & (t[1:] < at)].max()
    around = step[(t[1:] >= at) & (t[1:] < at + 2.0)].max()
    assert around <= 2.0 * before + 0.01, f"a force step of {around} N against {before} N"


def test_a_force_no_vehicle_can_be_sent_goes_out_as_zero_said_once(config, caplog):
    """A diverging loop's force past the wire's limit (or a NaN) is the session's to catch:
    zero force with the same sequence number, reported once; the codec only encodes."""
    drv = realtime(config)
    far = state(0.01, x=5e5)  # 500 km off: the law asks for more than the wire takes
    with caplog.at_level("WARNING", logger="guidance"):
        drv.run([(0.0, VehicleHeartbeat(armed=True)), (0.01 - LEAD, StateReceived(far)),
                 (0.02 - LEAD, StateReceived(state(0.02, x=5e5)))], until=0.025)  # fmt: skip
    sps = [sp for _, sp, _ in drv.setpoints()]
    assert sps and all(sp.failsafe and (sp.surge, sp.sway, sp.yaw) == (0.0, 0.0, 0.0) for sp in sps)
    assert [sp.seq for sp in sps] == list(range(1, len(sps) + 1))
    assert drv.session.errors[UNSENDABLE] == len(sps)
    assert sum("not sendable" in r.getMessage() for r in caplog.records) == 1
