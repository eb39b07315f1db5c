"""References give eta_d and its first two derivatives exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.config.fields import ConfigError
from service.config.reference import reference_from_mapping
from service.core.errors import ParameterError
from service.core.reference import Circle, Ellipse, StraightLine, WaypointPath
from tests.conftest import examples

WAYPOINT_POINTS = [(0, 0), (5, 1), (8, 6), (4, 10), (-2, 7)]


def _waypoints() -> WaypointPath:
    return WaypointPath(WAYPOINT_POINTS, speed=0.2)


# Factories, so each test builds its reference (mutation testing sees the constructors run).
REFERENCES = {
    "ellipse": lambda: Ellipse(center=(0.0, 2.5), semi_axes=(4.0, 2.5), rate=0.02),
    "circle": lambda: Circle(center=(1.0, -2.0), radius=3.0, rate=-0.05, phase0=0.3),
    "line": lambda: StraightLine(start=(1.0, 2.0), course=0.4, speed=0.3, heading=1.0),
    "waypoints": _waypoints,
    "waypoints_fixed_heading": lambda: WaypointPath(
        [(0, 0), (3, 2), (6, 0)], times=[0.0, 30.0, 70.0], heading=0.5
    ),
}


def _central(f, t, h):
    return (np.array(f(t + h)) - np.array(f(t - h))) / (2 * h)


@pytest.mark.parametrize("name", list(REFERENCES))
@settings(max_examples=examples(60), deadline=None)
@given(t=st.floats(0.5, 400.0))
def test_derivatives_match_finite_differences(name, t):
    ref = REFERENCES[name]()
    h = 1e-4  # [s]
    vel = _central(lambda s: ref(s).pos, t, h)
    acc = _central(lambda s: ref(s).vel, t, h)
    np.testing.assert_allclose(ref(t).vel, vel, rtol=1e-5, atol=1e-7)
    if isinstance(ref, WaypointPath) and any(
        abs(t - k) < 2 * h
        for k in ref._spline.x  # third derivative jumps at knots
    ):
        return
    np.testing.assert_allclose(ref(t).acc, acc, rtol=1e-4, atol=1e-6)


def test_paper_ellipse_is_eq_38():
    ref = REFERENCES["ellipse"]()
    for t in (0.0, 10.0, 123.4, 399.0):
        x, y, psi = ref(t).pos
        assert x == pytest.approx(4 * math.sin(0.02 * t))
        assert y == pytest.approx(2.5 * (1 - math.cos(0.02 * t)))
        assert psi == pytest.approx(0.02 * t)


def test_heading_stays_continuous_past_two_pi():
    ref = REFERENCES["ellipse"]()
    psi = [ref(t).pos[2] for t in np.arange(300.0, 330.0, 0.5)]
    assert max(psi) > 2 * math.pi
    assert np.all(np.diff(psi) > 0)


def test_waypoint_path_passes_through_points_and_is_c2():
    ref = _waypoints()
    for t, p in zip(ref._spline.x, WAYPOINT_POINTS, strict=True):
        assert ref(float(t)).pos[:2] == pytest.approx(p, abs=1e-9)
    # C2 across the end: straight continuation with zero acceleration (natural spline).
    te = ref.duration
    before, after = ref(te - 1e-7), ref(te + 1e-7)
    np.testing.assert_allclose(before.vel, after.vel, atol=1e-5)
    np.testing.assert_allclose(before.acc[:2], after.acc[:2], atol=1e-5)
    # Heading along the path is continuous even when it winds past pi.
    psi = np.array([ref(t).pos[2] for t in np.linspace(0, te + 20, 2000)])
    assert np.max(np.abs(np.diff(psi))) < 0.1


def test_waypoint_path_rejects_bad_input():
    with pytest.raises(ParameterError, match="consecutive waypoints must differ"):
        WaypointPath([(0, 0), (0, 0), (1, 1)], speed=1.0)
    with pytest.raises(ParameterError, match="strictly increasing"):
        WaypointPath([(0, 0), (1, 0)], times=[1.0, 1.0])
    with pytest.raises(ParameterError, match="stops"):
        WaypointPath([(0, 0), (1, 0), (0, 0)], times=[0.0, 1.0, 2.0])


def test_circle_line_and_ellipse_are_their_formulas():
    """Positions as well as derivatives (finite differences cannot see an offset)."""
    c = Circle(center=(1.0, -2.0), radius=3.0, rate=-0.05, phase0=0.3)
    line = StraightLine(start=(1.0, 2.0), course=0.4, speed=0.3, heading=1.0)
    e = Ellipse(center=(1.0, -1.5), semi_axes=(3.0, 2.0), rate=0.05, heading0=0.7)
    for t in (0.0, 7.5, 100.0):
        th, w = 0.3 - 0.05 * t, -0.05
        cos, sin = math.cos(th), math.sin(th)
        got = c(t)
        assert got.pos == pytest.approx((1.0 + 3 * cos, -2.0 + 3 * sin, th - math.pi / 2))
        assert got.vel == pytest.approx((-3 * w * sin, 3 * w * cos, w))
        assert got.acc == pytest.approx((-3 * w * w * cos, -3 * w * w * sin, 0.0))
        got = line(t)
        vx, vy = 0.3 * math.cos(0.4), 0.3 * math.sin(0.4)
        assert got.pos == pytest.approx((1.0 + vx * t, 2.0 + vy * t, 1.0))
        assert got.vel == pytest.approx((vx, vy, 0.0))
        assert got.acc == (0.0, 0.0, 0.0)
        w = 0.05
        got = e(t)
        sw, cw = math.sin(w * t), math.cos(w * t)
        assert got.pos == pytest.approx((1.0 + 3 * sw, -1.5 - 2 * cw, 0.7 + w * t))
        assert got.vel == pytest.approx((3 * w * cw, 2 * w * sw, w))
        assert got.acc == pytest.approx((-3 * w * w * sw, 2 * w * w * cw, 0.0))
    # Counter-clockwise circles head along +90 deg from the radius, clockwise ones -90 deg.
    assert Circle((0.0, 0.0), 1.0, 0.1)(0.0).pos[2] == pytest.approx(math.pi / 2)


def test_waypoint_path_ends_times_and_extrapolation():
    pts = [(1.0, 2.0), (4.0, 6.0), (4.5, 6.0), (8.0, 3.0)]  # 5 m, 0.5 m, 4.6 m chords
    ref = WaypointPath(pts, times=[10.0, 40.0, 50.0, 80.0])  # times start at 10 s: shifted
    assert ref.duration == pytest.approx(70.0)
    for t, p in zip((0.0, 30.0, 40.0, 70.0), pts, strict=True):
        assert ref(t).pos[:2] == pytest.approx(p, abs=1e-9), f"waypoint at {t} s"
    # Natural ends: zero acceleration at both ends.
    assert ref(0.0).acc[:2] == pytest.approx((0.0, 0.0), abs=1e-12)
    assert ref(70.0).acc[:2] == pytest.approx((0.0, 0.0), abs=1e-12)
    # Outside, a straight line at the end velocity, before the start and after the end.
    for t, t0 in ((-12.0, 0.0), (95.0, 70.0)):
        p0, v0 = np.array(ref(t0).pos[:2]), np.array(ref(t0).vel[:2])
        got = ref(t)
        assert got.pos[:2] == pytest.approx(tuple(p0 + v0 * (t - t0)), abs=1e-9)
        assert got.vel[:2] == pytest.approx(tuple(v0), abs=1e-12)
        assert got.acc == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # Waypoints closer than a metre are fine.
    assert WaypointPath([(0.0, 0.0), (0.3, 0.0), (0.3, 0.2)], speed=0.1).duration == (
        pytest.approx(5.0)
    )
    # A fixed heading is kept, with zero derivatives.
    fixed = WaypointPath(pts, speed=0.2, heading=0.5)
    assert fixed(12.0).pos[2] == 0.5 and fixed(12.0).vel[2] == 0.0 == fixed(12.0).acc[2]


def test_waypoint_heading_along_the_path():
    """Straight stretches along an axis, a slow path and sharp zigzags are legitimate; heading
    follows atan2(y_dot, x_dot) continuously over several turns."""
    along_x = WaypointPath([(0.0, 0.0), (5.0, 0.0), (10.0, 0.0)], speed=0.1)
    assert along_x(30.0).pos[2] == pytest.approx(0.0, abs=1e-12)
    slow = WaypointPath([(0.0, 0.0), (1.0, 1.0), (2.0, 0.0)], speed=0.005)
    assert slow.duration > 500.0
    zigzag = WaypointPath([(0.5 * i, 0.8 * (i % 2)) for i in range(12)], speed=0.1)
    for ref in (slow, zigzag):
        for t in np.linspace(0.0, ref.duration, 37):
            p = ref(float(t))
            speed = math.hypot(p.vel[0], p.vel[1])
            direction = (math.cos(p.pos[2]), math.sin(p.pos[2]))
            assert direction == pytest.approx((p.vel[0] / speed, p.vel[1] / speed), abs=1e-9)
    # Twice around a square of 20 m sides at 0.1 m/s (t_end = 1600 s): east, north, west,
    # south, twice, so the heading winds up by 3.5 pi without a jump (the spline's ends add a
    # little).
    square = [(0.0, 0.0), (20.0, 0.0), (20.0, 20.0), (0.0, 20.0)]
    loop = WaypointPath([*square, *square, (0.0, 0.0)], speed=0.1)
    psi = np.array([loop(float(t)).pos[2] for t in np.linspace(0.0, loop.duration, 4000)])
    assert np.max(np.abs(np.diff(psi))) < 0.2, "heading jumps along the loop"
    assert psi[-1] - psi[0] == pytest.approx(3.5 * math.pi, abs=0.6), "heading does not wind"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"waypoints": [(0, 0)], "speed": 1.0},
         "waypoints: expected a list of at least 2 [x, y] points"),
        ({"waypoints": [0.0, 1.0, 2.0], "speed": 1.0},
         "waypoints: expected a list of at least 2 [x, y] points"),
        ({"waypoints": [(0, 0, 0), (1, 1, 1)], "speed": 1.0},
         "waypoints: expected a list of at least 2 [x, y] points"),
        ({"waypoints": [(0, 0), (1, 1)]},
         "speed: a positive speed is needed when no times are given"),
        ({"waypoints": [(0, 0), (1, 1)], "speed": 0.0},
         "speed: a positive speed is needed when no times are given"),
        ({"waypoints": [(0, 0), (0, 0), (1, 1)], "speed": 1.0},
         "waypoints: consecutive waypoints must differ"),
        ({"waypoints": [(0, 0), (1, 0)], "times": [1.0, 1.0]},
         "times: expected one strictly increasing time per waypoint"),
        ({"waypoints": [(0, 0), (1, 0)], "times": [1.0, 2.0, 3.0]},
         "times: expected one strictly increasing time per waypoint"),
        ({"waypoints": [(0, 0), (1, 0), (0, 0)], "times": [0.0, 1.0, 2.0]},
         "heading: the path stops near t = 1.01 s, so heading along it is undefined;"
         " give a fixed heading"),
    ],
)  # fmt: skip
def test_waypoint_path_errors_name_the_field(kwargs, message):
    with pytest.raises(ParameterError) as info:
        WaypointPath(**kwargs)
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("section", "expected"),
    [
        ({"type": "ellipse", "center": [1, 2], "semi_axes": [3, 4], "rate": 0.1, "heading0": 0.5},
         Ellipse(center=(1.0, 2.0), semi_axes=(3.0, 4.0), rate=0.1, heading0=0.5)),
        ({"type": "ellipse", "center": [1, 2], "semi_axes": [3, 4], "rate": 0.1},
         Ellipse(center=(1.0, 2.0), semi_axes=(3.0, 4.0), rate=0.1, heading0=0.0)),
        ({"type": "circle", "center": [1, 2], "radius": 3, "rate": -0.1, "phase0": 0.2},
         Circle(center=(1.0, 2.0), radius=3.0, rate=-0.1, phase0=0.2)),
        ({"type": "circle", "center": [1, 2], "radius": 3, "rate": 0.1},
         Circle(center=(1.0, 2.0), radius=3.0, rate=0.1, phase0=0.0)),
        ({"type": "line", "start": [1, 2], "course": 0.3, "speed": 0.5},
         StraightLine(start=(1.0, 2.0), course=0.3, speed=0.5, heading=0.3)),
        ({"type": "line", "start": [1, 2], "course": 0.3, "speed": 0.0, "heading": 1.0},
         StraightLine(start=(1.0, 2.0), course=0.3, speed=0.0, heading=1.0)),
    ],
)  # fmt: skip
def test_reference_from_yaml_section(section, expected):
    assert reference_from_mapping(section, "P") == expected


def test_waypoints_from_yaml_section():
    pts = [[0.0, 0.0], [4.0, 3.0], [8.0, 0.0]]
    cases = [
        ({"points": pts, "speed": 0.5}, WaypointPath(pts, speed=0.5)),
        ({"points": pts, "times": [5, 15, 25]}, WaypointPath(pts, times=[5, 15, 25])),
        ({"points": pts, "speed": 0.5, "heading": 0.7}, WaypointPath(pts, 0.5, heading=0.7)),
        ({"points": pts, "speed": 0.5, "heading": "path"}, WaypointPath(pts, speed=0.5)),
    ]
    for extra, direct in cases:
        ref = reference_from_mapping({"type": "waypoints", **extra}, "P")
        for t in (0.0, 3.3, 9.9, 17.0, 40.0):
            got, exp = ref(t), direct(t)
            np.testing.assert_allclose(np.array(got), np.array(exp), atol=1e-12, err_msg=f"{t} s")


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ("x", "P: expected a mapping, got a string ('x')"),
        ({"center": [0, 0]}, "P.type: expected a string, got nothing"),
        ({"type": "spiral"},
         "P.type: expected one of ellipse, circle, line, waypoints, got 'spiral'"),
        ({"type": "ellipse", "center": [1, 2], "semi_axes": [3, 4]},
         "P.rate: missing required field"),
        ({"type": "ellipse", "center": [1], "semi_axes": [3, 4], "rate": 1},
         "P.center: expected 2 numbers, got 1"),
        ({"type": "ellipse", "center": [1, 2], "semi_axes": [3, -4], "rate": 0.1},
         "P.semi_axes[1]: must be positive, got -4"),
        ({"type": "ellipse", "center": [1, 2], "semi_axes": [3, 4], "rate": "a"},
         "P.rate: expected a number, got a string ('a')"),
        ({"type": "ellipse", "center": [1, 2], "semi_axes": [3, 4], "rate": 0.1, "heading0": "a"},
         "P.heading0: expected a number, got a string ('a')"),
        ({"type": "circle", "center": [1, 2], "radius": 3, "rate": 0}, "P.rate: must not be zero"),
        ({"type": "circle", "center": [1, 2], "radius": 3, "rate": "a"},
         "P.rate: expected a number, got a string ('a')"),
        ({"type": "circle", "center": [1, 2], "radius": -3, "rate": 1},
         "P.radius: must be positive, got -3"),
        ({"type": "circle", "center": [1, 2, 3], "radius": 3, "rate": 1},
         "P.center: expected 2 numbers, got 3"),
        ({"type": "circle", "center": [1, 2], "radius": 3, "rate": 1, "phase0": "a"},
         "P.phase0: expected a number, got a string ('a')"),
        ({"type": "circle", "center": [1, 2], "radius": 3, "rate": 1, "speed": 1},
         "P.speed: unknown field (expected one of: center, phase0, radius, rate, type)"),
        ({"type": "line", "start": [1, 2], "course": 0.3, "speed": -1},
         "P.speed: must not be negative, got -1"),
        ({"type": "line", "start": [1], "course": 0.3, "speed": 1},
         "P.start: expected 2 numbers, got 1"),
        ({"type": "line", "start": [1, 2], "course": "a", "speed": 1},
         "P.course: expected a number, got a string ('a')"),
        ({"type": "line", "start": [1, 2], "course": 0.3, "speed": 1, "heading": "a"},
         "P.heading: expected a number, got a string ('a')"),
        ({"type": "line", "start": [1, 2], "course": 0.3, "speed": 1, "colour": 1},
         "P.colour: unknown field (expected one of: course, heading, speed, start, type)"),
        ({"type": "waypoints", "points": 3},
         "P.points: expected a list of at least 2 [x, y] points"),
        ({"type": "waypoints", "points": [[0, 0]], "speed": 1},
         "P.points: expected a list of at least 2 [x, y] points"),
        ({"type": "waypoints", "points": [[0, 0], [1]], "speed": 1},
         "P.points[1]: expected 2 numbers, got 1"),
        ({"type": "waypoints", "points": [[0, 0], [1, 1]]},
         "P.speed: missing: give speed or times"),
        ({"type": "waypoints", "points": [[0, 0], [1, 1]], "speed": 0},
         "P.speed: must be positive, got 0"),
        ({"type": "waypoints", "points": [[0, 0], [1, 1]], "times": [0]},
         "P.times: expected 2 numbers, got 1"),
        ({"type": "waypoints", "points": [[0, 0], [1, 1]], "times": [0, 0]},
         "P.times: expected one strictly increasing time per waypoint"),
        ({"type": "waypoints", "points": [[0, 0], [0, 0], [1, 1]], "speed": 1},
         "P.waypoints: consecutive waypoints must differ"),
        ({"type": "waypoints", "points": [[0, 0], [1, 1]], "speed": 1, "heading": "x"},
         "P.heading: expected a number, got a string ('x')"),
        ({"type": "waypoints", "points": [[0, 0], [1, 1]], "speed": 1, "rate": 1},
         "P.rate: unknown field (expected one of: heading, points, speed, times, type)"),
    ],
)  # fmt: skip
def test_reference_section_errors_name_the_field(section, message):
    with pytest.raises(ConfigError) as info:
        reference_from_mapping(section, "P")
    assert str(info.value) == message


def test_waypoint_timing_from_speed_and_short_paths():
    """Knot times are chord / speed from 0 (a 5 m chord at 0.5 m/s takes 10 s); after a path
    shorter than a second the line continues from its end."""
    ref = WaypointPath([(0.0, 0.0), (3.0, 4.0), (3.0, 6.0)], speed=0.5)
    assert ref.duration == pytest.approx(14.0)
    for t, p in ((0.0, (0.0, 0.0)), (10.0, (3.0, 4.0)), (14.0, (3.0, 6.0))):
        assert ref(t).pos[:2] == pytest.approx(p, abs=1e-12), f"waypoint at {t} s"
    short = WaypointPath([(0.0, 0.0), (1.0, 0.0)], times=[0.0, 0.5])
    end, v_end = np.array(short(0.5).pos[:2]), np.array(short(0.5).vel[:2])
    assert short(0.8).pos[:2] == pytest.approx(tuple(end + 0.3 * v_end), abs=1e-12)
    # Repeated points with times make the path stop: heading along it is refused.
    with pytest.raises(ParameterError, match=r"^heading: the path stops near t = 12\.2 s"):
        WaypointPath([(0, 0), (1, 0), (1, 0), (2, 0)], times=[0, 10, 20, 30])
