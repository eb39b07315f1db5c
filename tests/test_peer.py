"""The peer rule (`protocol.peer`): each side follows one authenticated peer, nobody else.

* The rule on a fake clock, no sockets: who binds, who is dropped and why, when the peer may
  change, what is reported.
* Real UDP and TCP links on 127.0.0.1 from `open_link`: a stranger gets nothing back whatever
  it sends, cannot change where a link sends, and a peer that restarts on a new port is
  followed once the old one has been silent for the timeout; with signing the proof must be
  signed.

The process-level tests (a lockstep and a real-time SITL pair under a stranger's blast, and a
thousand strangers) are in ``tests/test_hostile.py``.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.mapping import encode_odometry
from protocol.mavlink import (
    DroppedDatagram,
    bound_address,
    dialect,
    new_mav,
    open_link,
    peer_binding,
)
from protocol.peer import Admission, DropReason, PeerBinding, PeerRule, format_address
from protocol.signing import enable_signing, new_signed_mav
from protocol.types import GuidanceStatus, VesselState
from service.config.guidance import load_guidance
from service.link import LinkSettings
from service.phases import Phase
from service.runtime import GuidanceService, ServiceOptions
from service.telemetry.schema import status_sample
from tests.conftest import PAPER
from tests.sitl_helpers import log_lines, receive

VEHICLE = (1, 1)  # (system, component)
SERVICE = (1, 191)
KEY = bytes(range(1, 33))
A = ("127.0.0.1", 40001)
B = ("127.0.0.1", 40002)
C = ("127.0.0.2", 40001)


def _heartbeat(ids: tuple[int, int], key: bytes | None = None) -> bytes:
    mav = new_mav(*ids) if key is None else new_signed_mav(*ids, key)
    msg = mav.heartbeat_encode(
        dialect.MAV_TYPE_SURFACE_BOAT, dialect.MAV_AUTOPILOT_GENERIC, 0, 0, 0
    )
    return bytes(msg.pack(mav))


def _parsed(frame: bytes) -> Any:
    msg = new_mav(255, 0).parse_char(frame)
    assert msg is not None
    return msg


HB_VEHICLE = _parsed(_heartbeat(VEHICLE))
HB_OTHER = _parsed(_heartbeat((7, 1)))
_STATE_MAV = new_mav(*VEHICLE)
ODOMETRY = _parsed(
    bytes(encode_odometry(_STATE_MAV, VesselState(1.0, 0, 0, 0, 0, 0, 0)).pack(_STATE_MAV))
)


# The rule, on a fake clock -------------------------------------------------------------------


def test_the_first_proof_binds_and_everyone_else_is_dropped_unparsed() -> None:
    binding = PeerBinding(PeerRule(*VEHICLE, timeout=3.0))
    assert binding.destination() is None, "a listening link has nobody to send to at first"
    assert binding.dropped[DropReason.NO_PEER] == 1
    # Before any proof, an address is parsed only for the proof.
    assert binding.admit(A, 0.0) is Admission.PROBE
    assert not binding.on_message(ODOMETRY, A, Admission.PROBE, 0.0), "unproven state passed"
    assert not binding.on_message(HB_OTHER, A, Admission.PROBE, 0.0), "wrong ids proved a peer"
    assert binding.peer is None
    assert binding.on_message(HB_VEHICLE, A, Admission.PROBE, 0.1)
    assert binding.peer == A and binding.destination() == A and binding.changes == 1
    # From now on: the peer's datagrams pass; another address's are dropped before parsing,
    # even a valid proof under the peer's ids.
    assert binding.admit(A, 0.2) is Admission.PEER
    assert binding.on_message(ODOMETRY, A, Admission.PEER, 0.2)
    for t in (0.3, 1.0, 3.0):
        assert binding.admit(B, t) is Admission.DROP
    assert binding.dropped[DropReason.STRANGER] == 3
    assert binding.dropped[DropReason.UNPROVEN] == 2
    assert binding.peer == A


def test_the_peer_changes_only_after_the_timeout_of_silence_and_a_new_proof() -> None:
    binding = PeerBinding(PeerRule(*VEHICLE, timeout=3.0))
    binding.on_message(HB_VEHICLE, A, binding.admit(A, 0.0), 0.0)
    # A's proofs keep it current; traffic that is not a proof does not.
    binding.on_message(HB_VEHICLE, A, binding.admit(A, 2.0), 2.0)
    binding.on_message(ODOMETRY, A, binding.admit(A, 4.5), 4.5)
    assert binding.admit(B, 5.0) is Admission.DROP, "replaced before 3 s without a proof"
    # 3 s after A's last proof (t = 2.0) A is silent: B may prove itself, and only with a proof.
    assert binding.admit(B, 5.01) is Admission.PROBE
    assert not binding.on_message(ODOMETRY, B, Admission.PROBE, 5.01)
    assert binding.peer == A, "a message that is no proof changed the peer"
    assert binding.on_message(HB_VEHICLE, B, binding.admit(B, 5.02), 5.02)
    assert binding.peer == B and binding.changes == 2
    # ... and now A is the stranger.
    assert binding.admit(A, 5.03) is Admission.DROP


def test_a_fixed_destination_never_changes() -> None:
    binding = PeerBinding(PeerRule(), fixed=A)
    assert binding.destination() == A
    for t in (0.0, 10.0, 1e6):
        assert binding.admit(B, t) is Admission.DROP
    assert binding.admit(A, 1e6) is Admission.PEER
    assert binding.peer == A and binding.changes == 0


def test_each_change_is_reported_and_each_drop_reason_once() -> None:
    rule = PeerRule(*VEHICLE, timeout=1.0)
    binding = PeerBinding(rule)
    for t in (0.0, 0.1):
        binding.on_message(ODOMETRY, C, binding.admit(C, t), t)
    binding.on_message(HB_VEHICLE, A, binding.admit(A, 0.2), 0.2)
    for _ in range(5):
        binding.admit(B, 0.3)
    binding.on_message(HB_VEHICLE, B, binding.admit(B, 2.0), 2.0)
    lines = [event.describe(rule) for event in binding.take_events()]
    assert lines == [
        "MAVLink messages before a HEARTBEAT from system 1, component 1 are dropped "
        "(first from 127.0.0.2:40001; further ones counted)",
        "MAVLink peer is 127.0.0.1:40001 (a HEARTBEAT from system 1, component 1)",
        "MAVLink datagrams from an address that is not the peer are dropped "
        "(first from 127.0.0.1:40002; further ones counted)",
        "MAVLink peer changed from 127.0.0.1:40001 to 127.0.0.1:40002 (the old one was silent "
        "for more than 1 s)",
    ]
    assert binding.take_events() == []
    assert binding.figures() == {
        "peer": "127.0.0.1:40002",
        "changes": 2,
        "dropped": {"stranger": 5, "unproven": 2, "no peer": 0},
    }


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"system": 256}, r"PeerRule\.system must be None or an integer in \[0, 255\]"),
        ({"component": -1}, r"PeerRule\.component must be None or an integer"),
        ({"timeout": 0.0}, r"PeerRule\.timeout must be finite and > 0 s, got 0\.0"),
        ({"timeout": float("nan")}, r"PeerRule\.timeout must be finite and > 0 s"),
    ],
)
def test_a_bad_rule_is_refused_by_name(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PeerRule(**kwargs)


# Real links ----------------------------------------------------------------------------------


class Stranger:
    """A UDP socket on its own loopback address: sends what it is told and counts what it gets."""

    def __init__(self, host: str = "127.0.0.1") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.setblocking(False)
        self.received = 0

    def send(self, data: bytes, to: tuple[str, int]) -> None:
        self.sock.sendto(data, to)

    def count(self) -> int:
        while True:
            try:
                self.sock.recv(65536)
            except BlockingIOError:
                return self.received
            self.received += 1

    def close(self) -> None:
        self.sock.close()


def _drain(link: Any, seconds: float) -> list[Any]:
    """Everything ``recv_msg`` gives within ``seconds`` (dropped datagrams included)."""
    out: list[Any] = []
    end = time.monotonic() + seconds
    while (remaining := end - time.monotonic()) > 0:
        select.select([link.fd], [], [], remaining)
        while (msg := link.recv_msg()) is not None:
            out.append(msg)
    return out


@pytest.fixture
def listening() -> Iterator[Any]:
    """A service-side udpin link that follows the vehicle (1/1), with a 0.3 s peer timeout."""
    link = open_link(
        "udpin:127.0.0.1:0", source_system=1, source_component=191,
        peer=PeerRule(*VEHICLE, timeout=0.3),
    )  # fmt: skip
    try:
        yield link
    finally:
        link.close()


@contextlib.contextmanager
def _vehicle(port: int) -> Iterator[Any]:
    link = open_link(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        yield link
    finally:
        link.close()


def _beat(link: Any) -> None:
    link.mav.heartbeat_send(dialect.MAV_TYPE_SURFACE_BOAT, dialect.MAV_AUTOPILOT_GENERIC, 0, 0, 0)


def test_a_stranger_gets_nothing_back_and_cannot_change_where_we_send(listening) -> None:
    address = bound_address(listening)
    stranger = Stranger()
    try:
        # Before the peer: garbage, an empty datagram and a proof with the wrong ids.
        for data in (b"\x00" * 8, b"", _heartbeat((7, 1)), _heartbeat(SERVICE)):
            stranger.send(data, address)
        got = _drain(listening, 0.1)
        assert [m.get_type() for m in got] == ["PEER_DROPPED"] * 4, "an unproven datagram passed"
        _beat(listening)  # nobody to send to yet
        assert stranger.count() == 0
        with _vehicle(address[1]) as vehicle:
            _beat(vehicle)
            assert receive(listening, "HEARTBEAT").get_srcSystem() == 1
            assert peer_binding(listening).peer == bound_address_of(vehicle)
            # The stranger now sends valid frames under the vehicle's own ids, many times.
            for _ in range(50):
                stranger.send(_heartbeat(VEHICLE), address)
                _beat(vehicle)
            got = _drain(listening, 0.2)
            hb = [m for m in got if m.get_type() == "HEARTBEAT"]
            assert len(hb) == 50, "the peer's heartbeats must all pass"
            dropped = [m for m in got if isinstance(m, DroppedDatagram)]
            assert len(dropped) == 50 and {m.source for m in dropped} == {
                stranger_address(stranger)
            }
            for _ in range(20):
                _beat(listening)
            assert _drain_raw(vehicle) >= 20
            assert stranger.count() == 0, "a stranger received our datagrams"
            figures = peer_binding(listening).figures()
            assert figures["dropped"]["stranger"] == 50 and figures["changes"] == 1
    finally:
        stranger.close()


def bound_address_of(link: Any) -> tuple[str, int]:
    """Where a udpout link's datagrams come from, as its peer sees it (loopback)."""
    _, port = link.port.getsockname()[:2]
    return ("127.0.0.1", port)


