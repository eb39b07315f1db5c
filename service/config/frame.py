"""The optional ``frame:`` section of a vessel file: its thrusters as ArduPilot drives them.

Schema (``deploy/vessels/cybership2.yaml`` has a complete one)::

    frame:
      type: omniX                  # omni3, omniX or omniplus (ArduPilot FRAME_TYPE 1, 2, 3)
      thrust_expo: 0.0             # thrust curve exponent, = ArduPilot MOT_THST_EXPO [-1, 1]
      servo_channels: [1, 2, 3, 4] # optional: SERVOn of motor 1, 2, ... (default 1, 2, ...)
      pwm:                         # optional default of every thruster's PWM curve
        {min_us: 1000, trim_us: 1500, max_us: 2000, dead_band_us: 0}
      rc:                          # optional, each channel {min_us, trim_us, max_us, dead_zone_us}
        steering: {...}            # ch1   (defaults 1000, 1500, 2000, 30)
        throttle: {...}            # ch3
        lateral: {...}             # ch4
      thrusters:                   # in ArduPilot's motor order
        - {x: 0.5, y: 0.12, angle_deg: -45, max_forward: 7.0, max_reverse: 7.0, pwm: {...}}

``x``, ``y`` [m] body FRD; ``angle_deg`` [deg] the direction of positive thrust from body x
toward body y; ``max_forward``, ``max_reverse`` [N] (both positive).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from service.config import fields as val
from service.config.fields import ConfigError
from service.core.errors import ParameterError
from service.core.thrusters import PwmCurve, RcInput, RcInputs, Thruster, ThrusterFrame

PWM_KEYS = ("min_us", "trim_us", "max_us", "dead_band_us")
RC_KEYS = ("min_us", "trim_us", "max_us", "dead_zone_us")
THRUSTER_KEYS = ("x", "y", "angle_deg", "max_forward", "max_reverse")


def load_frame(path: Path) -> ThrusterFrame | None:
    """The ``frame`` of a vessel file, or None if it has none.

    Raises
    ------
    ConfigError
        Naming the file and the field for any missing or invalid value.
    """
    return val.load_file(path, lambda d: frame_from_mapping(d["frame"]) if "frame" in d else None)


def frame_from_mapping(data: Any, path: str = "frame") -> ThrusterFrame:
    """Build a :class:`ThrusterFrame` from a parsed ``frame`` section."""
    data = val.mapping(data, path)
    val.check_keys(
        data, path, ("type", "thrusters"), ("thrust_expo", "servo_channels", "pwm", "rc")
    )
    frame_type = val.text(data["type"], val.join(path, "type"))
    expo = val.number(
        data.get("thrust_expo", 0.0), val.join(path, "thrust_expo"), minimum=-1.0, maximum=1.0
    )
    default_pwm = _pwm(data.get("pwm", {}), val.join(path, "pwm"), PwmCurve())
    rc = _rc(data.get("rc", {}), val.join(path, "rc"))
    items = data["thrusters"]
    where = val.join(path, "thrusters")
    if not isinstance(items, list) or not items:
        raise ConfigError(where, "expected a list of thrusters")
    thrusters = tuple(
        _thruster(item, val.join(where, i), default_pwm) for i, item in enumerate(items)
    )
    channels: tuple[int, ...] = ()
    if "servo_channels" in data:
        raw = data["servo_channels"]
        cpath = val.join(path, "servo_channels")
        if not isinstance(raw, list):
            raise ConfigError(cpath, "expected a list of output channel numbers")
        channels = tuple(val.integer(c, val.join(cpath, i), minimum=1) for i, c in enumerate(raw))
    try:
        return ThrusterFrame(frame_type, thrusters, expo, rc, channels)
    except ParameterError as exc:
        raise ConfigError(_under(path, exc.path), exc.message) from None


def _thruster(data: Any, path: str, default_pwm: PwmCurve) -> Thruster:
    data = val.mapping(data, path)
    val.check_keys(data, path, THRUSTER_KEYS, ("pwm",))
    x = val.number(data["x"], val.join(path, "x"))
    y = val.number(data["y"], val.join(path, "y"))
    angle = math.radians(
        val.number(data["angle_deg"], val.join(path, "angle_deg"), minimum=-360.0, maximum=360.0)
    )
    fwd = val.number(data["max_forward"], val.join(path, "max_forward"), positive=True)
    rev = val.number(data["max_reverse"], val.join(path, "max_reverse"), positive=True)
    pwm = _pwm(data.get("pwm", {}), val.join(path, "pwm"), default_pwm)
    try:
        return Thruster(x, y, angle, fwd, rev, pwm)
    except ParameterError as exc:
        raise ConfigError(_under(path, exc.path), exc.message) from None


def _pwm(data: Any, path: str, default: PwmCurve) -> PwmCurve:
    data = val.mapping(data, path)
    val.check_keys(data, path, (), PWM_KEYS)
    values = {
        key: val.integer(data.get(key, getattr(default, key)), val.join(path, key), minimum=0)
        for key in PWM_KEYS
    }
    try:
        return PwmCurve(**values)
    except ParameterError as exc:
        raise ConfigError(_under(path, exc.path), exc.message) from None


def _rc(data: Any, path: str) -> RcInputs:
    data = val.mapping(data, path)
    channels = ("steering", "throttle", "lateral")
    val.check_keys(data, path, (), channels)
    result = {}
    for name in channels:
        where = val.join(path, name)
        ch = val.mapping(data.get(name, {}), where)
        val.check_keys(ch, where, (), RC_KEYS)
        default = RcInput()
        values = {
            key: val.integer(ch.get(key, getattr(default, key)), val.join(where, key), minimum=0)
            for key in RC_KEYS
        }
        try:
            result[name] = RcInput(**values)
        except ParameterError as exc:
            raise ConfigError(_under(where, exc.path), exc.message) from None
    return RcInputs(**result)


def _under(path: str, sub: str) -> str:
    """``path.sub``, or ``path`` for an error about the whole item."""
    return val.join(path, sub) if sub else path
