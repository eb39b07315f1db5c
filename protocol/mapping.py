"""The one mapping between MAVLink messages and the protocol types.

Frames
------
Local NED frame (``MAV_FRAME_LOCAL_NED``)
    Earth-fixed, origin at a fixed point on the sea surface (the
    `GeodeticOrigin` when one is given); x north, y east, z down. Positions
    are in metres. Heading psi is the rotation about z from north towards
    east.
Body frame (``MAV_FRAME_BODY_FRD``)
    x forward (surge u, force "surge"), y starboard (sway v, force "sway"),
    z down (yaw rate r, moment "yaw"; positive turns the bow to starboard).

Messages
--------
`VesselState` <-> ODOMETRY (id 331, common.xml)
    ``frame_id = MAV_FRAME_LOCAL_NED`` (pose), ``child_frame_id =
    MAV_FRAME_BODY_FRD`` (twist, so vx, vy are body velocities). Fields:
    ``time_usec`` = time_s [us]; ``x, y`` = x, y [m], ``z = 0``; ``q`` =
    (w, x, y, z) = (cos(psi/2), 0, 0, sin(psi/2)), i.e. roll = pitch = 0;
    ``vx, vy`` = u, v [m/s], ``vz = 0``; ``rollspeed = pitchspeed = 0``,
    ``yawspeed`` = r [rad/s]; both covariances "unknown" (first element NaN,
    the rest 0); ``reset_counter`` (incremented by the sender when the state
    jumps, e.g. a simulator reset), ``estimator_type``
    (``MAV_ESTIMATOR_TYPE_NAIVE`` by default: common.xml has no "simulation"
    type, and a simulator's truth carries no covariance) and ``quality``
    (100 % by default). Decoding checks both frames, that the quaternion is
    finite and of unit norm within `QUATERNION_NORM_TOLERANCE`, that quality
    is not -1 ("failed") and that every used value is finite and within the
    `protocol.types` limits; roll and pitch are discarded; ``z``, ``vz``,
    ``rollspeed``, ``pitchspeed`` and the covariances are ignored. The decoded
    heading lies in (-pi, pi].
`SensorReading` <-> ODOMETRY
    What a vehicle's sensors measured, for a service that estimates the state
    (``guidance.estimator``): the same message and frames, ``time_usec`` the
    time it was taken, NaN for what is not measured (all of ``q`` for the
    heading), each measured value's variance on its covariance's diagonal
    (``pose_covariance`` [0], [6], [20] for x, y, yaw; ``velocity_covariance``
    likewise for vx, vy, yawspeed), infinite where not measured. ODOMETRY is
    what motion-capture and visual-odometry bridges already send an autopilot,
    and it carries a time and a covariance for any subset of the state: one
    message for every stream (see docs/sensors.md). A reading that measures
    nothing says only the vehicle's time: the SITL vehicle's clock.
`ForceSetpoint` <-> GUIDANCE_FORCE_SETPOINT (id 52100, this dialect)
    Times in us; ``flags`` bit ``GUIDANCE_SETPOINT_FLAGS_FAILSAFE`` = failsafe.
    When that bit is set the force fields are ignored and decode as 0.
`ActuatorSetpoint` <-> GUIDANCE_ACTUATOR_SETPOINT (id 52102, this dialect)
    The allocation's commands, sent before the force setpoint of the same ``seq`` (flag
    ``GUIDANCE_SETPOINT_FLAGS_ACTUATORS``): speeds in [-1, 1], angles [rad]; NaN past ``count``.
`GuidanceStatus` <-> GUIDANCE_STATUS (id 52101, this dialect)
    One field per message field; NaN floats mean "not available".

Ground-station telemetry (encode only; a simulator sends these so that a
ground station draws the vessel): ATTITUDE, LOCAL_POSITION_NED (NED
velocities, i.e. the body velocities rotated by psi) and GLOBAL_POSITION_INT
(see `local_to_geodetic` for the map projection).

Precision
---------
Floats are float32 on the wire. Encoders round every float to float32 before
building the message, so the returned message holds exactly what the receiver
decodes. A round trip keeps each float to within half a float32 unit in the
last place, a relative error of at most 2**-24 (about 6e-8): 6 um at 100 m,
0.03 m at 5e5 m. The heading passes through the float32 quaternion and comes
back to within about 1e-7 rad (modulo 2 pi). Times are integers in
microseconds: a time in seconds is rounded to the nearest microsecond, and an
integer number of microseconds below 2**50 (about 35 years) survives
``usec -> s -> usec`` exactly.

Every encoder validates its input (raising `MessageRejected` naming the field
of the type, e.g. ``VesselState.x``) and then validates the float32-rounded values, so it
never produces a message the receiver would reject. Decoders raise
`MessageRejected` naming the message field, e.g. ``ODOMETRY.frame_id``. This
module opens no sockets.
"""

