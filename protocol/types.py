"""Value types of the wire contract, their validity limits and `MessageRejected`.

Frames
------
Local earth-fixed frame ("local NED")
    Origin at a fixed point on the sea surface; x points north, y east, z down
    (z is not used: the vessel moves on the surface). Headings are measured in
    this frame, from north towards east.
Body frame (FRD)
    Origin at the vessel's reference point; x forward (surge), y starboard
    (sway), z down. A positive yaw rate or yaw moment turns the bow to
    starboard.

Limits
------
Every limit below is an exclusive bound on a magnitude: a value is accepted
only if it is finite and ``abs(value) < LIMIT``. So a 1e6 N force setpoint and a
1e30 m position are both rejected. The limits catch corrupted or absurd data;
they are not the vessel's physical limits.

This module has no dependency on pymavlink: `protocol.mapping` converts these
types to and from MAVLink messages.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any

# The project's 3-DOF shapes, one home for both sides of the link and the maths:
Vec3 = tuple[float, float, float]  # one vessel's (surge, sway, yaw) or (x, y, psi)
Vec3Like = tuple[Any, Any, Any]  # the same, each component a float or an array (a batch)
Mat3 = tuple[Vec3, Vec3, Vec3]  # a 3x3 matrix as three row tuples
State = tuple[float, float, float, float, float, float]  # one vessel's (x, y, psi, u, v, r)
StateLike = tuple[Any, ...]  # the same (x, y, psi, u, v, r), each a float or an array (a batch)

POSITION_LIMIT = 1.0e6  # [m] bound on |x|, |y| and on tracking errors |err_x|, |err_y|
SPEED_LIMIT = 100.0  # [m/s] bound on each body velocity component |u|, |v|
YAW_RATE_LIMIT = 50.0  # [rad/s] bound on |r|
HEADING_LIMIT = 1.0e6  # [rad] bound on |psi| before wrapping (an unwrapped heading is fine)
FORCE_LIMIT = 1.0e6  # [N] bound on surge and sway forces, setpoints and bias estimates
MOMENT_LIMIT = 1.0e6  # [N.m] bound on yaw moments, setpoints and bias estimates
TIME_LIMIT = 4.0e9  # [s] bound on timestamps (about year 2096 as UNIX time) and ages
ANGLE_WRAP_TOLERANCE = 1.0e-6  # [rad] slack on |err_psi| <= pi for float32 rounding of pi
UINT32_MAX = 2**32 - 1  # [-] largest sequence number or counter on the wire
ORIGIN_LATITUDE_LIMIT = 85.0  # [deg] bound on |lat0|; the flat-earth map degrades at the poles
ALTITUDE_LIMIT = 1.0e4  # [m] bound on |alt0| of a geodetic origin
# (limit, unit) of each kind of field, for `check_fields`
POSITION = (POSITION_LIMIT, "m")
HEADING = (HEADING_LIMIT, "rad")
SPEED = (SPEED_LIMIT, "m/s")
FORCE = (FORCE_LIMIT, "N")
MOMENT = (MOMENT_LIMIT, "N.m")
YAW_RATE = (YAW_RATE_LIMIT, "rad/s")
STATE_BOUNDS = {"x": POSITION, "y": POSITION, "psi": HEADING, "u": SPEED, "v": SPEED, "r": YAW_RATE}
FORCE_BOUNDS = {"surge": FORCE, "sway": FORCE, "yaw": MOMENT}
BHAT = {"bhat_surge": FORCE, "bhat_sway": FORCE, "bhat_yaw": MOMENT}
CONTEXT_BOUNDS = {"ref_x": POSITION, "ref_y": POSITION, "ref_psi": HEADING, **BHAT}
# The context's state (NaN where the sender does not say), as STATE_BOUNDS
ESTIMATE_BOUNDS = {f"est_{name}": bound for name, bound in STATE_BOUNDS.items()}


def wrap_angle(a: Any) -> Any:
    """Wrap an angle [rad] to (-pi, pi]; works for floats and arrays."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


