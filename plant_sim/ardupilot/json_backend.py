"""Sans-IO codec of ArduPilot's JSON SITL backend (``--model JSON:ADDRESS``).

Reproduces ``libraries/SITL/SIM_JSON.cpp`` (ArduPilot master 90700977c5) as read:

- ArduPilot sends a servo packet by UDP to port 9002 + 10 x instance, little-endian:
  ``<HHI16H`` (40 bytes, magic 18458) or ``<HHI32H`` (72 bytes, magic 29569): magic,
  frame_rate [Hz], frame_count, then the PWM [us] of 16 or 32 outputs. It waits for a reply
  and re-sends the same packet (same frame_count) about once a second while none comes.
- The physics replies with one JSON object per line. ArduPilot's parser is ``strstr`` on
  ``"key":`` followed directly by the value, so there must be no space after the colon;
  vectors are ``[a,b,c]``. Required: ``timestamp`` [s], ``imu.gyro`` [rad/s, body FRD],
  ``imu.accel_body`` [m/s^2, specific force, body FRD], ``position`` [m, NED from home],
  ``velocity`` [m/s, NED]; and ``attitude`` [roll, pitch, yaw rad] or ``quaternion``
  [w, x, y, z].

Datagrams from anyone else are expected on a UDP port: :func:`parse_servo_packet` raises
:class:`BadDatagram` with a short reason for anything that is not a servo packet.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

MAGIC_16 = 18458  # servo_packet_16 magic
MAGIC_32 = 29569  # servo_packet_32 magic
PACKET_16 = struct.Struct("<HHI16H")  # 40 bytes
PACKET_32 = struct.Struct("<HHI32H")  # 72 bytes
JSON_PORT = 9002  # ArduPilot's default SIM_OUT_PORT; instance N uses 9002 + 10 N
INSTANCE_PORT_STEP = 10  # SITL_cmdline.cpp: every port moves by 10 per -I instance


class BadDatagram(ValueError):
    """A datagram that is not an ArduPilot servo packet (``reason`` is one short phrase)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


@dataclass(frozen=True, slots=True)
class ServoPacket:
    """One decoded servo packet."""

    frame_rate: int  # [Hz] ArduPilot's physics rate
    frame_count: int  # increments by one per physics step
    pwm: tuple[int, ...]  # [us] outputs 1..16 (or 1..32), index 0 is SERVO1


def json_port(instance: int) -> int:
    """The UDP port ArduPilot instance ``-I instance`` sends servo packets to."""
    return JSON_PORT + INSTANCE_PORT_STEP * instance


def parse_servo_packet(data: bytes) -> ServoPacket:
    """Decode a servo packet.

    Raises
    ------
    BadDatagram
        Wrong size, wrong magic, or a zero frame rate.
    """
    if len(data) == PACKET_16.size:
        fields = PACKET_16.unpack(data)
        magic = MAGIC_16
    elif len(data) == PACKET_32.size:
        fields = PACKET_32.unpack(data)
        magic = MAGIC_32
    else:
        raise BadDatagram(
            f"size {len(data)} bytes (servo packets are {PACKET_16.size} or {PACKET_32.size})"
        )
    if fields[0] != magic:
        raise BadDatagram(f"magic {fields[0]} in a {len(data)}-byte packet (expected {magic})")
    if fields[1] == 0:
        raise BadDatagram("frame_rate 0")
    return ServoPacket(frame_rate=fields[1], frame_count=fields[2], pwm=tuple(fields[3:]))


def build_servo_packet(frame_rate: int, frame_count: int, pwm: Sequence[int]) -> bytes:
    """Encode a servo packet as ArduPilot does (16 outputs, or 32 if ``pwm`` has 32)."""
    if len(pwm) == 16:
        return PACKET_16.pack(MAGIC_16, frame_rate, frame_count, *pwm)
    if len(pwm) == 32:
        return PACKET_32.pack(MAGIC_32, frame_rate, frame_count, *pwm)
    raise ValueError(f"a servo packet carries 16 or 32 outputs, got {len(pwm)}")


class FrameTracker:
    """Tells a new frame from ArduPilot's re-send of the last one.

    ArduPilot increments ``frame_count`` once per physics step and re-sends the same packet
    when the reply is late or lost; the physics must then answer again without stepping.
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.resends = 0

    def is_new(self, packet: ServoPacket) -> bool:
        """True for a frame not seen just before (and remember it); False for a re-send."""
        if packet.frame_count == self.last:
            self.resends += 1
            return False
        self.last = packet.frame_count
        return True


@dataclass(frozen=True, slots=True)
class PhysicsState:
    """What the physics reports to ArduPilot for one frame (SI units, ArduPilot's frames)."""

    timestamp: float  # [s] physics time
    gyro: tuple[float, float, float]  # [rad/s] body FRD
    accel_body: tuple[float, float, float]  # [m/s^2] specific force, body FRD
    position: tuple[float, float, float]  # [m] NED from home
    velocity: tuple[float, float, float]  # [m/s] NED
    attitude: tuple[float, float, float]  # [rad] roll, pitch, yaw


# One %-format for the whole line, of the values' reprs (shortest round-trip digits): built
# piecewise (a generator and a join per vector) it cost 96 us a frame, half the physics' budget
# at 800 Hz. repr is most of what is left (2 us a number), and half the numbers of a level boat
# are exactly 0 (roll, pitch, their rates, the vertical position and speed): those are written
# without it.
_REPLY = (
    '{"timestamp":%s,"imu":{"gyro":[%s,%s,%s],"accel_body":[%s,%s,%s]},'
    '"position":[%s,%s,%s],"%s":[%s],"velocity":[%s,%s,%s]}\n'
)


def _number(x: float) -> str:
    return "0.0" if x == 0.0 else repr(x)


def _not_finite(values: Sequence[float]) -> bool:
    """True if any value is NaN or infinite (a finite sum minus itself is 0, else NaN)."""
    total = sum(values)
    return total - total != 0.0


def build_reply(state: PhysicsState, *, quaternion: bool = False) -> bytes:
    """The reply line, ``{...}\\n``, with no space after any ``:`` (SIM_JSON's parser).

    With ``quaternion`` the attitude goes as ``quaternion`` [w, x, y, z] (ZYX Euler angles
    converted), else as ``attitude`` [roll, pitch, yaw].

    Raises
    ------
    ValueError
        A non-finite value (ArduPilot's parser would read it as garbage).
    """
    if quaternion:
        key, att = "quaternion", euler_to_quaternion(*state.attitude)
    else:
        key, att = "attitude", state.attitude
    # float(): a NumPy scalar's repr is not a JSON number.
    values = tuple(map(float, (
        state.timestamp, *state.gyro, *state.accel_body, *state.position, *state.velocity, *att,
    )))  # fmt: skip
    if _not_finite(values):
        raise ValueError(f"not finite: {state}")
    text = tuple(map(_number, values))
    line = _REPLY % (*text[:10], key, ",".join(text[13:]), *text[10:13])
    return line.encode("ascii")


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """ZYX (yaw, pitch, roll) Euler angles [rad] -> unit quaternion (w, x, y, z)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