from __future__ import annotations

import math
import operator
import struct
from dataclasses import replace
from typing import Any

from protocol.constants import MS_PER_S, US_PER_S
from protocol.mavlink import dialect
from protocol.types import (
    ACTUATOR_SLOTS,
    ANGLE_WRAP_TOLERANCE,
    CONTEXT_BOUNDS,
    ESTIMATE_BOUNDS,
    FORCE,
    FORCE_BOUNDS,
    MOMENT,
    POSITION,
    SPEED,
    TIME_LIMIT,
    YAW_RATE,
    ActuatorSetpoint,
    ForceSetpoint,
    GeodeticOrigin,
    GuidanceContext,
    GuidanceSetpointFlags,
    GuidanceStatus,
    GuidanceStatusFlags,
    MessageRejected,
    SensorReading,
    VesselState,
    check_finite,
    check_flags,
    check_magnitude,
    check_magnitude_or_nan,
    check_mode,
    check_time,
    check_uint32,
    wrap_angle,
)

ODOMETRY_FRAME_ID = dialect.MAV_FRAME_LOCAL_NED  # [-] frame of ODOMETRY pose
ODOMETRY_CHILD_FRAME_ID = dialect.MAV_FRAME_BODY_FRD  # [-] frame of ODOMETRY twist
ODOMETRY_ESTIMATOR_TYPE = dialect.MAV_ESTIMATOR_TYPE_NAIVE  # [-] default estimator_type
ODOMETRY_QUALITY_BEST = 100  # [%] default quality (simulator truth)
ODOMETRY_QUALITY_FAILED = -1  # [%] quality value meaning "odometry has failed"
QUATERNION_NORM_TOLERANCE = 1.0e-3  # [-] largest accepted |norm(q) - 1|
HEADING_MIN_COS_PITCH = 1.0e-3  # [-] below this cos(pitch) the heading is undefined
COVARIANCE_UNKNOWN = (math.nan,) + (0.0,) * 20  # [-] MAVLink "unknown" 21-element covariance

WGS84_SEMI_MAJOR_AXIS = 6378137.0  # [m]
WGS84_FLATTENING = 1.0 / 298.257223563  # [-]
WGS84_ECCENTRICITY_SQUARED = WGS84_FLATTENING * (2.0 - WGS84_FLATTENING)  # [-]

DEGE7_PER_DEG = 1.0e7  # [degE7/deg] GLOBAL_POSITION_INT lat, lon scale
MM_PER_M = 1000.0  # [mm/m] GLOBAL_POSITION_INT alt scale
CM_PER_M = 100.0  # [cm/m] GLOBAL_POSITION_INT velocity scale
CDEG_PER_DEG = 100.0  # [cdeg/deg] GLOBAL_POSITION_INT hdg scale
BOOT_MS_MODULUS = 2**32  # [ms] time_boot_ms (uint32) wraps after about 49.7 days

_FLOAT32 = struct.Struct("<f")


def float32(value: float) -> float:
    """Return *value* rounded to the nearest IEEE-754 float32, as a Python float.

    NaN and infinities pass through; a finite value beyond the float32 range
    (about 3.4e38) raises `OverflowError`, so validate before rounding.
    """
    result: float = _FLOAT32.unpack(_FLOAT32.pack(value))[0]
    return result


def usec_from_seconds(time_s: float) -> int:
    """Return *time_s* [s] rounded to the nearest integer microsecond [us]."""
    return round(time_s * US_PER_S)


def seconds_from_usec(time_usec: int) -> float:
    """Return *time_usec* [us] in seconds [s]."""
    return time_usec / US_PER_S


def boot_ms_from_seconds(time_s: float) -> int:
    """Return *time_s* [s] as a ``time_boot_ms`` value [ms], wrapped to uint32."""
    return round(time_s * MS_PER_S) % BOOT_MS_MODULUS


def quaternion_from_heading(psi: float) -> tuple[float, float, float, float]:
    """Return the unit quaternion (w, x, y, z) of heading *psi* [rad], roll = pitch = 0."""
    half = 0.5 * psi
    return (math.cos(half), 0.0, 0.0, math.sin(half))


def heading_from_quaternion(q: tuple[float, float, float, float] | list[float]) -> float:
    """Return the heading (ZYX Euler yaw) [rad] in (-pi, pi] of quaternion (w, x, y, z).

    The formula is invariant to the sign and the scale of *q*; roll and pitch
    are discarded. *q* is not checked here: see `decode_odometry`.
    """
    w, x, y, z = q
    return wrap_angle(math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z))


def body_to_ned_velocity(psi: float, u: float, v: float) -> tuple[float, float]:
    """Return the (north, east) velocity [m/s] of body velocity (u, v) [m/s] at heading psi."""
    c, s = math.cos(psi), math.sin(psi)
    return (u * c - v * s, u * s + v * c)


