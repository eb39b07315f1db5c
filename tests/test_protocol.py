"""Tests of the wire contract: dialect, generated module, mapping and links.

Every round trip goes through bytes: ``msg.pack(mav)`` and a fresh parser.
The socket tests use real UDP/TCP sockets on 127.0.0.1 only.
"""

from __future__ import annotations

import math
import os
import pickle
import re
import socket
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import all as all_dialect
from pymavlink.dialects.v20 import ardupilotmega

from protocol import generate, mapping
from protocol.mavlink import (
    MAVLINK2_MAGIC,
    LinkError,
    bound_address,
    dialect,
    new_mav,
    open_link,
)
from protocol.types import (
    FORCE_LIMIT,
    MOMENT_LIMIT,
    POSITION_LIMIT,
    SPEED_LIMIT,
    TIME_LIMIT,
    YAW_RATE_LIMIT,
    ForceSetpoint,
    GeodeticOrigin,
    GuidanceMode,
    GuidanceSetpointFlags,
    GuidanceStatus,
    GuidanceStatusFlags,
    MessageRejected,
    VesselState,
)

FLOAT32_RELATIVE_ERROR = 2.0**-24  # [-] half a float32 ulp, relative
FLOAT32_SMALLEST = 2.0**-149  # [-] smallest float32 subnormal
HEADING_TOLERANCE = 1.0e-6  # [rad] heading round trip through a float32 quaternion
TIME_QUANTUM = 0.5e-6  # [s] half a microsecond
INSIDE = 0.999  # [-] fraction of a limit used by generators of valid values
SETTINGS = settings(max_examples=150, deadline=None)
GUIDANCE_MESSAGES = ("GUIDANCE_FORCE_SETPOINT", "GUIDANCE_STATUS", "GUIDANCE_ACTUATOR_SETPOINT")

STATE = VesselState(time_s=12.5, x=120.0, y=-45.5, psi=0.7, u=1.5, v=-0.25, r=0.05)
SETPOINT = ForceSetpoint(
    time_s=12.52, state_time_s=12.5, seq=41, surge=250.0, sway=-30.0, yaw=12.5, failsafe=False
)
STATUS = GuidanceStatus(
    time_s=12.52,
    mode=GuidanceMode.TRACKING,
    flags=GuidanceStatusFlags.ARMED | GuidanceStatusFlags.STATE_VALID,
    err_x=0.25,
    err_y=-0.5,
    err_psi=0.01,
    bhat_surge=5.0,
    bhat_sway=-2.0,
    bhat_yaw=0.5,
    overruns=1,
    state_age=0.02,
    ticks=1252,
    rejected=3,
)
ORIGIN = GeodeticOrigin(lat_deg=63.4305, lon_deg=10.3951, alt_m=0.0)


def close_float32(decoded: float, sent: float) -> bool:
    """True if *decoded* is *sent* rounded to float32 (NaN matches NaN)."""
    if math.isnan(sent):
        return math.isnan(decoded)
    return abs(decoded - sent) <= abs(sent) * FLOAT32_RELATIVE_ERROR + FLOAT32_SMALLEST


def through_wire(msg: Any) -> Any:
    """Pack *msg* as system 1, parse it with a fresh parser and return the parsed message."""
    buf = msg.pack(new_mav(1, 1))
    assert buf[0] == MAVLINK2_MAGIC
    parsed = dialect.MAVLink(None).parse_char(buf)
    assert parsed is not None
    assert parsed.get_type() == msg.get_type()
    return parsed


def bounded(limit: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=-INSIDE * limit, max_value=INSIDE * limit)


times = st.floats(min_value=0.0, max_value=INSIDE * TIME_LIMIT)
states = st.builds(
    VesselState,
    time_s=times,
    x=bounded(POSITION_LIMIT),
    y=bounded(POSITION_LIMIT),
    psi=st.floats(min_value=-1.0e4, max_value=1.0e4),
    u=bounded(SPEED_LIMIT),
    v=bounded(SPEED_LIMIT),
    r=bounded(YAW_RATE_LIMIT),
)
setpoints = st.builds(
    ForceSetpoint,
    time_s=times,
    state_time_s=times,
    seq=st.integers(min_value=0, max_value=2**32 - 1),
    surge=bounded(FORCE_LIMIT),
    sway=bounded(FORCE_LIMIT),
    yaw=bounded(MOMENT_LIMIT),
    failsafe=st.just(False),
)


def or_nan(strategy: st.SearchStrategy[float]) -> st.SearchStrategy[float]:
    return st.one_of(strategy, st.just(math.nan))


counters = st.integers(min_value=0, max_value=2**32 - 1)
statuses = st.builds(
    GuidanceStatus,
    time_s=times,
    mode=st.sampled_from(GuidanceMode),
    flags=st.integers(min_value=0, max_value=15).map(GuidanceStatusFlags),
    err_x=or_nan(bounded(POSITION_LIMIT)),
    err_y=or_nan(bounded(POSITION_LIMIT)),
    err_psi=or_nan(st.floats(min_value=-math.pi, max_value=math.pi)),
    bhat_surge=or_nan(bounded(FORCE_LIMIT)),
    bhat_sway=or_nan(bounded(FORCE_LIMIT)),
    bhat_yaw=or_nan(bounded(MOMENT_LIMIT)),
    overruns=counters,
    state_age=or_nan(st.floats(min_value=0.0, max_value=1.0e6)),
    ticks=counters,
    rejected=counters,
)


