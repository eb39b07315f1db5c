"""A declared thruster frame of an omni boat, and ArduPilot Rover's path from RC input to thrust.

The service commands an ArduPilot omni boat through RC_CHANNELS_OVERRIDE in MANUAL mode (no
MAVLink message carries a body force). This module is the one model of that path, used by the
service (force -> RC PWM) and by the ArduPilot physics (motor PWM -> force)::

    RC PWM ch1/ch3/ch4 --(RC_Channel, dead zone, integer control_in)--> control inputs
      --(Mode::get_pilot_desired_steering_and_throttle: skid rescale)--> efforts (t, s, l)
      --(AP_MotorsUGV::output_omni: factors, rescale to |o| <= 1)--> motor outputs o_i
      --(get_scaled_throttle: MOT_THST_EXPO; SRV_Channel::pwm_from_angle)--> motor PWM
      --(ESC: trim, dead band, thrust curve)--> thrust T_i [N]
      --(geometry)--> tau = (X [N], Y [N], N [N m]) in body FRD.

Each step reproduces ArduPilot's source (master 90700977c5, 2025-07) as read, cited per function:
``Rover/mode_manual.cpp``, ``Rover/mode.cpp``, ``Rover/radio.cpp``,
``libraries/RC_Channel/RC_Channel.cpp``, ``libraries/AR_Motors/AP_MotorsUGV.cpp``,
``libraries/SRV_Channel/SRV_Channel.cpp``. ArduPilot computes in single precision and truncates
to integers in two places (``int16_t control_in`` and the ``uint16_t`` PWM offset), so the
code below does the same in ``numpy.float32``: in double precision 57 % throttle gives 1784 us,
ArduPilot (and this model) 1785 us.

Assumed ArduPilot settings (``deploy/ardupilot/cybership2-omni.parm`` sets them): MANUAL mode,
PILOT_STEER_TYPE 3 (steering not reversed when backing up), MOT_SLEWRATE 0 (no throttle slew),
MOT_THR_MIN 0, MOT_THR_MAX 100, MANUAL_STR_EXPO 0, MANUAL_OPTIONS 0, RCMAP_ROLL 1,
RCMAP_THROTTLE 3, RCMAP_YAW 4, MOT_THST_EXPO equal to :attr:`ThrusterFrame.thrust_expo`,
SERVOn_MIN/TRIM/MAX equal to each thruster's :class:`PwmCurve`, and the RCn_MIN/TRIM/MAX/DZ
equal to :attr:`ThrusterFrame.rc`.

Body frame FRD: x forward, y starboard, z down; a thruster at ``(x, y)`` pushing with force
``T (cos a, sin a)`` gives the yaw moment ``N = x T sin a - y T cos a`` (positive turns the bow
to starboard, as ArduPilot's positive steering does).

For the service, :func:`rc_override_for_force` is the one call: desired ``tau`` -> the three
PWM values to send, the efforts ArduPilot will apply and the force they will give.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from protocol.types import Vec3
from service.core.errors import ParameterError

f32 = np.float32

STEERING_RANGE = 4500  # [centi-units] high_in of the steering channel (SERVO_MAX, radio.cpp)
PERCENT_RANGE = 100  # [%] high_in of the throttle and lateral channels (radio.cpp)
MOTOR_RANGE = 100  # [%] high_out of an omni motor output (setup_servo_output)
FLT_EPSILON = 1.1920928955078125e-07  # is_zero() threshold of AP_Math [1]

# AP_MotorsUGV::setup_omni(): (throttle, steering, lateral) factor of each motor.
OMNI_FACTORS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "omni3": ((1.0, -1.0, -1.0), (0.0, -1.0, 1.0), (1.0, 1.0, 1.0)),
    "omniX": ((1.0, -1.0, -1.0), (1.0, -1.0, 1.0), (1.0, 1.0, -1.0), (1.0, 1.0, 1.0)),
    "omniplus": ((0.0, 1.0, 1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 1.0), (1.0, 0.0, 0.0)),
}
FRAME_TYPES = {"omni3": 1, "omniX": 2, "omniplus": 3}  # FRAME_TYPE parameter values


class Efforts(NamedTuple):
    """Normalised efforts as ArduPilot's motor library sees them, each in [-1, 1].

    ``surge`` is the throttle (ch3, ``_throttle / 100``), ``sway`` the lateral (ch4,
    ``_lateral / 100``), ``yaw`` the steering (ch1, ``_steering / 4500``; positive turns to
    starboard).
    """

    surge: float
    sway: float
    yaw: float


@dataclass(frozen=True, slots=True)
class RcInput:
    """One RC input channel's calibration (RCn_MIN, RCn_TRIM, RCn_MAX, RCn_DZ), in us."""

    min_us: int = 1000  # [us]
    trim_us: int = 1500  # [us]
    max_us: int = 2000  # [us]
    dead_zone_us: int = 30  # [us] either side of trim

    def __post_init__(self) -> None:
        lo, hi = self.trim_us - self.dead_zone_us, self.trim_us + self.dead_zone_us
        if self.dead_zone_us < 0:
            raise ParameterError("dead_zone_us", f"must not be negative, got {self.dead_zone_us}")
        if not self.min_us < lo <= hi < self.max_us:
            raise ParameterError(
                "",
                f"need min_us < trim_us - dead_zone_us <= trim_us + dead_zone_us < max_us, got "
                f"{self.min_us}, {self.trim_us} +- {self.dead_zone_us}, {self.max_us}",
            )

    def control_in(self, pwm_us: int, high_in: int) -> int:
        """``RC_Channel::pwm_to_angle_dz_trim`` truncated to ``int16_t control_in``.

        The input is constrained to [min, max]; inside the dead zone it is 0; outside it scales
        linearly to +-``high_in`` at the ends. Looked up in a table of every PWM, built once
        per calibration and range by :meth:`_control_in` (the service needs it many times a
        tick, and float32 arithmetic in Python is slow).
        """
        r_in = min(max(int(pwm_us), self.min_us), self.max_us)
        return _control_table(self, high_in)[r_in - self.min_us]

    def _control_in(self, r_in: int, high_in: int) -> int:
        """:meth:`control_in` of a PWM [us] within [min, max], computed as ArduPilot does."""
        trim_high = self.trim_us + self.dead_zone_us
        trim_low = self.trim_us - self.dead_zone_us
        if r_in > trim_high:
            value = f32(high_in) * f32(r_in - trim_high) / f32(self.max_us - trim_high)
        elif r_in < trim_low:
            value = f32(high_in) * f32(r_in - trim_low) / f32(trim_low - self.min_us)
        else:
            return 0
        return int(value)  # C's float -> int16_t truncates toward zero

    def pwm_for(self, level: float, high_in: int) -> int:
        """The PWM [us] whose :meth:`control_in` is nearest ``level`` (ties: the smaller PWM
        offset from trim). ``level`` is in control units (-``high_in`` .. ``high_in``)."""
        level = min(max(level, -high_in), high_in)
        if level == 0.0:
            return self.trim_us
        if level > 0.0:
            base, sign = self.trim_us + self.dead_zone_us, 1
            span = self.max_us - base
        else:
            base, sign = self.trim_us - self.dead_zone_us, -1
            span = base - self.min_us
        k0 = abs(level) * span / high_in
        best_pwm, best_err = self.trim_us, abs(level)
        for k in range(max(0, math.floor(k0) - 1), min(span, math.ceil(k0) + 1) + 1):
            pwm = base + sign * k
            err = abs(self.control_in(pwm, high_in) - level)
            if err < best_err - 1e-12:
                best_pwm, best_err = pwm, err
        return best_pwm