class MessageRejected(ValueError):
    """A message or value violates the wire contract.

    Parameters
    ----------
    field : str
        Qualified name of the offending field, e.g. ``"ODOMETRY.x"`` or
        ``"VesselState.u"``.
    problem : str
        What was expected and what was found.

    Attributes
    ----------
    field : str
        As given.
    problem : str
        As given.
    """

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem

    def __reduce__(self) -> tuple[type[MessageRejected], tuple[str, str]]:
        return (type(self), (self.field, self.problem))


def check_finite(field: str, value: float, unit: str) -> float:
    """Return *value* if it is a finite float, else raise `MessageRejected`.

    Parameters
    ----------
    field : str
        Qualified field name used in the error message.
    value : float
        The value to check.
    unit : str
        Unit of *value*, for the error message (e.g. ``"m"``).
    """
    if not math.isfinite(value):
        raise MessageRejected(field, f"expected a finite value [{unit}], got {value!r}")
    return value


def check_magnitude(field: str, value: float, limit: float, unit: str) -> float:
    """Return *value* if it is finite with ``abs(value) < limit`` (the exclusive bound, in
    *unit*), else raise `MessageRejected` naming *field* (as `check_finite`)."""
    if abs(value) < limit:  # the common case first: NaN and infinities fail it too
        return value
    check_finite(field, value, unit)
    if not abs(value) < limit:
        raise MessageRejected(
            field, f"expected a magnitude below {limit:g} {unit}, got {value!r} {unit}"
        )
    return value


def check_magnitude_or_nan(field: str, value: float, limit: float, unit: str) -> float:
    """Like `check_magnitude`, but NaN ("not available") is accepted."""
    if math.isnan(value):
        return value
    return check_magnitude(field, value, limit, unit)


def check_fields(
    message: object, bounds: Mapping[str, tuple[float, str]], *, nan_ok: bool = False
) -> None:
    """`check_magnitude` on each of ``message``'s fields named in ``bounds`` (name: (limit,
    unit)), in order, the field named ``Type.name``; with ``nan_ok`` a NaN passes."""
    for name, (limit, unit) in bounds.items():
        value = getattr(message, name)
        if not abs(value) < limit and not (nan_ok and math.isnan(value)):
            check_magnitude(f"{type(message).__name__}.{name}", value, limit, unit)


def check_time(field: str, value: float) -> float:
    """Return a timestamp or age *value* [s] if ``0 <= value < TIME_LIMIT``, else raise."""
    check_finite(field, value, "s")
    if not 0.0 <= value < TIME_LIMIT:
        raise MessageRejected(field, f"expected a time in [0, {TIME_LIMIT:g}) s, got {value!r} s")
    return value


def check_uint32(field: str, value: int) -> int:
    """Return *value* if it is an integer in ``[0, UINT32_MAX]``, else raise."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageRejected(field, f"expected an integer, got {value!r}")
    if not 0 <= value <= UINT32_MAX:
        raise MessageRejected(field, f"expected an integer in [0, {UINT32_MAX}], got {value}")
    return value


class GuidanceMode(IntEnum):
    """Operating mode of the guidance service (XML enum ``GUIDANCE_MODE``)."""

    WAITING_FOR_VEHICLE = 0
    """Idle: no HEARTBEAT from the target vehicle yet; no setpoints are sent."""
    WAITING_FOR_STATE = 1
    """Vehicle present, no valid ODOMETRY yet; no setpoints are sent."""
    TRACKING = 2
    """Setpoints are computed from valid, fresh states."""
    FAILSAFE = 3
    """State invalid or stale, or guidance faulted; failsafe setpoints are sent."""


class GuidanceSetpointFlags(IntFlag):
    """Bits of ``GUIDANCE_FORCE_SETPOINT.flags`` (XML enum ``GUIDANCE_SETPOINT_FLAGS``)."""

    FAILSAFE = 1
    """The receiver applies zero force and moment, whatever the force fields hold."""
    CONTEXT = 2
    """The extension fields hold the tick's `GuidanceContext`."""
    ACTUATORS = 4
    """The force is what the `ActuatorSetpoint` of the same seq makes (the guidance
    allocates); a vehicle that takes actuator commands applies those."""


