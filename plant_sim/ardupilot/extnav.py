"""The lab's motion capture as ArduPilot's ExternalNav: what a mocap bridge sends a boat's
autopilot, from the scenario's ``sensors`` (the `plant_sim.sensors` model and seeds the direct
SITL uses).

A lab sets the EKF's origin itself (SET_GPS_GLOBAL_ORIGIN at the scenario's ``origin``: the
mocap frame's place on the map) and streams each pose as ODOMETRY, the message ArduPilot's
"Non-GPS Position Estimation" documentation lists first, at the profile's rate, each one sent
when it arrives (its latency after it was taken) and stamped with the time it was taken on
ArduPilot's clock (the physics' time: the JSON backend's timestamps). ArduPilot takes an
ODOMETRY for ExternalNav only with ``frame_id`` MAV_FRAME_LOCAL_FRD and ``child_frame_id``
MAV_FRAME_BODY_FRD, and fuses ``x, y, z`` as NED from the EKF origin whatever the label
(``libraries/GCS_MAVLink/GCS_Common.cpp``, ``handle_odometry``; ``AP_NavEKF3_PosVelFusion.cpp``):
the poses are NED, the label is ArduPilot's. What a reading does not measure is NaN (a
mocap gives no velocity; EK3_SRC1_VELXY 0 keeps the EKF from looking for it), each measured
value's variance is on the covariance's diagonal (ArduPilot floors it at VISO_POS_M_NSE and
VISO_YAW_M_NSE, and the EKF at 1 cm and 5 deg).

`ExternalNavBridge` is the sans-IO part (readings and the origin in, messages out); `ExternalNav`
its socket shell on ArduPilot's SERIAL2 (TCP ``5763 + 10 I``), connected once ArduPilot listens
and drained of what ArduPilot sends back (its GPS_GLOBAL_ORIGIN says the origin was taken).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from collections.abc import Sequence
from typing import Any

from plant_sim.sensors import Measurement, SensorSuite
from protocol import mapping
from protocol.mavlink import dialect, new_mav
from protocol.types import GeodeticOrigin, StateLike

log = logging.getLogger("plant_sim.ardupilot")

__all__ = ["EXTNAV_PORT", "ExternalNav", "ExternalNavBridge", "extnav_port"]

EXTNAV_PORT = 5763  # ArduPilot SITL's SERIAL2 (TCP), instance 0
MOCAP_COMPONENT = dialect.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197, the usual bridge's
RETRY = 0.5  # [s, wall] between attempts to connect while ArduPilot starts
_MM_PER_M = 1000.0


def extnav_port(instance: int) -> int:
    """ArduPilot instance ``-I instance``'s SERIAL2 TCP port."""
    return EXTNAV_PORT + 10 * instance


class ExternalNavBridge:
    """Mocap readings and the lab's origin as the messages ArduPilot's ExternalNav takes.

    Parameters
    ----------
    suite : SensorSuite
        The vessel's instruments (fresh, seeded).
    origin : GeodeticOrigin
        Where the mocap frame's (0, 0) is: the EKF origin the lab sets.
    system : int
        The autopilot's system id (the bridge speaks as a component of it).
    """

    def __init__(self, suite: SensorSuite, origin: GeodeticOrigin, system: int = 1) -> None:
        self.suite = suite
        self.origin = origin
        self.system = system
        self.mav = new_mav(system, MOCAP_COMPONENT)
        self.origin_taken = False  # ArduPilot said GPS_GLOBAL_ORIGIN
        self.sent = 0  # poses sent

    def step(self, t: float, x: StateLike) -> list[Measurement]:
        """The readings that arrive at physics time ``t`` [s] from the true state ``x``."""
        return self.suite.step(t, x)

    def pose_messages(self, readings: Sequence[Measurement]) -> list[Any]:
        """ODOMETRY of each reading (module notes)."""
        out = [
            mapping.encode_reading(
                self.mav, m.reading(), estimator_type=int(m.source),
                frame_id=dialect.MAV_FRAME_LOCAL_FRD,
            )
            for m in readings
        ]  # fmt: skip
        self.sent += len(out)
        return out

    def origin_message(self, t: float) -> Any:
        """SET_GPS_GLOBAL_ORIGIN at the lab's origin (sent until ArduPilot says it has one)."""
        o = self.origin
        return self.mav.set_gps_global_origin_encode(
            self.system, round(o.lat_deg * 1e7), round(o.lon_deg * 1e7),
            round(o.alt_m * _MM_PER_M), mapping.usec_from_seconds(t),
        )  # fmt: skip

    def received(self, msg: Any) -> None:
        """What ArduPilot sent back: its GPS_GLOBAL_ORIGIN confirms the origin."""
        if msg.get_type() == "GPS_GLOBAL_ORIGIN" and not self.origin_taken:
            self.origin_taken = True
            log.info("ExternalNav: ArduPilot's EKF origin set (%d poses sent)", self.sent)


class ExternalNav:
    """`ExternalNavBridge` on ArduPilot's SERIAL2 (module notes): call `poll` after each
    physics step."""

    def __init__(self, bridge: ExternalNavBridge, port: int, host: str = "127.0.0.1") -> None:
        self.bridge = bridge
        self.address = (host, port)
        self.sock: socket.socket | None = None
        self._next_try = 0.0  # [s, monotonic]
        self._parser = dialect.MAVLink(None)
        self._parser.robust_parsing = True
        self.dropped = 0  # poses taken while not connected (the EKF never saw them)

    def poll(self, t: float, x: StateLike) -> None:
        """The sensors at physics time ``t`` [s], what arrived sent; connect if not yet."""
        readings = self.bridge.step(t, x)
        if self.sock is None and not self._connect():
            self.dropped += len(readings)
            return
        msgs = self.bridge.pose_messages(readings)
        if not self.bridge.origin_taken and readings:
            msgs.insert(0, self.bridge.origin_message(t))
        self._send(msgs)
        self._drain()

    def _connect(self) -> bool:
        now = time.monotonic()
        if now < self._next_try:
            return False
        self._next_try = now + RETRY
        try:
            sock = socket.create_connection(self.address, timeout=1.0)
        except OSError:
            return False  # ArduPilot not listening yet
        sock.setblocking(False)
        self.sock = sock
        log.info("ExternalNav: connected to ArduPilot's SERIAL2 at %s:%d", *self.address)
        return True

    def _send(self, msgs: Sequence[Any]) -> None:
        assert self.sock is not None
        data = b"".join(m.pack(self.bridge.mav) for m in msgs)
        try:
            self.sock.setblocking(True)  # a few hundred bytes to a local socket
            self.sock.sendall(data)
            self.sock.setblocking(False)
        except OSError as exc:
            log.warning("ExternalNav: lost the link to ArduPilot (%s); reconnecting", exc)
            self.close()

    def _drain(self) -> None:
        if self.sock is None:
            return
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            self.close()
            return
        for msg in self._parser.parse_buffer(data) or ():
            self.bridge.received(msg)

    def close(self) -> None:
        """Close the link (idempotent)."""
        if self.sock is not None:
            with contextlib.suppress(OSError):
                self.sock.close()
            self.sock = None
            log.info("ExternalNav: %d poses sent, %d taken before ArduPilot listened",
                     self.bridge.sent, self.dropped)  # fmt: skip