@functools.cache
def _control_table(rc: RcInput, high_in: int) -> tuple[int, ...]:
    """``control_in`` of every PWM from ``rc.min_us`` to ``rc.max_us`` [us]."""
    return tuple(rc._control_in(pwm, high_in) for pwm in range(rc.min_us, rc.max_us + 1))


@dataclass(frozen=True, slots=True)
class RcInputs:
    """The three RC channels MANUAL reads (RCMAP_ROLL 1, RCMAP_THROTTLE 3, RCMAP_YAW 4)."""

    steering: RcInput = field(default_factory=RcInput)  # ch1
    throttle: RcInput = field(default_factory=RcInput)  # ch3
    lateral: RcInput = field(default_factory=RcInput)  # ch4


@dataclass(frozen=True, slots=True)
class PwmCurve:
    """A motor output's PWM range and its ESC's response.

    ``min_us``, ``trim_us``, ``max_us`` are both ArduPilot's SERVOn_MIN/TRIM/MAX (what it
    outputs for -100 %, 0, +100 %) and the ESC's full reverse, stop and full forward. The ESC
    gives no thrust within ``dead_band_us`` of trim, and scales the rest of each side to [0, 1].
    ArduPilot does not know the dead band: a nonzero one is a model error it cannot undo.
    """

    min_us: int = 1000  # [us]
    trim_us: int = 1500  # [us]
    max_us: int = 2000  # [us]
    dead_band_us: int = 0  # [us] either side of trim

    def __post_init__(self) -> None:
        if self.dead_band_us < 0:
            raise ParameterError("dead_band_us", f"must not be negative, got {self.dead_band_us}")
        if not (
            self.min_us < self.trim_us - self.dead_band_us
            and self.trim_us + self.dead_band_us < self.max_us
        ):
            raise ParameterError(
                "",
                f"need min_us < trim_us - dead_band_us and trim_us + dead_band_us < max_us, got "
                f"{self.min_us}, {self.trim_us} +- {self.dead_band_us}, {self.max_us}",
            )

    def pwm_from_percent(self, scaled: float) -> int:
        """``SRV_Channel::pwm_from_angle`` with ``high_out`` 100: -100..100 % -> PWM [us]."""
        s = min(max(f32(scaled), f32(-MOTOR_RANGE)), f32(MOTOR_RANGE))
        if s > 0:
            return self.trim_us + int(s * f32(self.max_us - self.trim_us) / f32(MOTOR_RANGE))
        return self.trim_us - int(-s * f32(self.trim_us - self.min_us) / f32(MOTOR_RANGE))

    def command(self, pwm_us: float) -> float:
        """The ESC's normalised command in [-1, 1] for a PWM [us] (0 inside the dead band).

        A PWM of 0 or less is no pulse (an output ArduPilot has not started): no thrust.
        """
        if pwm_us <= 0:
            return 0.0
        high = self.trim_us + self.dead_band_us
        low = self.trim_us - self.dead_band_us
        if pwm_us > high:
            c = (pwm_us - high) / (self.max_us - high)
        elif pwm_us < low:
            c = (pwm_us - low) / (low - self.min_us)
        else:
            return 0.0
        return min(max(c, -1.0), 1.0)