class GuidanceStatusFlags(IntFlag):
    """Bits of ``GUIDANCE_STATUS.flags`` (XML enum ``GUIDANCE_STATUS_FLAGS``)."""

    ARMED = 1
    """Guidance is permitted to command non-zero force."""
    STATE_VALID = 2
    """The latest state passed validation and is younger than the staleness limit."""
    VEHICLE_CONNECTED = 4
    """A HEARTBEAT from the target vehicle was received within the link timeout."""
    SATURATED = 8
    """The latest setpoint was clipped to the actuator limits."""


def known_bits(flags: type[IntFlag]) -> int:
    """Return the union of all bits defined by an `enum.IntFlag` class."""
    mask = 0
    for member in flags:
        mask |= int(member)
    return mask


def check_flags(field: str, value: int, flags: type[IntFlag]) -> int:
    """Return *value* if it sets no bit outside those *flags* defines, else raise."""
    unknown = value & ~known_bits(flags)
    if value < 0 or unknown:
        raise MessageRejected(
            field,
            f"expected only the {flags.__name__} bits 0x{known_bits(flags):x}, got 0x{value:x}",
        )
    return value


def check_mode(field: str, value: int) -> GuidanceMode:
    """Return *value* as a `GuidanceMode`, or raise if it is not one."""
    try:
        return GuidanceMode(value)
    except ValueError:
        raise MessageRejected(
            field, f"expected a GuidanceMode in {[int(m) for m in GuidanceMode]}, got {value!r}"
        ) from None


@dataclass(frozen=True, slots=True)
class VesselState:
    """Planar (3-DOF) state of the vessel.

    Parameters
    ----------
    time_s : float
        Time of validity on the vehicle's clock [s].
    x : float
        North position in the local NED frame [m].
    y : float
        East position in the local NED frame [m].
    psi : float
        Heading from north towards east [rad]; any finite value, wrapped on
        the wire to (-pi, pi].
    u : float
        Surge speed, body x [m/s].
    v : float
        Sway speed, body y [m/s].
    r : float
        Yaw rate about body z (down) [rad/s].
    """

    time_s: float
    x: float
    y: float
    psi: float
    u: float
    v: float
    r: float

    @classmethod
    def of(cls, time_s: float, x: StateLike) -> VesselState:
        """The state ``x`` = (x, y, psi, u, v, r) at ``time_s`` [s]."""
        return cls(time_s=time_s, x=x[0], y=x[1], psi=x[2], u=x[3], v=x[4], r=x[5])

    def validate(self) -> None:
        """Raise `MessageRejected` naming the first field that is non-finite or out of range."""
        check_time("VesselState.time_s", self.time_s)
        check_fields(self, STATE_BOUNDS)


STATE_FIELDS = ("x", "y", "psi", "u", "v", "r")  # a state's components, in order