def stranger_address(stranger: Stranger) -> tuple[str, int]:
    host, port = stranger.sock.getsockname()[:2]
    return (host, port)


def _drain_raw(link: Any, seconds: float = 0.2) -> int:
    return sum(1 for m in _drain(link, seconds) if not isinstance(m, DroppedDatagram))


def test_a_peer_that_restarts_on_a_new_port_is_followed_after_the_timeout(listening) -> None:
    address = bound_address(listening)
    binding = peer_binding(listening)
    with _vehicle(address[1]) as first:
        _beat(first)
        receive(listening, "HEARTBEAT")
        old = binding.peer
        with _vehicle(address[1]) as second:  # the restarted vehicle, on a new port
            _beat(second)
            got = _drain(listening, 0.1)
            assert binding.peer == old, "replaced while the old peer was not yet silent"
            assert [m.get_type() for m in got] == ["PEER_DROPPED"]
            time.sleep(0.35)  # the old one is silent for longer than the 0.3 s timeout
            _beat(second)
            receive(listening, "HEARTBEAT")
            assert binding.peer == bound_address_of(second) != old
            assert binding.changes == 2
            _beat(listening)
            assert _drain_raw(second) == 1
            assert _drain_raw(first) == 0, "the old peer still receives after the change"


def test_on_a_signed_link_only_a_signed_proof_binds(listening) -> None:
    enable_signing(listening, KEY)
    address = bound_address(listening)
    stranger = Stranger()
    try:
        stranger.send(_heartbeat(VEHICLE), address)  # right ids, unsigned
        stranger.send(_heartbeat(VEHICLE, key=bytes(32 * [7])), address)  # another key
        _drain(listening, 0.1)
        assert peer_binding(listening).peer is None, "an unsigned or mis-signed proof bound"
        _beat(listening)
        assert stranger.count() == 0
        stranger.send(_heartbeat(VEHICLE, key=KEY), address)
        receive(listening, "HEARTBEAT")
        assert peer_binding(listening).peer == stranger_address(stranger)
    finally:
        stranger.close()


