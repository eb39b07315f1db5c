"""ArduPilot Rover on an omni boat frame: the state from LOCAL_POSITION_NED and ATTITUDE, the force
as RC_CHANNELS_OVERRIDE in MANUAL (the only way a MAVLink peer commands sway on Rover; facts in
``docs/ardupilot.md``).

State
    LOCAL_POSITION_NED (x north, y east, NED velocity) and ATTITUDE (yaw, yaw rate) carry the
    EKF's estimate. They are paired by ``time_boot_ms`` and become one `VesselState` stamped
    with the position's time. A position is passed on at once when the latest attitude is
    within `PAIR_WINDOW` of it (both from one stream cycle, as SET_MESSAGE_INTERVAL streams
    come), else held until the next attitude; the two may then be up to `PAIR_HOLD` apart (the
    streams of SRn_ parameters are scheduled in different cycles), and the heading is carried
    to the position's time with the yaw rate. In the state, body velocity ``u, v`` is the NED
    velocity turned by the heading (eq. 1 inverted) and ``r`` the body yaw rate (the boat stays
    level). Both streams are asked for at the control
    rate (MAV_CMD_SET_MESSAGE_INTERVAL); Rover caps them at 0.8 x SCHED_LOOP_RATE and says why
    in a STATUSTEXT, which the refusal's report quotes.
Frames
    LOCAL_POSITION_NED is relative to the EKF origin, where the boat was at its first GPS fix,
    not to the reference's origin. With ``origin`` (the guidance file's geodetic origin of the
    reference, ``simulation.origin``) the codec asks for GPS_GLOBAL_ORIGIN
    (MAV_CMD_REQUEST_MESSAGE with each HEARTBEAT it sends, until one comes) and adds the EKF
    origin's north/east offset from ``origin`` to every position, with ArduPilot's own flat
    earth (``Location::get_distance_NE``: 0.011131884502145034 m per 1e-7 deg, longitude
    scaled by the cosine of the mean latitude), the one its SITL turns the physics' NED into
    GPS with. No state is passed on before the offset is known. Without ``origin`` the EKF
    frame is taken as the reference's (logged once). Headings need no mapping: both frames'
    x is north.
Commands
    The session asks for MANUAL (custom mode 0) and arms. A setpoint's force goes through the
    vessel file's frame model (`service.core.thrusters.rc_override_for_force`) into ch1
    (steering = yaw), ch3 (throttle = surge) and ch4 (lateral = sway); the other channels are
    left alone (UINT16_MAX).
Failsafe
    A failsafe setpoint releases the three channels (0: back to the pilot's RC). ArduPilot
    releases them itself after RC_OVERRIDE_TIME without an override and, with FS_GCS_ENABLE,
    holds the boat (FS_ACTION 2, Hold) when our HEARTBEAT stops: see
    ``deploy/ardupilot/cybership2-omni.parm`` and docs/ardupilot.md.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

from protocol.constants import MS_PER_S
from protocol.mavlink import dialect
from protocol.types import ForceSetpoint, VesselState, wrap_angle
from service.core.thrusters import ThrusterFrame, rc_override_for_force
from service.reporting import Reports
from service.session import Actuate, Event, Heartbeat, Output, StateReceived, VehicleTraits
from service.vehicles.codec import NO_EVENTS, VehicleCodec

log = logging.getLogger("guidance")

ROVER_MANUAL = 0  # [-] Rover's custom mode number of MANUAL
PAIR_WINDOW = 5  # [ms] LOCAL_POSITION_NED and ATTITUDE this close in time_boot_ms are one state
PAIR_HOLD = 20  # [ms] at most this far apart they still pair, the heading carried by the yaw rate
RC_IGNORE = 65535  # [-] RC_CHANNELS_OVERRIDE: leave this channel as it is
RC_RELEASE = 0  # [-] RC_CHANNELS_OVERRIDE ch1-8: back to the RC radio
MAV_CMD_REQUEST_MESSAGE = 512  # [-] common.xml
LOCATION_SCALING_FACTOR = 0.011131884502145034  # [m per 1e-7 deg] ArduPilot (AP_Common/Location)
DEG_TO_E7 = 1.0e7  # [1e-7 deg / deg]

ARDUPILOT_TRAITS = VehicleTraits(
    name="ArduPilot Rover",
    state_streams=(
        (dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED"),
        (dialect.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE"),
    ),
    streams_in_lockstep=True,
    mode=ROVER_MANUAL,
    mode_name="MANUAL",
)

SATURATED = "force beyond the frame"  # the report's kind


class ArduPilotRoverCodec(VehicleCodec):
    """LOCAL_POSITION_NED + ATTITUDE to `StateReceived`; `Actuate` to RC_CHANNELS_OVERRIDE.

    Parameters are `VehicleCodec`'s: ``frame``, the boat's thruster frame (the vessel file's
    ``frame:`` section), is required; ``origin`` [deg] (latitude, longitude of the reference's
    x = y = 0) maps the EKF's frame onto the reference's (module notes).

    Attributes
    ----------
    offset : (float, float) or None
        [m] north, east of the EKF origin from ``origin``; None until GPS_GLOBAL_ORIGIN came
        (``(0, 0)`` at once without ``origin``).
    ekf_origin : (float, float) or None
        [deg] GPS_GLOBAL_ORIGIN's latitude, longitude once received.

    Raises
    ------
    ValueError
        Without a frame (the force cannot be turned into RC inputs).
    """

    traits = ARDUPILOT_TRAITS

    def __init__(
        self,
        mav: Any,
        target: tuple[int, int],
        own: tuple[int, int],
        *,
        frame: ThrusterFrame | None = None,
        origin: tuple[float, float] | None = None,
        reports: Reports | None = None,
    ) -> None:
        super().__init__(mav, target, own, frame=frame, origin=origin, reports=reports)
        if frame is None:
            raise ValueError(
                "vehicle profile ardupilot: the vessel file has no frame: section (thrusters, "
                "PWM, RC), needed to turn forces into RC overrides"
            )
        self.frame = frame
        self.origin = origin
        self.ekf_origin: tuple[float, float] | None = None
        self.offset: tuple[float, float] | None = None if origin is not None else (0.0, 0.0)
        if origin is None:
            log.warning(
                "no simulation.origin in the guidance file: the reference is taken in the EKF's "
                "frame (its origin is where the boat was at its first GPS fix)"
            )
        self._position: Any = None  # the latest LOCAL_POSITION_NED not yet paired
        self._attitude: Any = None  # the latest ATTITUDE not yet paired
        self.last_override: Any = None  # the latest RcOverride (force as the boat gets it)

    @property
    def saturated(self) -> int:
        """Setpoints beyond the frame, scaled down so far."""
        return self.reports.counts.get(SATURATED, 0)

    def decode_state(self, msg: Any, kind: str) -> Sequence[Event]:
        if kind == "GPS_GLOBAL_ORIGIN":
            self._on_origin(msg)
            return NO_EVENTS
        if kind == "LOCAL_POSITION_NED":
            self._position = msg
            window = PAIR_WINDOW  # an attitude of this cycle; else wait for the next one
        elif kind == "ATTITUDE":
            self._attitude = msg
            window = PAIR_HOLD
        else:
            return NO_EVENTS
        pos, att = self._position, self._attitude
        if pos is None or att is None or abs(pos.time_boot_ms - att.time_boot_ms) > window:
            return NO_EVENTS
        self._position = None  # each position once; the attitude may serve the next one
        if self.offset is None:
            return NO_EVENTS  # no reference frame yet: the session waits for a state
        return (StateReceived(state_from_ekf(pos, att, self.offset)),)

    def _on_origin(self, msg: Any) -> None:
        lat, lon = msg.latitude / DEG_TO_E7, msg.longitude / DEG_TO_E7
        if self.ekf_origin == (lat, lon):
            return
        self.ekf_origin = (lat, lon)
        if self.origin is None:
            return
        self.offset = ne_offset(self.origin, self.ekf_origin)
        log.info(
            "EKF origin %.7f, %.7f deg: %.3f m north, %.3f m east of the reference's origin",
            lat, lon, *self.offset,
        )  # fmt: skip

    def encode(self, output: Output) -> Sequence[Any]:
        """The base's messages; with each HEARTBEAT of ours, a request for GPS_GLOBAL_ORIGIN
        until it has come (it appears once the EKF has its origin)."""
        messages = super().encode(output)
        if isinstance(output, Heartbeat) and self.ekf_origin is None and self.origin is not None:
            ts, tc = self.target
            request = self.mav.command_long_encode(
                ts, tc, MAV_CMD_REQUEST_MESSAGE, 0,
                dialect.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
            return (*messages, request)
        return messages

    def encode_actuate(self, output: Actuate) -> Sequence[Any]:
        sp = output.setpoint
        assert isinstance(sp, ForceSetpoint)
        ts, tc = self.target
        if sp.failsafe:
            steering = throttle = lateral = RC_RELEASE
        else:
            rc = rc_override_for_force(self.frame, (sp.surge, sp.sway, sp.yaw))
            self.last_override = rc
            if rc.saturated:
                asked, got = (sp.surge, sp.sway, sp.yaw), rc.force
                self.reports.add(
                    SATURATED,
                    "({:.2f} N, {:.2f} N, {:.2f} N m) scaled down to ({:.2f} N, {:.2f} N, "
                    "{:.2f} N m)".format(*asked, *got),
                )
            steering, throttle, lateral = rc.steering_us, rc.throttle_us, rc.lateral_us
        i = RC_IGNORE
        return (
            self.mav.rc_channels_override_encode(
                ts, tc, steering, i, throttle, lateral, i, i, i, i,
            ),
        )  # fmt: skip


def ne_offset(origin: tuple[float, float], point: tuple[float, float]) -> tuple[float, float]:
    """[m] north, east of ``point`` from ``origin`` (both [deg] latitude, longitude), as
    ArduPilot's ``Location::get_distance_NE`` computes it (flat earth, its radius)."""
    dlat = (point[0] - origin[0]) * DEG_TO_E7
    dlon = (point[1] - origin[1] + 180.0) % 360.0 - 180.0
    scale = max(math.cos(math.radians(0.5 * (origin[0] + point[0]))), 0.01)
    return dlat * LOCATION_SCALING_FACTOR, dlon * DEG_TO_E7 * LOCATION_SCALING_FACTOR * scale


def state_from_ekf(
    position: Any, attitude: Any, offset: tuple[float, float] = (0.0, 0.0)
) -> VesselState:
    """The `VesselState` of a LOCAL_POSITION_NED and an ATTITUDE of the same instant.

    ``x, y`` [m] are the EKF's plus ``offset`` (the EKF origin's north, east from the
    reference's origin); ``u, v`` [m/s] are the NED velocity in the body frame
    (``R(psi)^T [vx, vy]``, eq. 1); ``r`` [rad/s] is ATTITUDE's body yaw rate (the boat is
    level). The heading is carried from the attitude's ``time_boot_ms`` to the position's with
    the yaw rate.
    """
    dt = (position.time_boot_ms - attitude.time_boot_ms) / MS_PER_S  # [s]
    psi = wrap_angle(float(attitude.yaw) + float(attitude.yawspeed) * dt)
    c, s = math.cos(psi), math.sin(psi)
    vx, vy = float(position.vx), float(position.vy)
    state = VesselState(
        position.time_boot_ms / MS_PER_S,
        float(position.x) + offset[0],
        float(position.y) + offset[1],
        psi,
        c * vx + s * vy,
        -s * vx + c * vy,
        float(attitude.yawspeed),
    )
    state.validate()
    return state
