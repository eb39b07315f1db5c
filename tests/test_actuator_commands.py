"""Per-actuator commands: on the wire (GUIDANCE_ACTUATOR_SETPOINT, paired with the force
setpoint by seq), in the simulator (`plant_sim.actuators`: spin-up, turn rates, faults) and from
the operator (`service.operator`)."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant_sim.actuators import ActuatorPlant, faults_from_list
from plant_sim.closed_loop import run_scenario
from plant_sim.scenario import load_scenario
from plant_sim.vehicle import SimulatedVessel
from protocol import mapping
from protocol.mavlink import dialect, new_mav
from protocol.types import ActuatorSetpoint, ForceSetpoint, MessageRejected
from service.config.fields import ConfigError
from service.core.actuation import AllocatedActuation
from service.core.actuators import Actuator, ActuatorCommand, ActuatorKind, ActuatorSet
from service.core.allocation import Allocator
from service.operator import OperatorRequest, OperatorRequests, reconfigure
from service.vehicles.sitl import SitlVehicleCodec
from tests.conftest import FOUR_AZIMUTH
from tests.sitl_helpers import near_reference, scenario_file

K = ActuatorKind
DEG = math.pi / 180.0
ONE = ActuatorSet("one azimuth", (
    Actuator("az", K.AZIMUTH, -0.4, 0.0, 2.0, 0.0, thrust_rate=10.0, angle_rate=90 * DEG,
             forbidden=((170 * DEG, 190 * DEG),)),
))  # fmt: skip
PAIR = ActuatorSet("a main and a tunnel", (
    Actuator("main", K.PROPELLER, -0.5, 0.0, 2.0, 1.0, thrust_rate=4.0),
    Actuator("bow", K.TUNNEL, 0.5, 0.0, 1.0, 1.0, thrust_rate=4.0, angle=90 * DEG),
))  # fmt: skip


def wire(msg: Any) -> Any:
    """``msg`` packed as system 1 and parsed again."""
    parsed = dialect.MAVLink(None).parse_char(msg.pack(new_mav(1, 1)))
    assert parsed is not None
    return parsed


# --- the wire --------------------------------------------------------------------------------


def test_actuator_commands_round_trip_and_pair_with_their_setpoint():
    sp = ActuatorSetpoint(time_s=3.25, seq=41, speeds=(0.5, -0.25), angles=(0.0, 1.0))
    msg = wire(mapping.encode_actuator_setpoint(new_mav(1, 1), sp, target_system=1,
                                                target_component=1))  # fmt: skip
    assert msg.count == 2 and all(math.isnan(v) for v in msg.speed[2:])
    back = mapping.decode_actuator_setpoint(msg, own_system=1, own_component=1)
    assert back.seq == 41 and back.speeds == (0.5, -0.25) and back.angles[0] == 0.0
    assert abs(back.angles[1] - 1.0) < 1e-7  # float32
    force = ForceSetpoint(3.25, 3.0, 41, 1.0, 0.0, 0.5, False, actuators=True)
    msg = wire(mapping.encode_force_setpoint(new_mav(1, 1), force, target_system=1,
                                             target_component=1))  # fmt: skip
    assert msg.flags == 4 and mapping.decode_force_setpoint(msg).actuators


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"count": 0}, r"GUIDANCE_ACTUATOR_SETPOINT\.count: expected an integer in \[1, 8\]"),
        ({"count": 9}, r"GUIDANCE_ACTUATOR_SETPOINT\.count"),
        ({"speed": [1.5] + [0.0] * 7}, r"GUIDANCE_ACTUATOR_SETPOINT\.speed\[0\]: .* \[-1, 1\]"),
        ({"angle": [0.0, math.nan] + [0.0] * 6}, r"GUIDANCE_ACTUATOR_SETPOINT\.angle\[1\]"),
        ({"target_system": 7}, r"GUIDANCE_ACTUATOR_SETPOINT\.target_system: expected 1"),
    ],
)
def test_bad_actuator_commands_are_rejected_naming_the_field(overrides, match):
    fields = {"time_usec": 1_000_000, "target_system": 1, "target_component": 1, "seq": 3,
              "count": 2, "speed": [0.1] * 8, "angle": [0.0] * 8} | overrides  # fmt: skip
    msg = wire(dialect.MAVLink_guidance_actuator_setpoint_message(**fields))
    with pytest.raises(MessageRejected, match=match):
        mapping.decode_actuator_setpoint(msg, own_system=1, own_component=1)


def test_the_sitl_codec_sends_the_commands_before_the_force_they_make():
    alloc = AllocatedActuation(Allocator(PAIR, 0.01))
    codec = SitlVehicleCodec(new_mav(1, 191), (1, 1), (1, 191))
    applied = alloc.apply((0.02, 0.01, 0.0))
    from service.events import Actuate

    sp = ForceSetpoint(1.0, 1.0, 7, *applied.force, False, actuators=True)
    msgs = codec.encode_actuate(Actuate(sp, command=applied.command))
    assert [m.get_type() for m in msgs] == ["GUIDANCE_ACTUATOR_SETPOINT", "GUIDANCE_FORCE_SETPOINT"]
    assert msgs[0].seq == msgs[1].seq == 7 and msgs[0].count == 2
    thrust = applied.command.commands[0].thrust
    assert msgs[0].speed[0] == pytest.approx(math.sqrt(thrust / 2.0), rel=1e-6)  # T = 2 n^2


# --- the simulator ---------------------------------------------------------------------------


def test_a_propeller_spins_up_at_its_rate_and_an_azimuth_turns_at_its_own():
    plant = ActuatorPlant(ONE)
    plant.command([ActuatorCommand(2.0, 45 * DEG)])
    for _ in range(10):  # 0.1 s
        plant.step(0.0, 0.01, 0.0)
    (s,) = plant.state
    assert s.thrust == pytest.approx(1.0) and s.angle == pytest.approx(9 * DEG)
    for _ in range(100):
        plant.step(0.0, 0.01, 0.0)
    assert plant.state[0] == pytest.approx((2.0, 45 * DEG))


def test_an_azimuth_turns_the_short_way_across_the_back():
    a = ONE.actuators[0]
    s = a.respond(ActuatorCommand(0.0, 175 * DEG), ActuatorCommand(0.0, -175 * DEG), 0.01)
    assert s.angle == pytest.approx(175.9 * DEG)  # up through 180, not down through 0


def test_the_hull_gets_the_force_at_the_middle_of_the_step():
    plant = ActuatorPlant(PAIR)
    plant.command([ActuatorCommand(0.04, 0.0), ActuatorCommand(0.0, 0.0)])
    tau = plant.step(0.0, 0.01, 0.0)  # 4 N/s: 0.02 N at 5 ms, 0.04 N at 10 ms
    assert tau == pytest.approx((0.02, 0.0, 0.0))
    assert plant.state[0].thrust == pytest.approx(0.04)


def test_a_failed_actuator_makes_nothing_over_its_window_then_works_again():
    faults = faults_from_list([{"actuator": "bow", "start": 1.0, "end": 2.0}], "f", PAIR)
    plant = ActuatorPlant(PAIR, faults)
    plant.state = (ActuatorCommand(1.0, 0.0), ActuatorCommand(1.0, 0.0))
    plant.target = plant.state
    assert plant.step(0.5, 0.01, 0.0) == pytest.approx((1.0, 1.0, 0.5))
    assert plant.step(1.5, 0.01, 0.0) == pytest.approx((1.0, 0.0, 0.0))  # bow failed
    assert plant.step(2.0, 0.01, 0.0) == pytest.approx((1.0, 1.0, 0.5))


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ([{"actuator": "stern", "start": 1.0}], r"f\[0\]\.actuator: 'stern' is not one of"),
        ([{"actuator": "bow", "start": 5.0, "end": 2.0}], r"f\[0\]\.end: must be after start"),
        ([{"actuator": "bow"}], r"f\[0\]"),
        ({"actuator": "bow"}, r"f: expected a list"),
    ],
)
def test_a_bad_actuator_fault_is_one_line_naming_the_field(spec, message):
    with pytest.raises(ConfigError, match=message):
        faults_from_list(spec, "f", PAIR)


def test_faults_need_actuators_to_fail(tmp_path):
    path = scenario_file(tmp_path, simulation__actuator_faults=[{"actuator": "a", "start": 1}])
    with pytest.raises(ConfigError, match=r"simulation\.actuator_faults: needs guidance"):
        load_scenario(path)


def _vessel(tmp_path) -> SimulatedVessel:
    sc = load_scenario(scenario_file(tmp_path, base=FOUR_AZIMUTH))
    vessel = SimulatedVessel(sc)
    vessel.set_armed(True)
    return vessel


def test_the_vehicle_applies_the_commands_of_the_setpoint_s_seq_and_holds_them_if_lost(tmp_path):
    vessel = _vessel(tmp_path)
    n = len(vessel.actuators.actuators.actuators)
    speeds = (0.5,) * n
    angles = tuple(a.angle for a in vessel.actuators.actuators.actuators)
    vessel.on_actuators(ActuatorSetpoint(0.0, 1, speeds, angles))
    vessel.on_setpoint(ForceSetpoint(0.0, 0.0, 1, 0.0, 0.0, 0.0, False, actuators=True), 0.0)
    vessel.advance(0.4)  # 0.75 N each, reached in 50 ms at 15 N/s (within the 0.5 s timeout)
    assert all(s.thrust == pytest.approx(0.75) for s in vessel.actuators.state)
    # The next setpoint's commands lost on the link: the last ones are held, and counted
    vessel.on_setpoint(ForceSetpoint(0.4, 0.4, 2, 0.0, 0.0, 0.0, False, actuators=True), 0.4)
    vessel.advance(0.8)
    assert vessel.counters.actuators_missing == 1
    assert all(s.thrust == pytest.approx(0.75) for s in vessel.actuators.state)
    # A failsafe spins them down
    vessel.on_setpoint(ForceSetpoint.zero_failsafe(0.8, 0.8, 3), 0.8)
    vessel.advance(1.2)
    assert all(s.thrust == 0.0 for s in vessel.actuators.state)


def test_commands_for_another_actuator_set_are_rejected(tmp_path):
    vessel = _vessel(tmp_path)
    vessel.on_actuators(ActuatorSetpoint(0.0, 1, (0.5,), (0.0,)))
    assert vessel.counters.setpoints_rejected == 1


# --- the allocation's turning, the operator -----------------------------------------------------


def test_an_idle_azimuth_turns_toward_where_it_would_help_and_around_its_forbidden_sector():
    alloc = Allocator(ONE, 0.01)
    alloc.reset([ActuatorCommand(0.0, 120 * DEG)])  # idle, pushing aft to starboard
    c, s = math.cos(-120 * DEG), math.sin(-120 * DEG)
    out = alloc.allocate((c, s, -0.4 * s))  # its force at -120 deg (aft to port) is wanted
    # Within this tick it can push only within 0.9 deg of 120 deg, which does not help: it
    # stays idle but turns, the long way round (the short way crosses 170-190 deg)
    assert out.commands[0].thrust == 0.0
    assert out.commands[0].angle == pytest.approx(119.1 * DEG)
    alloc.reset([ActuatorCommand(0.0, 60 * DEG)])
    out = alloc.allocate((0.0, -1.0, 0.4))  # to port wanted, -90 deg: the short way, down
    assert out.commands[0].thrust == 0.0
    assert out.commands[0].angle == pytest.approx(59.1 * DEG)


@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_the_turn_never_enters_a_forbidden_sector(start, target):
    from service.core.allocation import _crosses, _turn

    a = ONE.actuators[0]
    if a.in_forbidden(start):
        return
    turn = _turn(a, start, target)
    assert not _crosses(start, turn, 170 * DEG, 190 * DEG)


def test_the_operator_s_requests_change_the_allocation_and_bad_ones_say_why():
    actuation = AllocatedActuation(Allocator(PAIR, 0.01))
    reply, line = reconfigure(actuation, OperatorRequest("lose", "bow"), 12)
    assert line == (
        "actuator bow lost: allocating without it from tick 12; alone the actuators give surge "
        "-1.00..2.00 N, sway 0.00..0.00 N, yaw 0.00..0.00 N m; sway, yaw not alone"
    )
    assert reply["lost"] == ["bow"] and reply["not_alone"] == ["sway", "yaw"]
    assert reply["capacity"]["surge"] == [-1.0, 2.0]
    reply, line = reconfigure(actuation, OperatorRequest("restore", "bow"), 13)
    assert reply["lost"] == [] and line is not None and "restored" in line
    for request, error in (
        (OperatorRequest("lose", "stern"), "lose: 'stern' is not one of ['main', 'bow']"),
        (
            OperatorRequest("break", "bow"),
            "action: expected one of ['lose', 'restore'], got 'break'",
        ),
    ):
        reply, line = reconfigure(actuation, request, 14)
        assert reply == {"error": error} and line is None
    reply, _ = reconfigure(None, OperatorRequest("lose", "bow"), 1)
    assert "does not allocate" in reply["error"]


def test_a_malformed_query_is_answered_without_waiting_for_the_loop():
    requests = OperatorRequests(Allocator(PAIR, 0.01))
    assert "expected one of lose=NAME" in requests.submit({"lose": "a", "restore": "b"})["error"]
    assert "expected one of" in requests.submit({"drop": "a"})["error"]
    assert "did not take" in requests.submit({"lose": "a"}, timeout=0.01)["error"]


def test_in_process_a_fault_reported_tracks_better_than_one_unreported(tmp_path):
    """The plant's azimuth fails at 10 s: the service allocating to it still tracks worse
    (the observer takes the missing force for a disturbance) than the service told at the
    next tick (the SITL's twin: tests/test_actuator_loss.py)."""
    sc = load_scenario(near_reference(
        tmp_path, 40.0, base=FOUR_AZIMUTH, simulation__steady_window=[30.0, 40.0],
        simulation__actuator_faults=[{"actuator": "fore_stbd", "start": 10.0}],
    ))  # fmt: skip
    rms = {}
    for told in (False, True):
        g = sc.guidance
        actuation = AllocatedActuation(Allocator(g.actuators, g.period))
        errors: list[float] = []

        def record(tick, actuation=actuation, told=told, errors=errors) -> None:
            if told and tick.k == 1001:
                actuation.allocator.lose("fore_stbd")
            if tick.t >= 30.0:
                errors.append(math.hypot(tick.x[0] - tick.ref.pos[0], tick.x[1] - tick.ref.pos[1]))

        run_scenario(sc, record, actuation=actuation)
        rms[told] = math.sqrt(sum(e * e for e in errors) / len(errors))
    assert rms[True] < 0.75 * rms[False], rms  # measured 2.8 mm against 4.6 mm
