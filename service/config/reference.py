"""The ``guidance.reference`` section of a scenario: which trajectory, with what numbers."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from service.config import fields as val
from service.config.fields import ConfigError
from service.core.errors import ParameterError
from service.core.reference import Circle, Ellipse, Reference, StraightLine, WaypointPath

REFERENCE_TYPES = ("ellipse", "circle", "line", "waypoints")


def reference_from_mapping(data: Any, path: str) -> Reference:
    """Build a reference from its scenario section.

    Raises
    ------
    ConfigError
        Naming the field for a missing, unknown or invalid value.
    """
    data = val.mapping(data, path)
    kind = val.text(data.get("type"), val.join(path, "type"), REFERENCE_TYPES)
    return _BUILDERS[kind](data, path)


def _pair(data: Mapping[str, Any], path: str, key: str, **bounds: Any) -> tuple[float, float]:
    """The two numbers at ``key`` (``bounds`` as for `fields.vector`)."""
    x = val.vector(data[key], val.join(path, key), 2, **bounds)
    return (x[0], x[1])


def _ellipse(data: Mapping[str, Any], path: str) -> Ellipse:
    """``type: ellipse``: center, semi-axes, rate, optional heading0."""
    f = val.join
    val.check_keys(data, path, ("type", "center", "semi_axes", "rate"), ("heading0",))
    return Ellipse(
        center=_pair(data, path, "center"),
        semi_axes=_pair(data, path, "semi_axes", positive=True),
        rate=val.number(data["rate"], f(path, "rate")),
        heading0=val.number(data.get("heading0", 0.0), f(path, "heading0")),
    )


def _circle(data: Mapping[str, Any], path: str) -> Circle:
    """``type: circle``: center, radius, a rate other than zero, optional phase0."""
    f = val.join
    val.check_keys(data, path, ("type", "center", "radius", "rate"), ("phase0",))
    rate = val.number(data["rate"], f(path, "rate"))
    if rate == 0.0:
        raise ConfigError(f(path, "rate"), "must not be zero")
    return Circle(
        center=_pair(data, path, "center"),
        radius=val.number(data["radius"], f(path, "radius"), positive=True),
        rate=rate,
        phase0=val.number(data.get("phase0", 0.0), f(path, "phase0")),
    )


def _line(data: Mapping[str, Any], path: str) -> StraightLine:
    """``type: line``: start, course, speed, optional heading (default the course)."""
    f = val.join
    val.check_keys(data, path, ("type", "start", "course", "speed"), ("heading",))
    course = val.number(data["course"], f(path, "course"))
    return StraightLine(
        start=_pair(data, path, "start"),
        course=course,
        speed=val.number(data["speed"], f(path, "speed"), nonnegative=True),
        heading=val.number(data.get("heading", course), f(path, "heading")),
    )


def _waypoints(data: Mapping[str, Any], path: str) -> WaypointPath:
    """``type: waypoints``: at least two points, with speed or times (or both)."""
    f = val.join
    val.check_keys(data, path, ("type", "points"), ("speed", "times", "heading"))
    pts_raw = data["points"]
    if not isinstance(pts_raw, list) or len(pts_raw) < 2:
        raise ConfigError(f(path, "points"), "expected a list of at least 2 [x, y] points")
    points = [val.vector(p, f(path, f"points[{i}]"), 2) for i, p in enumerate(pts_raw)]
    speed = val.number(data["speed"], f(path, "speed"), positive=True) if "speed" in data else None
    times = None
    if "times" in data:
        times = val.vector(data["times"], f(path, "times"), len(points))
    heading_raw = data.get("heading", "path")
    heading = None if heading_raw == "path" else val.number(heading_raw, f(path, "heading"))
    if speed is None and times is None:
        raise ConfigError(f(path, "speed"), "missing: give speed or times")
    try:
        return WaypointPath([(p[0], p[1]) for p in points], speed, times, heading)
    except ParameterError as exc:
        raise ConfigError(f(path, exc.path), exc.message) from None


_BUILDERS: dict[str, Callable[[Mapping[str, Any], str], Reference]] = {
    "ellipse": _ellipse,
    "circle": _circle,
    "line": _line,
    "waypoints": _waypoints,
}
"""The builder of each of `REFERENCE_TYPES` from its checked mapping and its path."""
