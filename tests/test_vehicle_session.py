"""The SITL vehicle's session on a fake clock: no sockets, no sleeps."""

from __future__ import annotations

import pytest

from plant_sim.scenario import Scenario
from plant_sim.session import (
    LOCKSTEP_RESEND,
    CommandReceived,
    Output,
    PeerHeartbeat,
    Rejected,
    SendAck,
    SendHeartbeat,
    SendState,
    SendText,
    SetpointReceived,
    VehicleSession,
)
from plant_sim.vehicle import SimulatedVessel
from protocol.constants import MavCmd, MavResult
from protocol.types import ForceSetpoint

GUIDANCE = (1, 191)


def session(paper: Scenario, lockstep: bool, duration: float = 10.0) -> VehicleSession:
    s = VehicleSession(paper, SimulatedVessel(paper), lockstep=lockstep, duration=duration)
    s.start(0.0)
    return s


def states(outs: list[Output]) -> list[float]:
    return [o.state.time_s for o in outs if isinstance(o, SendState)]


def arm(s: VehicleSession, now: float) -> list[Output]:
    s.receive(CommandReceived(MavCmd.COMPONENT_ARM_DISARM, 1.0, 0.0, GUIDANCE), now)
    return s.poll(now)


def test_arming_is_acknowledged_and_a_bad_parameter_denied(paper):
    s = session(paper, lockstep=True)
    s.receive(CommandReceived(MavCmd.COMPONENT_ARM_DISARM, 0.5, 0.0, GUIDANCE), 0.0)
    outs = arm(s, 0.01)
    acks = [(o.result, o.reply_to) for o in s.poll(0.0) + outs if isinstance(o, SendAck)]
    assert acks == [(MavResult.DENIED, GUIDANCE), (MavResult.ACCEPTED, GUIDANCE)]
    assert s.vessel.armed
    assert any(isinstance(o, SendHeartbeat) and o.armed for o in outs)


def test_a_held_setpoint_times_out_after_half_a_second_to_zero_force(paper, caplog):
    s = session(paper, lockstep=False)
    arm(s, 0.0)
    sp = ForceSetpoint(0.1, 0.1, 1, 2.0, 0.0, 0.0, False)
    s.receive(SetpointReceived(sp), 0.1)
    timeout = paper.setpoint_timeout
    assert timeout == pytest.approx(0.5)
    s.poll(0.1 + timeout - 0.01)
    assert s.vessel.applied_force(s.vessel.t) == (2.0, 0.0, 0.0)
    with caplog.at_level("INFO", logger="plant_sim"):
        outs = s.poll(0.1 + timeout + 0.01)
    assert s.vessel.applied_force(s.vessel.t) == (0.0, 0.0, 0.0)
    texts = [o.text for o in outs if isinstance(o, SendText)]
    assert any("timeout" in t for t in texts), texts
    milestones = [getattr(r, "event", None) for r in caplog.records]
    assert milestones[-1] == "setpoint_timeout" and milestones.count("setpoint_timeout") == 1
    assert s.vessel.counters.timeouts == 1


def test_lockstep_resends_the_state_until_a_setpoint_on_it_steps_time(paper):
    s = session(paper, lockstep=True)
    arm(s, 0.0)
    assert states(s.poll(0.001)) == []  # sent at arm time already
    assert s.next_wakeup() == pytest.approx(LOCKSTEP_RESEND)
    assert states(s.poll(LOCKSTEP_RESEND)) == [0.0]
    # A setpoint on another state does not step; one on the current state does, at once.
    s.receive(SetpointReceived(ForceSetpoint(0.06, 0.5, 1, 1.0, 0.0, 0.0, False)), 0.06)
    assert s.vessel.counters.setpoints_stale_seq == 1 and s.vessel.t == 0.0
    s.receive(SetpointReceived(ForceSetpoint(0.07, 0.0, 2, 1.0, 0.0, 0.0, False)), 0.07)
    assert states(s.poll(0.07)) == [pytest.approx(paper.guidance.period)]
    assert len(s.round_trips) == 1


def test_lockstep_ends_at_the_duration(paper):
    period = paper.guidance.period
    s = session(paper, lockstep=True, duration=3 * period)
    arm(s, 0.0)
    for k in range(4):
        t = k * period
        s.receive(SetpointReceived(ForceSetpoint(t, t, k + 1, 0.0, 0.0, 0.0, False)), 0.1 + k)
    assert s.done and s.vessel.t == pytest.approx(3 * period)


def test_a_new_peer_is_answered_at_once_and_rejections_counted(paper, caplog):
    s = session(paper, lockstep=True)
    s.poll(0.0)
    s.receive(PeerHeartbeat(1), 0.2)
    s.receive(PeerHeartbeat(1), 0.3)
    beats = [o for o in s.poll(0.3) if isinstance(o, SendHeartbeat)]
    assert len(beats) == 1
    with caplog.at_level("WARNING", logger="plant_sim"):
        for _ in range(3):
            s.receive(Rejected("signing rejected unsigned", "x", announce="signing rejected"), 0.4)
        s.receive(Rejected("setpoint rejected: surge", "NaN", setpoint=True), 0.4)
    outs = s.poll(0.4)
    assert [o.text for o in outs if isinstance(o, SendText)] == ["signing rejected"]
    c = s.vessel.counters
    assert (c.messages_rejected, c.setpoints_rejected) == (3, 1)
    assert len(caplog.records) == 2