@dataclass(frozen=True, slots=True)
class SensorReading:
    """What a vehicle's sensors measured at one time: some of the state's components, each
    with the standard deviation of its noise.

    Parameters
    ----------
    time_s : float
        When it was taken, on the vehicle's clock [s].
    values : State
        (x, y, psi, u, v, r) as in `VesselState`; NaN where not measured. A reading that
        measures nothing says only the vehicle's time (the SITL vehicle's clock).
    sigma : State
        Standard deviation of each measured value's noise [m, rad, m/s, rad/s]; NaN where not
        measured, or where the sender did not say (all of them, or none, are said).
    """

    time_s: float
    values: State
    sigma: State

    @property
    def measured(self) -> tuple[int, ...]:
        """Which components it measures (indices of (x, y, psi, u, v, r))."""
        return tuple(i for i, value in enumerate(self.values) if not math.isnan(value))

    @property
    def full(self) -> bool:
        """It measures the whole state."""
        return len(self.measured) == len(STATE_FIELDS)

    def validate(self) -> None:
        """Raise `MessageRejected` naming the first field out of range: a measured value beyond
        its limit, a negative or unmeasured sigma, some sigmas said and others not."""
        check_time("SensorReading.time_s", self.time_s)
        said = [i for i in self.measured if not math.isnan(self.sigma[i])]
        for i, name in enumerate(STATE_FIELDS):
            value, sigma = self.values[i], self.sigma[i]
            if not math.isnan(value):
                check_magnitude(f"SensorReading.values.{name}", value, *STATE_BOUNDS[name])
                if said and math.isnan(sigma):
                    raise MessageRejected(
                        f"SensorReading.sigma.{name}", "not said while others are"
                    )
            elif not math.isnan(sigma):
                raise MessageRejected(f"SensorReading.sigma.{name}", "given for no measurement")
            if not math.isnan(sigma) and not (0.0 <= sigma < math.inf):
                raise MessageRejected(
                    f"SensorReading.sigma.{name}", f"expected a finite sigma >= 0, got {sigma!r}"
                )


@dataclass(frozen=True, slots=True)
class GuidanceContext:
    """What the guidance used and estimated at a tick, carried with its setpoint for logging.

    Parameters
    ----------
    ref_x, ref_y : float
        Reference position, north and east in the local NED frame [m].
    ref_psi : float
        Reference heading, continuous (not wrapped) [rad].
    bhat_surge, bhat_sway : float
        Disturbance estimate along body x and y [N].
    bhat_yaw : float
        Disturbance estimate about body z [N.m].
    est_x, est_y, est_psi, est_u, est_v, est_r : float, optional
        The state the force was computed from (the guidance's estimate when it runs a state
        estimator), as `VesselState`'s; NaN (the default) where the sender does not say.
    """

    ref_x: float
    ref_y: float
    ref_psi: float
    bhat_surge: float
    bhat_sway: float
    bhat_yaw: float
    est_x: float = math.nan
    est_y: float = math.nan
    est_psi: float = math.nan
    est_u: float = math.nan
    est_v: float = math.nan
    est_r: float = math.nan

    @property
    def estimate(self) -> State:
        """``(est_x, ..., est_r)``."""
        return (self.est_x, self.est_y, self.est_psi, self.est_u, self.est_v, self.est_r)

    def validate(self) -> None:
        """Raise `MessageRejected` naming the first field that is non-finite or out of range
        (the state's fields may be NaN)."""
        check_fields(self, CONTEXT_BOUNDS)
        check_fields(self, ESTIMATE_BOUNDS, nan_ok=True)


