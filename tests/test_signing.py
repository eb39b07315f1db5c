"""MAVLink 2 signing (:mod:`protocol.signing`): key files and keygen, the verifier's rules,
pymavlink's lockout by one forged frame and ours not, and a signed SITL (vehicle and service as
processes over real UDP on 127.0.0.1) attacked by a third party.
"""

from __future__ import annotations

import hashlib
import json
import os
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from plant_sim.__main__ import main as plant_main
from plant_sim.processes import free_udp_port
from protocol import mapping
from protocol.mavlink import bound_address, dialect, new_mav, open_link
from protocol.signing import (
    KEY_BYTES,
    TICKS_PER_SECOND,
    Rejection,
    SigningClock,
    SigningKeyError,
    enable_signing,
    load_key,
    new_signed_mav,
    rejection_of,
    signing_ticks,
    write_new_key,
)
from protocol.signing import main as signing_main
from protocol.types import ForceSetpoint, VesselState
from service.__main__ import main as service_main
from service.config.arguments import run
from service.config.guidance import load_guidance
from service.events import Rejected
from service.record.timeseries import Timeseries, summary
from service.session import GuidanceSession
from service.telemetry import schema
from tests.conftest import PAPER, ROOT
from tests.sitl_helpers import Events, scenario_file, start, stop

KEY = bytes(range(1, KEY_BYTES + 1))  # the fleet's key in these tests
WRONG_KEY = hashlib.sha256(b"not the key").digest()
YEAR = 365 * 86400 * TICKS_PER_SECOND  # [ticks]
SERVICE = (1, dialect.MAV_COMP_ID_ONBOARD_COMPUTER)  # (sysid, compid) of the guidance service
VEHICLE = (1, dialect.MAV_COMP_ID_AUTOPILOT1)
GCS = (255, 190)  # a ground station without the key
ARM = dialect.MAV_CMD_COMPONENT_ARM_DISARM
ON_REFERENCE = {"eta": [0.0, 0.0, 0.0], "nu": [0.08, 0.0, 0.02]}  # the ellipse at t = 0
B0 = [1.3, -1.9, -0.8660254037844387]  # [N, N, N m] b(0) of the paper's disturbance
STEADY_RMS_BOUND = 0.01  # [m] as the unsigned SITL tests


# Frames -------------------------------------------------------------------------------------


def _now() -> int:
    return signing_ticks(time.time())


def _stock(system: int, component: int, key: bytes | None, timestamp: int = 0) -> Any:
    """A packer with pymavlink's own signing state (what ``link.setup_signing`` sets)."""
    mav = new_mav(system, component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = timestamp
    return mav


def _setpoint(mav: Any, seq: int, surge: float = 0.5, state_time: float = 0.0) -> bytes:
    sp = ForceSetpoint(state_time, state_time, seq, surge, 0.0, 0.0, failsafe=False)
    msg = mapping.encode_force_setpoint(mav, sp, target_system=1, target_component=1)
    return bytes(msg.pack(mav))


def _command(mav: Any, command: int = ARM, param1: float = 0.0) -> bytes:
    msg = mav.command_long_encode(1, 1, command, 0, param1, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def _heartbeat(mav: Any) -> bytes:
    return bytes(mav.heartbeat_encode(dialect.MAV_TYPE_SURFACE_BOAT, 0, 0, 0, 0).pack(mav))


def _odometry(mav: Any, x: float = 50.0) -> bytes:
    state = VesselState(1.0, x, 0.0, 0.0, 0.0, 0.0, 0.0)
    return bytes(mapping.encode_odometry(mav, state).pack(mav))


def _types(mav: Any, frame: bytes) -> list[str]:
    return [m.get_type() for m in mav.parse_buffer(frame) or []]


def _signed_frame(key: bytes, msgid: int, payload: bytes, timestamp: int) -> bytes:
    """A signed MAVLink 2 frame built by hand (for a message id no dialect knows)."""
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 1, 0, 0, *SERVICE, msgid & 0xFFFF, 0)
    body = head + payload + b"\x00\x00" + bytes([0]) + timestamp.to_bytes(6, "little")
    return body + hashlib.sha256(key + body).digest()[:6]


# Key files ----------------------------------------------------------------------------------


def _key_file(path: Path, text: str | bytes, mode: int = 0o600) -> Path:
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    path.chmod(mode)
    return path


def test_keygen_writes_a_0600_key_that_loads(tmp_path):
    path = tmp_path / "fleet.key"
    old = os.umask(0)  # a permissive umask must not widen the mode
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "protocol.signing", "keygen", str(path)],
            capture_output=True,
            text=True,
            timeout=30,
            cwd=ROOT,
        )
    finally:
        os.umask(old)
    assert proc.returncode == 0, proc.stderr
    assert (path.stat().st_mode & 0o777) == 0o600
    text = path.read_text()
    assert len(text) == 65 and text.endswith("\n")
    assert len(load_key(path)) == KEY_BYTES
    other = tmp_path / "other.key"
    assert signing_main(["keygen", str(other)]) == 0
    assert load_key(other) != load_key(path)