def test_a_sending_link_takes_datagrams_from_its_destination_only() -> None:
    listener = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
    try:
        with _vehicle(bound_address(listener)[1]) as sender:
            stranger = Stranger()
            try:
                _beat(sender)  # binds the sender's socket to a port, and proves it the peer
                receive(listener, "HEARTBEAT")
                stranger.send(_heartbeat(VEHICLE), bound_address_of(sender))
                got = _drain(sender, 0.1)
                assert [m.get_type() for m in got] == ["PEER_DROPPED"]
                _beat(listener)
                assert receive(sender, "HEARTBEAT").get_srcSystem() == 1
            finally:
                stranger.close()
    finally:
        listener.close()


def test_tcpin_holds_back_an_unproven_connection_and_closes_it_after_the_timeout() -> None:
    link = open_link(
        "tcpin:127.0.0.1:0", source_system=1, source_component=191,
        peer=PeerRule(*VEHICLE, timeout=0.3),
    )  # fmt: skip
    try:
        address = bound_address(link)
        stranger = socket.create_connection(address, timeout=2.0)
        try:
            stranger.sendall(_heartbeat((7, 1)))
            end = time.monotonic() + 0.6
            got = []
            while time.monotonic() < end:
                if (msg := link.recv_msg()) is not None:
                    got.append(msg)
                _beat(link)
                time.sleep(0.01)
            assert not [m for m in got if m.get_type() == "HEARTBEAT"]
            stranger.settimeout(0.5)
            assert stranger.recv(65536) == b"", "an unproven connection received data"
        finally:
            stranger.close()
        vehicle = socket.create_connection(address, timeout=2.0)
        try:
            vehicle.sendall(_heartbeat(VEHICLE))
            end = time.monotonic() + 2.0
            while peer_binding(link).peer is None and time.monotonic() < end:
                link.recv_msg()
                time.sleep(0.005)
            assert peer_binding(link).peer is not None, "the vehicle's connection did not bind"
            _beat(link)
            vehicle.settimeout(2.0)
            data = vehicle.recv(65536)
            assert data and new_mav(255, 0).parse_char(data).get_type() == "HEARTBEAT"
        finally:
            vehicle.close()
    finally:
        link.close()