@dataclass(frozen=True, slots=True)
class Thruster:
    """One fixed thruster.

    Parameters
    ----------
    x, y : float
        Position in the body frame FRD [m] (forward, starboard of the origin of the vessel
        model, the point its ``tau`` refers to).
    angle : float
        Direction of positive thrust, from body x toward body y [rad].
    max_forward, max_reverse : float
        Thrust at full forward and full reverse command [N], both positive.
    pwm : PwmCurve
        Its output's PWM range and ESC dead band.
    """

    x: float  # [m]
    y: float  # [m]
    angle: float  # [rad]
    max_forward: float  # [N]
    max_reverse: float  # [N]
    pwm: PwmCurve = field(default_factory=PwmCurve)

    def __post_init__(self) -> None:
        for name in ("x", "y", "angle", "max_forward", "max_reverse"):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(name, f"must be finite, got {getattr(self, name)}")
        if self.max_forward <= 0.0:
            raise ParameterError("max_forward", f"must be positive [N], got {self.max_forward:g}")
        if self.max_reverse <= 0.0:
            raise ParameterError("max_reverse", f"must be positive [N], got {self.max_reverse:g}")

    def thrust(self, pwm_us: float, thrust_expo: float = 0.0) -> float:
        """Thrust [N] for a PWM [us]: ``T = T_max ((1 - e) |c| + e c^2)`` with the sign of the
        command ``c`` (the curve that ArduPilot's MOT_THST_EXPO ``e`` linearises)."""
        c = self.pwm.command(pwm_us)
        shape = (1.0 - thrust_expo) * abs(c) + thrust_expo * c * c
        return self.max_forward * shape if c >= 0.0 else -self.max_reverse * shape

    def force_per_newton(self) -> Vec3:
        """Body force (X [N], Y [N], N [N m]) of 1 N of this thruster's thrust."""
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        return (ca, sa, self.x * sa - self.y * ca)