# --- dialect and generated module ----------------------------------------------------------


def dialect_messages() -> dict[str, int]:
    root = ET.parse(generate.DIALECT_XML).getroot()
    return {m.attrib["name"]: int(m.attrib["id"]) for m in root.iter("message")}


def test_dialect_defines_the_guidance_messages() -> None:
    assert dialect_messages() == {
        "GUIDANCE_FORCE_SETPOINT": 52100,
        "GUIDANCE_STATUS": 52101,
        "GUIDANCE_ACTUATOR_SETPOINT": 52102,
    }


@pytest.mark.parametrize("name", GUIDANCE_MESSAGES)
def test_message_ids_are_ours_and_unknown_to_ardupilotmega(name: str) -> None:
    msg_id = dialect_messages()[name]
    assert 52100 <= msg_id <= 59999
    assert msg_id not in ardupilotmega.mavlink_map, "MAVProxy's default dialect would decode it"
    assert msg_id not in all_dialect.mavlink_map
    assert dialect.mavlink_map[msg_id].msgname == name


def test_ardupilotmega_parser_passes_our_messages_through_as_unknown() -> None:
    mav = new_mav(1, 1)
    for msg in (
        mapping.encode_force_setpoint(mav, SETPOINT, target_system=1, target_component=1),
        mapping.encode_guidance_status(mav, STATUS),
    ):
        buf = msg.pack(mav)
        parser = ardupilotmega.MAVLink(None)
        parsed = parser.parse_char(buf)
        assert parsed is not None
        assert parsed.get_type() == f"UNKNOWN_{msg.id}"
        assert bytes(parsed.get_msgbuf()) == buf, "a router forwards the frame unchanged"


def test_every_guidance_field_is_documented_with_units_on_floats() -> None:
    root = ET.parse(generate.DIALECT_XML).getroot()
    for message in root.iter("message"):
        for field in message.iter("field"):
            where = f"{message.attrib['name']}.{field.attrib['name']}"
            assert (field.text or "").strip(), f"{where} has no description"
            if field.attrib["type"] == "float":
                assert field.attrib.get("units"), f"{where} has no units"
    fields = dialect.MAVLink_guidance_force_setpoint_message.fieldunits_by_name
    assert fields == {
        "time_usec": "us",
        "state_time_usec": "us",
        "surge": "N",
        "sway": "N",
        "yaw": "N.m",
        "ref_x": "m",
        "ref_y": "m",
        "ref_psi": "rad",
        "bhat_surge": "N",
        "bhat_sway": "N",
        "bhat_yaw": "N.m",
        "est_x": "m",
        "est_y": "m",
        "est_psi": "rad",
        "est_u": "m/s",
        "est_v": "m/s",
        "est_r": "rad/s",
    }


def test_python_enums_match_the_xml() -> None:
    for enum_name, python_enum in (
        ("GUIDANCE_MODE", GuidanceMode),
        ("GUIDANCE_SETPOINT_FLAGS", GuidanceSetpointFlags),
        ("GUIDANCE_STATUS_FLAGS", GuidanceStatusFlags),
    ):
        xml_entries = {
            entry.name.removeprefix(enum_name + "_"): value
            for value, entry in dialect.enums[enum_name].items()
            if not entry.name.endswith("_ENUM_END")
        }
        assert xml_entries == {member.name: int(member) for member in python_enum}


def test_committed_module_matches_the_xml_byte_for_byte() -> None:
    committed = generate.GENERATED_MODULE.read_text(encoding="utf-8")
    expected_header = generate.header()
    assert committed.startswith(expected_header), (
        "the committed module was generated by another pymavlink version than the installed "
        f"{generate.pymavlink_version()}: run `python -m protocol.generate` (and pin pymavlink)"
    )
    assert committed == generate.generate_source(), (
        "protocol/generated/marine_guidance.py is out of date: run `python -m protocol.generate`"
    )
    assert generate.main(["--check"]) == 0


def test_generated_module_is_mavlink2() -> None:
    assert dialect.WIRE_PROTOCOL_VERSION == "2.0"
    assert dialect.MAVLINK_MSG_ID_GUIDANCE_FORCE_SETPOINT == 52100
    assert dialect.MAVLINK_MSG_ID_GUIDANCE_STATUS == 52101


# --- round trips ---------------------------------------------------------------------------


def assert_state_round_trip(decoded: VesselState, sent: VesselState) -> None:
    assert decoded.time_s == mapping.seconds_from_usec(mapping.usec_from_seconds(sent.time_s))
    assert abs(decoded.time_s - sent.time_s) <= TIME_QUANTUM + 1e-15 * sent.time_s
    for name in ("x", "y", "u", "v", "r"):
        assert close_float32(getattr(decoded, name), getattr(sent, name)), name
    assert -math.pi < decoded.psi <= math.pi
    assert abs(mapping.wrap_angle(decoded.psi - sent.psi)) <= HEADING_TOLERANCE