def _earth_radii(lat0_deg: float) -> tuple[float, float]:
    """Return the WGS-84 (meridional, prime-vertical) radii of curvature [m] at lat0."""
    s = math.sin(math.radians(lat0_deg))
    w2 = 1.0 - WGS84_ECCENTRICITY_SQUARED * s * s
    meridional = WGS84_SEMI_MAJOR_AXIS * (1.0 - WGS84_ECCENTRICITY_SQUARED) / w2**1.5
    prime_vertical = WGS84_SEMI_MAJOR_AXIS / math.sqrt(w2)
    return meridional, prime_vertical


def _wrap_longitude(lon_deg: float) -> float:
    """Return *lon_deg* [deg] wrapped to [-180, 180)."""
    return (lon_deg + 180.0) % 360.0 - 180.0


def local_to_geodetic(origin: GeodeticOrigin, x: float, y: float) -> tuple[float, float]:
    """Return (latitude, longitude) [deg] of local NED point (x north, y east) [m].

    Flat-earth (local tangent plane) approximation on the WGS-84 ellipsoid:
    ``lat = lat0 + x / M(lat0)`` and ``lon = lon0 + y / (N(lat0) cos lat0)``,
    with M and N the meridional and prime-vertical radii of curvature at the
    origin. The error is second order in the distance; the dominant term,
    from ignoring the convergence of meridians, is about ``x * y * tan(lat0) /
    R`` east-west: about 0.16 m for x = y = 1 km at 45 deg latitude and 16 m
    for x = y = 10 km. Good for drawing a vessel on a ground-station map, not
    for navigation. The longitude is wrapped to [-180, 180); the latitude is
    not clamped (see `encode_global_position_int`).
    """
    meridional, prime_vertical = _earth_radii(origin.lat_deg)
    lat = origin.lat_deg + math.degrees(x / meridional)
    cos_lat0 = math.cos(math.radians(origin.lat_deg))
    lon = origin.lon_deg + math.degrees(y / (prime_vertical * cos_lat0))
    return lat, _wrap_longitude(lon)


def geodetic_to_local(
    origin: GeodeticOrigin, lat_deg: float, lon_deg: float
) -> tuple[float, float]:
    """Return the local NED (x north, y east) [m] of (lat_deg, lon_deg) [deg].

    Inverse of `local_to_geodetic` (same flat-earth approximation).
    """
    meridional, prime_vertical = _earth_radii(origin.lat_deg)
    x = math.radians(lat_deg - origin.lat_deg) * meridional
    cos_lat0 = math.cos(math.radians(origin.lat_deg))
    y = math.radians(_wrap_longitude(lon_deg - origin.lon_deg)) * prime_vertical * cos_lat0
    return x, y


def _check_type(msg: Any, expected: str) -> None:
    msg_type = msg.get_type()
    if msg_type != expected:
        raise MessageRejected(expected, f"expected a {expected} message, got {msg_type}")


def _check_target(msg: Any, name: str, own_system: int | None, own_component: int | None) -> None:
    """Reject a message of type ``name`` addressed to another system, or to a component that
    is neither 0 (all) nor ours (None: not checked)."""
    if own_system is not None and msg.target_system != own_system:
        raise MessageRejected(
            f"{name}.target_system", f"expected {own_system}, got {msg.target_system}"
        )
    if own_component is not None and msg.target_component not in (0, own_component):
        raise MessageRejected(
            f"{name}.target_component",
            f"expected 0 or {own_component}, got {msg.target_component}",
        )