class MixerOutput(NamedTuple):
    """What ``AP_MotorsUGV::output_omni`` sends each motor.

    ``outputs`` in [-1, 1] per motor, after ``scale`` (1 unless a motor would exceed 1, then
    ``1 / max |o_i|``). ``pwm_us`` the motor PWM after MOT_THST_EXPO and SERVOn ranges.
    """

    outputs: tuple[float, ...]
    scale: float
    pwm_us: tuple[int, ...]


@dataclass(frozen=True)
class ThrusterFrame:
    """An omni boat's thrusters as ArduPilot drives them.

    Parameters
    ----------
    frame_type : str
        ``omni3``, ``omniX`` or ``omniplus`` (FRAME_TYPE 1, 2, 3); gives the mixer factors.
    thrusters : sequence of Thruster
        In motor order: thruster ``i`` is ArduPilot's motor ``i + 1`` (SERVO function 33 + i).
    thrust_expo : float
        The thrusters' curve exponent, in [-1, 1]; ArduPilot's MOT_THST_EXPO must equal it.
        0 is linear (thrust proportional to the PWM offset).
    rc : RcInputs
        Calibration of the RC inputs the service overrides.
    servo_channels : sequence of int, optional
        Output channel (1-based, SERVOn) of each motor; default 1, 2, 3, ...

    Raises
    ------
    ParameterError
        For a wrong number of thrusters, an unknown frame type, an exponent outside [-1, 1] or
        a geometry that cannot produce surge, sway and yaw independently.
    """

    frame_type: str
    thrusters: tuple[Thruster, ...]
    thrust_expo: float = 0.0
    rc: RcInputs = field(default_factory=RcInputs)
    servo_channels: tuple[int, ...] = ()
    # Constants of the inverse map, built once (`effort_model`): not compared or shown.
    factor_matrix: np.ndarray = field(init=False, repr=False, compare=False)  # n x 3: t, l, s
    _effort_models: dict[tuple[float, ...] | None, tuple[np.ndarray, np.ndarray]] = field(
        init=False, repr=False, compare=False, default_factory=dict
    )

    def __post_init__(self) -> None:
        if self.frame_type not in OMNI_FACTORS:
            raise ParameterError(
                "type", f"expected one of {', '.join(OMNI_FACTORS)}, got {self.frame_type!r}"
            )
        n = len(OMNI_FACTORS[self.frame_type])
        if len(self.thrusters) != n:
            raise ParameterError(
                "thrusters", f"{self.frame_type} has {n} motors, got {len(self.thrusters)}"
            )
        if not (math.isfinite(self.thrust_expo) and -1.0 <= self.thrust_expo <= 1.0):
            raise ParameterError("thrust_expo", f"must be in [-1, 1], got {self.thrust_expo}")
        channels = self.servo_channels or tuple(range(1, n + 1))
        if len(channels) != n or len(set(channels)) != n or not all(1 <= c <= 32 for c in channels):
            raise ParameterError(
                "servo_channels", f"expected {n} distinct channels in 1..32, got {channels}"
            )
        object.__setattr__(self, "servo_channels", tuple(channels))
        factors = np.array([(ft, fl, fs) for ft, fs, fl in self.factors])
        object.__setattr__(self, "factor_matrix", factors)
        cond = float(np.linalg.cond(effort_matrix(self)))
        if not cond < 1e8:
            raise ParameterError(
                "thrusters",
                "the geometry cannot produce surge, sway and yaw independently through the "
                f"{self.frame_type} mixer (effort matrix condition number {cond:.3g})",
            )

    @property
    def factors(self) -> tuple[tuple[float, float, float], ...]:
        """ArduPilot's (throttle, steering, lateral) factor per motor."""
        return OMNI_FACTORS[self.frame_type]

    def effort_model(self, signs: tuple[float, ...] | None) -> tuple[np.ndarray, np.ndarray]:
        """``E(s)`` of :func:`effort_matrix` and its inverse, computed once per sign pattern
        of the motor outputs (None: all forward); the service asks for them every tick."""
        models = self._effort_models
        model = models.get(signs)
        if model is None:
            e = effort_matrix(self, signs)
            model = models[signs] = (e, np.linalg.inv(e))
        return model