def test_state_round_trip_through_odometry_bytes() -> None:
    parsed = through_wire(mapping.encode_odometry(new_mav(1, 1), STATE))
    assert parsed.frame_id == dialect.MAV_FRAME_LOCAL_NED
    assert parsed.child_frame_id == dialect.MAV_FRAME_BODY_FRD
    assert parsed.z == 0.0
    assert math.isnan(parsed.pose_covariance[0])
    assert math.isnan(parsed.velocity_covariance[0])
    assert parsed.quality == 100
    assert_state_round_trip(mapping.decode_odometry(parsed), STATE)


@SETTINGS
@given(states)
def test_any_valid_state_round_trips(state: VesselState) -> None:
    decoded = mapping.decode_odometry(through_wire(mapping.encode_odometry(new_mav(1, 1), state)))
    assert_state_round_trip(decoded, state)


@SETTINGS
@given(setpoints)
def test_any_valid_setpoint_round_trips(setpoint: ForceSetpoint) -> None:
    msg = mapping.encode_force_setpoint(
        new_mav(1, 1), setpoint, target_system=2, target_component=1
    )
    parsed = through_wire(msg)
    assert (parsed.target_system, parsed.target_component) == (2, 1)
    decoded = mapping.decode_force_setpoint(parsed, own_system=2, own_component=1)
    assert decoded.seq == setpoint.seq
    assert decoded.failsafe is False
    assert abs(decoded.time_s - setpoint.time_s) <= TIME_QUANTUM + 1e-15 * setpoint.time_s
    for name in ("surge", "sway", "yaw"):
        assert close_float32(getattr(decoded, name), getattr(setpoint, name)), name


def test_setpoint_round_trip_is_exact_for_float32_values() -> None:
    msg = mapping.encode_force_setpoint(
        new_mav(1, 1), SETPOINT, target_system=1, target_component=0
    )
    assert mapping.decode_force_setpoint(through_wire(msg)) == SETPOINT


def test_failsafe_setpoint_round_trips_with_zero_force() -> None:
    failsafe = ForceSetpoint.zero_failsafe(time_s=3.0, state_time_s=2.9, seq=7)
    parsed = through_wire(
        mapping.encode_force_setpoint(new_mav(1, 1), failsafe, target_system=1, target_component=1)
    )
    assert parsed.flags == dialect.GUIDANCE_SETPOINT_FLAGS_FAILSAFE
    assert mapping.decode_force_setpoint(parsed) == failsafe


def test_failsafe_bit_wins_over_the_force_fields() -> None:
    raw = new_mav(1, 1).guidance_force_setpoint_encode(
        3_000_000,
        2_900_000,
        1,
        1,
        7,
        500.0,
        math.nan,
        1e30,
        dialect.GUIDANCE_SETPOINT_FLAGS_FAILSAFE,
    )
    decoded = mapping.decode_force_setpoint(through_wire(raw))
    assert decoded == ForceSetpoint.zero_failsafe(time_s=3.0, state_time_s=2.9, seq=7)


@SETTINGS
@given(statuses)
def test_any_valid_status_round_trips(status: GuidanceStatus) -> None:
    msg = mapping.encode_guidance_status(new_mav(1, 1), status)
    decoded = mapping.decode_guidance_status(through_wire(msg))
    assert decoded.mode is status.mode
    assert decoded.flags == status.flags
    for name in ("overruns", "ticks", "rejected"):
        assert getattr(decoded, name) == getattr(status, name)
    for name in ("err_x", "err_y", "err_psi", "bhat_surge", "bhat_sway", "bhat_yaw", "state_age"):
        assert close_float32(getattr(decoded, name), getattr(status, name)), name


def test_status_round_trip_keeps_types_and_nan() -> None:
    waiting = GuidanceStatus(
        time_s=0.5,
        mode=GuidanceMode.WAITING_FOR_STATE,
        flags=GuidanceStatusFlags.VEHICLE_CONNECTED,
        err_x=math.nan,
        err_y=math.nan,
        err_psi=math.nan,
        bhat_surge=math.nan,
        bhat_sway=math.nan,
        bhat_yaw=math.nan,
        overruns=0,
        state_age=math.nan,
        ticks=50,
        rejected=0,
    )
    decoded = mapping.decode_guidance_status(
        through_wire(mapping.encode_guidance_status(new_mav(1, 1), waiting))
    )
    assert isinstance(decoded.mode, GuidanceMode)
    assert isinstance(decoded.flags, GuidanceStatusFlags)
    assert math.isnan(decoded.err_x) and math.isnan(decoded.state_age)
    f32 = mapping.float32
    expected = replace(STATUS, err_psi=f32(STATUS.err_psi), state_age=f32(STATUS.state_age))
    assert (
        mapping.decode_guidance_status(
            through_wire(mapping.encode_guidance_status(new_mav(1, 1), STATUS))
        )
        == expected
    )


@SETTINGS
@given(
    st.builds(
        VesselState,
        time_s=st.floats(min_value=0.0, max_value=2 * TIME_LIMIT),
        x=st.floats(width=32),
        y=st.floats(min_value=-2e6, max_value=2e6),
        psi=st.floats(),
        u=st.floats(min_value=-200.0, max_value=200.0),
        v=st.floats(min_value=-200.0, max_value=200.0),
        r=st.floats(min_value=-100.0, max_value=100.0),
    )
)
def test_encoder_never_emits_what_the_decoder_rejects(state: VesselState) -> None:
    try:
        msg = mapping.encode_odometry(new_mav(1, 1), state)
    except MessageRejected as exc:
        assert exc.field.startswith(("VesselState.", "ODOMETRY."))
        return
    mapping.decode_odometry(through_wire(msg))


