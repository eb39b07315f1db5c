"""Malformed and hostile input: both parsers and both endpoints.

Random bytes, truncated frames, bad CRC, unknown message ids, setpoints for another system or
from a forger, valid messages carrying NaN, infinities or absurd values, and timestamps or
sequence numbers that go backwards or repeat. Each must be dropped and counted; none may crash
or stall either process, and none may reach the law or the plant.

* Parsers (property tests): the decoders of `protocol.mapping` raise nothing but
  `MessageRejected` and never return a non-finite or absurd value, whatever the fields hold;
  pymavlink's robust parser, and a real UDP link's ``recv_msg`` as both endpoints call it, never
  raise on arbitrary bytes or mutated frames, and a bad datagram never takes the next one with
  it.
* Handlers (tables): one message of each hostile kind into `VehicleServer.handle` and
  `GuidanceService._handle` names the counter it moves and leaves the plant and the law as
  they were.
* Processes: a stranger on its own address blasts a lockstep SITL pair (``python -m plant_sim
  serve --lockstep`` and ``python -m service --lockstep``), signed and unsigned, with a few
  thousand hypothesis-generated hostile datagrams, valid frames under the real ids among them;
  the run must finish in time and track exactly as the in-process simulation does, the peer
  rule (`protocol.peer`) must drop every datagram unparsed, and the stranger must receive
  nothing. A thousand strangers on a thousand loopback addresses, against a real-time pair,
  receive nothing and change neither side's ticks. And a real-time service under a flood must
  keep its deadlines and recover.

The handler and parser tests feed the endpoints directly, as if the hostile frames came from
the peer's own address: what the peer rule lets through must still be safe. A *valid* message
under the real sender's ids *from the peer's address* (a spoofed source address on an unsigned
link) cannot be told from the real one without MAVLink 2 signing (`protocol.signing`).
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil

from plant_sim import processes
from plant_sim.processes import free_udp_port
from plant_sim.scenario import Scenario, load_scenario
from plant_sim.serve import AUTOPILOT_COMPONENT, LOCKSTEP_RESEND, ServeSettings, VehicleServer
from plant_sim.simulate import simulate
from plant_sim.sitl import share_one_cpu
from protocol import mapping
from protocol.mavlink import bound_address, dialect, new_mav, open_link, peer_binding
from protocol.peer import DropReason, PeerRule
from protocol.signing import write_new_key
from protocol.types import (
    FORCE_LIMIT,
    MOMENT_LIMIT,
    POSITION_LIMIT,
    SPEED_LIMIT,
    TIME_LIMIT,
    UINT32_MAX,
    YAW_RATE_LIMIT,
    ForceSetpoint,
    GuidanceMode,
    MessageRejected,
    VesselState,
)
from service.config.guidance import GuidanceConfig, load_guidance
from service.link import LinkSettings
from service.record.timeseries import Timeseries
from service.runtime import GuidanceService, ServiceOptions
from tests.conftest import CYBERSHIP2, PAPER, ROOT
from tests.sitl_helpers import Events, start

VEHICLE = (1, AUTOPILOT_COMPONENT)  # the vehicle's ids
SERVICE = (1, dialect.MAV_COMP_ID_ONBOARD_COMPUTER)  # the service's ids (1/191)
FORGER = 77  # a system id that is neither
LOCKSTEP_POSITION_BOUND = 1e-6  # [m] as tests/test_sitl.py
LOCKSTEP_HEADING_BOUND = 1e-6  # [rad]
PARSER_SETTINGS = settings(max_examples=300, deadline=None)
US = 1_000_000  # [us/s]


# Frames ---------------------------------------------------------------------------------------


def pack(msg: Any, ids: tuple[int, int]) -> bytes:
    """The wire frame of ``msg`` sent as system/component ``ids``."""
    return bytes(msg.pack(new_mav(*ids)))


def parse_one(frame: bytes) -> Any:
    """The one message a fresh robust parser makes of ``frame``."""
    msgs = new_mav(255, 0).parse_buffer(frame)
    assert msgs is not None and len(msgs) == 1, msgs
    return msgs[0]


_MAV = new_mav(255, 0)  # builds messages (the ids come from `pack`)


def raw_odometry(
    time_usec: int = 0,
    x: float = 1.0,
    y: float = 1.0,
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    vx: float = 0.0,
    vy: float = 0.0,
    yawspeed: float = 0.0,
    *,
    frame_id: int = mapping.ODOMETRY_FRAME_ID,
    child_frame_id: int = mapping.ODOMETRY_CHILD_FRAME_ID,
    quality: int = mapping.ODOMETRY_QUALITY_BEST,
) -> Any:
    """An ODOMETRY message with any field values (no validation)."""
    return _MAV.odometry_encode(
        time_usec,
        frame_id,
        child_frame_id,
        x,
        y,
        0.0,
        list(q),
        vx,
        vy,
        0.0,
        0.0,
        0.0,
        yawspeed,
        list(mapping.COVARIANCE_UNKNOWN),
        list(mapping.COVARIANCE_UNKNOWN),
        0,
        mapping.ODOMETRY_ESTIMATOR_TYPE,
        quality,
    )


def raw_setpoint(
    state_time_usec: int = 0,
    seq: int = 1,
    surge: float = 1.0,
    sway: float = 0.0,
    yaw: float = 0.0,
    *,
    time_usec: int | None = None,
    target: tuple[int, int] = VEHICLE,
    flags: int = 0,
) -> Any:
    """A GUIDANCE_FORCE_SETPOINT with any field values (no validation)."""
    return _MAV.guidance_force_setpoint_encode(
        state_time_usec if time_usec is None else time_usec,
        state_time_usec,
        target[0],
        target[1],
        seq,
        surge,
        sway,
        yaw,
        flags,
        *([math.nan] * 6),
    )


def raw_frame(msgid: int, payload: bytes, ids: tuple[int, int] = (1, 1), crc: int = 0) -> bytes:
    """A MAVLink 2 frame with any id, payload and checksum."""
    header = bytes([dialect.PROTOCOL_MARKER_V2, len(payload), 0, 0, 0, ids[0], ids[1]])
    return header + msgid.to_bytes(3, "little") + payload + crc.to_bytes(2, "little")


def heartbeat(mav_type: int = dialect.MAV_TYPE_SURFACE_BOAT, armed: bool = True) -> Any:
    base = dialect.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    return _MAV.heartbeat_encode(mav_type, dialect.MAV_AUTOPILOT_GENERIC, base, 0, 0)


UNKNOWN_IDS = st.integers(0, 2**24 - 1).filter(lambda i: i not in dialect.mavlink_map)


def valid_frames(vehicle: tuple[int, int], service: tuple[int, int]) -> list[bytes]:
    """One frame of each message the endpoints exchange, sent as ``vehicle`` or ``service``."""
    state = VesselState(1.25, 1.0, 2.0, 0.5, 0.2, 0.0, 0.01)
    sp = ForceSetpoint(1.25, 1.25, 7, 2.0, -1.0, 0.5, failsafe=False)
    return [
        pack(mapping.encode_odometry(_MAV, state), vehicle),
        pack(mapping.encode_force_setpoint(_MAV, sp, target_system=1, target_component=1), service),
        pack(heartbeat(), vehicle),
        pack(_MAV.command_long_encode(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0), service),
        pack(_MAV.statustext_encode(4, b"hello"), vehicle),
    ]


VALID_FRAMES = valid_frames(VEHICLE, SERVICE)
# For the endpoint blast: a mutation may leave a frame intact, and an intact valid frame under
# the real sender's ids is a forgery only signing can refuse (see the module docstring).
FOREIGN_FRAMES = valid_frames((FORGER, 1), (FORGER, 191))

Mutation = tuple[str, int, int]


def mutate(frame: bytes, mutations: list[Mutation]) -> bytes:
    """Apply (operation, position, value) edits: set, xor, insert, delete, truncate."""
    data = bytearray(frame)
    for op, pos, value in mutations:
        i = pos % (len(data) + 1)
        if op == "truncate":
            del data[i:]
        elif op == "insert":
            data[i:i] = bytes([value])
        elif not data:
            continue
        elif op == "delete":
            del data[i % len(data)]
        elif op == "set":
            data[i % len(data)] = value
        elif op == "xor":
            data[i % len(data)] ^= value or 1
    return bytes(data)


mutations = st.lists(
    st.tuples(
        st.sampled_from(["set", "xor", "insert", "delete", "truncate"]),
        st.integers(0, 400),
        st.integers(0, 255),
    ),
    min_size=1,
    max_size=4,
)


def garbage_from(frames: list[bytes]) -> st.SearchStrategy[bytes]:
    """Random bytes, mutated ``frames`` (alone or several in a datagram), unknown ids."""
    mutated = st.builds(mutate, st.sampled_from(frames), mutations)
    return st.one_of(
        st.binary(max_size=600),
        mutated,
        st.lists(mutated, min_size=2, max_size=4).map(b"".join),
        st.builds(lambda m, p: raw_frame(m, p), UNKNOWN_IDS, st.binary(max_size=255)),
    )


garbage = garbage_from(VALID_FRAMES)


# Decoders: property tests ---------------------------------------------------------------------

F32 = st.floats(width=32)  # NaN and infinities included
TIMES = st.one_of(st.integers(0, 10**12), st.integers(0, 2**64 - 1))


def near_valid(limit: float) -> st.SearchStrategy[float]:
    """Mostly values inside +-1.2 ``limit`` (float32), sometimes anything a float32 holds."""
    return st.one_of(st.floats(-1.2 * limit, 1.2 * limit, width=32), F32)


def _quaternions() -> st.SearchStrategy[tuple[float, float, float, float]]:
    unit = st.floats(-10.0, 10.0).map(lambda p: mapping.quaternion_from_heading(p))
    return st.one_of(unit, st.tuples(F32, F32, F32, F32))


def _assert_sane_state(s: VesselState) -> None:
    assert 0.0 <= s.time_s < TIME_LIMIT
    assert abs(s.x) < POSITION_LIMIT and abs(s.y) < POSITION_LIMIT
    assert abs(s.u) < SPEED_LIMIT and abs(s.v) < SPEED_LIMIT and abs(s.r) < YAW_RATE_LIMIT
    assert -math.pi < s.psi <= math.pi
    s.validate()


def _through_the_wire(msg: Any, ids: tuple[int, int]) -> Any:
    """What the receiver holds: packed (float32) and parsed by a fresh robust parser."""
    return parse_one(pack(msg, ids))


@PARSER_SETTINGS
@given(
    time_usec=TIMES,
    frame_id=st.one_of(st.just(mapping.ODOMETRY_FRAME_ID), st.integers(0, 255)),
    child=st.one_of(st.just(mapping.ODOMETRY_CHILD_FRAME_ID), st.integers(0, 255)),
    xy=st.tuples(near_valid(POSITION_LIMIT), near_valid(POSITION_LIMIT)),
    q=_quaternions(),
    uv=st.tuples(near_valid(SPEED_LIMIT), near_valid(SPEED_LIMIT)),
    r=near_valid(YAW_RATE_LIMIT),
    quality=st.integers(-128, 127),
)
def test_decode_odometry_rejects_or_returns_a_sane_state(
    time_usec, frame_id, child, xy, q, uv, r, quality
):
    msg = raw_odometry(
        time_usec, *xy, q, *uv, r, frame_id=frame_id, child_frame_id=child, quality=quality
    )
    for candidate in (msg, _through_the_wire(msg, VEHICLE)):
        try:
            state = mapping.decode_odometry(candidate)
        except MessageRejected:
            continue
        _assert_sane_state(state)


@PARSER_SETTINGS
@given(
    times=st.tuples(TIMES, TIMES),
    target=st.tuples(st.integers(0, 255), st.integers(0, 255)),
    seq=st.integers(0, UINT32_MAX),
    forces=st.tuples(near_valid(FORCE_LIMIT), near_valid(FORCE_LIMIT), near_valid(MOMENT_LIMIT)),
    flags=st.integers(0, 255),
    context=st.lists(st.one_of(st.floats(-2e6, 2e6, width=32), F32), min_size=6, max_size=6),
)
def test_decode_force_setpoint_rejects_or_returns_a_sane_setpoint(
    times, target, seq, forces, flags, context
):
    msg = _MAV.guidance_force_setpoint_encode(*times, *target, seq, *forces, flags, *context)
    for candidate in (msg, _through_the_wire(msg, SERVICE)):
        try:
            sp = mapping.decode_force_setpoint(candidate, own_system=1, own_component=1)
        except MessageRejected:
            continue
        sp.validate()
        assert candidate.target_system == 1 and candidate.target_component in (0, 1)
        assert abs(sp.surge) < FORCE_LIMIT and abs(sp.sway) < FORCE_LIMIT
        assert abs(sp.yaw) < MOMENT_LIMIT
        assert all(math.isfinite(v) for v in (sp.surge, sp.sway, sp.yaw, sp.time_s))
        if sp.context is not None:
            sp.context.validate()


@PARSER_SETTINGS
@given(
    time_usec=TIMES,
    mode=st.integers(0, 255),
    flags=st.integers(0, 255),
    floats=st.lists(st.one_of(st.floats(-2e6, 2e6, width=32), F32), min_size=7, max_size=7),
    counts=st.tuples(st.integers(0, UINT32_MAX), st.integers(0, UINT32_MAX)),
)
def test_decode_guidance_status_rejects_or_returns_a_sane_status(
    time_usec, mode, flags, floats, counts
):
    err_x, err_y, err_psi, b1, b2, b3, age = floats
    msg = _MAV.guidance_status_encode(
        time_usec, mode, flags, err_x, err_y, err_psi, b1, b2, b3, counts[0], age, counts[1], 0
    )
    for candidate in (msg, _through_the_wire(msg, SERVICE)):
        try:
            status = mapping.decode_guidance_status(candidate)
        except MessageRejected:
            continue
        status.validate()  # NaN means "not available"; nothing infinite or absurd
        for v in (status.err_x, status.err_y, status.bhat_surge, status.state_age):
            assert math.isnan(v) or math.isfinite(v)


@settings(max_examples=100, deadline=None)
@given(
    values=st.lists(
        st.one_of(st.floats(), st.sampled_from([1e30, -1e300, 1e6, 1e4])), min_size=7, max_size=7
    )
)
def test_decoders_reject_double_precision_absurd_values_built_in_process(values):
    """Messages built in process (not through float32): 1e30 m, 1e6 N, 1e4 m/s and NaN."""
    x, y, vx, vy, r, surge, yaw = values
    try:
        state = mapping.decode_odometry(raw_odometry(US, x, y, (1, 0, 0, 0), vx, vy, r))
    except MessageRejected:
        pass
    else:
        _assert_sane_state(state)
    try:
        sp = mapping.decode_force_setpoint(raw_setpoint(US, 3, surge, 0.0, yaw), own_system=1)
    except MessageRejected:
        pass
    else:
        assert abs(sp.surge) < FORCE_LIMIT and abs(sp.yaw) < MOMENT_LIMIT


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (raw_odometry(x=1e30), "ODOMETRY.x"),
        (raw_odometry(y=math.inf), "ODOMETRY.y"),
        (raw_odometry(vx=1e4), "ODOMETRY.vx"),
        (raw_odometry(vy=math.nan), "ODOMETRY.vy"),
        (raw_odometry(yawspeed=-math.inf), "ODOMETRY.yawspeed"),
        (raw_odometry(q=(0.0, 0.0, 0.0, 0.0)), "ODOMETRY.q"),
        (raw_odometry(q=(math.nan, 0.0, 0.0, 1.0)), "ODOMETRY.q[0]"),
        (raw_odometry(time_usec=2**64 - 1), "ODOMETRY.time_usec"),
        (raw_odometry(frame_id=dialect.MAV_FRAME_BODY_FRD), "ODOMETRY.frame_id"),
        (raw_odometry(quality=-1), "ODOMETRY.quality"),
        (raw_setpoint(surge=1e6), "GUIDANCE_FORCE_SETPOINT.surge"),
        (raw_setpoint(sway=math.nan), "GUIDANCE_FORCE_SETPOINT.sway"),
        (raw_setpoint(yaw=math.inf), "GUIDANCE_FORCE_SETPOINT.yaw"),
        (raw_setpoint(flags=0x80), "GUIDANCE_FORCE_SETPOINT.flags"),
        (raw_setpoint(target=(7, 1)), "GUIDANCE_FORCE_SETPOINT.target_system"),
        (raw_setpoint(target=(1, 99)), "GUIDANCE_FORCE_SETPOINT.target_component"),
        (raw_setpoint(time_usec=2**63), "GUIDANCE_FORCE_SETPOINT.time_usec"),
        (heartbeat(), "ODOMETRY"),
    ],
)
def test_each_absurd_field_is_rejected_by_name(msg: Any, field: str) -> None:
    wire = _through_the_wire(msg, VEHICLE)
    decode: Callable[[Any], Any] = (
        mapping.decode_odometry
        if field.startswith("ODOMETRY")
        else lambda m: mapping.decode_force_setpoint(m, own_system=1, own_component=1)
    )
    with pytest.raises(MessageRejected) as info:
        decode(wire)
    assert info.value.field == field


# pymavlink's parser: property tests -----------------------------------------------------------


def _check_parsed(msgs: list[Any] | None) -> None:
    """Whatever the parser returns, our decoders only ever reject it."""
    for msg in msgs or []:
        kind = msg.get_type()
        decoder = {
            "ODOMETRY": mapping.decode_odometry,
            "GUIDANCE_FORCE_SETPOINT": mapping.decode_force_setpoint,
            "GUIDANCE_STATUS": mapping.decode_guidance_status,
        }.get(kind)
        if decoder is not None:
            with contextlib.suppress(MessageRejected):
                decoder(msg)


@PARSER_SETTINGS
@given(data=st.one_of(st.binary(max_size=2000), garbage), chunk=st.integers(1, 64))
def test_robust_parser_never_raises_on_garbage(data: bytes, chunk: int) -> None:
    _check_parsed(new_mav(1, 1).parse_buffer(data))
    mav = new_mav(1, 1)  # the same bytes in pieces, as a stream link delivers them
    for i in range(0, len(data), chunk):
        _check_parsed(mav.parse_buffer(data[i : i + chunk]))
    while (msg := mav.parse_char(b"")) is not None:
        _check_parsed([msg])


@PARSER_SETTINGS
@given(frame=st.sampled_from(VALID_FRAMES), mutation=mutations)
def test_a_mutated_frame_never_passes_for_the_original(frame: bytes, mutation) -> None:
    """A bit flip or a changed byte is caught by the CRC: the result is BAD_DATA (or, for a
    changed message id, an unknown or other message), never the original message altered."""
    data = mutate(frame, mutation)
    original = parse_one(frame)
    for msg in new_mav(1, 1).parse_buffer(data) or []:
        if msg.get_type() == original.get_type() and data != frame:
            # Only garbage around the intact frame, or an edit inside the zeros MAVLink 2
            # trims from the end of a payload, can leave the same message.
            assert bytes(msg.get_payload()).rstrip(b"\0") == bytes(original.get_payload()).rstrip(
                b"\0"
            )


@pytest.fixture(scope="module")
def udp_link() -> Iterator[tuple[Any, socket.socket, tuple[str, int]]]:
    """A ``udpin`` link from `open_link`, as the vehicle has, and a raw socket aimed at it that
    has proven itself the link's peer (`protocol.peer`: a stranger's datagrams never reach the
    parser), with a peer timeout longer than the module's tests."""
    link = open_link(
        "udpin:127.0.0.1:0", source_system=1, source_component=1, peer=PeerRule(timeout=3600.0)
    )
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        address = bound_address(link)
        sender.sendto(pack(heartbeat(), SERVICE), address)
        deadline = time.monotonic() + 2.0
        while peer_binding(link).peer is None:
            assert time.monotonic() < deadline, "the sender's HEARTBEAT did not make it the peer"
            select.select([link.fd], [], [], 0.05)
            link.recv_msg()
        yield link, sender, address
    finally:
        sender.close()
        link.close()