# RC input -> efforts ----------------------------------------------------------------------


def efforts_from_rc(
    frame: ThrusterFrame, steering_us: int, throttle_us: int, lateral_us: int
) -> Efforts:
    """The efforts MANUAL mode gives the motors for RC inputs ch1, ch3, ch4 [us].

    ``RC_Channel::update`` makes integer ``control_in`` values (steering +-4500, throttle and
    lateral +-100). ``Mode::get_pilot_input`` (PILOT_STEER_TYPE 3) passes them on;
    ``Mode::get_pilot_desired_steering_and_throttle`` divides steering and throttle by
    ``|s| + |t|`` when that exceeds 1 (an omni frame counts as skid steering there);
    ``ModeManual::update`` applies MANUAL_STR_EXPO (0: identity, but through a float round
    trip), and ``AP_MotorsUGV::set_throttle``/``set_lateral`` constrain to +-100.
    """
    steering = f32(frame.rc.steering.control_in(steering_us, STEERING_RANGE))
    throttle = f32(frame.rc.throttle.control_in(throttle_us, PERCENT_RANGE))
    lateral = f32(frame.rc.lateral.control_in(lateral_us, PERCENT_RANGE))
    steer_n = min(max(steering / f32(STEERING_RANGE), f32(-1)), f32(1))
    throttle_n = min(max(throttle * f32(0.01), f32(-1)), f32(1))
    saturation = abs(steer_n) + abs(throttle_n)
    if saturation > f32(1):
        steering = steering / saturation
        throttle = throttle / saturation
    # ModeManual::update: 4500.0 * input_expo(desired_steering / 4500, 0)
    expo_in = min(max(steering / f32(STEERING_RANGE), f32(-1)), f32(1))
    steering = f32(4500.0 * float(expo_in))
    throttle = min(max(throttle, f32(-100)), f32(100))
    lateral = min(max(lateral, f32(-100)), f32(100))
    return Efforts(
        float(throttle) / PERCENT_RANGE,
        float(lateral) / PERCENT_RANGE,
        float(steering) / STEERING_RANGE,
    )


# Efforts -> motor outputs -> PWM -> thrust -> force ------------------------------------------


def scaled_throttle(percent: float, thrust_expo: float) -> float:
    """``AP_MotorsUGV::get_scaled_throttle`` with MOT_THR_MIN 0: -100..100 % -> -100..100 %.

    The inverse of the thrust curve ``(1 - e) c + e c^2``, so thrust is linear in the mixer's
    output when MOT_THST_EXPO equals the thrusters' ``e``.
    """
    x = f32(percent)
    if abs(x) < FLT_EPSILON:
        return float(x)
    e = f32(thrust_expo)
    if e == 0 or e > 1 or e < -1:
        return float(x)
    sign = f32(-1) if x < 0 else f32(1)
    p = min(max(x, f32(-100)), f32(100)) * f32(0.01)
    root = f32(math.sqrt(max(float((f32(1) - e) * (f32(1) - e) + f32(4) * e * abs(p)), 0.0)))
    return float(f32(100) * sign * ((e - f32(1)) + root) / (f32(2) * e))