def _check_int_range(field: str, value: int, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise MessageRejected(field, f"expected an integer in [{low}, {high}], got {value!r}")
    return value


def _enum_name(enum: str, value: int) -> str:
    entry = dialect.enums.get(enum, {}).get(value)
    return f"{entry.name} ({value})" if entry is not None else str(value)


def _check_frame(field: str, value: int, expected: int) -> None:
    if value != expected:
        raise MessageRejected(
            field,
            f"expected {_enum_name('MAV_FRAME', expected)}, got {_enum_name('MAV_FRAME', value)}",
        )


def _time_from_usec(field: str, time_usec: int) -> float:
    """Return wire time *time_usec* [us] in seconds, or raise if out of range."""
    _check_int_range(field, time_usec, 0, 2**64 - 1)
    time_s = seconds_from_usec(time_usec)
    if not time_s < TIME_LIMIT:
        raise MessageRejected(field, f"expected a time below {TIME_LIMIT:g} s, got {time_usec} us")
    return time_s


def encode_odometry(
    mav: Any,
    state: VesselState,
    *,
    reset_counter: int = 0,
    estimator_type: int = ODOMETRY_ESTIMATOR_TYPE,
    quality: int = ODOMETRY_QUALITY_BEST,
) -> Any:
    """Return the ODOMETRY message of *state* (see the module docstring).

    Parameters
    ----------
    mav : dialect.MAVLink
        Packer of this dialect, e.g. ``link.mav`` or `protocol.mavlink.new_mav`.
    state : VesselState
        The state; validated first.
    reset_counter : int, optional
        Estimate reset counter in [0, 255]; increment (mod 256) when the state
        jumps.
    estimator_type : int, optional
        A ``MAV_ESTIMATOR_TYPE`` value.
    quality : int, optional
        Quality [%] in [-1, 100] (-1 failed, 0 unknown).

    Returns
    -------
    dialect.MAVLink_odometry_message

    Raises
    ------
    MessageRejected
        If *state* or an option is invalid.
    """
    state.validate()
    # And what goes on the wire: float32 may round a value just inside a limit onto it.
    state = VesselState(
        state.time_s, float32(state.x), float32(state.y), state.psi,
        float32(state.u), float32(state.v), float32(state.r),
    )  # fmt: skip
    state.validate()
    _check_int_range("ODOMETRY.reset_counter", reset_counter, 0, 255)
    _check_int_range("ODOMETRY.estimator_type", estimator_type, 0, 255)
    _check_int_range("ODOMETRY.quality", quality, ODOMETRY_QUALITY_FAILED, 100)
    msg = mav.odometry_encode(
        usec_from_seconds(state.time_s),
        ODOMETRY_FRAME_ID,
        ODOMETRY_CHILD_FRAME_ID,
        float32(state.x),
        float32(state.y),
        0.0,
        [float32(c) for c in quaternion_from_heading(state.psi)],
        float32(state.u),
        float32(state.v),
        0.0,
        0.0,
        0.0,
        float32(state.r),
        list(COVARIANCE_UNKNOWN),
        list(COVARIANCE_UNKNOWN),
        reset_counter,
        estimator_type,
        quality,
    )
    return msg


def decode_odometry(msg: Any) -> VesselState:
    """Return the `VesselState` of an ODOMETRY message, or raise `MessageRejected`.

    Checks, in order: message type; ``time_usec`` below `TIME_LIMIT`;
    ``frame_id`` is ``MAV_FRAME_LOCAL_NED``; ``child_frame_id`` is
    ``MAV_FRAME_BODY_FRD``; ``quality`` is not -1; ``x``, ``y``, ``q``, ``vx``,
    ``vy``, ``yawspeed`` finite and within limits; ``q`` of unit norm and not
    pitched to +-90 deg (where the heading is undefined). The returned ``psi``
    lies in (-pi, pi].
    """
    time_s = _odometry_time(msg)
    x = check_magnitude("ODOMETRY.x", msg.x, *POSITION)
    y = check_magnitude("ODOMETRY.y", msg.y, *POSITION)
    psi = heading_of_odometry_q(msg.q)
    u = check_magnitude("ODOMETRY.vx", msg.vx, *SPEED)
    v = check_magnitude("ODOMETRY.vy", msg.vy, *SPEED)
    r = check_magnitude("ODOMETRY.yawspeed", msg.yawspeed, *YAW_RATE)
    return VesselState(time_s=time_s, x=x, y=y, psi=psi, u=u, v=v, r=r)


def _odometry_time(msg: Any) -> float:
    """An ODOMETRY's time [s], after the checks of its type, frames and quality."""
    _check_type(msg, "ODOMETRY")
    time_s = _time_from_usec("ODOMETRY.time_usec", msg.time_usec)
    _check_frame("ODOMETRY.frame_id", msg.frame_id, ODOMETRY_FRAME_ID)
    _check_frame("ODOMETRY.child_frame_id", msg.child_frame_id, ODOMETRY_CHILD_FRAME_ID)
    if msg.quality == ODOMETRY_QUALITY_FAILED:
        raise MessageRejected(
            "ODOMETRY.quality", "expected quality in [0, 100] %, got -1 (odometry has failed)"
        )
    return time_s


def heading_of_odometry_q(quaternion: Any) -> float:
    """The heading in (-pi, pi] of ODOMETRY's ``q``, checked finite, of unit norm and not
    pitched to +-90 deg."""
    q = [check_finite(f"ODOMETRY.q[{i}]", c, "-") for i, c in enumerate(quaternion)]
    norm = math.sqrt(sum(c * c for c in q))
    if not abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE:
        raise MessageRejected(
            "ODOMETRY.q",
            f"expected a unit quaternion (norm within {QUATERNION_NORM_TOLERANCE:g} of 1), "
            f"got norm {norm!r}",
        )
    w, qx, qy, qz = (c / norm for c in q)
    cos_pitch = math.hypot(2.0 * (w * qz + qx * qy), w * w + qx * qx - qy * qy - qz * qz)
    if cos_pitch < HEADING_MIN_COS_PITCH:
        raise MessageRejected(
            "ODOMETRY.q", "heading undefined: the attitude is pitched to +-90 deg"
        )
    return heading_from_quaternion(q)


# Diagonal of a 6x6 covariance kept as its 21-element upper triangle, row by row: the variance of
# x (vx), y (vy) and yaw (yawspeed) in ODOMETRY's pose (twist) covariance.
_VARIANCE_INDEX = (0, 6, 20)
_POSE, _TWIST = (0, 1, 2), (3, 4, 5)  # the reading's components in each


def encode_reading(
    mav: Any,
    reading: SensorReading,
    *,
    estimator_type: int = ODOMETRY_ESTIMATOR_TYPE,
    frame_id: int = ODOMETRY_FRAME_ID,
) -> Any:
    """Return the ODOMETRY message of a sensor *reading* (see `decode_reading`; ``frame_id``:
    ArduPilot's ExternalNav takes only MAV_FRAME_LOCAL_FRD, with the pose still NED).

    What is not measured is NaN (the heading: all of ``q``); each measured value's variance
    sits on its covariance's diagonal, an unmeasured one's is infinite, ``z``, roll and pitch
    are exact (0); a reading that does not say its noise has both covariances "unknown".
    """
    reading.validate()
    v = [float32(c) for c in reading.values]
    reading = replace(reading, values=(v[0], v[1], reading.values[2], v[3], v[4], v[5]))
    reading.validate()
    _check_int_range("ODOMETRY.estimator_type", estimator_type, 0, 255)
    said = any(not math.isnan(sigma) for sigma in reading.sigma)
    psi = reading.values[2]
    q = [math.nan] * 4 if math.isnan(psi) else quaternion_from_heading(psi)
    return mav.odometry_encode(
        usec_from_seconds(reading.time_s), frame_id, ODOMETRY_CHILD_FRAME_ID,
        v[0], v[1], 0.0, [float32(c) for c in q], v[3], v[4], 0.0, 0.0, 0.0, v[5],
        _covariance(reading, _POSE) if said else list(COVARIANCE_UNKNOWN),
        _covariance(reading, _TWIST) if said else list(COVARIANCE_UNKNOWN),
        0, estimator_type, ODOMETRY_QUALITY_BEST,
    )  # fmt: skip


def _covariance(reading: SensorReading, components: tuple[int, ...]) -> list[float]:
    cov = [0.0] * 21
    for i, index in zip(components, _VARIANCE_INDEX, strict=True):
        sigma = reading.sigma[i]
        cov[index] = math.inf if math.isnan(reading.values[i]) else float32(sigma * sigma)
    return cov


def decode_reading(msg: Any) -> SensorReading:
    """Return the `SensorReading` of an ODOMETRY message, or raise `MessageRejected`.

    As `decode_odometry`, but a NaN value (all of ``q`` for the heading) is not measured, and
    the noise comes from the covariances' diagonals (the variance of x, y, yaw in
    ``pose_covariance``, of vx, vy, yawspeed in ``velocity_covariance``; infinite where not
    measured): a state with "unknown" covariances is a reading of everything, its noise not
    said. An ODOMETRY that measures nothing gives only the vehicle's time.
    """
    time_s = _odometry_time(msg)
    nan = math.nan
    x = check_magnitude_or_nan("ODOMETRY.x", msg.x, *POSITION)
    y = check_magnitude_or_nan("ODOMETRY.y", msg.y, *POSITION)
    psi = nan if all(math.isnan(c) for c in msg.q) else heading_of_odometry_q(msg.q)
    u = check_magnitude_or_nan("ODOMETRY.vx", msg.vx, *SPEED)
    v = check_magnitude_or_nan("ODOMETRY.vy", msg.vy, *SPEED)
    r = check_magnitude_or_nan("ODOMETRY.yawspeed", msg.yawspeed, *YAW_RATE)
    values = (x, y, psi, u, v, r)
    sigma = [nan] * 6
    for name, cov, components in (
        ("pose_covariance", msg.pose_covariance, _POSE),
        ("velocity_covariance", msg.velocity_covariance, _TWIST),
    ):
        if math.isnan(cov[0]):
            continue  # unknown
        for i, index in zip(components, _VARIANCE_INDEX, strict=True):
            var, field = cov[index], f"ODOMETRY.{name}[{index}]"
            if math.isnan(values[i]):
                continue  # not measured: its variance says nothing
            if not 0.0 <= var < math.inf:
                raise MessageRejected(field, f"expected a finite variance >= 0, got {var!r}")
            sigma[i] = math.sqrt(var)
    s0, s1, s2, s3, s4, s5 = sigma
    reading = SensorReading(time_s=time_s, values=values, sigma=(s0, s1, s2, s3, s4, s5))
    said = [i for i in reading.measured if not math.isnan(sigma[i])]
    if said and len(said) != len(reading.measured):
        raise MessageRejected(
            "ODOMETRY.pose_covariance", "unknown for one of pose and velocity, given for the other"
        )
    return reading


# The flag bits as plain ints: IntFlag arithmetic costs microseconds a tick.
_FAILSAFE_BIT = int(GuidanceSetpointFlags.FAILSAFE)
_CONTEXT_BIT = int(GuidanceSetpointFlags.CONTEXT)
_ACTUATORS_BIT = int(GuidanceSetpointFlags.ACTUATORS)


def encode_force_setpoint(
    mav: Any, setpoint: ForceSetpoint, *, target_system: int, target_component: int
) -> Any:
    """Return the GUIDANCE_FORCE_SETPOINT message of *setpoint*.

    Parameters
    ----------
    mav : dialect.MAVLink
        Packer of this dialect.
    setpoint : ForceSetpoint
        The setpoint; validated first.
    target_system : int
        System id of the vehicle, in [1, 255] (no broadcast).
    target_component : int
        Component id of the vehicle, in [0, 255] (0 = all components).

    Returns
    -------
    dialect.MAVLink_guidance_force_setpoint_message
    """
    setpoint.validate()
    _check_int_range("GUIDANCE_FORCE_SETPOINT.target_system", target_system, 1, 255)
    _check_int_range("GUIDANCE_FORCE_SETPOINT.target_component", target_component, 0, 255)
    ctx = setpoint.context
    forces = (setpoint.surge, setpoint.sway, setpoint.yaw)
    flags = (_FAILSAFE_BIT if setpoint.failsafe else 0) | (
        _ACTUATORS_BIT if setpoint.actuators else 0
    )
    if ctx is None:
        (surge, sway, yaw), context = _on_the_wire(forces), _NO_CONTEXT
    else:
        wire = _on_the_wire((*forces, *_CONTEXT_VALUES(ctx)))
        (surge, sway, yaw), context = wire[:3], wire[3:]
        flags |= _CONTEXT_BIT
    return mav.guidance_force_setpoint_encode(
        usec_from_seconds(setpoint.time_s),
        usec_from_seconds(setpoint.state_time_s),
        target_system,
        target_component,
        setpoint.seq,
        surge,
        sway,
        yaw,
        flags,
        *context,
    )


def decode_force_setpoint(
    msg: Any, *, own_system: int | None = None, own_component: int | None = None
) -> ForceSetpoint:
    """Return the `ForceSetpoint` of a GUIDANCE_FORCE_SETPOINT message, or raise.

    Parameters
    ----------
    msg : MAVLink_message
        The received message.
    own_system : int, optional
        If given, reject a setpoint whose ``target_system`` differs.
    own_component : int, optional
        If given, reject a setpoint whose ``target_component`` is neither 0
        (all components) nor this.

    Raises
    ------
    MessageRejected
        Wrong type or target, a time beyond `TIME_LIMIT`, unknown flag bits,
        or (without the failsafe bit) a non-finite or too large force. With
        the failsafe bit the force fields are ignored and decode as 0.

    Notes
    -----
    Rejecting stale, duplicated or out-of-order setpoints (``seq`` not greater
    than the last accepted one) is the receiver's job: it owns that state.
    """
    name = "GUIDANCE_FORCE_SETPOINT"
    _check_type(msg, name)
    _check_target(msg, name, own_system, own_component)
    time_s = _time_from_usec(f"{name}.time_usec", msg.time_usec)
    state_time_s = _time_from_usec(f"{name}.state_time_usec", msg.state_time_usec)
    seq = check_uint32(f"{name}.seq", msg.seq)
    flags = GuidanceSetpointFlags(check_flags(f"{name}.flags", msg.flags, GuidanceSetpointFlags))
    context = _decode_context(msg) if GuidanceSetpointFlags.CONTEXT in flags else None
    actuators = GuidanceSetpointFlags.ACTUATORS in flags
    if GuidanceSetpointFlags.FAILSAFE in flags:
        failsafe = ForceSetpoint.zero_failsafe(time_s, state_time_s, seq)
        return replace(failsafe, context=context, actuators=actuators)
    return ForceSetpoint(
        time_s=time_s,
        state_time_s=state_time_s,
        seq=seq,
        surge=check_magnitude(f"{name}.surge", msg.surge, *FORCE),
        sway=check_magnitude(f"{name}.sway", msg.sway, *FORCE),
        yaw=check_magnitude(f"{name}.yaw", msg.yaw, *MOMENT),
        failsafe=False,
        context=context,
        actuators=actuators,
    )


def encode_actuator_setpoint(
    mav: Any, setpoint: ActuatorSetpoint, *, target_system: int, target_component: int
) -> Any:
    """Return the GUIDANCE_ACTUATOR_SETPOINT message of *setpoint* (validated first; the
    arguments as `encode_force_setpoint`'s)."""
    setpoint.validate()
    _check_int_range("GUIDANCE_ACTUATOR_SETPOINT.target_system", target_system, 1, 255)
    _check_int_range("GUIDANCE_ACTUATOR_SETPOINT.target_component", target_component, 0, 255)
    n = len(setpoint.speeds)
    pad = (math.nan,) * (ACTUATOR_SLOTS - n)
    speeds = [min(max(float32(v), -1.0), 1.0) for v in setpoint.speeds]  # float32 inside
    return mav.guidance_actuator_setpoint_encode(
        usec_from_seconds(setpoint.time_s),
        target_system,
        target_component,
        setpoint.seq,
        n,
        [*speeds, *pad],
        [*(float32(a) for a in setpoint.angles), *pad],
    )


def decode_actuator_setpoint(
    msg: Any, *, own_system: int | None = None, own_component: int | None = None
) -> ActuatorSetpoint:
    """Return the `ActuatorSetpoint` of a GUIDANCE_ACTUATOR_SETPOINT message, or raise
    `MessageRejected` naming the field (the target checks as `decode_force_setpoint`'s)."""
    name = "GUIDANCE_ACTUATOR_SETPOINT"
    _check_type(msg, name)
    _check_target(msg, name, own_system, own_component)
    n = _check_int_range(f"{name}.count", msg.count, 1, ACTUATOR_SLOTS)
    setpoint = ActuatorSetpoint(
        time_s=_time_from_usec(f"{name}.time_usec", msg.time_usec),
        seq=check_uint32(f"{name}.seq", msg.seq),
        speeds=tuple(msg.speed[:n]),
        angles=tuple(msg.angle[:n]),
    )
    try:
        setpoint.validate()
    except MessageRejected as exc:
        field = exc.field.replace("ActuatorSetpoint.speeds", f"{name}.speed")
        raise MessageRejected(field.replace("ActuatorSetpoint.angles", f"{name}.angle"),
                              exc.problem) from None  # fmt: skip
    return setpoint


# GuidanceContext's fields, the message's names too
_CONTEXT_FIELDS = (*CONTEXT_BOUNDS, *ESTIMATE_BOUNDS)
_CONTEXT_VALUES = operator.attrgetter(*_CONTEXT_FIELDS)


_NO_CONTEXT = (math.nan,) * len(_CONTEXT_FIELDS)
# What a setpoint puts on the wire as float32, in the order of _on_the_wire's values
_WIRE_CHECKS = (
    *((f"ForceSetpoint.{name}", bound) for name, bound in FORCE_BOUNDS.items()),
    *((f"GuidanceContext.{name}", bound) for name, bound in CONTEXT_BOUNDS.items()),
    *((f"GuidanceContext.{name}", bound) for name, bound in ESTIMATE_BOUNDS.items()),
)
_FLOAT32S = {n: struct.Struct(f"<{n}f") for n in (3, len(_WIRE_CHECKS))}
_NAN_OK = {f"GuidanceContext.{name}" for name in ESTIMATE_BOUNDS}  # the context's state


def _on_the_wire(values: tuple[float, ...]) -> tuple[float, ...]:
    """``values`` (validated) as float32 puts them on the wire, checked again: rounding may
    put a value just inside a limit onto it."""
    packer = _FLOAT32S[len(values)]
    rounded: tuple[float, ...] = packer.unpack(packer.pack(*values))
    for (field, (limit, unit)), value in zip(_WIRE_CHECKS, rounded, strict=False):
        if not abs(value) < limit and not (math.isnan(value) and field in _NAN_OK):
            check_magnitude(field, value, limit, unit)
    return rounded


def _decode_context(msg: Any) -> GuidanceContext:
    """The context extension, present when the CONTEXT flag is set: the reference and b_hat
    valid, the state valid or NaN."""
    values = [getattr(msg, f) for f in _CONTEXT_FIELDS]
    context = GuidanceContext(*values)
    try:
        context.validate()
    except MessageRejected as exc:
        field = exc.field.replace("GuidanceContext", "GUIDANCE_FORCE_SETPOINT")
        raise MessageRejected(field, exc.problem) from None
    return context


def encode_guidance_status(mav: Any, status: GuidanceStatus) -> Any:
    """Return the GUIDANCE_STATUS message of *status* (validated first).

    Returns
    -------
    dialect.MAVLink_guidance_status_message
    """
    status.validate()
    msg = mav.guidance_status_encode(
        usec_from_seconds(status.time_s),
        int(status.mode),
        int(status.flags),
        float32(status.err_x),
        float32(status.err_y),
        float32(status.err_psi),
        float32(status.bhat_surge),
        float32(status.bhat_sway),
        float32(status.bhat_yaw),
        status.overruns,
        float32(status.state_age),
        status.ticks,
        status.rejected,
    )
    decode_guidance_status(msg)
    return msg


def decode_guidance_status(msg: Any) -> GuidanceStatus:
    """Return the `GuidanceStatus` of a GUIDANCE_STATUS message, or raise.

    NaN floats ("not available") are accepted; infinities, out-of-range
    values, unknown modes and unknown flag bits are rejected.
    """
    name = "GUIDANCE_STATUS"
    _check_type(msg, name)
    state_age = msg.state_age
    if not math.isnan(state_age):
        check_time(f"{name}.state_age", state_age)
    return GuidanceStatus(
        time_s=_time_from_usec(f"{name}.time_usec", msg.time_usec),
        mode=check_mode(f"{name}.mode", msg.mode),
        flags=GuidanceStatusFlags(check_flags(f"{name}.flags", msg.flags, GuidanceStatusFlags)),
        err_x=check_magnitude_or_nan(f"{name}.err_x", msg.err_x, *POSITION),
        err_y=check_magnitude_or_nan(f"{name}.err_y", msg.err_y, *POSITION),
        err_psi=check_magnitude_or_nan(
            f"{name}.err_psi", msg.err_psi, math.pi + ANGLE_WRAP_TOLERANCE, "rad"
        ),
        bhat_surge=check_magnitude_or_nan(f"{name}.bhat_surge", msg.bhat_surge, *FORCE),
        bhat_sway=check_magnitude_or_nan(f"{name}.bhat_sway", msg.bhat_sway, *FORCE),
        bhat_yaw=check_magnitude_or_nan(f"{name}.bhat_yaw", msg.bhat_yaw, *MOMENT),
        overruns=check_uint32(f"{name}.overruns", msg.overruns),
        state_age=state_age,
        ticks=check_uint32(f"{name}.ticks", msg.ticks),
        rejected=check_uint32(f"{name}.rejected", msg.rejected),
    )


def encode_attitude(mav: Any, state: VesselState) -> Any:
    """Return the ATTITUDE message of *state*: roll = pitch = 0, yaw = psi in (-pi, pi].

    ``time_boot_ms`` is ``time_s`` in milliseconds, wrapped to uint32.
    """
    state.validate()
    return mav.attitude_encode(
        boot_ms_from_seconds(state.time_s),
        0.0,
        0.0,
        float32(wrap_angle(state.psi)),
        0.0,
        0.0,
        float32(state.r),
    )


def encode_local_position_ned(mav: Any, state: VesselState) -> Any:
    """Return the LOCAL_POSITION_NED message of *state*.

    ``x, y`` are the local NED position [m] (``z = 0``); ``vx, vy`` are the
    north and east velocities [m/s] (`body_to_ned_velocity`), ``vz = 0``.
    """
    state.validate()
    v_north, v_east = body_to_ned_velocity(state.psi, state.u, state.v)
    return mav.local_position_ned_encode(
        boot_ms_from_seconds(state.time_s),
        float32(state.x),
        float32(state.y),
        0.0,
        float32(v_north),
        float32(v_east),
        0.0,
    )


def encode_global_position_int(mav: Any, state: VesselState, origin: GeodeticOrigin) -> Any:
    """Return the GLOBAL_POSITION_INT message of *state* around *origin*.

    ``lat, lon`` [degE7] from `local_to_geodetic`; ``alt`` [mm] is the
    origin's altitude above mean sea level and ``relative_alt`` [mm] is 0 (the
    vessel is on the surface); ``vx, vy`` [cm/s] are the north and east
    velocities, ``vz = 0``; ``hdg`` [cdeg] is psi in [0, 36000).

    Raises
    ------
    MessageRejected
        If *state* or *origin* is invalid, or the position maps beyond a pole.
    """
    state.validate()
    origin.validate()
    lat, lon = local_to_geodetic(origin, state.x, state.y)
    if not -90.0 <= lat <= 90.0:
        raise MessageRejected(
            "GLOBAL_POSITION_INT.lat",
            f"expected a latitude in [-90, 90] deg, got {lat!r} deg "
            f"(x = {state.x!r} m from lat0 = {origin.lat_deg!r} deg)",
        )
    v_north, v_east = body_to_ned_velocity(state.psi, state.u, state.v)
    heading_deg = math.degrees(state.psi % (2.0 * math.pi))
    return mav.global_position_int_encode(
        boot_ms_from_seconds(state.time_s),
        round(lat * DEGE7_PER_DEG),
        round(lon * DEGE7_PER_DEG),
        round(origin.alt_m * MM_PER_M),
        0,
        round(v_north * CM_PER_M),
        round(v_east * CM_PER_M),
        0,
        round(heading_deg * CDEG_PER_DEG) % 36000,
    )