@SETTINGS
@given(st.integers(min_value=0, max_value=2**50))
def test_integer_microseconds_survive_conversion_to_seconds(time_usec: int) -> None:
    assert mapping.usec_from_seconds(mapping.seconds_from_usec(time_usec)) == time_usec


# --- heading and frames --------------------------------------------------------------------


@pytest.mark.parametrize("psi", [math.pi, -math.pi, 3 * math.pi, -3 * math.pi])
def test_heading_near_plus_minus_pi_decodes_into_half_open_interval(psi: float) -> None:
    state = VesselState(0.0, 0.0, 0.0, psi, 0.0, 0.0, 0.0)
    decoded = mapping.decode_odometry(through_wire(mapping.encode_odometry(new_mav(1, 1), state)))
    assert -math.pi < decoded.psi <= math.pi
    assert abs(math.remainder(decoded.psi - math.pi, 2 * math.pi)) <= HEADING_TOLERANCE


def test_heading_from_quaternion_maps_minus_pi_to_pi() -> None:
    assert mapping.heading_from_quaternion((-0.0, -0.0, 0.0, 1.0)) == math.pi
    assert mapping.heading_from_quaternion((0.0, 0.0, 0.0, -1.0)) == math.pi


@SETTINGS
@given(st.floats(min_value=-1e4, max_value=1e4))
def test_wrap_angle_lies_in_half_open_interval(angle: float) -> None:
    wrapped = mapping.wrap_angle(angle)
    assert -math.pi < wrapped <= math.pi
    assert abs(math.sin(wrapped) - math.sin(angle)) <= 1e-9
    assert abs(math.cos(wrapped) - math.cos(angle)) <= 1e-9


def test_heading_ignores_roll_and_pitch() -> None:
    roll, pitch, yaw = 0.2, -0.1, 2.0
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
    assert mapping.heading_from_quaternion(q) == pytest.approx(yaw, abs=1e-12)


@pytest.mark.parametrize(
    ("psi", "north", "east"),
    [(0.0, 2.0, 1.0), (math.pi / 2, -1.0, 2.0), (math.pi, -2.0, -1.0), (-math.pi / 2, 1.0, -2.0)],
)
def test_local_position_ned_rotates_body_velocity(psi: float, north: float, east: float) -> None:
    state = VesselState(1.0, 10.0, 20.0, psi, 2.0, 1.0, 0.0)
    parsed = through_wire(mapping.encode_local_position_ned(new_mav(1, 1), state))
    assert (parsed.x, parsed.y, parsed.z) == (10.0, 20.0, 0.0)
    assert parsed.vx == pytest.approx(north, abs=1e-6)
    assert parsed.vy == pytest.approx(east, abs=1e-6)
    assert parsed.time_boot_ms == 1000


def test_attitude_carries_wrapped_heading_and_yaw_rate() -> None:
    state = VesselState(2.5, 0.0, 0.0, 2 * math.pi + 0.5, 0.0, 0.0, -0.125)
    parsed = through_wire(mapping.encode_attitude(new_mav(1, 1), state))
    assert (parsed.roll, parsed.pitch) == (0.0, 0.0)
    assert parsed.yaw == pytest.approx(0.5, abs=1e-6)
    assert parsed.yawspeed == -0.125
    assert parsed.time_boot_ms == 2500


def test_global_position_int_places_the_vessel_around_the_origin() -> None:
    origin = GeodeticOrigin(lat_deg=45.0, lon_deg=-179.9995, alt_m=12.0)
    # Independent reference: the standard series for the length of one degree on WGS-84.
    phi = math.radians(origin.lat_deg)
    m_per_deg_lat = (
        111132.92
        - 559.82 * math.cos(2 * phi)
        + 1.175 * math.cos(4 * phi)
        - 0.0023 * math.cos(6 * phi)
    )
    m_per_deg_lon = 111412.84 * math.cos(phi) - 93.5 * math.cos(3 * phi) + 0.118 * math.cos(5 * phi)
    state = VesselState(60.0, m_per_deg_lat, -m_per_deg_lon, -math.pi / 2, 3.0, 0.0, 0.0)
    parsed = through_wire(mapping.encode_global_position_int(new_mav(1, 1), state, origin))
    assert parsed.lat == pytest.approx(46.0e7, abs=5)  # 5 degE7 = 0.06 m
    assert parsed.lon == pytest.approx(179.0005e7, abs=5)  # across the antimeridian
    assert (parsed.alt, parsed.relative_alt) == (12_000, 0)
    assert (parsed.vx, parsed.vy, parsed.vz) == (0, -300, 0)
    assert parsed.hdg == 27000
    assert parsed.time_boot_ms == 60_000