SENTINEL = pack(_MAV.statustext_encode(6, b"sentinel"), (9, 9))


def _receive_until_sentinel(link: Any, timeout: float = 2.0) -> list[Any]:
    out: list[Any] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        select.select([link.fd], [], [], 0.05)
        while (msg := link.recv_msg()) is not None:
            out.append(msg)
            if msg.get_type() == "STATUSTEXT" and msg.get_srcSystem() == 9:
                return out
    raise AssertionError(f"the sentinel datagram did not arrive; got {out}")


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(datagrams=st.lists(st.one_of(garbage, st.just(b"")), min_size=1, max_size=4))
def test_udp_link_drops_each_bad_datagram_alone(udp_link, datagrams: list[bytes]) -> None:
    """The receive path both endpoints use (``link.recv_msg``, pymavlink's bookkeeping
    included) never raises, and a datagram ending inside a frame does not swallow the next
    one: the sentinel sent after the garbage always arrives intact."""
    link, sender, address = udp_link
    for data in datagrams:
        sender.sendto(data, address)
    sender.sendto(SENTINEL, address)
    msgs = _receive_until_sentinel(link)
    assert msgs[-1].text == "sentinel"
    _check_parsed(msgs)
    assert link.mav.buf_len() == 0


def test_a_flood_does_not_pile_up_in_the_parser(udp_link) -> None:
    """pymavlink's own ``mavudp.recv_msg`` reads a datagram per message it parses, so while
    datagrams of many frames keep coming they pile up in its buffer (hundreds of MB in a
    couple of seconds of flood). The link holds at most the datagram in hand."""
    link, sender, address = udp_link
    junk = b"".join([b"\xfd\x05" + bytes(15)] * 200)  # 200 bad frames in one datagram
    for _ in range(50):
        sender.sendto(junk, address)
    sender.sendto(SENTINEL, address)
    largest, bad = 0, 0
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        select.select([link.fd], [], [], 0.05)
        msg = link.recv_msg()
        largest = max(largest, link.mav.buf_len())
        if msg is not None and msg.get_type() == "BAD_DATA":
            bad += 1
        elif msg is not None and msg.get_type() == "STATUSTEXT":
            break
    assert largest <= len(junk)
    assert bad >= 50 * 200 * 0.9


