"""The guidance session's phase table, row by row, and its invariants under random events.

On a fake clock, no sockets: each row of `service.phases.TRANSITIONS` is fired from its source
phase and must reach its target with its effects (the milestones a supervisor reads, the
STATUSTEXT, the requests that follow); a trigger without a row changes nothing. Then hypothesis
plays random sequences of HEARTBEATs, states, silences, stale and backward states into a real-time
session and checks, after every step:

* never a non-zero force outside tracking;
* a zero-force failsafe setpoint within a control period of losing the vehicle (once the
  reference has started);
* nothing but our HEARTBEAT and status before a vehicle has been heard.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.constants import MavCmd
from protocol.types import VesselState
from service.config.guidance import GuidanceConfig, load_guidance
from service.events import (
    Actuate,
    Announce,
    Command,
    Heartbeat,
    Output,
    StateReceived,
    Status,
    VehicleHeartbeat,
)
from service.options import ServiceOptions
from service.phases import CONNECTED, TICK_SENDS, TRANSITIONS, Effect, Phase, Sends, Trigger
from service.session import GuidanceSession
from tests.conftest import PAPER

T = 0.01  # [s] the paper's control period
HEARTBEAT_TIMEOUT = 3.0  # [s] the default
MILESTONES = {  # what each effect says on the log, by milestone name
    Effect.CONNECTED: {"vehicle_connected"},
    Effect.CONFIGURE: set(),
    Effect.TRACK: {"tracking"},
    Effect.FAILSAFE: {"failsafe"},
    Effect.RESUME: {"tracking_resumed"},
    Effect.LOST: {"vehicle_lost"},
    Effect.RESTART: {"vehicle_restarted"},
}


@pytest.fixture(scope="module")
def config() -> GuidanceConfig:
    return load_guidance(PAPER)


def session_in(config: GuidanceConfig, phase: Phase) -> GuidanceSession:
    """A real-time session that arms, put in ``phase`` (with a state, the reference not yet
    started)."""
    session = GuidanceSession(config, ServiceOptions(arm=True, status_rate=0.0))
    session.start(0.0)
    session.vehicle.state = VesselState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    session.ticker.start_at = 0.0
    session.vehicle.heard_at = 0.0  # heard just now
    session.phase = phase
    if phase in (Phase.TRACKING, Phase.FAILSAFE):
        session.node.start(0.0)  # tracking has begun
    return session


@pytest.mark.parametrize(
    ("source", "trigger"), list(TRANSITIONS), ids=[f"{p.name}-{t.name}" for p, t in TRANSITIONS]
)
def test_each_row_reaches_its_target_with_its_effects(config, caplog, source, trigger):
    row = TRANSITIONS[(source, trigger)]
    session = session_in(config, source)
    with caplog.at_level("INFO", logger="guidance"):
        session._fire(trigger)
    assert session.phase is row.target
    said = {getattr(r, "event", None) for r in caplog.records} - {None}
    expected = set().union(*(MILESTONES[e] for e in row.effects))
    assert said == expected, f"{source.name} on {trigger.name}: said {said}"
    out = session.poll(0.0)
    announced = [o for o in out if isinstance(o, Announce)]
    assert bool(announced) == bool({Effect.FAILSAFE, Effect.RESUME} & set(row.effects))
    if Effect.FAILSAFE in row.effects:
        assert session.counters.failsafe_events == 1
    configures = {Effect.CONFIGURE, Effect.RESTART} & set(row.effects)
    if configures and row.target in CONNECTED:
        arm = [
            o for o in out if isinstance(o, Command) and o.command == MavCmd.COMPONENT_ARM_DISARM
        ]
        assert arm, "configuring without asking to arm"
    if Effect.TRACK in row.effects:
        assert session.node.started
        assert [o for o in out if isinstance(o, Actuate)], "tracking without a setpoint"


@pytest.mark.parametrize(
    ("source", "trigger"),
    [pair for pair in itertools.product(Phase, Trigger) if pair not in TRANSITIONS],
    ids=lambda v: v.name,
)
def test_a_trigger_without_a_row_changes_nothing(config, caplog, source, trigger):
    session = session_in(config, source)
    with caplog.at_level("INFO", logger="guidance"):
        session._fire(trigger)
    assert session.phase is source
    assert not caplog.records
    assert not [o for o in session._outbox if not isinstance(o, Heartbeat)]


def test_every_phase_says_what_a_tick_sends():
    assert set(TICK_SENDS) == set(Phase)
    assert TICK_SENDS[Phase.TRACKING] is Sends.LAW
    assert [p for p, s in TICK_SENDS.items() if s is Sends.LAW] == [Phase.TRACKING]


# Invariants under random events ------------------------------------------------------------

# A step: how long until it [s], and what comes then.
STEP = st.tuples(
    st.floats(min_value=0.0, max_value=1.5),
    st.sampled_from(["armed", "disarmed", "states", "silence", "backward", "stale"]),
)


@dataclass
class Run:
    """A real-time session on a fake clock with a vehicle whose clock is ours."""

    session: GuidanceSession
    now: float = 0.0
    vehicle_time: float = 0.0  # [s] its next state's time
    lost_at: float | None = None  # [s] when it last went from heard to lost
    failsafe_since_lost: bool = False
    log: list[tuple[float, Phase, Output]] = field(default_factory=list)

    def take(self, outputs: list[Output]) -> None:
        phase = self.session.phase
        for out in outputs:
            self.log.append((self.now, phase, out))
            if isinstance(out, Actuate):
                sp = out.setpoint
                if (sp.surge, sp.sway, sp.yaw) != (0.0, 0.0, 0.0):
                    assert phase is Phase.TRACKING, f"force {sp} sent in {phase}"
                if sp.failsafe and self.lost_at is not None:
                    self.failsafe_since_lost = True
            if not self.session.vehicle.heard_at > -math.inf:
                assert isinstance(out, Heartbeat | Status), f"{out} before any vehicle"

    def advance(self, until: float) -> None:
        """Poll at each wake-up up to ``until``, watching the loss of the vehicle."""
        polls_here = 0
        while True:
            t = min(self.session.next_wakeup(), until)
            polls_here = polls_here + 1 if t <= self.now else 0
            assert polls_here < 100, self._stuck()
            self.now = max(self.now, t)
            before = self.session.phase
            self.take(self.session.poll(self.now))
            if self.session.phase is Phase.VEHICLE_LOST and before is not Phase.VEHICLE_LOST:
                self.lost_at, self.failsafe_since_lost = self.now, False
            if (
                self.lost_at is not None
                and self.session.phase is Phase.VEHICLE_LOST
                and self.session.node.started
                and self.now > self.lost_at + 1.5 * T
            ):
                assert self.failsafe_since_lost, (
                    f"no failsafe setpoint after the loss at {self.lost_at}"
                )
            if t >= until:
                return

    def _stuck(self) -> str:
        s = self.session
        return (
            f"stuck at {self.now}: phase {s.phase}, beacon {s.beacon.next_wakeup()}, "
            f"schedule {s.schedule.next_wakeup()}, configurator {s.configurator.next_wakeup()}, "
            f"clock {s.clock.next_wakeup()}, heard {s.vehicle.heard_at}"
        )

    def state(self, time_s: float) -> None:
        state = VesselState(time_s, 0.1, -0.1, 0.0, 0.05, 0.0, 0.0)
        self.session.receive(StateReceived(state), self.now)
        self.take(self.session.poll(self.now))


@pytest.mark.slow  # a few hundred ticks an example
@given(steps=st.lists(STEP, min_size=1, max_size=12))
def test_random_events_keep_the_invariants(config, steps):
    session = GuidanceSession(config, ServiceOptions(arm=True, status_rate=2.0))
    session.start(0.0)
    run = Run(session)
    for gap, kind in steps:
        end = run.now + gap
        if kind == "states":  # a fresh state every period meanwhile
            while run.now + T <= end:
                run.advance(run.now + T - 0.002)
                run.vehicle_time = run.now
                run.state(run.vehicle_time)
        run.advance(end)
        if kind in ("armed", "disarmed"):
            session.receive(VehicleHeartbeat(armed=kind == "armed"), run.now)
            run.take(session.poll(run.now))
        elif kind == "backward":  # an old state: rejected, nothing moves
            run.state(run.vehicle_time - 0.5)
        elif kind == "stale":  # the latest state again
            run.state(run.vehicle_time)
    run.advance(run.now + HEARTBEAT_TIMEOUT + 2 * T)  # silence: the vehicle is lost
    if session.vehicle.heard_at > -math.inf:
        assert session.phase in (Phase.VEHICLE_LOST, Phase.NO_VEHICLE)