def test_global_position_int_rejects_a_position_beyond_the_pole() -> None:
    origin = GeodeticOrigin(lat_deg=84.0, lon_deg=0.0)
    state = VesselState(0.0, 900_000.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(MessageRejected, match=r"GLOBAL_POSITION_INT\.lat"):
        mapping.encode_global_position_int(new_mav(1, 1), state, origin)


@pytest.mark.parametrize(
    ("origin", "field"),
    [
        (GeodeticOrigin(89.0, 0.0), "lat_deg"),
        (GeodeticOrigin(math.nan, 0.0), "lat_deg"),
        (GeodeticOrigin(0.0, 181.0), "lon_deg"),
        (GeodeticOrigin(0.0, 0.0, math.inf), "alt_m"),
    ],
)
def test_invalid_origin_is_rejected(origin: GeodeticOrigin, field: str) -> None:
    with pytest.raises(MessageRejected, match=rf"GeodeticOrigin\.{field}"):
        mapping.encode_global_position_int(new_mav(1, 1), STATE, origin)


@SETTINGS
@given(
    st.floats(min_value=-80.0, max_value=80.0),
    st.floats(min_value=-180.0, max_value=180.0),
    st.floats(min_value=-5e4, max_value=5e4),
    st.floats(min_value=-5e4, max_value=5e4),
)
def test_geodetic_mapping_inverts(lat0: float, lon0: float, x: float, y: float) -> None:
    origin = GeodeticOrigin(lat0, lon0)
    lat, lon = mapping.local_to_geodetic(origin, x, y)
    assert -180.0 <= lon < 180.0
    back_x, back_y = mapping.geodetic_to_local(origin, lat, lon)
    assert back_x == pytest.approx(x, abs=1e-6)
    assert back_y == pytest.approx(y, abs=1e-6)


# --- rejection -----------------------------------------------------------------------------


def overridden(msg: Any, **overrides: Any) -> Any:
    """``msg`` with some fields overridden, parsed from bytes."""
    fields = {name: getattr(msg, name) for name in msg.fieldnames}
    return through_wire(type(msg)(**{**fields, **overrides}))


def odometry(**overrides: Any) -> Any:
    """An ODOMETRY message of STATE with some fields overridden, parsed from bytes."""
    return overridden(mapping.encode_odometry(new_mav(1, 1), STATE), **overrides)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (
            {"frame_id": dialect.MAV_FRAME_LOCAL_FRD},
            r"ODOMETRY\.frame_id: expected MAV_FRAME_LOCAL_NED",
        ),
        ({"frame_id": dialect.MAV_FRAME_BODY_FRD}, r"ODOMETRY\.frame_id"),
        (
            {"child_frame_id": dialect.MAV_FRAME_LOCAL_NED},
            r"ODOMETRY\.child_frame_id: expected MAV_FRAME_BODY_FRD",
        ),
        ({"child_frame_id": 200}, r"ODOMETRY\.child_frame_id.*got 200"),
        ({"x": math.nan}, r"ODOMETRY\.x: expected a finite value"),
        ({"y": -math.inf}, r"ODOMETRY\.y: expected a finite value"),
        ({"x": 1e30}, r"ODOMETRY\.x: expected a magnitude below 1e\+06 m"),
        ({"x": 1e6}, r"ODOMETRY\.x"),
        ({"vx": math.inf}, r"ODOMETRY\.vx"),
        ({"vy": 150.0}, r"ODOMETRY\.vy: expected a magnitude below 100 m/s"),
        ({"yawspeed": 60.0}, r"ODOMETRY\.yawspeed: .* 50 rad/s"),
        ({"yawspeed": math.nan}, r"ODOMETRY\.yawspeed"),
        ({"q": [1.0, 1.0, 0.0, 0.0]}, r"ODOMETRY\.q: expected a unit quaternion"),
        ({"q": [0.0, 0.0, 0.0, 0.0]}, r"ODOMETRY\.q: expected a unit quaternion"),
        ({"q": [math.nan, 0.0, 0.0, 1.0]}, r"ODOMETRY\.q\[0\]: expected a finite value"),
        ({"q": [math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0]}, r"ODOMETRY\.q: heading undefined"),
        ({"quality": -1}, r"ODOMETRY\.quality"),
        ({"time_usec": int(TIME_LIMIT * 1e6)}, r"ODOMETRY\.time_usec"),
    ],
)
def test_odometry_with_bad_field_is_rejected(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(MessageRejected, match=match):
        mapping.decode_odometry(odometry(**overrides))


def test_slightly_unnormalised_quaternion_is_accepted() -> None:
    q = [c * (1.0 + 0.5e-3) for c in mapping.quaternion_from_heading(0.7)]
    assert mapping.decode_odometry(odometry(q=q)).psi == pytest.approx(0.7, abs=1e-6)


def test_decoder_rejects_another_message_type() -> None:
    heartbeat = through_wire(new_mav(1, 1).heartbeat_encode(6, 8, 0, 0, 0))
    for decode, name in (
        (mapping.decode_odometry, "ODOMETRY"),
        (mapping.decode_force_setpoint, "GUIDANCE_FORCE_SETPOINT"),
        (mapping.decode_guidance_status, "GUIDANCE_STATUS"),
    ):
        with pytest.raises(
            MessageRejected, match=rf"{name}: expected a {name} message, got HEARTBEAT"
        ):
            decode(heartbeat)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("time_s", math.nan, r"VesselState\.time_s: expected a finite value"),
        ("time_s", -1.0, r"VesselState\.time_s: expected a time in \[0, "),
        ("x", 1e30, r"VesselState\.x: expected a magnitude below 1e\+06 m, got 1e\+30"),
        ("y", -math.inf, r"VesselState\.y: expected a finite value \[m\]"),
        ("psi", math.nan, r"VesselState\.psi"),
        ("u", 100.0, r"VesselState\.u: .* 100 m/s"),
        ("v", math.nan, r"VesselState\.v"),
        ("r", -50.0, r"VesselState\.r: .* 50 rad/s"),
    ],
)
def test_invalid_state_is_not_encoded(field: str, value: float, match: str) -> None:
    state = replace(STATE, **{field: value})
    with pytest.raises(MessageRejected, match=match):
        state.validate()
    for encode in (
        mapping.encode_odometry,
        mapping.encode_attitude,
        mapping.encode_local_position_ned,
    ):
        with pytest.raises(MessageRejected, match=match):
            encode(new_mav(1, 1), state)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        (
            "surge",
            1e6,
            r"ForceSetpoint\.surge: expected a magnitude below 1e\+06 N, got 1000000\.0",
        ),
        ("sway", -2e6, r"ForceSetpoint\.sway"),
        ("yaw", math.inf, r"ForceSetpoint\.yaw: expected a finite value \[N\.m\]"),
        ("surge", math.nan, r"ForceSetpoint\.surge"),
        ("seq", -1, r"ForceSetpoint\.seq: expected an integer in \[0, 4294967295\]"),
        ("seq", 2**32, r"ForceSetpoint\.seq"),
        ("time_s", math.inf, r"ForceSetpoint\.time_s"),
        ("state_time_s", -0.5, r"ForceSetpoint\.state_time_s"),
    ],
)
def test_invalid_setpoint_is_not_encoded(field: str, value: Any, match: str) -> None:
    setpoint = replace(SETPOINT, **{field: value})
    with pytest.raises(MessageRejected, match=match):
        mapping.encode_force_setpoint(new_mav(1, 1), setpoint, target_system=1, target_component=1)


