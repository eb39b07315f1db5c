"""ArduPilot's JSON SITL backend codec: servo packets in, sensor lines out, hostile bytes."""

from __future__ import annotations

import json
import math
import re
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant_sim.ardupilot.json_backend import (
    MAGIC_16,
    MAGIC_32,
    BadDatagram,
    FrameTracker,
    PhysicsState,
    build_reply,
    build_servo_packet,
    euler_to_quaternion,
    json_port,
    parse_servo_packet,
)

STATE = PhysicsState(
    timestamp=12.5,
    gyro=(0.0, 0.0, 0.1),
    accel_body=(0.2, -0.05, -9.80665),
    position=(1.0, 2.0, 0.0),
    velocity=(0.3, 0.4, 0.0),
    attitude=(0.0, 0.0, 0.7),
)


def test_16_channel_packet_is_40_bytes_with_its_magic() -> None:
    pwm = [1100 + i for i in range(16)]
    data = build_servo_packet(400, 7, pwm)
    assert len(data) == 40
    assert struct.unpack_from("<HHI", data) == (MAGIC_16, 400, 7)
    packet = parse_servo_packet(data)
    assert (packet.frame_rate, packet.frame_count, packet.pwm) == (400, 7, tuple(pwm))


def test_32_channel_packet_is_72_bytes_with_its_magic() -> None:
    pwm = [1500] * 32
    data = build_servo_packet(1200, 2**32 - 1, pwm)
    assert len(data) == 72
    assert struct.unpack_from("<H", data) == (MAGIC_32,)
    assert parse_servo_packet(data).pwm == tuple(pwm)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", r"size 0 bytes"),
        (b"hello", r"size 5 bytes \(servo packets are 40 or 72\)"),
        (build_servo_packet(400, 1, [1500] * 16) + b"\0", r"size 41 bytes"),
        (struct.pack("<HHI16H", MAGIC_32, 400, 1, *[1500] * 16), r"magic 29569 in a 40-byte"),
        (struct.pack("<HHI32H", MAGIC_16, 400, 1, *[1500] * 32), r"magic 18458 in a 72-byte"),
        (struct.pack("<HHI16H", 0, 400, 1, *[1500] * 16), r"magic 0"),
        (build_servo_packet(0, 1, [1500] * 16), r"frame_rate 0"),
    ],
)
def test_wrong_sizes_and_magic_are_rejected_with_a_reason(data: bytes, reason: str) -> None:
    with pytest.raises(BadDatagram, match=reason):
        parse_servo_packet(data)


@given(st.binary(max_size=200))
def test_hostile_bytes_either_parse_or_raise_bad_datagram(data: bytes) -> None:
    try:
        packet = parse_servo_packet(data)
    except BadDatagram as exc:
        assert exc.reason
    else:
        assert len(data) in (40, 72) and packet.frame_rate > 0


def test_a_repeated_frame_count_is_a_resend() -> None:
    tracker = FrameTracker()
    a = parse_servo_packet(build_servo_packet(400, 5, [1500] * 16))
    b = parse_servo_packet(build_servo_packet(400, 6, [1600] * 16))
    assert tracker.is_new(a)
    assert not tracker.is_new(a)
    assert tracker.is_new(b)
    assert not tracker.is_new(b)
    assert tracker.resends == 2
    assert tracker.is_new(a)  # ArduPilot restarted: counting again is new


def test_reply_is_one_json_line_without_spaces_after_colons() -> None:
    line = build_reply(STATE)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    text = line.decode()
    assert ": " not in text and ", " not in text
    doc = json.loads(text)
    assert doc["timestamp"] == 12.5
    assert doc["imu"]["gyro"] == [0.0, 0.0, 0.1]
    assert doc["imu"]["accel_body"] == [0.2, -0.05, -9.80665]
    assert doc["position"] == [1.0, 2.0, 0.0]
    assert doc["velocity"] == [0.3, 0.4, 0.0]
    assert doc["attitude"] == [0.0, 0.0, 0.7]
    assert "quaternion" not in doc


def test_reply_is_read_by_sim_json_parser_rules() -> None:
    # SIM_JSON::parse_sensors: strstr(section), then strstr(key) after it, then skip the key
    # and 2 characters ('":') and read the value there.
    text = build_reply(STATE).decode()
    for section, key, expected in [
        ("", "timestamp", "12.5"),
        ("imu", "gyro", "[0.0,"),
        ("imu", "accel_body", "[0.2,"),
        ("", "position", "[1.0,"),
        ("", "velocity", "[0.3,"),
        ("", "attitude", "[0.0,"),
    ]:
        p = text.find(section) + len(section) + 1 if section else 0
        p = text.find(key, p)
        assert p >= 0
        assert text[p + len(key) + 2 :].startswith(expected), key


def test_quaternion_reply() -> None:
    doc = json.loads(build_reply(STATE, quaternion=True))
    w, x, y, z = doc["quaternion"]
    assert "attitude" not in doc
    assert (w, x, y, z) == pytest.approx((math.cos(0.35), 0.0, 0.0, math.sin(0.35)))
    assert sum(q * q for q in euler_to_quaternion(0.1, -0.2, 3.0)) == pytest.approx(1.0)


def test_a_non_finite_state_is_not_sent() -> None:
    bad = PhysicsState(1.0, (math.nan, 0.0, 0.0), (0.0, 0.0, -9.8), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="not finite"):
        build_reply(bad)


def test_json_port_follows_the_instance() -> None:
    assert json_port(0) == 9002
    assert json_port(3) == 9032


def test_numbers_keep_full_precision() -> None:
    state = PhysicsState(1 / 3, (0, 0, 0), (0, 0, -9.80665), (123456.789012345, 0, 0), (0, 0, 0),
                         (0, 0, 0))  # fmt: skip
    text = build_reply(state).decode()
    assert re.search(r'"timestamp":0\.3333333333333333,', text)
    assert json.loads(text)["position"][0] == 123456.789012345