def mix(frame: ThrusterFrame, efforts: Efforts) -> MixerOutput:
    """``AP_MotorsUGV::output_omni`` (armed): efforts -> motor outputs and PWM.

    ``o_i = t f_t,i + s f_s,i + l f_l,i``, all scaled by ``1 / max(1, max |o_i|)``; each motor
    then gets ``o_i * 100 %`` through :func:`scaled_throttle` and its SERVOn range.
    """
    t = min(max(f32(efforts.surge * PERCENT_RANGE), f32(-100)), f32(100))
    s = min(max(f32(efforts.yaw * STEERING_RANGE), f32(-4500)), f32(4500))
    lat = min(max(f32(efforts.sway * PERCENT_RANGE), f32(-100)), f32(100))
    scaled_t, scaled_s, scaled_l = t * f32(0.01), s / f32(4500), lat * f32(0.01)
    outs = []
    largest = f32(1)
    for ft, fs, fl in frame.factors:
        o = scaled_t * f32(ft) + scaled_s * f32(fs) + scaled_l * f32(fl)
        outs.append(o)
        largest = max(largest, abs(o))
    scale = f32(1) / largest
    pwm = tuple(
        th.pwm.pwm_from_percent(scaled_throttle(float(o * f32(100) * scale), frame.thrust_expo))
        for th, o in zip(frame.thrusters, outs, strict=True)
    )
    return MixerOutput(tuple(float(o * scale) for o in outs), float(scale), pwm)


def thrusts_from_pwm(frame: ThrusterFrame, pwm_us: Sequence[float]) -> tuple[float, ...]:
    """Thrust of each thruster [N] for its motor PWM [us] (in motor order)."""
    return tuple(
        th.thrust(p, frame.thrust_expo) for th, p in zip(frame.thrusters, pwm_us, strict=True)
    )


def force_from_thrusts(frame: ThrusterFrame, thrusts: Sequence[float]) -> Vec3:
    """Body force ``tau`` (X [N], Y [N], N [N m]) of the thrusts [N]."""
    x = y = n = 0.0
    for th, t in zip(frame.thrusters, thrusts, strict=True):
        a, b, c = th.force_per_newton()
        x, y, n = x + a * t, y + b * t, n + c * t
    return (x, y, n)


def force_from_pwm(frame: ThrusterFrame, pwm_us: Sequence[float]) -> Vec3:
    """Body force ``tau`` [N, N, N m] for the motor PWM [us] (motor order)."""
    return force_from_thrusts(frame, thrusts_from_pwm(frame, pwm_us))


def force_from_efforts(frame: ThrusterFrame, efforts: Efforts) -> Vec3:
    """The whole forward map: efforts -> mixer -> PWM -> thrust -> ``tau`` [N, N, N m]."""
    return force_from_pwm(frame, mix(frame, efforts).pwm_us)


def force_from_rc(
    frame: ThrusterFrame, steering_us: int, throttle_us: int, lateral_us: int
) -> Vec3:
    """``tau`` [N, N, N m] the boat gets for RC inputs ch1, ch3, ch4 [us] in MANUAL."""
    return force_from_efforts(frame, efforts_from_rc(frame, steering_us, throttle_us, lateral_us))


# The inverse, for the service ------------------------------------------------------------


def effort_matrix(
    frame: ThrusterFrame, signs: Sequence[float] | np.ndarray | None = None
) -> np.ndarray:
    """``E`` with ``tau = E e`` for efforts ``e = (surge, sway, yaw)`` below saturation.

    The linear part of the forward map: no rescale, no PWM rounding, no ESC dead band. A motor
    whose output is positive (``signs[i] >= 0``, the default) thrusts up to ``max_forward``, a
    negative one up to ``max_reverse``.
    """
    b = np.array([th.force_per_newton() for th in frame.thrusters]).T  # 3 x n
    gains = [
        th.max_forward if (signs is None or signs[i] >= 0.0) else th.max_reverse
        for i, th in enumerate(frame.thrusters)
    ]
    a = np.array([(ft, fl, fs) for ft, fs, fl in frame.factors])  # n x 3, columns t, l, s
    result: np.ndarray = b @ np.diag(gains) @ a
    return result


class EffortCommand(NamedTuple):
    """The answer of :func:`efforts_for_force`.

    ``requested``: the efforts that give ``tau`` exactly by the linear part (may exceed what
    ArduPilot can apply). ``applied``: the efforts that will be applied, ``requested * scale``
    with ``scale = 1 / max(1, max_i |o_i|, |t| + |s|)``, so neither ArduPilot's mixer rescale
    nor its skid rescale changes them further (and the force keeps its direction).
    ``force``: the linear part's ``tau`` of ``applied`` [N, N, N m]. ``saturated``: scale < 1.
    """

    requested: Efforts
    applied: Efforts
    force: Vec3
    scale: float
    saturated: bool


