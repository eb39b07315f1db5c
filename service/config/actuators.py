"""An actuator file: a vessel's thrusters, propellers and rudders (`service.core.actuators`).

Schema (``deploy/actuators/`` has two complete ones)::

    name: CyberShip II as built
    source: where the numbers come from
    hull: {length: 1.255, beam: 0.29}      # [m] every actuator sits within it
    actuators:
      - name: port_main                   # unique
        type: propeller_rudder            # propeller, propeller_rudder, tunnel or azimuth
        x: -0.55                          # [m] body x (forward) of where it pushes
        y: -0.08                          # [m] body y (starboard)
        max_forward: 2.0                  # [N] thrust ahead
        max_astern: 1.0                   # [N] thrust astern (0: none)
        thrust_rate: 10.0                 # [N/s] optional; spin-up (default: none)
        thrust_law: quadratic             # optional: T ~ n^2 (default) or linear, T ~ n
        angle_deg: 0.0                    # propeller, tunnel: direction of thrust; azimuth: at rest
        angle_limit_deg: 35.0             # rudder: largest |delta|
        angle_rate_deg: 200.0             # rudder, azimuth [deg/s]
        lift_slope: 1.2                   # rudder [1/rad]: lift = lift_slope * T * delta
        speed_half: 0.3                   # tunnel [m/s]: the forward speed that halves it
        forbidden_deg: [[160, 200]]       # azimuth: sectors it must not point into

A bad field is one line naming it (``actuators[2].max_forward: must be positive, got 0``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from service.config import fields as val
from service.config.fields import ConfigError
from service.core.actuators import Actuator, ActuatorKind, ActuatorSet
from service.core.errors import ParameterError

__all__ = ["actuator_set_from_mapping", "load_actuator_set"]

_COMMON = ("name", "type", "x", "y", "max_forward", "max_astern")
_OPTIONAL = {
    ActuatorKind.PROPELLER: ("thrust_rate", "thrust_law", "angle_deg"),
    ActuatorKind.TUNNEL: ("thrust_rate", "thrust_law", "angle_deg", "speed_half"),
    ActuatorKind.PROPELLER_RUDDER: ("thrust_rate", "thrust_law", "angle_limit_deg",
                                    "angle_rate_deg", "lift_slope"),
    ActuatorKind.AZIMUTH: ("thrust_rate", "thrust_law", "angle_deg", "angle_rate_deg",
                           "forbidden_deg"),
}  # fmt: skip
_REQUIRED = {ActuatorKind.PROPELLER_RUDDER: ("angle_limit_deg", "lift_slope")}


def load_actuator_set(path: Path) -> ActuatorSet:
    """The actuator set in ``path``.

    Raises
    ------
    ConfigError
        Naming the file and the field for any missing or invalid value.
    """
    return val.load_file(path, actuator_set_from_mapping)


def actuator_set_from_mapping(data: Any, path: str = "") -> ActuatorSet:
    """Build an :class:`ActuatorSet` from a parsed actuator file."""
    data = val.mapping(data, path)
    val.check_keys(data, path, ("name", "hull", "actuators"), ("source",))
    hull_path = val.join(path, "hull")
    hull = val.mapping(data["hull"], hull_path)
    val.check_keys(hull, hull_path, ("length", "beam"))
    length = val.number(hull["length"], val.join(hull_path, "length"), positive=True)
    beam = val.number(hull["beam"], val.join(hull_path, "beam"), positive=True)
    items = data["actuators"]
    where = val.join(path, "actuators")
    if not isinstance(items, list) or not items:
        raise ConfigError(where, "expected a non-empty list of actuators")
    actuators = tuple(
        _actuator(item, val.join(where, i), length, beam) for i, item in enumerate(items)
    )
    try:
        return ActuatorSet(val.text(data["name"], val.join(path, "name")), actuators)
    except ParameterError as exc:
        raise ConfigError(where, exc.message) from None


def _actuator(data: Any, path: str, length: float, beam: float) -> Actuator:
    data = val.mapping(data, path)
    choices = [k.value for k in ActuatorKind]
    kind = ActuatorKind(val.text(data.get("type"), val.join(path, "type"), choices))
    val.check_keys(data, path, (*_COMMON, *_REQUIRED.get(kind, ())), _OPTIONAL[kind])

    def num(key: str, default: float | None = None, **bounds: Any) -> float:
        if key not in data and default is not None:
            return default
        return val.number(data[key], val.join(path, key), **bounds)

    x, y = num("x"), num("y")
    if abs(x) > length / 2 or abs(y) > beam / 2:
        raise ConfigError(
            path, f"at ({x:g}, {y:g}) m: outside the hull ({length:g} m x {beam:g} m, "
            "centred on the origin)"
        )  # fmt: skip
    forbidden: list[tuple[float, float]] = []
    fpath = val.join(path, "forbidden_deg")
    for i, sector in enumerate(data.get("forbidden_deg", [])):
        lo, hi = val.vector(sector, val.join(fpath, i), 2)
        forbidden.append((math.radians(lo), math.radians(hi)))
    try:
        return Actuator(
            name=val.text(data["name"], val.join(path, "name")),
            kind=kind,
            x=x,
            y=y,
            max_forward=num("max_forward", positive=True),
            max_astern=num("max_astern", nonnegative=True),
            thrust_rate=num("thrust_rate", math.inf, positive=True),
            linear=val.text(data.get("thrust_law", "quadratic"), val.join(path, "thrust_law"),
                            ("quadratic", "linear")) == "linear",
            angle=math.radians(num("angle_deg", 0.0)),
            angle_limit=math.radians(num("angle_limit_deg", 180.0, positive=True, maximum=90.0
                                         if kind is ActuatorKind.PROPELLER_RUDDER else 180.0)),
            angle_rate=math.radians(num("angle_rate_deg", math.inf, positive=True)),
            forbidden=tuple(forbidden),
            lift_slope=num("lift_slope", 0.0, positive=True),
            speed_half=num("speed_half", math.inf, positive=True),
        )  # fmt: skip
    except ParameterError as exc:
        field = exc.path.split(".", 1)[-1]
        raise ConfigError(val.join(path, field), exc.message) from None