# Handlers: one hostile message of each kind ---------------------------------------------------


@pytest.fixture(scope="module")
def config() -> GuidanceConfig:
    return load_guidance(PAPER)


@pytest.fixture
def vehicle_server(paper: Scenario) -> Iterator[VehicleServer]:
    """A lockstep vehicle, armed, holding setpoint seq 5 (surge 2 N) on its state at t = 0."""
    server = VehicleServer(paper, ServeSettings("udpin:127.0.0.1:0", lockstep=True))
    try:
        server.vessel.set_armed(True)
        assert server.handle(_wire(raw_setpoint(0, 5, 2.0), SERVICE), 0.0)
        yield server
    finally:
        server.close()


def _wire(msg: Any, ids: tuple[int, int]) -> Any:
    return parse_one(pack(msg, ids))


HOSTILE_SETPOINTS: list[tuple[str, bytes, str]] = [
    # (what, frame, counter that must move)
    (
        "forger: system 77 as 191, current state, top seq",
        pack(raw_setpoint(0, UINT32_MAX, 50.0), (FORGER, 191)),
        "setpoints_rejected",
    ),
    (
        "forger: system 77 as component 1",
        pack(raw_setpoint(0, 6, 50.0), (FORGER, 1)),
        "setpoints_rejected",
    ),
    (
        "for another system (7)",
        pack(raw_setpoint(0, 6, 50.0, target=(7, 1)), SERVICE),
        "setpoints_rejected",
    ),
    (
        "for another component (99)",
        pack(raw_setpoint(0, 6, 50.0, target=(1, 99)), SERVICE),
        "setpoints_rejected",
    ),
    ("NaN surge", pack(raw_setpoint(0, 6, math.nan), SERVICE), "setpoints_rejected"),
    ("infinite sway", pack(raw_setpoint(0, 6, 0.0, math.inf), SERVICE), "setpoints_rejected"),
    ("1e6 N surge", pack(raw_setpoint(0, 6, 1e6), SERVICE), "setpoints_rejected"),
    ("1e30 N.m yaw", pack(raw_setpoint(0, 6, 0.0, 0.0, 1e30), SERVICE), "setpoints_rejected"),
    ("unknown flag bits", pack(raw_setpoint(0, 6, flags=0xF0), SERVICE), "setpoints_rejected"),
    (
        "time beyond TIME_LIMIT",
        pack(raw_setpoint(0, 6, time_usec=2**63), SERVICE),
        "setpoints_rejected",
    ),
    ("duplicated seq", pack(raw_setpoint(0, 5, 50.0), SERVICE), "setpoints_stale_seq"),
    ("seq going backwards", pack(raw_setpoint(0, 4, 50.0), SERVICE), "setpoints_stale_seq"),
    (
        "not the current state (lockstep)",
        pack(raw_setpoint(5 * US, 6, 50.0), SERVICE),
        "setpoints_stale_seq",
    ),
    (
        "bad CRC",
        mutate(pack(raw_setpoint(0, 6, 50.0), SERVICE), [("xor", -1, 1)]),
        "messages_rejected",
    ),
    ("truncated frame", pack(raw_setpoint(0, 6, 50.0), SERVICE)[:20], "messages_rejected"),
    ("random bytes", bytes(range(7, 90)), "messages_rejected"),
    ("unknown message id", raw_frame(4_000_000, b"\x01\x02\x03"), "messages_rejected"),
    ("MAVLink 1 frame, bad CRC", b"\xfe\x03\x00\x01\x01\x00abc\x00\x00", "messages_rejected"),
]