def efforts_for_force(frame: ThrusterFrame, tau: Sequence[float]) -> EffortCommand:
    """Efforts for a desired body force ``tau`` (X [N], Y [N], N [N m]).

    Solves ``E(s) e = tau`` exactly, where ``s`` are the signs of the motor outputs the
    solution gives (found by iterating from all forward; one step for a frame whose forward
    and reverse maxima are equal). If ``e`` would make a motor exceed 1 (ArduPilot's
    ``output_omni`` would then scale all motors down) or ``|t| + |s| > 1`` (MANUAL's skid
    rescale of throttle and steering), the whole effort vector is scaled down so neither
    happens; the result says so and gives the force that will act.
    """
    target = np.asarray(tau, dtype=float).reshape(3)
    a = frame.factor_matrix
    signs: tuple[float, ...] | None = None
    e = np.zeros(3)
    for _ in range(len(frame.thrusters) + 2):
        e = frame.effort_model(signs)[1] @ target
        new_signs = tuple(np.sign(a @ e).tolist())
        if signs is not None and new_signs == signs:
            break
        signs = new_signs
    requested = Efforts(float(e[0]), float(e[1]), float(e[2]))
    largest = max(1.0, float(np.max(np.abs(a @ e))), abs(e[0]) + abs(e[2]))
    scale = 1.0 / largest
    applied = Efforts(*(float(x * scale) for x in e))
    force = frame.effort_model(signs)[0] @ (e * scale)
    return EffortCommand(
        requested, applied, (float(force[0]), float(force[1]), float(force[2])), scale, scale < 1
    )


class RcOverride(NamedTuple):
    """RC_CHANNELS_OVERRIDE values for a force, and what ArduPilot will make of them.

    ``steering_us`` (ch1), ``throttle_us`` (ch3), ``lateral_us`` (ch4) [us]. ``efforts``: what
    MANUAL will apply for them (integer control inputs, skid rescale). ``force``: ``tau`` [N,
    N, N m] those efforts give through the mixer, the PWM rounding and the thrusters.
    ``saturated``: the force asked for was beyond what the frame can give (scaled down).
    """

    steering_us: int
    throttle_us: int
    lateral_us: int
    efforts: Efforts
    force: Vec3
    saturated: bool


def rc_override_for_efforts(frame: ThrusterFrame, efforts: Efforts) -> RcOverride:
    """The RC PWM [us] whose control inputs are nearest ``efforts`` (undoing the dead zone)."""
    rc = frame.rc
    steering = rc.steering.pwm_for(efforts.yaw * STEERING_RANGE, STEERING_RANGE)
    throttle = rc.throttle.pwm_for(efforts.surge * PERCENT_RANGE, PERCENT_RANGE)
    lateral = rc.lateral.pwm_for(efforts.sway * PERCENT_RANGE, PERCENT_RANGE)
    seen = efforts_from_rc(frame, steering, throttle, lateral)
    return RcOverride(
        steering, throttle, lateral, seen, force_from_efforts(frame, seen), saturated=False
    )


def rc_override_for_force(frame: ThrusterFrame, tau: Sequence[float]) -> RcOverride:
    """Desired ``tau`` (X [N], Y [N], N [N m]) -> RC override PWM for ch1, ch3, ch4 [us].

    :func:`efforts_for_force`, then :func:`rc_override_for_efforts`. The returned ``force`` is
    the forward model of those PWM values (what the boat will get, to the resolution of 1 % of
    throttle and lateral and 1/4500 of steering), which is the force the disturbance observer
    should be told was applied.
    """
    cmd = efforts_for_force(frame, tau)
    out = rc_override_for_efforts(frame, cmd.applied)
    return out._replace(saturated=cmd.saturated)


def max_force(frame: ThrusterFrame) -> Vec3:
    """Largest ``|X|`` [N], ``|Y|`` [N], ``|N|`` [N m] on each axis alone (the others zero)."""
    result = []
    for axis in range(3):
        unit = [0.0, 0.0, 0.0]
        unit[axis] = 1e6
        result.append(abs(efforts_for_force(frame, unit).force[axis]))
    return (result[0], result[1], result[2])
