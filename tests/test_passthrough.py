"""RC passthrough (`service.core.passthrough`): the service's allocation drives each actuator of an
ArduPilot boat through RC9-RC16, and the ArduPilot physics reads the servo outputs back through
the same map."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant_sim.actuators import ActuatorPlant
from plant_sim.ardupilot.json_backend import ServoPacket
from plant_sim.ardupilot.physics import DelayedDisturbance, OmniBoatPhysics
from protocol.mavlink import new_mav
from protocol.types import ForceSetpoint
from service.config.actuators import load_actuator_set
from service.config.guidance import load_guidance
from service.core.actuation import AllocatedCommands, PassthroughActuation
from service.core.actuators import Actuator, ActuatorCommand, ActuatorKind, ActuatorSet
from service.core.errors import ParameterError
from service.core.passthrough import channel_count, commands_for_pwm, pwm_for_commands
from service.events import Actuate
from service.vehicles.ardupilot import ArduPilotRoverCodec
from tests.conftest import ROOT

K = ActuatorKind
DEG = math.pi / 180.0
AS_BUILT = load_actuator_set(ROOT / "deploy" / "actuators" / "cybership2-as-built.yaml")
OMNI = load_actuator_set(ROOT / "deploy" / "actuators" / "cybership2-omni-thrusters.yaml")
PASSTHROUGH = ROOT / "deploy" / "ardupilot" / "paper-passthrough.yaml"


def test_each_actuator_takes_a_speed_channel_and_an_angled_one_an_angle_channel():
    assert channel_count(AS_BUILT) == 5  # two mains with rudders, a tunnel
    assert channel_count(OMNI) == 4
    commands = (ActuatorCommand(2.0, 35 * DEG), ActuatorCommand(-1.0, -17.5 * DEG),
                ActuatorCommand(0.0))  # fmt: skip
    assert pwm_for_commands(AS_BUILT, commands) == (1900, 1900, 1100, 1300, 1500)


def test_more_actuators_than_rc9_to_rc16_is_one_line():
    azimuths = ActuatorSet("five azimuths", tuple(
        Actuator(f"az{i}", K.AZIMUTH, 0.0, 0.0, 1.0, 0.0) for i in range(5)
    ))  # fmt: skip
    with pytest.raises(ParameterError, match=r"needs 10 RC channels; passthrough has RC9-RC16"):
        channel_count(azimuths)


@given(st.lists(st.tuples(st.floats(-1.0, 2.0), st.floats(-35.0, 35.0)), min_size=3, max_size=3))
def test_commands_survive_the_pwm_to_its_resolution(values):
    commands = tuple(ActuatorCommand(t, a * DEG) for t, a in values)
    back = commands_for_pwm(AS_BUILT, pwm_for_commands(AS_BUILT, commands))
    for act, c, b in zip(AS_BUILT.actuators, commands, back, strict=True):
        assert b is not None
        # Half a 1/400 speed step, through T = T_max n^2 (dT/dn <= 2 T_max)
        expected = min(max(c.thrust, -act.max_astern), act.max_forward)
        assert abs(b.thrust - expected) <= max(act.max_forward, act.max_astern) / 400 + 1e-9
        if act.kind is K.PROPELLER_RUDDER:
            assert abs(b.angle - c.angle) <= act.angle_limit / 400


def test_no_signal_and_arduPilot_s_boot_outputs_are_no_command():
    # 0 us: RC released or timed out (SITL's receiver holds RC9-16 at 0); 1000 us: output 1
    # while ArduPilot boots, before the service (measured)
    assert commands_for_pwm(OMNI, (0, 1000, 1500, 2000)) == (None, None, ActuatorCommand(0.0), None)


def test_the_arduPilot_codec_sends_each_actuator_on_rc9_on_and_releases_them_in_failsafe():
    config = load_guidance(PASSTHROUGH)
    actuation = ArduPilotRoverCodec.actuation(config)
    assert isinstance(actuation, PassthroughActuation)
    codec = ArduPilotRoverCodec(new_mav(1, 191), (1, 1), (1, 191))
    applied = actuation.apply((1.0, 0.5, 0.2))
    assert isinstance(applied.command, AllocatedCommands)
    # What the observer is told is what the rounded PWM makes
    rounded = commands_for_pwm(OMNI, pwm_for_commands(OMNI, applied.command.commands))
    assert applied.force == pytest.approx(OMNI.force(rounded), abs=1e-12)
    assert applied.force == pytest.approx((1.0, 0.5, 0.2), abs=0.02)
    sp = ForceSetpoint(1.0, 1.0, 5, *applied.force, False, actuators=True)
    (msg,) = codec.encode_actuate(Actuate(sp, command=applied.command))
    channels = [getattr(msg, f"chan{i}_raw") for i in range(1, 19)]
    assert channels[:8] == [65535] * 8  # ch1-8 left alone
    assert channels[8:12] == list(pwm_for_commands(OMNI, applied.command.commands))
    assert channels[12:] == [0] * 6  # ignored
    (msg,) = codec.encode_actuate(Actuate(ForceSetpoint.zero_failsafe(2.0, 2.0, 6)))
    channels = [getattr(msg, f"chan{i}_raw") for i in range(1, 19)]
    assert channels[8:16] == [65534] * 8  # released: back to the radio
    assert channels[0] == channels[2] == channels[3] == 0


def test_the_arduPilot_physics_drives_the_actuators_from_the_servo_outputs():
    config = load_guidance(PASSTHROUGH)
    physics = OmniBoatPhysics(
        config.nominal, None, DelayedDisturbance(lambda t: (0.0, 0.0, 0.0), math.inf),
        (0.0,) * 6, actuators=ActuatorPlant(OMNI),
    )  # fmt: skip
    commands = (ActuatorCommand(3.5), ActuatorCommand(-7.0), ActuatorCommand(0.0),
                ActuatorCommand(7.0))  # fmt: skip
    pwm = pwm_for_commands(OMNI, commands)
    physics.on_packet(ServoPacket(800, 1, (*pwm, *(0,) * 12)))
    assert physics.tau == pytest.approx(OMNI.force(commands))  # linear, no spin-up