def _parse_all(data: bytes) -> list[Any]:
    mav = new_mav(255, 0)
    msgs = list(mav.parse_buffer(data) or [])
    if mav.buf_len():
        msgs.append(dialect.MAVLink_bad_data(mav.buf[mav.buf_index :], "truncated frame"))
    return msgs


@pytest.mark.parametrize(
    ("frame", "counter"), [h[1:] for h in HOSTILE_SETPOINTS], ids=[h[0] for h in HOSTILE_SETPOINTS]
)
def test_vehicle_drops_and_counts_each_hostile_setpoint(vehicle_server, frame, counter):
    server = vehicle_server
    vessel = server.vessel
    before = vars(vessel.counters).copy()
    held = (vessel._tau_cmd, vessel._last_seq, vessel._failsafe_cmd, vessel.t, vessel.x)
    for msg in _parse_all(frame):
        assert server.handle(msg, vessel.t) is False  # never advances lockstep
    after = vars(vessel.counters)
    moved = {k for k in after if k != "events" and after[k] != before[k]}
    assert moved == {counter}, (before, after)
    assert (vessel._tau_cmd, vessel._last_seq, vessel._failsafe_cmd, vessel.t, vessel.x) == held
    assert vessel.applied_force(vessel.t) == (2.0, 0.0, 0.0)


def test_vehicle_ignores_commands_not_for_it_or_out_of_range(vehicle_server):
    server = vehicle_server
    arm = dialect.MAV_CMD_COMPONENT_ARM_DISARM
    for target, param1 in (((9, 1), 0.0), ((1, 77), 0.0), ((1, 1), math.nan), ((1, 1), 0.5)):
        msg = _wire(
            _MAV.command_long_encode(*target, arm, 0, param1, 0, 0, 0, 0, 0, 0), (FORGER, 1)
        )
        server.handle(msg, 0.0)
    assert server.vessel.armed  # NaN and 0.5 are DENIED, the others not ours
    assert server.vessel.counters.arm_changes == 1


T0, NEXT = 5 * US, 6 * US  # [us] the state answered, a newer one


@pytest.fixture
def lockstep_service(config: GuidanceConfig) -> Iterator[GuidanceService]:
    """A lockstep service that has heard its armed vehicle and answered its state at 5 s."""
    port = free_udp_port()
    service = GuidanceService(
        config,
        LinkSettings(f"udpout:127.0.0.1:{port}"),
        ServiceOptions(lockstep=True),
    )
    try:
        service._handle(_wire(heartbeat(), VEHICLE), time.monotonic())
        service._handle(_wire(raw_odometry(T0), VEHICLE), time.monotonic())
        assert service.counters.ticks == 1 and service.session.phase.mode == GuidanceMode.TRACKING
        yield service
    finally:
        service.close()


HOSTILE_STATES: list[tuple[str, bytes, str]] = [
    # (what, frame, what must move: "rejected" or an `errors` kind)
    ("1e30 m position", pack(raw_odometry(NEXT, x=1e30), VEHICLE), "rejected"),
    ("infinite y", pack(raw_odometry(NEXT, y=-math.inf), VEHICLE), "rejected"),
    ("NaN x", pack(raw_odometry(NEXT, x=math.nan), VEHICLE), "rejected"),
    ("1e4 m/s surge speed", pack(raw_odometry(NEXT, vx=1e4), VEHICLE), "rejected"),
    ("1e3 rad/s yaw rate", pack(raw_odometry(NEXT, yawspeed=1e3), VEHICLE), "rejected"),
    ("zero quaternion", pack(raw_odometry(NEXT, q=(0, 0, 0, 0)), VEHICLE), "rejected"),
    (
        "wrong frame_id",
        pack(raw_odometry(NEXT, frame_id=dialect.MAV_FRAME_BODY_FRD), VEHICLE),
        "rejected",
    ),
    ("quality -1 (failed)", pack(raw_odometry(NEXT, quality=-1), VEHICLE), "rejected"),
    ("time beyond TIME_LIMIT", pack(raw_odometry(2**64 - 1), VEHICLE), "rejected"),
    ("time going backwards", pack(raw_odometry(T0 - 10_000), VEHICLE), "rejected"),
    ("duplicated time, other values", pack(raw_odometry(T0, x=9.0), VEHICLE), "nothing"),
    ("from 4 s back (no restart)", pack(raw_odometry(T0 - 4 * US), VEHICLE), "rejected"),
    ("bad CRC", mutate(pack(raw_odometry(NEXT), VEHICLE), [("xor", -1, 0x10)]), "rejected"),
    ("truncated frame", pack(raw_odometry(NEXT), VEHICLE)[:30], "rejected"),
    ("random bytes", bytes(range(200)) * 3, "rejected"),
    (
        "from another system (77)",
        pack(raw_odometry(NEXT), (FORGER, 1)),
        "ODOMETRY from another system ignored",
    ),
    (
        "from another component (1/2)",
        pack(raw_odometry(NEXT), (1, 2)),
        "ODOMETRY from another system ignored",
    ),
    (
        "unknown message id",
        raw_frame(4_000_000, b"\x01\x02", VEHICLE),
        "unknown message id ignored",
    ),
]


