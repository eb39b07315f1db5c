"""The omni frame model against ArduPilot's measured mixing, its own inverse, and bad frames."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.config.fields import ConfigError
from service.config.frame import frame_from_mapping, load_frame
from service.core.errors import ParameterError
from service.core.thrusters import (
    Efforts,
    PwmCurve,
    RcInput,
    Thruster,
    ThrusterFrame,
    efforts_for_force,
    efforts_from_rc,
    force_from_efforts,
    force_from_rc,
    max_force,
    mix,
    rc_override_for_efforts,
    rc_override_for_force,
    scaled_throttle,
)
from tests.conftest import CYBERSHIP2

FRAME = load_frame(CYBERSHIP2)
assert FRAME is not None
TRIM = 1500  # [us]


def pwm_for_rc(steering: int = TRIM, throttle: int = TRIM, lateral: int = TRIM) -> tuple[int, ...]:
    return mix(FRAME, efforts_from_rc(FRAME, steering, throttle, lateral)).pwm_us


def test_mixer_reproduces_the_measured_omnix_outputs_at_1800_us() -> None:
    # docs/ardupilot.md, measured on ArduPilot master 90700977c5 SITL with FRAME_TYPE 2.
    assert pwm_for_rc(throttle=1800) == (1785, 1785, 1785, 1785)
    assert pwm_for_rc(steering=1800) == (1213, 1213, 1787, 1787)
    assert pwm_for_rc(lateral=1800) == (1215, 1785, 1215, 1785)
    assert pwm_for_rc() == (TRIM,) * 4


def test_rc_input_dead_zone_and_integer_control_in() -> None:
    ch = RcInput()
    assert ch.control_in(1530, 100) == 0  # inside the 30 us dead zone
    assert ch.control_in(1470, 100) == 0
    assert ch.control_in(1531, 100) == 0  # 100/470: truncated
    assert ch.control_in(1535, 100) == 1  # 500/470
    assert ch.control_in(2000, 100) == 100
    assert ch.control_in(2200, 100) == 100  # constrained to RCn_MAX
    assert ch.control_in(1000, 4500) == -4500
    assert ch.control_in(1300, 100) == -(100 * 170 // 470)  # toward zero


def test_pwm_for_undoes_the_dead_zone() -> None:
    ch = RcInput()
    for level in range(-100, 101):
        assert ch.control_in(ch.pwm_for(level, 100), 100) == level
    assert ch.pwm_for(0.0, 100) == TRIM
    assert ch.pwm_for(0.4, 100) == TRIM  # nearest level is 0
    assert ch.pwm_for(1.0, 100) == 1535


def test_manual_skid_rescale_of_throttle_and_steering() -> None:
    # |t| + |s| > 1: Mode::get_pilot_desired_steering_and_throttle divides both by it.
    e = efforts_from_rc(FRAME, 2000, 2000, 2000)
    assert e.surge == pytest.approx(0.5)
    assert e.yaw == pytest.approx(0.5, rel=1e-6)
    assert e.sway == 1.0


def test_mixer_rescale_keeps_every_motor_within_one() -> None:
    out = mix(FRAME, Efforts(0.5, 0.5, 0.5))
    assert out.scale == pytest.approx(1 / 1.5)
    assert max(abs(o) for o in out.outputs) == pytest.approx(1.0)
    # o = t + s f_s + l f_l = (-0.5, 0.5, 0.5, 1.5), then all divided by 1.5
    assert out.outputs == pytest.approx((-1 / 3, 1 / 3, 1 / 3, 1.0))
    assert out.pwm_us == (1334, 1666, 1666, 2000)


def test_each_axis_alone_gives_a_pure_force_in_its_direction() -> None:
    x, y, n = force_from_efforts(FRAME, Efforts(0.5, 0.0, 0.0))
    assert x > 9.0 and abs(y) < 1e-9 and abs(n) < 1e-9  # forward
    x, y, n = force_from_efforts(FRAME, Efforts(0.0, 0.5, 0.0))
    assert y > 9.0 and abs(x) < 1e-9 and abs(n) < 1e-9  # starboard
    x, y, n = force_from_efforts(FRAME, Efforts(0.0, 0.0, 0.5))
    assert n > 5.0 and abs(x) < 1e-9 and abs(y) < 1e-9  # bow to starboard


def test_max_force_covers_the_papers_forces_with_margin() -> None:
    fx, fy, fn = max_force(FRAME)
    assert fx == pytest.approx(4 * 7.0 * math.cos(math.pi / 4))
    assert fy == pytest.approx(fx)
    assert fn == pytest.approx(4 * 7.0 * 0.62 * math.sin(math.pi / 4))
    # The paper's run peaks near 4.8 N, 6.9 N, 5.0 N m (not at once; together they use at most
    # 75 % of the mixer's range). Even all three at once would be within it.
    assert min(fx / 4.8, fy / 6.9, fn / 5.0) > 2.4
    assert 4.8 / fx + 6.9 / fy + 5.0 / fn < 1.0


@given(
    st.floats(-6.0, 6.0), st.floats(-6.0, 6.0), st.floats(-4.0, 4.0),
)  # fmt: skip
def test_force_to_pwm_to_force_round_trip_within_rounding(x: float, y: float, n: float) -> None:
    cmd = rc_override_for_force(FRAME, (x, y, n))
    assert not cmd.saturated  # |X|/19.8 + |Y|/19.8 + |N|/12.3 <= 0.93 here
    # What ArduPilot + the thrusters make of the PWM is the reported force ...
    assert force_from_rc(FRAME, cmd.steering_us, cmd.throttle_us, cmd.lateral_us) == cmd.force
    # ... and it is the desired one to the resolution: 1 % throttle and lateral (0.2 N per
    # axis), 1/4500 steering, plus the 1 us PWM truncation of each motor (0.04 N a motor).
    fx, fy, fn = max_force(FRAME)
    assert abs(cmd.force[0] - x) <= 0.01 * fx + 4 * 0.04
    assert abs(cmd.force[1] - y) <= 0.01 * fy + 4 * 0.04
    assert abs(cmd.force[2] - n) <= 0.01 * (fn / 4500 * 100) + 4 * 0.04 * 0.62


@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_efforts_for_force_inverts_the_linear_part(t: float, s: float, lat: float) -> None:
    total = abs(t) + abs(s) + abs(lat)
    scale = 1.0 if total <= 1.0 else 1.0 / total
    e = Efforts(t * scale, lat * scale, s * scale)
    tau = force_from_efforts(replace(FRAME), e)
    cmd = efforts_for_force(FRAME, tau)
    # force_from_efforts has the PWM truncation; the inverse is of the linear part.
    assert np.allclose(cmd.requested, e, atol=2.5e-3)


def test_saturation_scales_the_whole_force_and_says_so() -> None:
    cmd = efforts_for_force(FRAME, (30.0, 0.0, 10.0))
    assert cmd.saturated and cmd.scale < 1.0
    assert abs(cmd.applied.surge) + abs(cmd.applied.sway) + abs(cmd.applied.yaw) == (
        pytest.approx(1.0)
    )
    assert cmd.force[0] / cmd.force[2] == pytest.approx(3.0)  # direction kept
    rc = rc_override_for_force(FRAME, (30.0, 0.0, 10.0))
    assert rc.saturated
    assert mix(FRAME, rc.efforts).scale == pytest.approx(1.0, abs=0.02)


def test_rc_override_for_efforts_is_what_manual_applies() -> None:
    rc = rc_override_for_efforts(FRAME, Efforts(0.57, 0.0, 0.0))
    assert (rc.steering_us, rc.throttle_us, rc.lateral_us) == (TRIM, 1798, TRIM)
    assert rc.efforts == Efforts(0.57, 0.0, 0.0)


def test_thrust_expo_is_undone_by_arduPilots_scaled_throttle() -> None:
    expo = 0.6
    curved = replace(FRAME, thrust_expo=expo)
    for percent in (5.0, 20.0, 57.0, 100.0, -35.0):
        out = scaled_throttle(percent, expo)
        c = out / 100
        assert (1 - expo) * abs(c) + expo * c * c == pytest.approx(abs(percent) / 100, rel=1e-5)
    linear = force_from_efforts(FRAME, Efforts(0.4, 0.0, 0.0))[0]
    assert force_from_efforts(curved, Efforts(0.4, 0.0, 0.0))[0] == pytest.approx(linear, rel=0.01)
    assert scaled_throttle(50.0, 0.0) == 50.0


def test_asymmetric_thrusters_are_inverted_by_sign() -> None:
    weak = tuple(replace(th, max_reverse=3.5) for th in FRAME.thrusters)
    frame = replace(FRAME, thrusters=weak)
    for tau in ((2.0, -1.0, 0.5), (-3.0, 0.0, 0.0), (0.0, 2.0, -1.0)):
        cmd = efforts_for_force(frame, tau)
        assert np.allclose(cmd.force, tau)


def test_esc_dead_band_and_no_pulse() -> None:
    th = Thruster(0.0, 0.0, 0.0, 7.0, 5.0, PwmCurve(dead_band_us=25))
    assert th.thrust(1520) == 0.0
    assert th.thrust(2000) == 7.0
    assert th.thrust(1000) == -5.0
    assert th.thrust(1525 + 237.5) == pytest.approx(3.5)
    assert th.thrust(0) == 0.0  # no pulse: the output has not started


def thruster_item(**change: object) -> dict[str, object]:
    item: dict[str, object] = {
        "x": 0.5, "y": 0.12, "angle_deg": -45.0, "max_forward": 7.0, "max_reverse": 7.0,
    }  # fmt: skip
    item.update(change)
    return item


def frame_doc(**change: object) -> dict[str, object]:
    doc: dict[str, object] = {
        "type": "omniX",
        "thrusters": [
            thruster_item(),
            thruster_item(x=-0.5, angle_deg=45.0),
            thruster_item(x=-0.5, y=-0.12),
            thruster_item(y=-0.12, angle_deg=45.0),
        ],
    }
    doc.update(change)
    return doc


def test_frame_file_section_builds_the_same_frame() -> None:
    assert frame_from_mapping(frame_doc()).thrusters == FRAME.thrusters


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"type": "hexa"}, r"^frame\.type: expected one of omni3, omniX, omniplus"),
        ({"thrusters": [thruster_item()]}, r"^frame\.thrusters: omniX has 4 motors, got 1"),
        ({"thrust_expo": 1.5}, r"^frame\.thrust_expo: must be at most 1"),
        ({"speed": 3}, r"^frame\.speed: unknown field"),
        ({"rc": {"throttle": {"dead_zone_us": 600}}}, r"^frame\.rc\.throttle: need min_us <"),
        ({"pwm": {"trim_us": 900}}, r"^frame\.pwm: need min_us < trim_us"),
        ({"servo_channels": [1, 1, 2, 3]}, r"^frame\.servo_channels: expected 4 distinct"),
    ],
)
def test_bad_frame_sections_name_the_field(change: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        frame_from_mapping(frame_doc(**change))


def test_bad_thruster_fields_name_the_thruster() -> None:
    bad = frame_doc()
    bad["thrusters"][2] = thruster_item(max_reverse=-1.0)  # type: ignore[index]
    with pytest.raises(ConfigError, match=r"^frame\.thrusters\[2\]\.max_reverse: must be positive"):
        frame_from_mapping(bad)
    missing = frame_doc()
    missing["thrusters"][0] = {"x": 0.1}  # type: ignore[index]
    with pytest.raises(ConfigError, match=r"^frame\.thrusters\[0\]\.y: missing required field"):
        frame_from_mapping(missing)


def test_a_geometry_without_yaw_is_refused() -> None:
    # All four on the centreline, all pointing forward: no sway, no yaw.
    line = [thruster_item(y=0.0, angle_deg=0.0) for _ in range(4)]
    with pytest.raises(ConfigError, match=r"^frame\.thrusters: the geometry cannot produce"):
        frame_from_mapping(frame_doc(thrusters=line))


def test_model_errors_are_parameter_errors() -> None:
    with pytest.raises(ParameterError, match=r"^max_forward: must be positive \[N\]"):
        Thruster(0.0, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ParameterError, match=r"^thrusters: omni3 has 3 motors, got 4"):
        ThrusterFrame("omni3", FRAME.thrusters)