def test_failsafe_setpoint_with_force_is_not_encoded() -> None:
    setpoint = replace(SETPOINT, failsafe=True)
    with pytest.raises(MessageRejected, match=r"ForceSetpoint\.surge: expected 0 when failsafe"):
        setpoint.validate()


@pytest.mark.parametrize(("system", "component"), [(0, 1), (256, 1), (1, -1), (1, 256)])
def test_setpoint_needs_a_valid_target(system: int, component: int) -> None:
    with pytest.raises(MessageRejected, match=r"GUIDANCE_FORCE_SETPOINT\.target_"):
        mapping.encode_force_setpoint(
            new_mav(1, 1), SETPOINT, target_system=system, target_component=component
        )


def raw_setpoint(**overrides: Any) -> Any:
    """A GUIDANCE_FORCE_SETPOINT of SETPOINT to (1, 1) with fields overridden, from bytes."""
    fields: dict[str, Any] = {
        "time_usec": 12_520_000,
        "state_time_usec": 12_500_000,
        "target_system": 1,
        "target_component": 1,
        "seq": 41,
        "surge": 250.0,
        "sway": -30.0,
        "yaw": 12.5,
        "flags": 0,
    }
    fields.update(overrides)
    return through_wire(dialect.MAVLink_guidance_force_setpoint_message(**fields))


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"surge": 1e6}, r"GUIDANCE_FORCE_SETPOINT\.surge: expected a magnitude below 1e\+06 N"),
        ({"sway": math.nan}, r"GUIDANCE_FORCE_SETPOINT\.sway: expected a finite value"),
        ({"yaw": -math.inf}, r"GUIDANCE_FORCE_SETPOINT\.yaw"),
        ({"yaw": 3e6}, r"GUIDANCE_FORCE_SETPOINT\.yaw: .* N\.m"),
        ({"flags": 0x80}, r"GUIDANCE_FORCE_SETPOINT\.flags: expected only .* got 0x80"),
        ({"flags": 0x0F}, r"GUIDANCE_FORCE_SETPOINT\.flags"),
        ({"time_usec": 2**63}, r"GUIDANCE_FORCE_SETPOINT\.time_usec"),
        ({"state_time_usec": 2**64 - 1}, r"GUIDANCE_FORCE_SETPOINT\.state_time_usec"),
        ({"target_system": 9}, r"GUIDANCE_FORCE_SETPOINT\.target_system: expected 1, got 9"),
        ({"target_component": 5}, r"GUIDANCE_FORCE_SETPOINT\.target_component: expected 0 or 1"),
    ],
)
def test_setpoint_with_bad_field_is_rejected(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(MessageRejected, match=match):
        mapping.decode_force_setpoint(raw_setpoint(**overrides), own_system=1, own_component=1)


def test_setpoint_to_all_components_is_accepted() -> None:
    decoded = mapping.decode_force_setpoint(
        raw_setpoint(target_component=0), own_system=1, own_component=1
    )
    assert decoded == SETPOINT


def raw_status(**overrides: Any) -> Any:
    """A GUIDANCE_STATUS of STATUS with fields overridden, parsed from bytes."""
    return overridden(mapping.encode_guidance_status(new_mav(1, 1), STATUS), **overrides)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"mode": 9}, r"GUIDANCE_STATUS\.mode: expected a GuidanceMode in \[0, 1, 2, 3\], got 9"),
        ({"flags": 0x10}, r"GUIDANCE_STATUS\.flags: expected only the GuidanceStatusFlags bits"),
        ({"err_x": math.inf}, r"GUIDANCE_STATUS\.err_x: expected a finite value"),
        ({"err_y": 1e30}, r"GUIDANCE_STATUS\.err_y"),
        ({"err_psi": 4.0}, r"GUIDANCE_STATUS\.err_psi: expected a magnitude below 3\.14"),
        ({"bhat_surge": 2e6}, r"GUIDANCE_STATUS\.bhat_surge"),
        ({"bhat_yaw": -math.inf}, r"GUIDANCE_STATUS\.bhat_yaw"),
        ({"state_age": -1.0}, r"GUIDANCE_STATUS\.state_age: expected a time in \[0, "),
        ({"state_age": math.inf}, r"GUIDANCE_STATUS\.state_age"),
    ],
)
def test_status_with_bad_field_is_rejected(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(MessageRejected, match=match):
        mapping.decode_guidance_status(raw_status(**overrides))


def test_status_err_psi_of_float32_pi_is_accepted() -> None:
    decoded = mapping.decode_guidance_status(raw_status(err_psi=math.pi))
    assert decoded.err_psi == mapping.float32(math.pi)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("mode", 7, r"GuidanceStatus\.mode"),
        ("flags", 0x40, r"GuidanceStatus\.flags"),
        ("overruns", -1, r"GuidanceStatus\.overruns"),
        ("ticks", 2**32, r"GuidanceStatus\.ticks"),
        ("rejected", 1.5, r"GuidanceStatus\.rejected: expected an integer"),
        ("err_x", math.inf, r"GuidanceStatus\.err_x"),
    ],
)
def test_invalid_status_is_not_encoded(field: str, value: Any, match: str) -> None:
    status = replace(STATUS, **{field: value})
    with pytest.raises(MessageRejected, match=match):
        mapping.encode_guidance_status(new_mav(1, 1), status)


