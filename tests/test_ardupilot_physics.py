"""The omni CyberShip II behind ArduPilot's JSON backend: forces, IMU, frames, log rows."""

from __future__ import annotations

import math

import pytest

from plant_sim.ardupilot.cli import build_physics, scenario_frame
from plant_sim.ardupilot.json_backend import ServoPacket, build_servo_packet, parse_servo_packet
from plant_sim.ardupilot.physics import GRAVITY, DelayedDisturbance, OmniBoatPhysics
from plant_sim.disturbance import NoDisturbance
from plant_sim.scenario import Scenario
from service.core.model import VesselParameters, coriolis_damping_force
from service.core.thrusters import Efforts, ThrusterFrame, force_from_pwm, mix
from service.record.timeseries import COLUMNS

RATE = 400  # [Hz] ArduPilot's physics frame rate with SCHED_LOOP_RATE 400


@pytest.fixture(scope="module")
def frame(paper: Scenario) -> ThrusterFrame:
    return scenario_frame(paper)


def physics_at_rest(vessel: VesselParameters, frame: ThrusterFrame) -> OmniBoatPhysics:
    return OmniBoatPhysics(vessel, frame, NoDisturbance(), (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def packet(count: int, motor_pwm: tuple[int, ...] = (1500,) * 4) -> ServoPacket:
    return parse_servo_packet(build_servo_packet(RATE, count, [*motor_pwm, *[0] * 12]))


def run(
    physics: OmniBoatPhysics, motor_pwm: tuple[int, ...], seconds: float, start: int = 0
) -> int:
    n = round(seconds * RATE)
    for k in range(start, start + n):
        physics.on_packet(packet(k, motor_pwm))
    return start + n


def test_a_level_boat_at_rest_reads_minus_g(vessel: VesselParameters, frame: ThrusterFrame) -> None:
    phys = physics_at_rest(vessel, frame)
    state = phys.on_packet(packet(0))
    assert state.accel_body == (0.0, 0.0, -GRAVITY)
    assert GRAVITY == 9.80665
    assert state.gyro == (0.0, 0.0, 0.0)
    assert state.timestamp == pytest.approx(1 / RATE)
    assert state.position == (0.0, 0.0, 0.0)


def test_a_resend_does_not_step(vessel: VesselParameters, frame: ThrusterFrame) -> None:
    phys = physics_at_rest(vessel, frame)
    pwm = mix(frame, Efforts(0.5, 0.0, 0.0)).pwm_us
    first = phys.on_packet(packet(0, pwm))
    again = phys.on_packet(packet(0, pwm))
    assert again == first
    assert phys.counters.resends == 1 and phys.counters.frames == 1
    assert phys.on_packet(packet(1, pwm)).timestamp == pytest.approx(2 / RATE)


def test_constant_thrust_reaches_the_models_steady_speed(
    vessel: VesselParameters, frame: ThrusterFrame
) -> None:
    pwm = mix(frame, Efforts(0.2, 0.0, 0.0)).pwm_us
    tau_x = force_from_pwm(frame, pwm)[0]
    phys = physics_at_rest(vessel, frame)
    run(phys, pwm, 60.0)
    u = phys.x[3]
    # Steady surge: d11(u) u = X.
    assert coriolis_damping_force(vessel, u, 0.0, 0.0)[0] == pytest.approx(tau_x, rel=1e-6)
    state = phys.report()
    assert state.velocity[0] == pytest.approx(u) and abs(state.velocity[1]) < 1e-12
    assert abs(state.accel_body[0]) < 1e-6  # no acceleration left
    assert state.position[0] > 10.0 and abs(state.position[1]) < 1e-9  # went north (psi 0)


def test_sway_and_yaw_efforts_move_starboard_and_turn_starboard(
    vessel: VesselParameters, frame: ThrusterFrame
) -> None:
    phys = physics_at_rest(vessel, frame)
    run(phys, mix(frame, Efforts(0.0, 0.3, 0.0)).pwm_us, 5.0)
    assert phys.x[4] > 0.05 and phys.x[1] > 0.1  # v > 0, east of the start
    phys = physics_at_rest(vessel, frame)
    run(phys, mix(frame, Efforts(0.0, 0.0, 0.3)).pwm_us, 5.0)
    assert phys.x[5] > 0.1 and phys.x[2] > 0.3  # r > 0: bow to starboard
    assert phys.report().gyro[2] == phys.x[5]


def test_specific_force_in_a_steady_turn_is_the_centripetal_acceleration(
    vessel: VesselParameters, frame: ThrusterFrame
) -> None:
    # A gentle turn (at large yaw efforts this model's Coriolis terms drive u negative).
    pwm = mix(frame, Efforts(0.2, 0.0, 0.02)).pwm_us
    phys = physics_at_rest(vessel, frame)
    run(phys, pwm, 120.0)
    _, _, _, u, v, r = phys.x
    ax, ay, az = phys.report().accel_body
    u_dot, v_dot, r_dot = phys.body_acceleration()
    assert max(abs(u_dot), abs(v_dot), abs(r_dot)) < 1e-6  # steady
    assert ax == pytest.approx(-r * v, abs=1e-6)
    assert ay == pytest.approx(r * u, abs=1e-6)  # toward the centre of the turn (starboard)
    assert u > 0.1 and r > 0.1 and ay > 0.05 and az == -GRAVITY
    # Steady circle: |a| = speed x turn rate, pointing at the centre (normal to the velocity).
    assert math.hypot(ax, ay) == pytest.approx(math.hypot(u, v) * r)
    assert ax * u + ay * v == pytest.approx(0.0, abs=1e-9)
    # NED velocity's direction is the course: heading plus the drift angle.
    vn, ve, _ = phys.report().velocity
    assert math.atan2(ve, vn) == pytest.approx(
        math.atan2(math.sin(phys.x[2] + math.atan2(v, u)), math.cos(phys.x[2] + math.atan2(v, u)))
    )


def test_specific_force_includes_the_acceleration_from_rest(
    vessel: VesselParameters, frame: ThrusterFrame
) -> None:
    pwm = mix(frame, Efforts(0.5, 0.0, 0.0)).pwm_us
    phys = physics_at_rest(vessel, frame)
    state = phys.on_packet(packet(0, pwm))
    tau_x = force_from_pwm(frame, pwm)[0]
    # Just after the start: u_dot ~ X / m11.
    assert state.accel_body[0] == pytest.approx(tau_x / vessel.m11, rel=1e-2)


def test_the_disturbance_starts_when_asked(vessel: VesselParameters, frame: ThrusterFrame) -> None:
    class Constant:
        def __call__(self, t: float) -> tuple[float, float, float]:
            return (1.0, 0.0, 0.0)

    b = DelayedDisturbance(Constant(), 2.0)
    phys = OmniBoatPhysics(vessel, frame, b, (0.0,) * 6)
    n = run(phys, (1500,) * 4, 1.9)
    assert phys.x[3] == 0.0
    run(phys, (1500,) * 4, 1.0, n)
    assert phys.x[3] > 0.0


def test_log_rows_are_timeseries_rows_of_the_truth(paper: Scenario) -> None:
    rows: list[tuple[float, ...]] = []
    phys = build_physics(paper, log_period=0.01)
    phys.row_sink = lambda row: rows.append(tuple(row))
    run(phys, (1600, 1600, 1600, 1600), 1.0)
    assert len(rows) == 100
    assert all(len(r) == len(COLUMNS) for r in rows)
    t = [r[0] for r in rows]
    assert t[1] - t[0] == pytest.approx(0.01)
    first = dict(zip(COLUMNS, rows[0], strict=True))
    assert (first["x"], first["y"], first["psi"]) == pytest.approx(paper.eta0)
    assert math.isnan(first["x_d"]) and math.isnan(first["bhat_surge"])
    assert first["b_surge"] == pytest.approx(1.3)  # the paper's b(0)
    later = dict(zip(COLUMNS, rows[50], strict=True))
    assert later["tau_surge"] == pytest.approx(force_from_pwm(phys.frame, (1600,) * 4)[0])