def test_the_service_logs_announces_and_reports_its_peer() -> None:
    """The service listening (udpin): the vehicle's HEARTBEAT makes it the peer; the change is
    logged, announced to the vehicle in a STATUSTEXT, and carried by the status that the zenoh
    publisher sends (``peer``, ``peer_changes``, ``peer_dropped``); a stranger after it is
    logged once and counted."""
    statuses: list[GuidanceStatus] = []
    service = GuidanceService(
        load_guidance(PAPER),
        LinkSettings("udpin:127.0.0.1:0"),
        ServiceOptions(arm=False, status_rate=20.0),
    )
    service.on_status.append(statuses.append)
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    stranger = Stranger()
    stranger_at = format_address(stranger_address(stranger))
    texts: list[str] = []
    collecting = log_lines()
    lines = collecting.__enter__()
    try:
        thread.start()
        port = bound_address(service.link)[1]
        with _vehicle(port) as vehicle:
            end = time.monotonic() + 3.0
            while not (statuses and statuses[-1].peer_dropped >= 3):
                assert time.monotonic() < end, f"no peer in the status: {statuses[-1:]}"
                _beat(vehicle)
                stranger.send(_heartbeat(VEHICLE), ("127.0.0.1", port))
                texts += [m.text for m in _drain(vehicle, 0.05) if m.get_type() == "STATUSTEXT"]
            me = f"127.0.0.1:{bound_address_of(vehicle)[1]}"
    finally:
        stop.set()
        thread.join(5.0)
        service.close()
        received = stranger.count()
        stranger.close()
        collecting.__exit__(None, None, None)
    status = statuses[-1]
    assert (status.peer, status.peer_changes) == (me, 1)
    sample = status_sample(status)
    assert (sample["peer"], sample["peer_changes"]) == (me, 1)
    assert sample["peer_dropped"] == status.peer_dropped >= 3
    assert f"guidance: MAVLink peer is {me} (a HEARTBEAT from system 1, component 1)" in lines
    assert [line for line in lines if "not the peer are dropped" in line] == [
        "guidance: MAVLink datagrams from an address that is not the peer are dropped (first "
        f"from {stranger_at}; further ones counted)"
    ]
    assert any(text.startswith("guidance: MAVLink peer is") for text in texts), texts
    assert received == 0