@dataclass(frozen=True, slots=True)
class ForceSetpoint:
    """Body-frame force and moment setpoint from guidance to the vehicle.

    Parameters
    ----------
    time_s : float
        Time the setpoint was computed, on the sender's clock [s].
    state_time_s : float
        ``VesselState.time_s`` of the state it was computed from [s].
    seq : int
        Sequence number, strictly increasing per sender, in [0, 2**32 - 1].
    surge : float
        Force along body x [N].
    sway : float
        Force along body y [N].
    yaw : float
        Moment about body z [N.m].
    failsafe : bool
        If true the receiver applies zero force and moment; surge, sway and
        yaw must then be 0 (see `zero_failsafe`).
    context : GuidanceContext, optional
        Reference and disturbance estimate of the tick, for the receiver's log.
    """

    time_s: float
    state_time_s: float
    seq: int
    surge: float
    sway: float
    yaw: float
    failsafe: bool
    context: GuidanceContext | None = None
    actuators: bool = False  # the force is what the ActuatorSetpoint of this seq makes

    @classmethod
    def zero_failsafe(cls, time_s: float, state_time_s: float, seq: int) -> ForceSetpoint:
        """Return a failsafe setpoint: zero force and moment, failsafe flag set."""
        return cls(
            time_s=time_s,
            state_time_s=state_time_s,
            seq=seq,
            surge=0.0,
            sway=0.0,
            yaw=0.0,
            failsafe=True,
        )

    def validate(self) -> None:
        """Raise `MessageRejected` naming the first field that is non-finite or out of range."""
        check_time("ForceSetpoint.time_s", self.time_s)
        check_time("ForceSetpoint.state_time_s", self.state_time_s)
        check_uint32("ForceSetpoint.seq", self.seq)
        check_fields(self, FORCE_BOUNDS)
        if self.context is not None:
            self.context.validate()
        if self.failsafe:
            for name in ("surge", "sway", "yaw"):
                if getattr(self, name) != 0.0:
                    raise MessageRejected(
                        f"ForceSetpoint.{name}",
                        f"expected 0 when failsafe is set, got {getattr(self, name)!r}",
                    )


ACTUATOR_SLOTS = 8  # [-] actuators a GUIDANCE_ACTUATOR_SETPOINT commands at most


@dataclass(frozen=True, slots=True)
class ActuatorSetpoint:
    """Per-actuator commands of the guidance's allocation, paired with the `ForceSetpoint` of
    the same ``seq`` (which says what they make and carries the lockstep rules).

    Parameters
    ----------
    time_s : float
        Time the commands were computed, on the sender's clock [s].
    seq : int
        The ``seq`` of the force setpoint they belong to.
    speeds : tuple of float
        Normalised propeller speed of each actuator, in [-1, 1] (negative astern).
    angles : tuple of float
        Each actuator's angle [rad]: a rudder's deflection, an azimuth's direction, 0 for
        fixed ones.
    """

    time_s: float
    seq: int
    speeds: tuple[float, ...]
    angles: tuple[float, ...]

    def validate(self) -> None:
        """Raise `MessageRejected` naming the first field that is out of range."""
        check_time("ActuatorSetpoint.time_s", self.time_s)
        check_uint32("ActuatorSetpoint.seq", self.seq)
        n = len(self.speeds)
        if not 1 <= n <= ACTUATOR_SLOTS or len(self.angles) != n:
            raise MessageRejected(
                "ActuatorSetpoint.speeds",
                f"expected 1 to {ACTUATOR_SLOTS} speeds and as many angles, "
                f"got {n} and {len(self.angles)}",
            )
        for i, (speed, angle) in enumerate(zip(self.speeds, self.angles, strict=True)):
            if not -1.0 <= speed <= 1.0:
                raise MessageRejected(
                    f"ActuatorSetpoint.speeds[{i}]", f"expected a speed in [-1, 1], got {speed!r}"
                )
            check_magnitude(f"ActuatorSetpoint.angles[{i}]", angle, 2.0 * math.pi, "rad")