@pytest.mark.parametrize(
    ("frame", "counter"), [h[1:] for h in HOSTILE_STATES], ids=[h[0] for h in HOSTILE_STATES]
)
def test_service_drops_and_counts_each_hostile_state(lockstep_service, frame, counter):
    service = lockstep_service
    node = service.node
    before = (service.counters.rejected, dict(service.errors))

    def held() -> tuple[Any, ...]:
        session = service.session
        return (session.vehicle.state, node._beta, service.counters.ticks, node.seq,
                session.phase.mode, session.schedule.answer)  # fmt: skip

    held_before = held()
    for msg in _parse_all(frame):
        service._handle(msg, time.monotonic())
    assert held() == held_before
    if counter == "rejected":
        assert service.counters.rejected == before[0] + 1
    elif counter == "nothing":  # the lockstep vehicle repeating its state: not used again
        assert (service.counters.rejected, service.errors) == before
    else:
        assert service.counters.rejected == before[0]
        assert service.errors.get(counter, 0) == before[1].get(counter, 0) + 1


def test_service_ignores_messages_from_others(lockstep_service):
    service = lockstep_service
    node = service.node
    held = (
        service.session.vehicle.state,
        service.counters.ticks,
        node.seq,
        service.session.vehicle.armed,
        service.counters.rejected,
    )
    for msg, ids in (
        (heartbeat(armed=False), (FORGER, 1)),  # another vehicle, disarmed
        (raw_setpoint(NEXT, 99, 5.0), (FORGER, 191)),  # setpoints are not for the service
        (_MAV.command_ack_encode(400, 4, 0, 0, 1, 191), (FORGER, 1)),
    ):
        service._handle(_wire(msg, ids), time.monotonic())
    assert (
        service.session.vehicle.state,
        service.counters.ticks,
        node.seq,
        service.session.vehicle.armed,
        service.counters.rejected,
    ) == held


def test_old_states_do_not_pass_for_a_vehicle_restart(lockstep_service):
    """A vehicle restart (its clock goes back) resets the node. Old states that do not keep to
    one clock, too few of them, or a burst of them are stragglers or forgeries: dropped and
    counted. (A forger who sends a slow, consistent new clock cannot be told from a restart
    without signing.)"""
    from service.session import VEHICLE_RESTART_CONFIRM, VEHICLE_RESTART_STATES

    service = lockstep_service
    node = service.node
    held = (service.session.vehicle.state, node._beta, service.counters.ticks)
    n = VEHICLE_RESTART_STATES
    now = time.monotonic()
    step = 2 * VEHICLE_RESTART_CONFIRM / n  # [s] wall between states: slow enough for a clock
    old = [T0 - 2 * US - k * 10_000 for k in range(3 * n)]  # decreasing ...
    old[::2] = [T0 - 3 * US] * len(old[::2])  # ... and interleaved with a fixed old time
    for k, usec in enumerate([*old, *[T0 - 4 * US] * (n - 1)]):  # then one short of a clock
        service._handle(_wire(raw_odometry(usec), VEHICLE), now + k * step)
    assert (service.session.vehicle.state, node._beta, service.counters.ticks) == held
    assert service.counters.rejected == len(old) + n - 1
    now += len(old) * step + 1.0
    for k in range(2 * n):  # a burst on one clock, faster than a vehicle sends
        service._handle(_wire(raw_odometry(k * 1000), VEHICLE), now + k * 1e-4)
    assert service.session.vehicle.state is held[0]
    now += 1.0
    service._handle(_wire(raw_odometry(T0), VEHICLE), now)  # the vehicle again: streak over
    for k in range(n):  # a restarted lockstep vehicle repeats its first state every 50 ms
        service._handle(_wire(raw_odometry(0), VEHICLE), now + (k + 1) * LOCKSTEP_RESEND)
    assert (
        service.session.vehicle.state is not None and service.session.vehicle.state.time_s == 0.0
    )  # a new clock: followed


def test_a_forged_state_from_the_future_does_not_stall_lockstep(lockstep_service):
    """One valid ODOMETRY from the future under the vehicle's ids (a forgery: without signing
    it passes for the vehicle's) made every real state "old": the lockstep vehicle, repeating
    its state every 50 ms, waited for ever. Now its repeated clock is followed within 0.25 s."""
    service = lockstep_service
    now = time.monotonic()
    service._handle(_wire(raw_odometry(T0 + 300_000), VEHICLE), now)  # the forgery
    ticks = service.counters.ticks
    for k in range(5):  # the vehicle's next state, repeated while it waits for an answer
        service._handle(_wire(raw_odometry(T0 + 10_000), VEHICLE), now + (k + 1) * 0.05)
    assert (
        service.session.vehicle.state is not None
        and service.session.vehicle.state.time_s == pytest.approx(5.01)
    )
    assert service.counters.ticks == ticks + 1  # answered


def test_realtime_service_counts_duplicated_and_backward_states(config):
    port = free_udp_port()
    with GuidanceService(config, LinkSettings(f"udpout:127.0.0.1:{port}")) as service:
        service._handle(_wire(heartbeat(), VEHICLE), time.monotonic())
        for usec in (US, US, US // 2):  # new, duplicated, backwards
            service._handle(_wire(raw_odometry(usec), VEHICLE), time.monotonic())
        assert service.counters.rejected == 2
        assert (
            service.session.vehicle.state is not None
            and service.session.vehicle.state.time_s == 1.0
        )


# Processes: a lockstep SITL under a hostile blast ---------------------------------------------


def _scenario_file(tmp_path: Path, duration: float) -> Path:
    doc = yaml.safe_load(PAPER.read_text())
    doc["vessel"] = str(CYBERSHIP2)
    doc["simulation"]["duration"] = duration
    doc["simulation"]["steady_window"] = [0.0, duration]
    path = tmp_path / "hostile.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def udp_ports_of(pid: int) -> list[int]:
    """Local ports of the UDP sockets process ``pid`` holds (Linux /proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:["):
                inodes.add(target[len("socket:[") : -1])
    ports = []
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        cols = line.split()
        if cols[9] in inodes:
            ports.append(int(cols[1].rsplit(":", 1)[1], 16))
    return [p for p in ports if p != 0]


class Hostile:
    """The stranger's socket, on its own address: aims at both endpoints and counts every
    datagram it gets back (the peer rule says: none). It cannot hear the vehicle's stream, so
    it guesses the state time from the wall clock at about lockstep speed (`LOCKSTEP_SPEED`):
    close enough for its forged setpoints to be current now and then, were they ever parsed."""

    def __init__(self, vehicle_port: int, service_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.targets = {
            "vehicle": ("127.0.0.1", vehicle_port),
            "service": ("127.0.0.1", service_port),
        }
        self.sent: Counter[str] = Counter()
        self.received = 0  # datagrams either endpoint sent to the stranger
        self._t0 = time.monotonic()

    def state_usec(self) -> int:
        """The guessed current state time [us], on the simulation's 10 ms grid."""
        ticks = round((time.monotonic() - self._t0) * LOCKSTEP_SPEED * 100)
        return ticks * 10_000

    def send(self, to: str, kind: str, data: bytes) -> None:
        self.sock.sendto(data, self.targets[to])
        self.sent[f"{to}:{kind}"] += 1

    def listen(self) -> None:
        while True:
            try:
                self.sock.recv(65536)
            except BlockingIOError:
                return
            self.received += 1

    def close(self) -> None:
        self.listen()
        self.sock.close()


LOCKSTEP_SPEED = 30.0  # [-] simulated seconds per wall second of a lockstep run, roughly


# A hostile datagram is (endpoint, kind, builder of bytes from the current state time [us]).
Datagram = tuple[str, str, Callable[[int], bytes]]
ABSURD = st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -3e38, 1e6, -1e7])