def test_keygen_refuses_to_overwrite_unless_forced(tmp_path, capsys):
    path = _key_file(tmp_path / "k", KEY.hex() + "\n", 0o644)
    assert signing_main(["keygen", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists" in err and str(path) in err
    assert signing_main(["keygen", "--force", str(path)]) == 0
    assert (path.stat().st_mode & 0o777) == 0o600 and load_key(path) != KEY


@pytest.mark.parametrize(
    ("content", "mode", "match"),
    [
        (None, 0o600, "no such file"),
        ("", 0o600, "got 0 characters"),
        (KEY.hex()[:-2] + "\n", 0o600, "64 hexadecimal digits.*got 62"),
        (KEY.hex() + "00\n", 0o600, "got 66"),
        (KEY.hex() + "\n\n", 0o600, "got 65"),
        ("zz" + KEY.hex()[2:] + "\n", 0o600, "not a hexadecimal digit"),
        (KEY, 0o600, "got 32 characters"),  # 32 raw bytes are not the format
        ("00" * 32 + "\n", 0o600, "all-zero"),
        (KEY.hex() + "\n", 0o644, "permissions 0644.*chmod 600"),
        (KEY.hex() + "\n", 0o640, "permissions 0640"),
        (KEY.hex() + "\n", 0o602, "permissions 0602"),
    ],
)
def test_bad_key_file_is_refused_in_one_line_naming_it(tmp_path, content, mode, match):
    path = tmp_path / "k.key"
    if content is not None:
        _key_file(path, content, mode)
    with pytest.raises(SigningKeyError, match=match) as info:
        load_key(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_key_file_formats_that_load(tmp_path):
    assert load_key(_key_file(tmp_path / "a", KEY.hex())) == KEY  # no newline
    assert load_key(_key_file(tmp_path / "b", KEY.hex().upper() + "\r\n")) == KEY
    assert load_key(_key_file(tmp_path / "c", KEY.hex() + "\n", 0o400)) == KEY
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_key(tmp_path)


@pytest.mark.parametrize("command", ["service", "serve", "sitl"])
def test_bad_key_file_exits_2_in_one_line(tmp_path, capsys, command):
    open_key = _key_file(tmp_path / "open.key", KEY.hex() + "\n", 0o644)
    short = _key_file(tmp_path / "short.key", "abcd\n")
    for key in (open_key, short, tmp_path / "missing.key"):
        key_args = ["--signing-key", str(key)]
        if command == "service":
            status = service_main(
                ["--config", str(PAPER), "--mavlink", "udpout:127.0.0.1:9", *key_args]
            )
        elif command == "serve":
            status = run(plant_main, ["serve", "--scenario", str(PAPER), "--mavlink",
                                      "udpin:127.0.0.1:0", *key_args])  # fmt: skip
        else:
            status = run(plant_main, ["sitl", "--scenario", str(PAPER), "--out",
                                      str(tmp_path / "o"), *key_args])  # fmt: skip
        captured = capsys.readouterr()
        assert status == 2, captured
        assert captured.err.count("\n") == 1, captured.err
        assert "--signing-key" in captured.err and str(key) in captured.err


@pytest.mark.slow
def test_a_too_open_key_file_stops_each_process_with_status_2(tmp_path):
    key = _key_file(tmp_path / "open.key", KEY.hex() + "\n", 0o644)
    commands = {
        "service": ["service", "--config", str(PAPER), "--mavlink", "udpout:127.0.0.1:9"],
        "serve": ["plant_sim", "serve", "--scenario", str(PAPER), "--mavlink",
                  "udpin:127.0.0.1:0", "--no-telemetry"],
        "sitl": ["plant_sim", "sitl", "--scenario", str(PAPER), "--out", str(tmp_path / "o")],
    }  # fmt: skip
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-m", *args, "--signing-key", str(key)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        for name, args in commands.items()
    }
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, (name, out, err)
        assert err.count("\n") == 1 and "permissions 0644" in err, (name, err)


# The verifier's rules -----------------------------------------------------------------------


class FakeClock:
    """A signing clock the test sets [ticks]."""

    def __init__(self, now: int) -> None:
        self.now = now

    def __call__(self) -> int:
        return self.now


def test_verifier_rules_change_no_state_before_a_frame_is_valid():
    t0 = _now()
    clock = FakeClock(t0)
    rx = new_signed_mav(*VEHICLE, KEY, clock=clock)
    verifier = rx.verifier

    def reasons(frame: bytes) -> list[str | None]:
        out = []
        for m in rx.parse_buffer(frame) or []:
            r = rejection_of(m)
            out.append(r.kind.value if r is not None else None)
        return out

    real = _stock(*SERVICE, KEY, t0)
    assert reasons(_setpoint(real, 1)) == [None]
    assert verifier.last_timestamp(0, *SERVICE) == t0
    # Forged far future, wrong key: rejected for its signature; the stream does not move.
    assert reasons(_setpoint(_stock(*SERVICE, WRONG_KEY, t0 + YEAR), 2)) == ["bad signature"]
    assert verifier.last_timestamp(0, *SERVICE) == t0
    # Right key, but 61 s ahead of / behind the local clock (a replay after a clock step).
    ahead, behind = t0 + 61 * TICKS_PER_SECOND, t0 - 61 * TICKS_PER_SECOND
    assert reasons(_setpoint(_stock(*SERVICE, KEY, ahead), 3)) == ["too new"]
    assert reasons(_setpoint(_stock(*SERVICE, KEY, behind), 3)) == ["too old"]
    assert reasons(_setpoint(_stock(*GCS, KEY, behind), 3)) == ["too old"]  # new stream, too
    assert verifier.last_timestamp(0, *SERVICE) == t0
    assert verifier.last_timestamp(0, *GCS) is None
    # Replay: the same timestamp, or an older one within the window.
    assert reasons(_setpoint(_stock(*SERVICE, KEY, t0), 4)) == ["replayed"]
    assert reasons(_setpoint(_stock(*SERVICE, KEY, t0 - 5), 4)) == ["replayed"]
    # 59 s ahead is inside the window; streams are separate, and so are link ids.
    assert reasons(_setpoint(_stock(*SERVICE, KEY, t0 + 59 * TICKS_PER_SECOND), 5)) == [None]
    assert reasons(_setpoint(_stock(*GCS, KEY, t0 - 59 * TICKS_PER_SECOND), 1)) == [None]
    other_link = _stock(*SERVICE, KEY, t0 + 1)
    other_link.signing.link_id = 7
    assert reasons(_setpoint(other_link, 6)) == [None]
    # Unsigned, MAVLink 1, and an unknown message id (pymavlink would skip the check).
    assert reasons(_setpoint(new_mav(*SERVICE), 7)) == ["unsigned"]
    v1 = new_mav(*SERVICE)
    assert reasons(bytes(v1.heartbeat_encode(0, 0, 0, 0, 0).pack(v1, force_mavlink1=True))) == [
        "unsigned"
    ]
    unknown = _signed_frame(WRONG_KEY, 42424, b"\x01\x02", t0 + 2)
    assert reasons(unknown) == ["bad signature"]
    assert _types(_stock(*VEHICLE, KEY, t0), unknown) == ["UNKNOWN_42424"]  # stock: unchecked
    latest = t0 + 59 * TICKS_PER_SECOND  # the stream's last timestamp
    assert _types(rx, _signed_frame(KEY, 42424, b"\x01\x02", latest + 1)) == ["UNKNOWN_42424"]
    counts = verifier.counts.as_dict()
    assert counts == {
        "accepted": 5,
        "unsigned": 2,
        "bad_signature": 2,
        "too_new": 1,
        "too_old": 2,
        "replayed": 2,
        "rejected": 9,
    }


def test_bad_data_from_signing_names_kind_message_and_sender():
    rx = new_signed_mav(*VEHICLE, KEY)
    (msg,) = rx.parse_buffer(_command(new_mav(*GCS)))
    rejected = rejection_of(msg)
    assert rejected is not None
    assert rejected.kind is Rejection.UNSIGNED
    assert rejected.detail == "COMMAND_LONG from 255/190"
    assert rejected.source == GCS
    (corrupt,) = rx.parse_buffer(b"\x00\x01\x02")
    assert corrupt.get_type() == "BAD_DATA" and rejection_of(corrupt) is None


def test_outgoing_timestamps_follow_the_local_clock_only():
    clock = FakeClock(_now())
    mav = new_signed_mav(*SERVICE, KEY, clock=clock)

    def sent_timestamp() -> int:
        return int.from_bytes(_heartbeat(mav)[-12:-6], "little")

    first = sent_timestamp()
    assert first == clock.now
    assert sent_timestamp() == first + 1  # strictly increasing within one tick
    # A validly signed far-future frame (a peer with a wrong clock) is rejected and does not
    # move our clock (pymavlink's check would set signing.timestamp to it).
    peer = _stock(*VEHICLE, KEY, clock.now + YEAR)
    assert _types(mav, _heartbeat(peer)) == ["BAD_DATA"]
    mav.signing.timestamp = clock.now + YEAR  # even a direct write is capped at the window
    assert sent_timestamp() <= clock.now + 60 * TICKS_PER_SECOND
    clock.now += 120 * TICKS_PER_SECOND
    assert sent_timestamp() == clock.now


def test_signing_clock_is_utc_since_2015_moved_by_the_monotonic_clock():
    mono = [100.0]
    clock = SigningClock(wall=lambda: 1420070400.0 + 10.0, monotonic=lambda: mono[0])
    assert clock() == 10 * TICKS_PER_SECOND
    mono[0] += 0.5
    assert clock() == 10.5 * TICKS_PER_SECOND
    assert signing_ticks(0.0) == 0


# pymavlink's lockout, and ours not ----------------------------------------------------------


def _udp_pair(signing: str) -> tuple[Any, Any, Any]:
    """Receiver (vehicle), real sender (service), forger (spoofs the service's ids), over UDP;
    ``signing`` is "stock" (``link.setup_signing``) or "ours" (`enable_signing`)."""
    rx = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
    host, port = bound_address(rx)
    tx = open_link(f"udpout:{host}:{port}", source_system=SERVICE[0], source_component=SERVICE[1])
    forger = open_link(
        f"udpout:{host}:{port}", source_system=SERVICE[0], source_component=SERVICE[1]
    )
    forger.port.close()
    forger.port = tx.port  # it spoofs the sender's address: past the peer rule, at the verifier
    if signing == "stock":
        rx.setup_signing(KEY, sign_outgoing=True, link_id=0)
        tx.setup_signing(KEY, sign_outgoing=True, link_id=0)
    else:
        enable_signing(rx, KEY)
        enable_signing(tx, KEY)
    tx.mav.heartbeat_send(
        dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0
    )
    assert rx.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0) is not None
    # The forger has no key: any key, the real sender's link id, a timestamp a year ahead.
    forger.setup_signing(WRONG_KEY, sign_outgoing=True, link_id=0, initial_timestamp=_now() + YEAR)
    return rx, tx, forger


def _exchange(rx: Any, sender: Any, seq: int) -> str:
    sender.mav.send(
        mapping.encode_force_setpoint(
            sender.mav,
            ForceSetpoint(0.0, 0.0, seq, 0.5, 0.0, 0.0, failsafe=False),
            target_system=1,
            target_component=1,
        )
    )
    msg = rx.recv_match(blocking=True, timeout=2.0)
    assert msg is not None, "nothing arrived"
    return str(msg.get_type())


def test_stock_pymavlink_is_locked_out_by_one_forged_frame():
    """pymavlink 2.4.50 stores a frame's timestamp as its stream's before it checks the
    signature: one forged frame a year ahead makes every genuine frame after it 'old'."""
    rx, tx, forger = _udp_pair("stock")
    try:
        assert _exchange(rx, tx, 1) == "GUIDANCE_FORCE_SETPOINT"
        assert _exchange(rx, forger, 2) == "BAD_DATA"  # rejected for its signature ...
        stream = rx.mav.signing.stream_timestamps[(0, *SERVICE)]
        assert stream > _now() + YEAR - 60 * TICKS_PER_SECOND  # ... but its timestamp kept
        assert [_exchange(rx, tx, seq) for seq in range(3, 8)] == ["BAD_DATA"] * 5  # locked out
    finally:
        for link in (rx, tx, forger):
            link.close()


def test_stock_pymavlink_lets_a_signed_far_future_frame_move_its_clock():
    """A validly signed frame from a peer whose clock is a year ahead (or a captured one
    replayed after a clock step) is accepted and drags the receiver's own outgoing timestamp
    a year ahead; the stream is then locked for the real sender with a correct clock."""
    rx = _stock(*VEHICLE, KEY, _now())
    fast = _stock(*SERVICE, KEY, _now() + YEAR)
    assert _types(rx, _setpoint(fast, 1)) == ["GUIDANCE_FORCE_SETPOINT"]
    assert rx.signing.timestamp > _now() + YEAR - 60 * TICKS_PER_SECOND
    sent = int.from_bytes(_heartbeat(rx)[-12:-6], "little")
    assert sent > _now() + YEAR - 60 * TICKS_PER_SECOND
    assert _types(rx, _setpoint(_stock(*SERVICE, KEY, _now()), 2)) == ["BAD_DATA"]
    ours = new_signed_mav(*VEHICLE, KEY)
    assert [rejection_of(m).kind for m in ours.parse_buffer(_setpoint(fast, 3))] == [
        Rejection.TOO_NEW
    ]
    assert _types(ours, _setpoint(_stock(*SERVICE, KEY, _now()), 4)) == ["GUIDANCE_FORCE_SETPOINT"]


def test_our_verifier_is_not_locked_out_by_a_forged_frame():
    rx, tx, forger = _udp_pair("ours")
    try:
        assert _exchange(rx, tx, 1) == "GUIDANCE_FORCE_SETPOINT"
        assert _exchange(rx, forger, 2) == "BAD_DATA"
        assert [_exchange(rx, tx, seq) for seq in range(3, 8)] == ["GUIDANCE_FORCE_SETPOINT"] * 5
        assert rx.mav.verifier.counts.bad_signature == 1
    finally:
        for link in (rx, tx, forger):
            link.close()


# Status and telemetry -----------------------------------------------------------------------


def test_signature_rejections_reach_guidance_status_and_the_zenoh_sample():
    session = GuidanceSession(load_guidance(PAPER))
    session.receive(Rejected("rejected ODOMETRY.x", "not finite"), 0.0)
    for _ in range(2):
        session.receive(Rejected("signing rejected unsigned", "HEARTBEAT", signature=True), 0.0)
    status = session.status(0.0)
    assert (status.rejected, status.rejected_signature) == (3, 2)
    sample = schema.status_sample(status)
    assert (sample["rejected"], sample["rejected_signature"]) == (3, 2)
    assert "rejected_signature" in dict(schema.STATUS_FIELDS)
    wire = mapping.decode_guidance_status(mapping.encode_guidance_status(new_mav(1, 191), status))
    assert wire.rejected == 3  # GUIDANCE_STATUS.rejected counts signing rejections too


# Signed SITL processes ----------------------------------------------------------------------


def _short_scenario(tmp_path: Path, duration: float) -> Path:
    return scenario_file(
        tmp_path,
        f"signed_{duration:g}.yaml",
        simulation__duration=duration,
        simulation__initial_state=ON_REFERENCE,
        guidance__initial_b_hat=B0,
        simulation__steady_window=[duration / 2, duration],
    )


def _tlog_frames(path: Path) -> list[bytes]:
    data = path.read_bytes()
    frames, i = [], 0
    while i + 8 < len(data):
        i += 8  # timestamp
        signed = data[i] == 0xFD and data[i + 2] & 1
        n = (12 if data[i] == 0xFD else 8) + data[i + 1] + (13 if signed else 0)
        frames.append(data[i : i + n])
        i += n
    return frames


@pytest.mark.slow
def test_signed_lockstep_sitl_runs_and_tracks(tmp_path):
    key = tmp_path / "fleet.key"
    write_new_key(key)
    scen = _short_scenario(tmp_path, 10.0)
    out = tmp_path / "sitl"
    proc = subprocess.run(
        [sys.executable, "-m", "plant_sim", "sitl", "--scenario", str(scen), "--out", str(out),
         "--no-telemetry", "--no-figures", "--signing-key", str(key)],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["steady_rms"]["position_m"] < STEADY_RMS_BOUND
    assert Timeseries.read_csv(out / "timeseries.csv")["t"][-1] == pytest.approx(10.0)
    frames = _tlog_frames(out / "vehicle.tlog")
    assert len(frames) > 1000
    assert all(f[0] == 0xFD and f[2] & 1 for f in frames)  # both directions signed
    logs = (out / "vehicle.log").read_text() + (out / "service.log").read_text()
    assert "signing rejected" not in logs and "rejected 0" in logs


class Relay:
    """The test in the middle: UDP from the service to the vehicle and back, as the wire.

    It records what passes (to replay it), decodes it without the key (as a ground station
    without the key reads signed telemetry), and owns the attacker's socket: a third party on
    another port that sends straight to the vehicle and to the service.
    """

    def __init__(self, vehicle_port: int) -> None:
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.listen = self._socket()  # the service sends here
        self.upstream = self._socket()  # we send to the vehicle from here
        self.attacker = self._socket()
        self.port = self.listen.getsockname()[1]
        self.service: tuple[str, int] | None = None
        self.from_service: list[tuple[str, bytes]] = []
        self.from_vehicle: list[tuple[str, bytes]] = []
        self.decoded: list[Any] = []  # what a keyless ground station reads, both ways
        self.to_attacker: Counter[str] = Counter()
        self._reader = new_mav(*GCS)
        self._attacker_reader = new_mav(*GCS)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="relay", daemon=True)
        self._thread.start()

    @staticmethod
    def _socket() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        return s

    def _read(self, data: bytes) -> str:
        msgs = self._reader.parse_buffer(data) or []
        self.decoded.extend(msgs)
        return str(msgs[0].get_type()) if msgs else "?"

    def _loop(self) -> None:
        socks = [self.listen, self.upstream, self.attacker]
        while not self._stop.is_set():
            readable, _, _ = select.select(socks, [], [], 0.05)
            for s in readable:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue  # e.g. the vehicle's port not open yet
                if s is self.listen:
                    self.service = addr
                    self.from_service.append((self._read(data), data))
                    self.upstream.sendto(data, self.vehicle)
                elif s is self.upstream:
                    self.from_vehicle.append((self._read(data), data))
                    if self.service is not None:
                        self.listen.sendto(data, self.service)
                else:
                    for m in self._attacker_reader.parse_buffer(data) or []:
                        self.to_attacker[m.get_type()] += 1

    def setpoints(self) -> int:
        return sum(1 for k, _ in list(self.from_service) if k == "GUIDANCE_FORCE_SETPOINT")

    def captured(self, kind: str, source: list[tuple[str, bytes]]) -> list[bytes]:
        return [data for k, data in list(source) if k == kind]

    def attack(self, frames_to_vehicle: list[bytes], frames_to_service: list[bytes]) -> None:
        """Each frame twice: from the attacker's own address, which the peer rule drops unread
        (`protocol.peer`), and spoofed from the peer's address (the relay's own sockets), which
        only signing stops."""
        for frame in frames_to_vehicle:
            self.attacker.sendto(frame, self.vehicle)
            self.upstream.sendto(frame, self.vehicle)
        assert self.service is not None
        for frame in frames_to_service:
            self.attacker.sendto(frame, self.service)
            self.listen.sendto(frame, self.service)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for s in (self.listen, self.upstream, self.attacker):
            s.close()


def _wait(predicate: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


ROUNDS = 3  # attack rounds, one every ROUND_TICKS setpoints
ROUND_TICKS = 300  # [ticks] 3 s of simulated time


def _attack_round(relay: Relay, key: bytes) -> tuple[list[bytes], list[bytes]]:
    """One round of frames for the vehicle and for the service (``key``: the fleet's)."""
    now = _now()
    unsigned_service, unsigned_gcs = new_mav(*SERVICE), new_mav(*GCS)
    wrong = new_signed_mav(*SERVICE, WRONG_KEY)
    forged_future = _stock(*SERVICE, WRONG_KEY, now + YEAR)  # no key, a year ahead
    signed_future = _stock(*SERVICE, key, now + YEAR)  # the key, a clock a year ahead
    setpoints = relay.captured("GUIDANCE_FORCE_SETPOINT", relay.from_service)
    arm = relay.captured("COMMAND_LONG", relay.from_service)
    odometry = relay.captured("ODOMETRY", relay.from_vehicle)
    huge = 10**9  # a seq that would make every real setpoint after it stale
    to_vehicle = [
        _setpoint(unsigned_service, huge, surge=100.0),  # unsigned: 4
        _command(unsigned_gcs),  # disarm
        _command(unsigned_service),
        _command(unsigned_gcs, dialect.MAV_CMD_DO_SET_MODE, 1.0),
        _setpoint(wrong, huge, surge=100.0),  # bad signature: 4
        _command(wrong),
        _setpoint(forged_future, huge, surge=100.0),
        _command(forged_future),
        _command(signed_future),  # too new: 1
        *setpoints[-12:-7],  # replayed: 6
        *arm[:1],
    ]
    to_service = [
        _odometry(new_mav(*VEHICLE)),  # unsigned: 2
        _heartbeat(new_mav(*VEHICLE)),
        _odometry(new_signed_mav(*VEHICLE, WRONG_KEY)),  # bad signature: 1
        *odometry[-10:-7],  # replayed: 3
    ]
    return to_vehicle, to_service


@pytest.mark.slow
def test_attacks_on_a_signed_sitl_are_rejected_and_counted_while_the_service_keeps_control(
    tmp_path,
):
    duration = 20.0  # [s] simulated
    key = tmp_path / "fleet.key"
    write_new_key(key)
    scen = _short_scenario(tmp_path, duration)
    vehicle_port = free_udp_port()
    out = tmp_path / "out"
    vstats, sstats = tmp_path / "vehicle.json", tmp_path / "service.json"
    vehicle_events = Events()
    vehicle = start(
        ["plant_sim", "serve", "--scenario", str(scen), "--mavlink",
         f"udpin:127.0.0.1:{vehicle_port}", "--lockstep", "--out", str(out), "--no-telemetry",
         "--stats", str(vstats), "--signing-key", str(key)],
        tmp_path / "vehicle.log", vehicle_events,
    )  # fmt: skip
    relay = Relay(vehicle_port)
    service_events = Events()
    service = start(
        ["service", "--config", str(scen), "--mavlink", f"udpout:127.0.0.1:{relay.port}",
         "--lockstep", "--no-telemetry", "--stats", str(sstats), "--signing-key", str(key)],
        tmp_path / "service.log", service_events,
    )  # fmt: skip
    try:
        for r in range(1, ROUNDS + 1):
            assert _wait(lambda r=r: relay.setpoints() > r * ROUND_TICKS, 60), (
                tmp_path / "vehicle.log"
            ).read_text() + (tmp_path / "service.log").read_text()
            relay.attack(*_attack_round(relay, load_key(key)))
        assert vehicle.poll() is None, "the run ended before the attacks were over"
        assert vehicle.wait(60) == 0
        n = len(relay.decoded)
        assert _wait(  # GUIDANCE_STATUS at 2 Hz: let one more pass after the last attack
            lambda: any(m.get_type() == "GUIDANCE_STATUS" for m in relay.decoded[n:]), 3.0
        )
    finally:
        stop(service)
        stop(vehicle)
        relay.close()
        vehicle_milestones = vehicle_events.names()
        service_events.names()
        vehicle_events.close()
        service_events.close()
    vehicle_log = (tmp_path / "vehicle.log").read_text()
    service_log = (tmp_path / "service.log").read_text()

    # The real service kept control: the run reached its end, tracking, never disarmed.
    ts = Timeseries.read_csv(out / "timeseries.csv")
    assert ts["t"][-1] == pytest.approx(duration)
    s = summary(ts, (duration / 2, duration), duration)
    assert s["steady_rms"]["position_m"] < STEADY_RMS_BOUND
    assert float(abs(ts["tau_surge"]).max()) < 10.0  # the 100 N setpoints never applied
    assert "armed" in vehicle_milestones and "disarmed" not in vehicle_milestones
    v = json.loads(vstats.read_text())
    # The seq was never poisoned: nothing rejected, and a stale setpoint only where the real
    # service re-sent an answer (lockstep: a state it answered came again after 50 ms, when the
    # relay thread was slow; the late original then arrives after its copy).
    st = json.loads(sstats.read_text())
    assert v["setpoints_rejected"] == 0
    assert v["setpoints_stale"] <= st["resends"], (v["setpoints_stale"], st["resends"])
    assert v["signing"] == {
        "accepted": v["signing"]["accepted"],
        "unsigned": 4 * ROUNDS,
        "bad_signature": 4 * ROUNDS,
        "too_new": ROUNDS,
        "too_old": 0,
        "replayed": 6 * ROUNDS,
        "rejected": 15 * ROUNDS,
    }
    assert v["signing"]["accepted"] > 2000
    # Counted where an operator looks: vehicle stderr and STATUSTEXT once per kind, SYS_STATUS.
    problems = [e["kind"] for e in vehicle_events.seen if e["event"] == "problem"]
    for kind in ("unsigned", "bad signature", "too new", "replayed"):
        assert problems.count(f"signing rejected {kind}") == 1, vehicle_log
    texts = [m.text for m in relay.decoded if m.get_type() == "STATUSTEXT"]
    assert "signing rejected unsigned from 1/191" in texts
    assert "signing rejected too new from 1/191" in texts
    sys_status = [m for m in relay.decoded if m.get_type() == "SYS_STATUS"]
    assert max(m.errors_count1 for m in sys_status) == 15 * ROUNDS
    assert max(m.errors_comm for m in sys_status) >= 15 * ROUNDS
    # The attacker's own address got nothing back (no ack, no telemetry), and every frame it
    # sent from there was dropped before the parser.
    assert sum(relay.to_attacker.values()) == 0, relay.to_attacker
    assert v["peer"]["dropped"]["stranger"] == 15 * ROUNDS

    # The service rejected the spoofed vehicle frames and said so.
    assert st["signing"]["unsigned"] == 2 * ROUNDS
    assert st["signing"]["bad_signature"] == ROUNDS
    assert st["signing"]["replayed"] == 3 * ROUNDS
    assert st["rejected_signature"] == 6 * ROUNDS
    assert st["peer"]["dropped"]["stranger"] == 6 * ROUNDS
    unsigned = [e for e in service_events.seen if e.get("kind") == "signing rejected unsigned"]
    assert len(unsigned) == 1 and "ODOMETRY from 1/1" in unsigned[0]["text"], service_log
    statuses = [m for m in relay.decoded if m.get_type() == "GUIDANCE_STATUS"]
    assert max(m.rejected for m in statuses) >= 6 * ROUNDS