def test_message_rejected_names_field_and_survives_pickling() -> None:
    error = MessageRejected("ODOMETRY.x", "expected a finite value [m], got nan")
    assert isinstance(error, ValueError)
    assert str(error) == "ODOMETRY.x: expected a finite value [m], got nan"
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.field, copy.problem) == (error.field, error.problem)


# --- links over real sockets ---------------------------------------------------------------


@pytest.fixture
def udp_pair() -> Iterator[tuple[Any, Any]]:
    """(vehicle, guidance): a udpin link on a free port and a udpout link to it; the guidance
    side has proven itself the udpin side's peer with a HEARTBEAT (`protocol.peer`)."""
    vehicle = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
    try:
        _, port = bound_address(vehicle)
        guidance = open_link(f"udpout:127.0.0.1:{port}", source_system=2, source_component=191)
        try:
            guidance.mav.heartbeat_send(
                dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
            assert vehicle.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0) is not None
            yield vehicle, guidance
        finally:
            guidance.close()
    finally:
        vehicle.close()


def test_setpoint_and_status_cross_a_udp_link_in_mavlink2(udp_pair: tuple[Any, Any]) -> None:
    vehicle, guidance = udp_pair
    environ_before = os.environ.get("MAVLINK20")
    assert vehicle.mavlink20() and guidance.mavlink20()
    guidance.mav.send(
        mapping.encode_force_setpoint(guidance.mav, SETPOINT, target_system=1, target_component=1)
    )
    received = vehicle.recv_match(type="GUIDANCE_FORCE_SETPOINT", blocking=True, timeout=2.0)
    assert received is not None, "no GUIDANCE_FORCE_SETPOINT within 2 s"
    assert received.get_msgbuf()[0] == MAVLINK2_MAGIC
    assert (received.get_srcSystem(), received.get_srcComponent()) == (2, 191)
    assert mapping.decode_force_setpoint(received, own_system=1, own_component=1) == SETPOINT

    # The udpin side follows the peer that sent the HEARTBEAT, and only it: it can answer.
    vehicle.mav.send(mapping.encode_odometry(vehicle.mav, STATE))
    vehicle.mav.heartbeat_send(
        dialect.MAV_TYPE_SURFACE_BOAT, dialect.MAV_AUTOPILOT_GENERIC, 0, 0, 0
    )
    odometry_msg = guidance.recv_match(type="ODOMETRY", blocking=True, timeout=2.0)
    heartbeat = guidance.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
    assert odometry_msg is not None and heartbeat is not None
    assert_state_round_trip(mapping.decode_odometry(odometry_msg), STATE)
    assert heartbeat.get_msgbuf()[0] == MAVLINK2_MAGIC, "ids below 256 must go out as MAVLink 2"
    assert os.environ.get("MAVLINK20") == environ_before
    assert mavutil.mavlink is not dialect, "open_link must not rebind pymavlink's global dialect"