def _setpoint_to_vehicle(kind: str, ids: tuple[int, int], **kw: Any) -> Datagram:
    def build(now: int) -> bytes:
        args = {"state_time_usec": now, **kw}
        return pack(raw_setpoint(**args), ids)

    return ("vehicle", kind, build)


def _odometry_to_service(kind: str, ids: tuple[int, int], **kw: Any) -> Datagram:
    def build(now: int) -> bytes:
        return pack(raw_odometry(**{"time_usec": now + 10_000, **kw}), ids)

    return ("service", kind, build)


def _static(to: str, kind: str, data: bytes) -> Datagram:
    return (to, kind, lambda now: data)


ENDPOINTS = st.sampled_from(["vehicle", "service"])
hostile_datagrams: st.SearchStrategy[Datagram] = st.one_of(
    st.builds(_static, ENDPOINTS, st.just("garbage"), garbage_from(FOREIGN_FRAMES)),
    st.builds(_static, ENDPOINTS, st.just("empty"), st.just(b"")),
    st.builds(_static, ENDPOINTS, st.just("big"), st.binary(min_size=2000, max_size=8000)),
    # Setpoints the vehicle must reject: from a forger (current state, high seq), for another
    # system or component, absurd forces, unknown flags.
    st.builds(
        lambda seq, surge: _setpoint_to_vehicle("forged", (FORGER, 191), seq=seq, surge=surge),
        st.integers(10**6, UINT32_MAX),
        st.floats(-50, 50),
    ),
    st.builds(
        lambda t: _setpoint_to_vehicle("other target", SERVICE, seq=UINT32_MAX, target=t),
        st.sampled_from([(7, 1), (255, 1), (1, 99), (0, 1)]),
    ),
    st.builds(
        lambda f, axis: _setpoint_to_vehicle("absurd", SERVICE, seq=UINT32_MAX, **{axis: f}),
        ABSURD,
        st.sampled_from(["surge", "sway", "yaw"]),
    ),
    st.builds(
        lambda flags: _setpoint_to_vehicle("bad flags", SERVICE, seq=UINT32_MAX, flags=flags),
        st.integers(4, 255),
    ),
    # ... and ones it must hold as stale: duplicated or reordered (seq and state time both
    # old; a low seq on the current state is what a restarted service sends, and is obeyed).
    st.builds(
        lambda seq, back: (
            "vehicle",
            "stale seq",
            lambda now: pack(raw_setpoint(max(0, now - back), seq, 40.0), SERVICE),
        ),
        st.integers(0, 1),
        st.integers(10_000, 100_000),
    ),
    # States the service must reject or ignore.
    st.builds(
        lambda f, field: _odometry_to_service("absurd", VEHICLE, **{field: f}),
        ABSURD,
        st.sampled_from(["x", "y", "vx", "vy", "yawspeed"]),
    ),
    st.builds(
        lambda v: _odometry_to_service("absurd", VEHICLE, vx=v),
        st.floats(SPEED_LIMIT, 1e4, width=32),
    ),
    st.builds(
        lambda q: _odometry_to_service("bad attitude", VEHICLE, q=q),
        st.sampled_from([(0, 0, 0, 0), (2, 0, 0, 0), (math.nan, 0, 0, 1), (0, 0.7071, 0, 0.7071)]),
    ),
    st.builds(
        lambda frame: _odometry_to_service("bad frame", VEHICLE, frame_id=frame),
        st.integers(0, 255).filter(lambda f: f != mapping.ODOMETRY_FRAME_ID),
    ),
    st.builds(
        lambda t: ("service", "time backwards", lambda now: pack(raw_odometry(t), VEHICLE)),
        st.integers(0, 50_000),
    ),
    st.builds(
        lambda ids: _odometry_to_service("other source", ids, x=3.0),
        st.sampled_from([(FORGER, 1), (1, 2), (2, 1)]),
    ),
    st.builds(
        lambda to, m, p: (to, "unknown id", lambda now: raw_frame(m, p, VEHICLE)),
        ENDPOINTS,
        UNKNOWN_IDS,
        st.binary(max_size=60),
    ),
    st.builds(
        lambda to, p1: (
            to,
            "command",
            lambda now: pack(
                _MAV.command_long_encode(1, 1, 400, 0, p1, 0, 0, 0, 0, 0, 0), (FORGER, 190)
            ),
        ),
        ENDPOINTS,
        st.sampled_from([math.nan, 0.5, -1.0, 2.0]),
    ),
    st.builds(lambda to: (to, "heartbeat", lambda now: pack(heartbeat(), (FORGER, 1))), ENDPOINTS),
    # Valid frames under the real ids, from the stranger's own address: without the peer rule
    # an unsigned endpoint could not tell them from the real ones.
    st.builds(
        lambda surge: _setpoint_to_vehicle("real ids", SERVICE, seq=UINT32_MAX, surge=surge),
        st.floats(-50, 50),
    ),
    st.builds(lambda x: _odometry_to_service("real ids", VEHICLE, x=x), st.floats(-5, 5)),
    st.just(
        (
            "vehicle",
            "real ids",
            lambda now: pack(heartbeat(dialect.MAV_TYPE_ONBOARD_CONTROLLER), SERVICE),
        )
    ),
    st.just(("service", "real ids", lambda now: pack(heartbeat(armed=False), VEHICLE))),
)


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as fh:
        return subprocess.Popen(
            [sys.executable, "-m", *args], stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT
        )


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> int:
    return processes.stop(proc, sig, 10.0)


DURATION = 50.0  # [s] simulated: 5000 lockstep ticks, 3-15 s of wall time, the blast 1-2 s
RUN_BOUND = 80.0  # [s] wall: the run (startup included) must end within this, blast and all
BLAST_EXAMPLES = 150  # hypothesis examples of 10-30 datagrams: about 2500 datagrams


