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
    not to the reference's origin. The profile's traits say so (``needs_origin``): the session
    asks for GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE, retried until one comes), which this
    codec decodes to `OriginReceived`, and shifts every position by the EKF origin's offset from
    the guidance file's ``simulation.origin`` (`service.core.geodesy.ne_offset`, ArduPilot's
    flat earth); it passes no state on before that. Headings need no mapping: both frames' x is
    north.
Commands
    The session asks for MANUAL (custom mode 0) and arms. The force the boat will get is decided
    before the observer sees it: the profile's actuation (`OmniFrameActuation`, the vessel file's
    frame model) turns the law's force into ch1 (steering = yaw), ch3 (throttle = surge) and ch4
    (lateral = sway) and the force those give; this codec only puts that command on the wire,
    the other channels left alone (UINT16_MAX). With ``guidance.actuators`` the service
    allocates instead (`PassthroughActuation`): each actuator's PWM on RC9-RC16, which
    ArduPilot passes to servo outputs 1-8 (SERVOn_FUNCTION 59-66;
    ``deploy/ardupilot/cybership2-passthrough.parm``, `service.core.passthrough`).
Failsafe
    A failsafe setpoint (or one without its RC command) releases the three channels (0: back
    to the pilot's RC) and RC9-RC16 (65534; SITL's RC holds 0 us there: no thrust). ArduPilot
    releases them itself after RC_OVERRIDE_TIME without an override and, with FS_GCS_ENABLE,
    holds the boat (FS_ACTION 2, Hold) when our HEARTBEAT stops: see
    ``deploy/ardupilot/cybership2-omni.parm`` and docs/ardupilot.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from protocol.constants import MS_PER_S, MsgId
from protocol.mavlink import dialect
from protocol.types import SensorReading, VesselState, wrap_angle
from service.config.guidance import GuidanceConfig
from service.core.actuation import (
    Actuation,
    AllocatedCommands,
    OmniFrameActuation,
    PassthroughActuation,
)
from service.core.allocation import Allocator
from service.core.geodesy import DEG_TO_E7
from service.core.passthrough import channel_count, pwm_for_commands
from service.events import (
    Actuate,
    Event,
    OriginReceived,
    PositionHealth,
    ReadingReceived,
    StateReceived,
)
from service.options import VehicleTraits
from service.vehicles.codec import NO_EVENTS, Decoder, VehicleCodec

ROVER_MANUAL = 0  # [-] Rover's custom mode number of MANUAL
PAIR_WINDOW = 5  # [ms] LOCAL_POSITION_NED and ATTITUDE this close in time_boot_ms are one state
PAIR_HOLD = 20  # [ms] at most this far apart they still pair, the heading carried by the yaw rate
RC_IGNORE = 65535  # [-] RC_CHANNELS_OVERRIDE: leave this channel as it is
RC_RELEASE = 0  # [-] RC_CHANNELS_OVERRIDE ch1-8: back to the RC radio
SYS_STATUS_RATE = 5.0  # [Hz] the position sources' health, asked for once configuring
POSITION_SENSORS = (  # SYS_STATUS bits of the sources an EKF position comes from
    (dialect.MAV_SYS_STATUS_SENSOR_GPS, "GPS"),
    (dialect.MAV_SYS_STATUS_SENSOR_VISION_POSITION, "vision position"),
)
RC_RELEASE_9_16 = 65534  # [-] RC_CHANNELS_OVERRIDE ch9-16: back to the RC radio (0: ignore)
UNSAID = (math.nan,) * 6  # the EKF's messages carry no covariance: the noise is not said

ARDUPILOT_TRAITS = VehicleTraits(
    name="ArduPilot Rover",
    state_streams=(
        (MsgId.LOCAL_POSITION_NED, "LOCAL_POSITION_NED"),
        (MsgId.ATTITUDE, "ATTITUDE"),
    ),
    streams_in_lockstep=True,
    mode=ROVER_MANUAL,
    mode_name="MANUAL",
    needs_origin=True,
    health_streams=((MsgId.SYS_STATUS, "SYS_STATUS", SYS_STATUS_RATE),),
)