def test_signing_hooks_work_on_our_links(udp_pair: tuple[Any, Any]) -> None:
    vehicle, guidance = udp_pair
    key = bytes(range(32))
    guidance.setup_signing(key, sign_outgoing=True)
    vehicle.setup_signing(key, sign_outgoing=False)
    guidance.mav.send(mapping.encode_guidance_status(guidance.mav, STATUS))
    received = vehicle.recv_match(type="GUIDANCE_STATUS", blocking=True, timeout=2.0)
    assert received is not None and received.get_signed()
    vehicle.setup_signing(bytes(32), sign_outgoing=False)  # a different key
    guidance.mav.send(mapping.encode_guidance_status(guidance.mav, STATUS))
    assert vehicle.recv_match(type="GUIDANCE_STATUS", blocking=True, timeout=0.5) is None


def test_bound_address_refuses_a_sending_link(udp_pair: tuple[Any, Any]) -> None:
    _, guidance = udp_pair
    with pytest.raises(LinkError, match="not a udpin or tcpin link"):
        bound_address(guidance)


@pytest.mark.parametrize(
    ("connection", "match"),
    [
        ("udpin:127.0.0.1", "expected SCHEME:HOST:PORT"),
        ("udpout::14550", "expected SCHEME:HOST:PORT"),
        ("udpin:127.0.0.1:fourteen", "port 'fourteen' is not an integer"),
        ("udpout:127.0.0.1:0", r"port must be in \[1, 65535\], got 0"),
        ("tcpin:127.0.0.1:70000", r"port must be in \[0, 65535\], got 70000"),
        ("flight.tlog", "unsupported form"),
        ("/dev/no-such-serial-port", "No such file"),
    ],
)
def test_bad_connection_raises_link_error_naming_it(connection: str, match: str) -> None:
    with pytest.raises(LinkError, match=re.escape(repr(connection))) as caught:
        open_link(connection, source_system=1, source_component=1)
    assert re.search(match, str(caught.value))


def test_port_in_use_raises_link_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen(1)
        connection = f"tcpin:127.0.0.1:{holder.getsockname()[1]}"
        with pytest.raises(LinkError, match=re.escape(repr(connection)) + ".*in use"):
            open_link(connection, source_system=1, source_component=1)


def test_refused_tcp_connection_raises_link_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # nothing listens on it
        connection = f"tcp:127.0.0.1:{port}"
        with pytest.raises(LinkError, match=re.escape(repr(connection)) + ".*refused"):
            open_link(connection, source_system=1, source_component=1)


@pytest.mark.parametrize(("system", "component"), [(0, 1), (256, 1), (1, 256), (True, 1)])
def test_link_ids_are_checked(system: int, component: int) -> None:
    with pytest.raises(ValueError, match="source_"):
        open_link("udpin:127.0.0.1:0", source_system=system, source_component=component)


def test_setpoint_context_round_trips_and_is_optional() -> None:
    from protocol.mapping import decode_force_setpoint, encode_force_setpoint
    from protocol.types import GuidanceContext

    mav = new_mav(1, 191)
    ctx = GuidanceContext(0.0, 2.5, 7.0, 1.25, -0.875, 0.0, 1.5, -2.0, 0.25, 0.125, 0.0, -0.5)
    sp = ForceSetpoint(1.0, 0.99, 3, 1.0, 2.0, 3.0, failsafe=False, context=ctx)
    msg = encode_force_setpoint(mav, sp, target_system=1, target_component=1)
    parsed = new_mav(1, 1).parse_char(msg.pack(mav))
    assert decode_force_setpoint(parsed).context == ctx  # exact in float32
    # The state is optional: NaN where the sender does not say, the rest as sent.
    unsaid = GuidanceContext(0.0, 2.5, 7.0, 1.25, -0.875, 0.0)
    sp = ForceSetpoint(1.0, 0.99, 3, 1.0, 2.0, 3.0, failsafe=False, context=unsaid)
    msg = encode_force_setpoint(mav, sp, target_system=1, target_component=1)
    got = decode_force_setpoint(new_mav(1, 1).parse_char(msg.pack(mav))).context
    assert got is not None and all(math.isnan(v) for v in got.estimate)
    assert (got.ref_x, got.ref_y, got.bhat_yaw) == (0.0, 2.5, 0.0)
    with pytest.raises(MessageRejected, match=r"GuidanceContext\.est_u"):
        encode_force_setpoint(
            mav, ForceSetpoint(1.0, 0.99, 3, 1.0, 2.0, 3.0, failsafe=False,
                               context=GuidanceContext(0, 0, 0, 0, 0, 0, 0, 0, 0, math.inf)),
            target_system=1, target_component=1,
        )  # fmt: skip
    bare = ForceSetpoint(1.0, 0.99, 4, 1.0, 2.0, 3.0, failsafe=False)
    msg = encode_force_setpoint(mav, bare, target_system=1, target_component=1)
    assert decode_force_setpoint(new_mav(1, 1).parse_char(msg.pack(mav))).context is None
    half = mav.guidance_force_setpoint_encode(
        1, 1, 1, 1, 5, 0.0, 0.0, 0.0, 2, 1.0, math.nan, 0.0, 0.0, 0.0, 0.0
    )
    with pytest.raises(MessageRejected, match=r"GUIDANCE_FORCE_SETPOINT\.ref_y"):
        decode_force_setpoint(half)
    # Without the CONTEXT flag the extension is ignored (a sender that predates it pads zeros).
    legacy = mav.guidance_force_setpoint_encode(1, 1, 1, 1, 6, 0.0, 0.0, 0.0, 0)
    assert decode_force_setpoint(legacy).context is None