@functools.cache  # derandomized: the same blast for both parameters, drawn once
def _hostile_batches() -> list[list[Datagram]]:
    """The blast, drawn by hypothesis before the run (drawing is slower than the loop)."""
    batches: list[list[Datagram]] = []

    @settings(
        max_examples=BLAST_EXAMPLES,
        deadline=None,
        database=None,
        derandomize=True,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(batch=st.lists(hostile_datagrams, min_size=10, max_size=30))
    def draw(batch: list[Datagram]) -> None:
        batches.append(batch)

    draw()
    return batches


@pytest.mark.slow
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_lockstep_sitl_under_a_strangers_blast_tracks_exactly_and_answers_nobody(
    tmp_path: Path, signed: bool
) -> None:
    """A stranger on its own address blasts both endpoints with a few thousand hostile
    datagrams: garbage, bad CRC, valid-CRC frames with hostile values and valid frames under
    the real ids. The peer rule drops every one before the parser (`protocol.peer`), so the
    run is the clean in-process one, nothing counts as a rejected message, and the stranger
    gets not a single datagram back."""
    batches = _hostile_batches()
    scen = _scenario_file(tmp_path, DURATION)
    port = free_udp_port()
    out = tmp_path / "out"
    vehicle_stats, service_stats = tmp_path / "vehicle.json", tmp_path / "service.json"
    key_args: list[str] = []
    if signed:
        write_new_key(tmp_path / "key")
        key_args = ["--signing-key", str(tmp_path / "key")]
    started, unix_start = time.monotonic(), time.time()
    vehicle_events = Events()
    vehicle = start(
        ["plant_sim", "serve", "--scenario", str(scen), "--mavlink", f"udpin:127.0.0.1:{port}",
         "--lockstep", "--out", str(out), "--no-telemetry", "--stats", str(vehicle_stats),
         *key_args],
        tmp_path / "vehicle.log", vehicle_events,
    )  # fmt: skip
    service_events = Events()
    service = start(
        ["service", "--config", str(scen), "--mavlink", f"udpout:127.0.0.1:{port}", "--lockstep",
         "--no-telemetry", "--stats", str(service_stats), *key_args],
        tmp_path / "service.log", service_events,
    )  # fmt: skip
    hostile: Hostile | None = None
    try:
        share_one_cpu([vehicle.pid, service.pid])
        # The stranger shows up once the service is the vehicle's peer (before that, on an
        # unsigned link, a forged HEARTBEAT could win the race: see docs/faults.md).
        peer = vehicle_events.wait_for("peer", 20.0)
        assert peer["address"].startswith("127.0.0.1:")
        service_ports = udp_ports_of(service.pid)
        assert service_ports, "the service holds no UDP socket"
        hostile = Hostile(port, service_ports[0])
        blast_start = time.monotonic()
        for batch in batches:
            hostile.listen()
            if vehicle.poll() is not None:
                break
            for to, kind, build in batch:
                hostile.send(to, kind, build(hostile.state_usec()))
            time.sleep(0.005)  # about 3000 datagrams/s over about a second of the run
        blast_wall = time.monotonic() - blast_start
        assert service.poll() is None, "the service died in the blast"
        vehicle.wait(max(1.0, RUN_BOUND - (time.monotonic() - started)))
    finally:
        wall = time.monotonic() - started
        if hostile is not None:
            hostile.close()
        vehicle_status = _stop(vehicle)
        service_status = _stop(service)
        service_names = service_events.names()
        vehicle_events.close()
        service_events.close()
    assert vehicle_status == 0 and service_status == 0, (tmp_path / "service.log").read_text()
    assert wall < RUN_BOUND
    assert hostile is not None

    # Nothing hostile reached the law or the plant: the run is the clean in-process one.
    ts = Timeseries.read_csv(out / "timeseries.csv")
    ref = simulate(load_scenario(scen))
    assert len(ts) == len(ref) == round(DURATION * 100) + 1
    assert np.isfinite(ts.data).all()
    np.testing.assert_allclose(ts["t"], ref["t"], atol=1e-9)
    for col in ("x", "y"):
        assert np.max(np.abs(ts[col] - ref[col])) < LOCKSTEP_POSITION_BOUND
    assert np.max(np.abs(ts["psi"] - ref["psi"])) < LOCKSTEP_HEADING_BOUND
    for col in ("tau_surge", "tau_sway", "tau_yaw", "bhat_surge", "bhat_sway", "bhat_yaw"):
        np.testing.assert_allclose(ts[col], ref[col], rtol=1e-5, atol=1e-5)

    # The stranger got nothing back, and every datagram of its was dropped unparsed.
    sent = hostile.sent
    v = json.loads(vehicle_stats.read_text())
    s = json.loads(service_stats.read_text())
    to_vehicle = sum(n for k, n in sent.items() if k.startswith("vehicle:"))
    to_service = sum(n for k, n in sent.items() if k.startswith("service:"))
    print(f"\nstranger sent {sum(sent.values())} datagrams {dict(sorted(sent.items()))}")
    print(f"vehicle peer {v['peer']}\nservice peer {s['peer']}")
    print(f"wall {wall:.1f} s, blast {blast_wall:.1f} s, stranger received {hostile.received}")
    assert sum(sent.values()) >= 1500, "the run outpaced the blast: lengthen it"
    assert hostile.received == 0, "the stranger received datagrams from an endpoint"
    # Loopback may lose a datagram to a full socket buffer, never invent one.
    assert 0.8 * to_vehicle <= v["peer"]["dropped"]["stranger"] <= to_vehicle
    assert 0.8 * to_service <= s["peer"]["dropped"]["stranger"] <= to_service
    assert v["peer"]["changes"] == 1 and s["peer"]["changes"] == 0
    assert v["setpoints_rejected"] == v["messages_rejected"] == v["setpoints_stale"] == 0
    assert s["rejected"] == 0 and s["overruns"] == 0
    assert "ODOMETRY from another system ignored" not in s["errors"]
    if signed:  # nothing of the stranger's reached the signature checks either
        assert v["signing"]["rejected"] == s["signing"]["rejected"] == 0
    assert "vehicle_restarted" not in service_names  # no forged state passed for a new clock

    # The vehicle's .tlog reads back whole, and holds nothing of the stranger's.
    log = mavutil.mavlink_connection(str(out / "vehicle.tlog"))
    kinds: Counter[str] = Counter()
    try:
        while (msg := log.recv_msg()) is not None:
            kinds[msg.get_type()] += 1
            assert unix_start - 1.0 <= msg._timestamp <= time.time(), msg
    finally:
        log.close()
    assert kinds["BAD_DATA"] == 0
    assert kinds["ODOMETRY"] >= len(ts)


STRANGERS = 1000  # [-] sockets, each on its own loopback address
REALTIME_RUN = 60.0  # [s] the vehicle's run, longer than the test: it is stopped
STRANGERS_AT = 3.0  # [s] after the peer is bound, the strangers show up ...
STRANGERS_WATCH = 4.0  # [s] ... and listen this long for anything sent to them


def _tlog_messages(path: Path) -> list[Any]:
    """Every message of a .tlog (UNIX receive time in ``msg._timestamp``), in our dialect."""
    log = mavutil.mavlink_connection(str(path))
    log.mav = new_mav(255, 0)  # GUIDANCE_STATUS is not in pymavlink's default dialect
    out = []
    try:
        while (msg := log.recv_msg()) is not None:
            out.append(msg)
    finally:
        log.close()
    return out


def _strangers(count: int) -> list[socket.socket]:
    """``count`` UDP sockets on 127.0.1.1, 127.0.1.2, ...: distinct source addresses."""
    socks = []
    for i in range(count):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((f"127.0.{1 + i // 250}.{1 + i % 250}", 0))
        sock.setblocking(False)
        socks.append(sock)
    return socks


def _received(socks: list[socket.socket]) -> int:
    n = 0
    for sock in socks:
        while True:
            try:
                sock.recv(65536)
            except BlockingIOError:
                break
            n += 1
    return n


@pytest.mark.slow
@pytest.mark.exclusive  # it counts the service's missed deadlines: the machine to itself
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_thousand_strangers_get_nothing_and_change_nothing_in_real_time(
    tmp_path: Path, signed: bool
) -> None:
    """A real-time SITL pair; 1000 strangers on 1000 loopback addresses each send both
    endpoints an 8-byte datagram and a HEARTBEAT under the real ids. Before the peer rule
    every one of them received every datagram the vehicle sent from then on (a 5,871x
    amplification). Now: none receives anything, the vehicle never falls into its setpoint
    timeout, and the service keeps its ticks and never fails safe."""
    scen = _scenario_file(tmp_path, REALTIME_RUN)
    port = free_udp_port()
    vehicle_stats, service_stats = tmp_path / "vehicle.json", tmp_path / "service.json"
    key_args: list[str] = []
    if signed:
        write_new_key(tmp_path / "key")
        key_args = ["--signing-key", str(tmp_path / "key")]
    out = tmp_path / "out"
    vehicle_events = Events()
    vehicle = start(
        ["plant_sim", "serve", "--scenario", str(scen), "--mavlink", f"udpin:127.0.0.1:{port}",
         "--no-telemetry", "--stats", str(vehicle_stats), "--out", str(out), *key_args],
        tmp_path / "vehicle.log", vehicle_events,
    )  # fmt: skip
    service = _start(
        ["service", "--config", str(scen), "--mavlink", f"udpout:127.0.0.1:{port}",
         "--no-telemetry", "--stats", str(service_stats), *key_args],
        tmp_path / "service.log",
    )  # fmt: skip
    strangers: list[socket.socket] = []
    try:
        peer = vehicle_events.wait_for("peer", 20.0)
        assert peer["address"].startswith("127.0.0.1:")
        bound_at = time.monotonic()
        service_port = udp_ports_of(service.pid)[0]
        strangers = _strangers(STRANGERS)
        time.sleep(STRANGERS_AT)  # the loop tracks before they come (blind wait: no event)
        strangers_at = time.time()  # [s] UNIX, as the vehicle's .tlog stamps what it receives
        frames = {
            "vehicle": (b"\x00" * 8, pack(heartbeat(dialect.MAV_TYPE_ONBOARD_CONTROLLER), SERVICE)),
            "service": (b"\x00" * 8, pack(heartbeat(), VEHICLE)),
        }
        for sock in strangers:  # paced, ~4000 datagrams/s: a burst would overflow the
            for to, target in (("vehicle", port), ("service", service_port)):  # socket buffer
                for frame in frames[to]:
                    sock.sendto(frame, ("127.0.0.1", target))
            time.sleep(0.001)
        watch_end = time.monotonic() + STRANGERS_WATCH
        received = 0
        while time.monotonic() < watch_end:
            received += _received(strangers)
            time.sleep(0.05)
        received += _received(strangers)
        assert vehicle.poll() is None and service.poll() is None, "a process died"
        run_wall = time.monotonic() - bound_at
    finally:
        for sock in strangers:
            sock.close()
        service_status = _stop(service)  # first: its last setpoint is a failsafe, at once
        vehicle_status = _stop(vehicle)
        vehicle_events.close()
    assert vehicle_status == 0 and service_status == 0, (tmp_path / "service.log").read_text()
    v = json.loads(vehicle_stats.read_text())
    s = json.loads(service_stats.read_text())
    print(f"\nstrangers received {received}; vehicle {v}\nservice {s}")
    assert received == 0, f"{STRANGERS} strangers received {received} datagrams"
    sent = 2 * STRANGERS
    assert 0.8 * sent <= v["peer"]["dropped"]["stranger"] <= sent
    assert 0.8 * sent <= s["peer"]["dropped"]["stranger"] <= sent
    assert v["peer"]["changes"] == 1, "the strangers changed the vehicle's peer"
    assert v["timeouts"] == 0, "the vehicle fell into its setpoint timeout"
    assert v["setpoints_rejected"] == v["messages_rejected"] == 0
    assert s["rejected"] == 0, f"the service rejected {s['rejected']} messages: {s['errors']}"
    assert s["failsafe_events"] == 0, "the service failed safe"
    # The service's ticks: on time (measured p99 lateness ~0.2 ms; half a period is the bound)
    # and at the configured rate over the run (the vehicle ran REALTIME_RUN s of it).
    # Overruns while the strangers knock: from the GUIDANCE_STATUS (2 Hz) the vehicle logged
    # just before they came to the last one (the count since start would also hold a stall of
    # the service's start-up on a busy machine, which has nothing to do with strangers).
    overruns = [
        (m._timestamp, m.overruns)
        for m in _tlog_messages(out / "vehicle.tlog")
        if m.get_type() == "GUIDANCE_STATUS"
    ]
    before = [n for t, n in overruns if t <= strangers_at]
    assert before and overruns[-1][0] > strangers_at + STRANGERS_WATCH - 1.0
    assert overruns[-1][1] - before[-1] == 0, f"overruns while the strangers came: {overruns}"
    assert s["lateness"]["p99_ms"] < 5.0
    assert v["setpoints_accepted"] >= 0.9 * run_wall * 100


# A real-time service under a flood ------------------------------------------------------------

FLOODER = """
import os, socket, sys, time
port, seconds = int(sys.argv[1]), float(sys.argv[2])
junk = [os.urandom(60000), b"", b"\\x55" * 200, b"".join([b"\\xfd\\x05" + bytes(15)] * 300)]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
end, n = time.monotonic() + seconds, 0
while time.monotonic() < end:
    try:
        s.sendto(junk[n % len(junk)], ("127.0.0.1", port))
    except OSError:
        pass
    n += 1
print(n)
"""


class StreamingVehicle:
    """A vehicle thread: HEARTBEAT (armed) every 0.2 s and ODOMETRY at 200 Hz on ``udpin``."""

    def __init__(self) -> None:
        self.link = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
        host, port = bound_address(self.link)
        self.connection = f"udpout:{host}:{port}"
        self.setpoints: list[tuple[float, Any]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        t0 = next_hb = next_state = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if peer_binding(self.link).peer is not None and now >= next_hb:
                next_hb = now + 0.2
                self.link.mav.send(heartbeat())
            if peer_binding(self.link).peer is not None and now >= next_state:
                next_state = max(next_state + 0.005, now)
                state = VesselState(now - t0, 1.0, 1.0, 0.5, 0.2, 0.0, 0.0)
                self.link.mav.send(mapping.encode_odometry(self.link.mav, state))
            select.select([self.link.fd], [], [], 0.002)
            while (msg := self.link.recv_msg()) is not None:
                if msg.get_type() == "GUIDANCE_FORCE_SETPOINT":
                    self.setpoints.append((time.monotonic(), msg))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.link.close()


@pytest.mark.slow
@pytest.mark.exclusive  # it measures the service's lateness: the machine to itself
def test_realtime_service_keeps_its_deadlines_under_a_flood_and_recovers(config):
    """About 10^5 garbage datagrams a second (60 kB random, empty, no-magic runs, datagrams of
    300 bad frames) for 1.5 s. The drain stops at each deadline (`_drain(until)`), and the
    link reads a datagram only once the previous one is used up: before, the ticks stalled
    and hundreds of MB piled up in the parser, burying the real states for minutes."""
    vehicle = StreamingVehicle()
    service = GuidanceService(config, LinkSettings(vehicle.connection))
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 5.0
        while service.session.phase.mode != GuidanceMode.TRACKING or service.timing.count < 50:
            assert time.monotonic() < deadline, "the service did not start tracking"
            time.sleep(0.02)
        port = service.link.port.getsockname()[1]
        ticks0, rejected0 = service.timing.count, service.counters.rejected
        flood_s = 1.5
        flood = subprocess.run(
            [sys.executable, "-c", FLOODER, str(port), str(flood_s)],
            capture_output=True,
            text=True,
            timeout=30,
        )
        ticks = service.timing.count - ticks0
        backlog = service.link.mav.buf_len()
        recovered = time.monotonic()
        deadline = recovered + 2.0
        while not (
            service.session.phase.mode == GuidanceMode.TRACKING
            and vehicle.setpoints
            and vehicle.setpoints[-1][0] > recovered
            and not mapping.decode_force_setpoint(vehicle.setpoints[-1][1]).failsafe
        ):
            assert time.monotonic() < deadline, (
                f"no tracking 2 s after the flood ({service.session.phase.mode})"
            )
            time.sleep(0.01)
        lateness = service.timing.lateness()[ticks0 : ticks0 + ticks]
    finally:
        stop.set()
        thread.join(5.0)
        service.close()
        vehicle.close()
    print(
        f"\nflood: {flood.stdout.strip()} datagrams in {flood_s} s; ticks {ticks}; "
        f"lateness p99 {np.percentile(lateness, 99) * 1e3:.2f} ms max {lateness.max() * 1e3:.2f}"
        f" ms; rejected {service.counters.rejected - rejected0}; backlog {backlog} B"
    )
    assert not thread.is_alive()
    # Deadlines kept (measured: >= 155 ticks, p99 lateness 2-6 ms; without the bounded drain
    # 90-120 ticks and 22-26 ms): loose bounds for a shared machine.
    assert ticks >= 0.85 * flood_s * config.rate
    assert np.percentile(lateness, 90) < 1.5 * config.period
    assert backlog < 65536  # at most the datagram in hand
    # The flood came from a stranger's address: dropped before the parser (`protocol.peer`),
    # so nothing of it counts as a rejected MAVLink message.
    assert service.peer is not None
    assert service.peer.dropped[DropReason.STRANGER] > 1000
    assert service.counters.rejected == rejected0