@dataclass(frozen=True, slots=True)
class GuidanceStatus:
    """Health and tracking status of the guidance service.

    Float fields other than ``time_s`` may be NaN, meaning "not available"
    (e.g. tracking errors before the first valid state).

    Parameters
    ----------
    time_s : float
        Time on the sender's clock [s].
    mode : GuidanceMode
        Operating mode.
    flags : GuidanceStatusFlags
        Status flags.
    err_x, err_y : float
        Tracking error in the local NED frame, measured minus reference,
        north and east [m].
    err_psi : float
        Heading error, measured minus reference, wrapped to (-pi, pi] [rad].
    bhat_surge, bhat_sway : float
        Estimated disturbance (bias) force along body x and y [N].
    bhat_yaw : float
        Estimated disturbance (bias) moment about body z [N.m].
    overruns : int
        Control ticks since start that missed their deadline.
    state_age : float
        Age of the most recent valid state when the status was sent [s];
        NaN if none has been received.
    ticks : int
        Control ticks since start.
    rejected : int
        Received messages rejected since start.
    rejected_signature : int, optional
        Of those, the ones rejected by MAVLink 2 signing (unsigned, bad signature, replayed,
        timestamp out of window; see `protocol.signing`). Not on the wire: GUIDANCE_STATUS
        carries only ``rejected``, so a decoded status has 0 here.
    peer : str or None, optional
        The MAVLink peer's address ``host:port`` (`protocol.peer`); None before one has proven
        itself or on a link without addresses. Not on the wire.
    peer_changes : int, optional
        Times the peer was set or replaced. Not on the wire.
    peer_dropped : int, optional
        Datagrams and messages dropped by the peer rule (strangers, unproven senders). Not on
        the wire.
    time_to_act : float, optional
        From sending a setpoint to its acting on the vehicle [s] (half the TIMESYNC round
        trip); NaN unknown. Not on the wire.
    clock_offset : float, optional
        The vehicle's clock minus the service's [s] (TIMESYNC); NaN unknown. Not on the wire.
    """

    time_s: float
    mode: GuidanceMode
    flags: GuidanceStatusFlags
    err_x: float
    err_y: float
    err_psi: float
    bhat_surge: float
    bhat_sway: float
    bhat_yaw: float
    overruns: int
    state_age: float
    ticks: int
    rejected: int
    rejected_signature: int = 0
    peer: str | None = None
    peer_changes: int = 0
    peer_dropped: int = 0
    time_to_act: float = math.nan
    clock_offset: float = math.nan

    def validate(self) -> None:
        """Raise `MessageRejected` naming the first field that is invalid."""
        check_time("GuidanceStatus.time_s", self.time_s)
        check_mode("GuidanceStatus.mode", int(self.mode))
        check_flags("GuidanceStatus.flags", int(self.flags), GuidanceStatusFlags)
        wrapped = (math.pi + ANGLE_WRAP_TOLERANCE, "rad")
        errors = {"err_x": POSITION, "err_y": POSITION, "err_psi": wrapped}
        check_fields(self, {**errors, **BHAT}, nan_ok=True)
        check_uint32("GuidanceStatus.overruns", self.overruns)
        if not math.isnan(self.state_age):
            check_time("GuidanceStatus.state_age", self.state_age)
        check_uint32("GuidanceStatus.ticks", self.ticks)
        check_uint32("GuidanceStatus.rejected", self.rejected)
        check_uint32("GuidanceStatus.rejected_signature", self.rejected_signature)
        check_uint32("GuidanceStatus.peer_changes", self.peer_changes)
        check_uint32("GuidanceStatus.peer_dropped", self.peer_dropped)


@dataclass(frozen=True, slots=True)
class GeodeticOrigin:
    """WGS-84 position of the local NED frame's origin, for map display.

    Parameters
    ----------
    lat_deg : float
        Latitude [deg], ``|lat_deg| < ORIGIN_LATITUDE_LIMIT``.
    lon_deg : float
        Longitude [deg], in [-180, 180].
    alt_m : float, optional
        Altitude of the sea surface above mean sea level [m]; default 0.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def validate(self) -> None:
        """Raise `MessageRejected` naming the first field that is invalid."""
        check_magnitude("GeodeticOrigin.lat_deg", self.lat_deg, ORIGIN_LATITUDE_LIMIT, "deg")
        check_finite("GeodeticOrigin.lon_deg", self.lon_deg, "deg")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise MessageRejected(
                "GeodeticOrigin.lon_deg",
                f"expected a value in [-180, 180] deg, got {self.lon_deg!r}",
            )
        check_magnitude("GeodeticOrigin.alt_m", self.alt_m, ALTITUDE_LIMIT, "m")
