"""References give eta_d and its first two derivatives exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.reference import Circle, Ellipse, StraightLine, WaypointPath
from service.validation import ConfigError

WAYPOINTS = WaypointPath([(0, 0), (5, 1), (8, 6), (4, 10), (-2, 7)], speed=0.2)
REFERENCES = {
    "ellipse": Ellipse(center=(0.0, 2.5), semi_axes=(4.0, 2.5), rate=0.02),
    "circle": Circle(center=(1.0, -2.0), radius=3.0, rate=-0.05, phase0=0.3),
    "line": StraightLine(start=(1.0, 2.0), course=0.4, speed=0.3, heading=1.0),
    "waypoints": WAYPOINTS,
    "waypoints_fixed_heading": WaypointPath(
        [(0, 0), (3, 2), (6, 0)], times=[0.0, 30.0, 70.0], heading=0.5
    ),
}


def _central(f, t, h):
    return (np.array(f(t + h)) - np.array(f(t - h))) / (2 * h)


@pytest.mark.parametrize("name", list(REFERENCES))
@settings(max_examples=60, deadline=None)
@given(t=st.floats(0.5, 400.0))
def test_derivatives_match_finite_differences(name, t):
    ref = REFERENCES[name]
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
    ref = REFERENCES["ellipse"]
    for t in (0.0, 10.0, 123.4, 399.0):
        x, y, psi = ref(t).pos
        assert x == pytest.approx(4 * math.sin(0.02 * t))
        assert y == pytest.approx(2.5 * (1 - math.cos(0.02 * t)))
        assert psi == pytest.approx(0.02 * t)


def test_heading_stays_continuous_past_two_pi():
    ref = REFERENCES["ellipse"]
    psi = [ref(t).pos[2] for t in np.arange(300.0, 330.0, 0.5)]
    assert max(psi) > 2 * math.pi
    assert np.all(np.diff(psi) > 0)


def test_waypoint_path_passes_through_points_and_is_c2():
    ref = WAYPOINTS
    for t, p in zip(ref._spline.x, [(0, 0), (5, 1), (8, 6), (4, 10), (-2, 7)], strict=True):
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
    with pytest.raises(ConfigError, match="consecutive waypoints must differ"):
        WaypointPath([(0, 0), (0, 0), (1, 1)], speed=1.0)
    with pytest.raises(ConfigError, match="strictly increasing"):
        WaypointPath([(0, 0), (1, 0)], times=[1.0, 1.0])
    with pytest.raises(ConfigError, match="stops"):
        WaypointPath([(0, 0), (1, 0), (0, 0)], times=[0.0, 1.0, 2.0])