class ArduPilotRoverCodec(VehicleCodec):
    """LOCAL_POSITION_NED + ATTITUDE to `StateReceived`, GPS_GLOBAL_ORIGIN to `OriginReceived`;
    `Actuate` to RC_CHANNELS_OVERRIDE.

    The two state messages are paired (module notes): the codec keeps the latest of each until
    its partner comes, a decoding buffer and no more.
    """

    traits = ARDUPILOT_TRAITS

    @classmethod
    def actuation(cls, config: GuidanceConfig) -> Actuation:
        """The omni frame's model (the vessel file's ``frame:``), or with
        ``guidance.actuators`` the service's allocation through RC passthrough.

        Raises
        ------
        ValueError
            Neither a frame nor actuators (the force cannot be turned into RC inputs), or more
            actuators than passthrough has channels for.
        """
        if config.actuators is not None:
            channel_count(config.actuators)  # raises a ParameterError (a ValueError)
            return PassthroughActuation(Allocator(config.actuators, config.period))
        if config.frame is None:
            raise ValueError(
                "vehicle profile ardupilot: the vessel file has no frame: section (thrusters, "
                "PWM, RC), needed to turn forces into RC overrides"
            )
        return OmniFrameActuation(config.frame)

    _position: Any = None  # the latest LOCAL_POSITION_NED not yet paired
    _attitude: Any = None  # the latest ATTITUDE not yet paired

    def state_decoders(self) -> dict[str, Decoder]:
        return {
            "GPS_GLOBAL_ORIGIN": lambda msg: (
                OriginReceived(msg.latitude / DEG_TO_E7, msg.longitude / DEG_TO_E7),
            ),
            "LOCAL_POSITION_NED": self._decode_position,
            "ATTITUDE": self._decode_attitude,
            "SYS_STATUS": self._decode_health,
        }

    def _decode_health(self, msg: Any) -> Sequence[Event]:
        """The position sources ArduPilot uses and says are unhealthy (SYS_STATUS: GPS, vision
        position; its VisOdom is unhealthy 0.3 s after the poses stop)."""
        enabled, healthy = msg.onboard_control_sensors_enabled, msg.onboard_control_sensors_health
        unhealthy = [name for bit, name in POSITION_SENSORS if enabled & bit and not healthy & bit]
        return (PositionHealth(", ".join(unhealthy)),)

    def _decode_position(self, msg: Any) -> Sequence[Event]:
        self._position = msg
        return self._paired(PAIR_WINDOW)  # an attitude of this cycle; else wait for the next

    def _decode_attitude(self, msg: Any) -> Sequence[Event]:
        self._attitude = msg
        return self._paired(PAIR_HOLD)

    def _paired(self, window: int) -> Sequence[Event]:
        pos, att = self._position, self._attitude
        if pos is None or att is None or abs(pos.time_boot_ms - att.time_boot_ms) > window:
            return NO_EVENTS
        self._position = None  # each position once; the attitude may serve the next one
        state = state_from_ekf(pos, att)
        if self.readings:  # the service's estimator smooths the EKF's state
            values = (state.x, state.y, state.psi, state.u, state.v, state.r)
            return (ReadingReceived(SensorReading(state.time_s, values, UNSAID)),)
        return (StateReceived(state),)

    def encode_actuate(self, output: Actuate) -> Sequence[Any]:
        rc, system, component = output.command, *self.target
        i, r = RC_IGNORE, RC_RELEASE
        if output.setpoint.failsafe or rc is None:  # every channel back to the pilot's RC
            released = (RC_RELEASE_9_16,) * 8  # passthrough's: SITL's RC holds 0 us there
            return (
                self.mav.rc_channels_override_encode(system, component, r, i, r, r, i, i, i, i,
                                                     *released),
            )  # fmt: skip
        if isinstance(rc, AllocatedCommands):  # passthrough: RC9 on, ch1-8 left alone
            pwm = pwm_for_commands(rc.actuators, rc.commands)
            return (self.mav.rc_channels_override_encode(system, component, *(i,) * 8, *pwm),)
        return (
            self.mav.rc_channels_override_encode(
                system, component, rc.steering_us, i, rc.throttle_us, rc.lateral_us, i, i, i, i
            ),
        )


def state_from_ekf(position: Any, attitude: Any) -> VesselState:
    """The `VesselState` of a LOCAL_POSITION_NED and an ATTITUDE of the same instant, in the
    EKF's frame.

    ``x, y`` [m] are the EKF's; ``u, v`` [m/s] are the NED velocity in the body frame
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
        float(position.x),
        float(position.y),
        psi,
        c * vx + s * vy,
        -s * vx + c * vy,
        float(attitude.yawspeed),
    )
    state.validate()
    return state
