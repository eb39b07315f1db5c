"""Reference trajectories ``eta_d(t)`` with exact first and second derivatives.

Every reference is a callable ``ref(t) -> ReferencePoint`` of the time since the reference
started [s]. ``psi_d`` is continuous (never wrapped); the law wraps the heading error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from protocol.types import Vec3
from service.core.errors import ParameterError


class ReferencePoint(NamedTuple):
    """``eta_d``, ``eta_d_dot`` and ``eta_d_ddot`` at one instant (earth frame)."""

    pos: Vec3  # [m, m, rad]
    vel: Vec3  # [m/s, m/s, rad/s]
    acc: Vec3  # [m/s^2, m/s^2, rad/s^2]


class Reference(Protocol):
    """A reference trajectory."""

    def __call__(self, t: float) -> ReferencePoint: ...


@dataclass(frozen=True, slots=True)
class Ellipse:
    """The paper's reference (eq. 38), generalised::

        x_d = cx + ax sin(w t),  y_d = cy - ay cos(w t),  psi_d = psi0 + w t

    The paper's case is ``center = (0, 2.5)``, ``semi_axes = (4, 2.5)``, ``w = 0.02``,
    ``psi0 = 0``: ``x_d = 4 sin(0.02 t)``, ``y_d = 2.5 (1 - cos(0.02 t))``, ``psi_d = 0.02 t``.
    """

    center: tuple[float, float]  # [m]
    semi_axes: tuple[float, float]  # [m]
    rate: float  # angular rate w [rad/s]
    heading0: float = 0.0  # psi_d at t = 0 [rad]

    def __call__(self, t: float) -> ReferencePoint:
        w = self.rate
        ax, ay = self.semi_axes
        s, c = math.sin(w * t), math.cos(w * t)
        return ReferencePoint(
            (self.center[0] + ax * s, self.center[1] - ay * c, self.heading0 + w * t),
            (ax * w * c, ay * w * s, w),
            (-ax * w * w * s, ay * w * w * c, 0.0),
        )


@dataclass(frozen=True, slots=True)
class Circle:
    """A circle at constant speed, heading along the track (counter-clockwise for ``rate > 0``
    in the x-y plane)::

        x_d = cx + R cos(th),  y_d = cy + R sin(th),  th = th0 + w t,  psi_d = th + sign(w) pi/2
    """

    center: tuple[float, float]  # [m]
    radius: float  # [m]
    rate: float  # angular rate w [rad/s]
    phase0: float = 0.0  # th0 [rad]

    def __call__(self, t: float) -> ReferencePoint:
        w, rad = self.rate, self.radius
        th = self.phase0 + w * t
        c, s = math.cos(th), math.sin(th)
        return ReferencePoint(
            (
                self.center[0] + rad * c,
                self.center[1] + rad * s,
                th + math.copysign(math.pi / 2.0, w),
            ),
            (-rad * w * s, rad * w * c, w),
            (-rad * w * w * c, -rad * w * w * s, 0.0),
        )


@dataclass(frozen=True, slots=True)
class StraightLine:
    """A straight line at constant speed and constant heading."""

    start: tuple[float, float]  # [m]
    course: float  # direction of travel [rad]
    speed: float  # [m/s]
    heading: float  # [rad]

    def __call__(self, t: float) -> ReferencePoint:
        vx = self.speed * math.cos(self.course)
        vy = self.speed * math.sin(self.course)
        return ReferencePoint(
            (self.start[0] + vx * t, self.start[1] + vy * t, self.heading),
            (vx, vy, 0.0),
            (0.0, 0.0, 0.0),
        )


class WaypointPath:
    """A smooth path through waypoints, C2 in position (cubic splines in time).

    Knot times come from the chord lengths at the given average ``speed`` (or are given). The
    spline has natural end conditions (zero acceleration), so continuing in a straight line at
    the end velocity after the last waypoint (and before the first) keeps the path C2.

    Heading is either fixed or along the path (``atan2(y_dot, x_dot)``, kept continuous); along
    the path its derivatives follow from the spline's derivatives up to the third, so
    ``psi_d_ddot`` is piecewise continuous.
    """

    def __init__(
        self,
        waypoints: Sequence[tuple[float, float]],
        speed: float | None = None,
        times: Sequence[float] | None = None,
        heading: float | None = None,
    ) -> None:
        pts = np.asarray(waypoints, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
            raise ParameterError("waypoints", "expected a list of at least 2 [x, y] points")
        if times is None:
            if speed is None or speed <= 0.0:
                raise ParameterError("speed", "a positive speed is needed when no times are given")
            chords = np.hypot(*np.diff(pts, axis=0).T)
            if np.any(chords <= 0.0):
                raise ParameterError("waypoints", "consecutive waypoints must differ")
            knots = np.concatenate(([0.0], np.cumsum(chords) / speed))
        else:
            knots = np.asarray(times, dtype=float)
            if knots.shape != (pts.shape[0],) or np.any(np.diff(knots) <= 0.0):
                raise ParameterError("times", "expected one strictly increasing time per waypoint")
            knots = knots - knots[0]
        # Imported here: scipy.interpolate costs a process about a second to import, and only
        # waypoint paths need it.
        from scipy.interpolate import CubicSpline

        self._spline = CubicSpline(knots, pts, bc_type="natural")
        self._t_end = float(knots[-1])
        self._end = [self._spline(self._t_end, nu) for nu in range(2)]
        self._begin = [self._spline(0.0, nu) for nu in range(2)]
        self._heading = heading
        self._grid: np.ndarray | None = None
        self._grid_heading: np.ndarray | None = None
        if heading is None:
            grid = np.linspace(0.0, self._t_end, max(200, 20 * pts.shape[0]))
            vel = self._spline(grid, 1)
            speed_on_grid = np.hypot(vel[:, 0], vel[:, 1])
            heading_grid = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
            # A stop (or a cusp between grid points) shows as a tiny speed or a heading jump.
            slow = speed_on_grid < 1e-3 * float(speed_on_grid.max())
            slow[1:] |= np.abs(np.diff(heading_grid)) > 0.5 * math.pi
            if np.any(slow):
                t_stop = float(grid[np.argmax(slow)])
                raise ParameterError(
                    "heading",
                    f"the path stops near t = {t_stop:.3g} s, so heading along it is undefined;"
                    " give a fixed heading",
                )
            self._grid = grid
            self._grid_heading = heading_grid

    @property
    def duration(self) -> float:
        """Time at the last waypoint [s]."""
        return self._t_end

    def _derivatives(self, t: float) -> tuple[np.ndarray, ...]:
        if t < 0.0 or t > self._t_end:
            p0, v0 = (self._begin if t < 0.0 else self._end)[:2]
            t0 = 0.0 if t < 0.0 else self._t_end
            zero = np.zeros(2)
            return p0 + v0 * (t - t0), v0, zero, zero
        s = self._spline
        return s(t), s(t, 1), s(t, 2), s(t, 3)

    def __call__(self, t: float) -> ReferencePoint:
        p, v, a, j = self._derivatives(t)
        if self._heading is not None:
            psi, dpsi, ddpsi = self._heading, 0.0, 0.0
        else:
            assert self._grid is not None and self._grid_heading is not None
            wrapped = math.atan2(v[1], v[0])
            near = float(np.interp(t, self._grid, self._grid_heading))
            psi = wrapped + 2.0 * math.pi * round((near - wrapped) / (2.0 * math.pi))
            sp2 = v[0] * v[0] + v[1] * v[1]
            cross = v[0] * a[1] - v[1] * a[0]
            dpsi = cross / sp2
            dcross = v[0] * j[1] - v[1] * j[0]
            dsp2 = 2.0 * (v[0] * a[0] + v[1] * a[1])
            ddpsi = (dcross * sp2 - cross * dsp2) / (sp2 * sp2)
        return ReferencePoint(
            (float(p[0]), float(p[1]), float(psi)),
            (float(v[0]), float(v[1]), float(dpsi)),
            (float(a[0]), float(a[1]), float(ddpsi)),
        )