def test_a_silent_stranger_on_tcpin_is_closed_and_the_vehicle_then_gets_through() -> None:
    """A stranger connects to the service's tcpin port first and says nothing: pymavlink
    would hold that connection for good (and the vehicle's wait in the backlog). The peer rule
    closes it after the timeout; the vehicle's connection then proves itself."""
    service = GuidanceService(
        load_guidance(PAPER),
        LinkSettings("tcpin:127.0.0.1:0"),
        ServiceOptions(arm=False, heartbeat_timeout=0.3),
    )
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    try:
        thread.start()
        address = bound_address(service.link)
        stranger = socket.create_connection(address, timeout=2.0)
        vehicle = socket.create_connection(address, timeout=2.0)  # waits in the backlog
        try:
            stranger.settimeout(2.0)
            assert stranger.recv(65536) == b"", "the silent stranger was not closed"
            end = time.monotonic() + 3.0
            while not (service.peer is not None and service.peer.peer is not None):
                assert time.monotonic() < end, "the vehicle's connection never proved itself"
                vehicle.sendall(_heartbeat(VEHICLE))
                time.sleep(0.05)
            assert service.session.phase is not Phase.NO_VEHICLE
        finally:
            stranger.close()
            vehicle.close()
    finally:
        stop.set()
        thread.join(5.0)
        service.close()


# The rule under random traffic ----------------------------------------------------------------


class _Msg:
    """A parsed message, as much of one as the rule reads."""

    def __init__(self, proof: bool, system: int) -> None:
        self.proof, self.system = proof, system

    def get_msgId(self) -> int:
        return 0 if self.proof else 331

    def get_type(self) -> str:
        return "HEARTBEAT" if self.proof else "ODOMETRY"

    def get_srcSystem(self) -> int:
        return self.system

    def get_srcComponent(self) -> int:
        return 1


DATAGRAM = st.tuples(
    st.floats(min_value=0.0, max_value=2.0),  # [s] after the previous one
    st.integers(min_value=0, max_value=3),  # which of four addresses sent it
    st.booleans(),  # a HEARTBEAT (else some other message)
    st.sampled_from([1, 1, 1, 9]),  # its system id: mostly the expected one
)


@given(traffic=st.lists(DATAGRAM, max_size=60))
def test_nothing_goes_to_an_address_that_has_not_proven_itself(traffic) -> None:
    """Random datagrams from four addresses into a listening link's rule: it sends only to an
    address whose proof it delivered, delivers nothing else of an address that is not the
    peer, and changes the peer only after the current one has been silent for the timeout."""
    rule = PeerRule(system=1, component=1, timeout=1.0)
    binding = PeerBinding(rule)
    proven: set[tuple[str, int]] = set()
    last_proof = -math.inf
    now = 0.0
    for gap, who, heartbeat, system in traffic:
        now += gap
        source = (f"127.0.0.{who + 1}", 14550 + who)
        msg = _Msg(heartbeat, system)
        peer_before = binding.peer
        admission = binding.admit(source, now)
        # A dropped datagram is never parsed (protocol.mavlink): no message to judge.
        delivered = admission is not Admission.DROP and binding.on_message(
            msg, source, admission, now
        )
        proof = heartbeat and system == 1
        if source != peer_before and delivered:
            assert proof, "a stranger's message was delivered"
            assert peer_before is None or now - last_proof > rule.timeout, "peer taken over"
        if delivered and proof:
            proven.add(source)
            last_proof = now if binding.peer == source else last_proof
        destination = binding.destination()
        assert destination is None or destination in proven, f"sent to {destination}"
