"""Constrained thrust allocation: the law's force, as the actuators can make it this tick.

Each tick, a quadratic programme over the actuators' force components ``v`` (one along a fixed
propeller or tunnel thruster; two for an azimuth, ``(F_x, F_y)``; two for a propeller with
rudder, thrust and lift)::

    minimise   (tau - B v)' W (tau - B v) + v' R v
    subject to each actuator's reach this tick

``B`` maps the components to ``(X, Y, N)`` (`service.core.actuators`), ``W`` weighs the axes'
force error and ``R`` the effort. An actuator's reach this tick is its limits intersected with
what its rates allow from its last command over one period:

* thrust within ``[-max_astern, max_forward]`` and ``thrust_rate`` of the last;
* a rudder's lift ``L = lift_slope * T * delta``: with the propeller ahead, ``T >= 0`` and
  ``delta`` within the angles reachable this tick, exactly the cone ``lift_slope * delta_lo * T
  <= L <= lift_slope * delta_hi * T`` (linear in ``T`` and ``L``); astern or at rest, no lift
  (no slipstream), and a propeller ahead goes astern through a tick at zero;
* an azimuth's force within the sector of directions it can turn to this tick (``angle_rate``),
  cut where a forbidden sector begins (it does not turn through one), and within its thrust
  (an 8-sided polygon inside the circle ``|F| <= T_max``: at most 7.6 % of the reach lost
  between the corners); its spin-down as a floor on the force along its present direction.

The solver is DAQP (a dual active-set method for small dense QPs, ``daqp``). The actuators'
commands come from the solution (thrust, rudder angle ``L / (lift_slope T)``, azimuth angle
``atan2(F_y, F_x)``) and the **achieved force** is what those commands make
(`ActuatorSet.force`): that, not the force asked for, is what the hull gets and what the
observer (eq. 8) must be fed. Where the force asked for is out of reach, the allocation says
which axes it gave up and by how much (`Allocated.shortfall`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from protocol.types import Vec3, wrap_angle
from service.core.actuators import (
    Actuator,
    ActuatorCommand,
    ActuatorKind,
    ActuatorSet,
    in_sector,
)

__all__ = [
    "AXES",
    "Allocated",
    "AllocationSettings",
    "Allocator",
    "QuadraticProgram",
    "Reach",
    "axes_not_alone",
]

AXES = ("surge", "sway", "yaw")
_POLYGON = 8  # [-] sides of the polygon inside an azimuth's thrust circle
_TINY_THRUST = 1e-6  # [N] below it an azimuth keeps its angle, a rudder its lift is none
_TURN = 2.0 * math.pi  # [rad]
_EDGE = 1e-9  # [rad] kept from a forbidden sector's edge (rounding must not cross it)
_CONE = 0.49 * math.pi  # [rad] an azimuth's widest cone of directions in one tick
_WANTED = 1e-3  # [N] an idle azimuth turns when the cost's descent along its force is above


@dataclass(frozen=True)
class AllocationSettings:
    """The allocation's weights: the force error per axis against the effort."""

    axis_weight: Vec3 = (1.0, 1.0, 1.0)  # [1/N^2, 1/N^2, 1/(N m)^2]
    effort_weight: float = 1e-3  # [1/N^2] on each force component
    shortfall_tolerance: Vec3 = (0.01, 0.01, 0.01)  # [N, N, N m] a larger error is given up


def axes_not_alone(capacity: Sequence[tuple[float, float]], tolerance: Vec3) -> list[str]:
    """The axes whose ``capacity`` (`Allocator.capacity`) is nil both ways (within
    ``tolerance`` [N, N, N m])."""
    return [
        axis
        for axis, (lo, hi), tol in zip(AXES, capacity, tolerance, strict=True)
        if max(-lo, hi) <= tol
    ]


class Allocated(NamedTuple):
    """One tick's allocation."""

    commands: tuple[ActuatorCommand, ...]  # one per actuator, in the set's order
    achieved: Vec3  # [N, N, N m] what the commands make
    shortfall: Vec3  # [N, N, N m] requested - achieved where beyond tolerance, else 0
    iterations: int  # the solver's


class QuadraticProgram(NamedTuple):
    """One tick's allocation problem (`Allocator.problem`), in DAQP's form."""

    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    bupper: np.ndarray
    blower: np.ndarray
    lower: np.ndarray  # the bounds on v (also the first entries of blower, bupper)
    upper: np.ndarray
    reach: tuple[Reach | None, ...]  # each actuator's this tick (None: lost)
    B: np.ndarray  # (3, n): the components' force on the hull this tick


class Reach(NamedTuple):
    """What one actuator can reach this tick from its last command (`Allocator.problem`)."""

    thrust_lo: float  # [N]
    thrust_hi: float  # [N]
    angle_lo: float = 0.0  # [rad] a rudder's delta, an azimuth's direction
    angle_hi: float = 0.0  # [rad]


class Allocator:
    """The allocation for one actuator set at one control period (module notes).

    Parameters
    ----------
    actuators : ActuatorSet
    period : float
        The control period [s]: how far the rates let each actuator move in a tick.
    settings : AllocationSettings, optional
    """

    def __init__(
        self, actuators: ActuatorSet, period: float, settings: AllocationSettings | None = None
    ) -> None:
        import daqp  # the solver; imported here so that a service without actuators needs none

        self._solve = daqp.solve
        self.actuators, self.period = actuators, period
        self.settings = settings if settings is not None else AllocationSettings()
        self._columns: list[tuple[int, ...]] = []  # each actuator's components' indices
        n = 0
        for act in actuators.actuators:
            width = 1 if act.kind in (ActuatorKind.PROPELLER, ActuatorKind.TUNNEL) else 2
            self._columns.append(tuple(range(n, n + width)))
            n += width
        self.n = n
        self._W = np.diag(self.settings.axis_weight)
        self.last: tuple[ActuatorCommand, ...] = actuators.at_rest()
        self.lost: set[str] = set()  # actuators allocated nothing (`lose`)
        self.names = tuple(a.name for a in actuators.actuators)

    def lose(self, name: str) -> None:
        """Allocate without actuator ``name`` from the next tick on (it is lost: zero
        command). What the others can give: `capacity` (too slow for a tick: tens of ms).

        Raises
        ------
        KeyError
            No actuator of that name.
        """
        if name not in self.names:
            raise KeyError(f"actuator {name!r}: not in {self.actuators.name!r}")
        self.lost.add(name)

    def restore(self, name: str) -> None:
        """Allocate to actuator ``name`` again (from rest)."""
        self.lost.discard(name)

    def not_alone(self, lost: Collection[str] | None = None) -> list[str]:
        """The axes (surge, sway, yaw) the actuators not lost (``lost``; default those lost
        now) cannot give alone, the other two held at zero (`capacity`: neither way). The
        allocation still gives what it can of them together with the others (the weighted
        least squares within reach): a rudder's lift needs thrust ahead, so a main with its
        rudder gives sway and yaw with surge, not alone."""
        return axes_not_alone(self.capacity(lost), self.settings.shortfall_tolerance)

    def capacity(self, lost: Collection[str] | None = None) -> tuple[tuple[float, float], ...]:
        """What the actuators not lost (``lost``; default those lost now) can give on each axis
        alone, the other two at zero,
        within their limits (rates not counted): ``(least, most)`` [N, N, N m] for surge, sway
        and yaw; ``(0, 0)`` for an axis they cannot give alone.

        A linear programme over the problem with the rates lifted and each azimuth anywhere on
        its turn (`problem`'s ``whole_turn``: a forbidden sector cut off by its chord, so an
        azimuth may be counted for up to ``cos(half the sector)`` of its thrust inside it), from
        each rudder's two modes (ahead: lift; astern: none).
        """
        from scipy.optimize import linprog  # only on an operator's request

        free = ActuatorSet(self.actuators.name, tuple(
            dataclasses.replace(a, thrust_rate=math.inf, angle_rate=math.inf)
            for a in self.actuators.actuators
        ))  # fmt: skip
        probe = Allocator(free, self.period, self.settings)
        probe.lost = set(self.lost if lost is None else lost)
        rudders = [
            i for i, a in enumerate(free.actuators) if a.kind is ActuatorKind.PROPELLER_RUDDER
        ]
        problems = []
        for ahead in itertools.product((False, True), repeat=len(rudders)):
            start = list(free.at_rest())
            for i, on in zip(rudders, ahead, strict=True):
                start[i] = ActuatorCommand(_TINY_THRUST if on else 0.0)
            probe.reset(start)
            problems.append(probe.problem((0.0, 0.0, 0.0), whole_turn=True))
        out = []
        for axis in range(3):
            others = [j for j in range(3) if j != axis]
            ends = []
            for sign in (-1.0, 1.0):
                best = 0.0
                for qp in problems:
                    res = linprog(
                        -sign * qp.B[axis], A_ub=qp.A, b_ub=qp.bupper[self.n :],
                        A_eq=qp.B[others], b_eq=np.zeros(2),
                        bounds=list(zip(qp.lower, qp.upper, strict=True)), method="highs",
                    )  # fmt: skip
                    if res.status == 0:
                        best = max(best, sign * float(qp.B[axis] @ res.x))
                ends.append(sign * best + 0.0)  # not -0.0
            out.append((ends[0], ends[1]))
        return tuple(out)

    def reset(self, commands: Sequence[ActuatorCommand] | None = None) -> None:
        """Start from ``commands`` (default: at rest), as after a restart of the vehicle."""
        self.last = tuple(commands) if commands is not None else self.actuators.at_rest()

    def allocate(self, tau: Vec3, surge_speed: float = 0.0) -> Allocated:
        """The commands for ``tau`` [N, N, N m] this tick at forward speed ``surge_speed``
        [m/s], from the last ones; they become the last."""
        qp = self.problem(tau, surge_speed)
        v, _, flag, info = self._solve(qp.H, qp.f, qp.A, qp.bupper, qp.blower)
        if flag < 1:  # not solved (it should not happen: the box always holds v = its centre)
            v = np.zeros(self.n)
        return self.finish(tau, surge_speed, qp, np.asarray(v), info)

    def problem(
        self, tau: Vec3, surge_speed: float = 0.0, whole_turn: bool = False
    ) -> QuadraticProgram:
        """This tick's QP (module notes), for the last commands: ``0.5 v' H v + f' v`` with
        ``lower <= v <= upper`` (the first ``n`` of ``blower``/``bupper``) and ``A v <=``
        the rest of ``bupper``. ``whole_turn``: each azimuth anywhere on its turn (no cone,
        no spin-down; each forbidden sector cut off by its chord: the convex hull of what it
        can push), for `capacity`."""
        B = np.zeros((3, self.n))
        lower, upper = np.zeros(self.n), np.zeros(self.n)
        rows: list[tuple[int, int, tuple[float, float], float]] = []  # (i, j, a, bound): a v <= b
        reach = tuple(
            None  # a lost one's components stay at zero
            if act.name in self.lost
            else self._reach(act, cols, last, surge_speed, B, lower, upper, rows, whole_turn)
            for act, cols, last in zip(
                self.actuators.actuators, self._columns, self.last, strict=True
            )
        )
        W, R = self._W, self.settings.effort_weight * np.eye(self.n)
        H = 2.0 * (B.T @ W @ B + R)
        f = -2.0 * (B.T @ W @ np.asarray(tau, dtype=float))
        A = np.zeros((len(rows), self.n))
        b_up = np.empty(len(rows))
        for k, (i, j, (ai, aj), bound) in enumerate(rows):
            A[k, i], A[k, j], b_up[k] = ai, aj, bound
        bupper = np.concatenate([upper, b_up])
        blower = np.concatenate([lower, np.full(len(rows), -1e30)])
        return QuadraticProgram(H, f, A, bupper, blower, lower, upper, reach, B)

    def finish(
        self, tau: Vec3, surge_speed: float, qp: QuadraticProgram, v: np.ndarray, info: Any
    ) -> Allocated:
        """The commands from a solution ``v`` of `problem`, what they make; they become the
        last."""
        v = np.clip(v, qp.lower, qp.upper)  # the solver's tolerance (1e-6) must not pass a bound
        # Where each component would help most: the descent direction of the cost at v (the
        # weighted force still missing, less the effort). An idle azimuth turns toward it.
        residual = np.asarray(tau, dtype=float) - qp.B @ v
        wanted = qp.B.T @ (self._W @ residual) - self.settings.effort_weight * v
        commands = tuple(
            ActuatorCommand(0.0, last.angle)
            if reach is None
            else self._command(act, last, reach, v[list(cols)], wanted[list(cols)], surge_speed)
            for act, cols, last, reach in zip(
                self.actuators.actuators, self._columns, self.last, qp.reach, strict=True
            )
        )
        achieved = self.actuators.force(commands, surge_speed)
        tol = self.settings.shortfall_tolerance
        shortfall = tuple(
            (r - a) if abs(r - a) > t else 0.0 for r, a, t in zip(tau, achieved, tol, strict=True)
        )
        self.last = commands
        return Allocated(
            commands, achieved, (shortfall[0], shortfall[1], shortfall[2]),
            int(info.get("iterations", 0)) if isinstance(info, dict) else 0,
        )  # fmt: skip

    # Each actuator ----------------------------------------------------------------------

    def _thrust_range(self, act: Actuator, last: float) -> tuple[float, float]:
        step = act.thrust_rate * self.period
        return max(-act.max_astern, last - step), min(act.max_forward, last + step)

    def _angle_range(self, act: Actuator, last: float) -> tuple[float, float]:
        step = act.angle_rate * self.period
        if act.kind is ActuatorKind.PROPELLER_RUDDER:
            return max(-act.angle_limit, last - step), min(act.angle_limit, last + step)
        step = min(step, _CONE)  # the cone stays convex (below half a turn)
        lo, hi = last - step, last + step
        for f_lo, f_hi in act.forbidden:  # stop where a forbidden sector begins
            ahead = (f_lo - last) % (2.0 * math.pi)  # its start, turning up from here
            if ahead < hi - last:
                hi = last + max(ahead - _EDGE, 0.0)
            behind = (last - f_hi) % (2.0 * math.pi)  # its end, turning down from here
            if behind < last - lo:
                lo = last - max(behind - _EDGE, 0.0)
        return lo, hi

    def _reach(
        self,
        act: Actuator,
        cols: tuple[int, ...],
        last: ActuatorCommand,
        surge_speed: float,
        B: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        rows: list[tuple[int, int, tuple[float, float], float]],
        whole_turn: bool = False,
    ) -> Reach:
        """Fill ``act``'s columns of ``B``, its bounds and its constraint rows; its reach."""
        t_lo, t_hi = self._thrust_range(act, last.thrust)
        x, y = act.x, act.y
        if act.kind in (ActuatorKind.PROPELLER, ActuatorKind.TUNNEL):
            (i,) = cols
            c, s = math.cos(act.angle), math.sin(act.angle)
            gain = act.effectiveness(surge_speed)  # v is the effective thrust
            B[:, i] = (c, s, x * s - y * c)
            lower[i], upper[i] = gain * t_lo, gain * t_hi
            return Reach(t_lo, t_hi)
        i, j = cols
        B[:, i] = (1.0, 0.0, -y)  # F_x
        B[:, j] = (0.0, 1.0, x)  # F_y
        if act.kind is ActuatorKind.PROPELLER_RUDDER:
            d_lo, d_hi = self._angle_range(act, last.angle)
            if last.thrust <= 0.0:  # astern or at rest: no slipstream over the rudder now
                lower[i], upper[i] = t_lo, t_hi
                lower[j] = upper[j] = 0.0
                return Reach(t_lo, t_hi, d_lo, d_hi)
            # Ahead: L = s T delta with T >= 0 and delta in [d_lo, d_hi] is exactly the cone
            # s d_lo T <= L <= s d_hi T (linear in T and L); astern waits for T = 0.
            t_lo = max(t_lo, 0.0)
            sl = act.lift_slope
            lower[i], upper[i] = t_lo, t_hi
            lower[j] = sl * min(d_lo * t_lo, d_lo * t_hi)
            upper[j] = sl * max(d_hi * t_lo, d_hi * t_hi)
            rows.append((i, j, (-sl * d_hi, 1.0), 0.0))  # L <= s d_hi T
            rows.append((i, j, (sl * d_lo, -1.0), 0.0))  # L >= s d_lo T
            return Reach(t_lo, t_hi, d_lo, d_hi)
        # Azimuth: no astern (it turns instead); the cone of directions and the polygon, and
        # its spin-down: along its present direction at least what the rate leaves of the last
        # thrust (a half-plane, which keeps |F| above it too).
        t_hi = max(t_hi, 0.0)
        lower[i] = lower[j] = -t_hi
        upper[i] = upper[j] = t_hi
        if whole_turn:
            a_lo, a_hi = -math.pi, math.pi
            for f_lo, f_hi in act.forbidden:  # beyond the chord across the sector's ends
                half = 0.5 * ((f_hi - f_lo) % _TURN)
                mid = f_lo + half
                rows.append((i, j, (math.cos(mid), math.sin(mid)), t_hi * math.cos(half)))
        else:
            if t_lo > 0.0:
                c0, s0 = math.cos(last.angle), math.sin(last.angle)
                rows.append((i, j, (-c0, -s0), -t_lo))
            a_lo, a_hi = self._angle_range(act, last.angle)
            rows.append((i, j, (math.sin(a_lo), -math.cos(a_lo)), 0.0))  # left of a_lo's ray
            rows.append((i, j, (-math.sin(a_hi), math.cos(a_hi)), 0.0))  # right of a_hi's ray
        inside = t_hi * math.cos(math.pi / _POLYGON)
        for k in range(_POLYGON):
            phi = 2.0 * math.pi * (k + 0.5) / _POLYGON
            rows.append((i, j, (math.cos(phi), math.sin(phi)), inside))
        return Reach(t_lo, t_hi, a_lo, a_hi)

    def _command(
        self,
        act: Actuator,
        last: ActuatorCommand,
        reach: Reach,
        v: np.ndarray,
        wanted: np.ndarray,
        surge_speed: float,
    ) -> ActuatorCommand:
        """The command from the solution's components ``v`` of ``act``, within its ``reach``
        (the solver's tolerance must not take it past a rate). An azimuth the solution leaves
        idle turns toward ``wanted`` (where its force would help most), the way that does not
        cross a forbidden sector: the QP sees only this tick's cone of directions, and without
        this an idle azimuth pointing the wrong way would never turn."""
        if act.kind in (ActuatorKind.PROPELLER, ActuatorKind.TUNNEL):
            gain = act.effectiveness(surge_speed)  # v is the effective thrust (see _reach)
            return ActuatorCommand(float(v[0]) / gain, 0.0)
        fx, fy = float(v[0]), float(v[1])
        if act.kind is ActuatorKind.PROPELLER_RUDDER:
            d_lo, d_hi = reach.angle_lo, reach.angle_hi
            if fx > _TINY_THRUST:
                delta = min(max(fy / (act.lift_slope * fx), d_lo), d_hi)
            else:
                delta = min(max(last.angle, d_lo), d_hi)
            return ActuatorCommand(fx, delta)
        thrust = math.hypot(fx, fy)
        a = last.angle
        lo, hi = reach.angle_lo - a, reach.angle_hi - a  # the turns it can make this tick
        if thrust < _TINY_THRUST:
            if math.hypot(wanted[0], wanted[1]) < _WANTED:
                return ActuatorCommand(0.0, a)
            turn = _turn(act, a, math.atan2(wanted[1], wanted[0]))
            return ActuatorCommand(0.0, a + min(max(turn, lo), hi))
        angle = a + min(max(wrap_angle(math.atan2(fy, fx) - a), lo), hi)
        return ActuatorCommand(min(max(thrust, reach.thrust_lo, 0.0), reach.thrust_hi), angle)


def _turn(act: Actuator, angle: float, target: float) -> float:
    """The signed turn [rad] from ``angle`` to ``target`` (inside a forbidden sector: to its
    nearer edge): the short way, unless a forbidden sector lies on it (then the long way; none
    if both are blocked)."""
    target = _allowed(act, target)
    short = wrap_angle(target - angle)
    for turn in (short, short - math.copysign(2.0 * math.pi, short)):
        if not any(_crosses(angle, turn, lo, hi) for lo, hi in act.forbidden):
            return turn
    return 0.0


def _allowed(act: Actuator, target: float) -> float:
    """``target`` [rad], or the nearer edge of the forbidden sector it lies in."""
    for lo, hi in act.forbidden:
        if in_sector(target, lo, hi):
            past_lo, before_hi = (target - lo) % _TURN, (hi - target) % _TURN
            return lo - 2.0 * _EDGE if past_lo < before_hi else hi + 2.0 * _EDGE
    return target


def _crosses(angle: float, turn: float, lo: float, hi: float) -> bool:
    """Whether turning by ``turn`` from ``angle`` enters the sector from ``lo`` to ``hi``."""
    if turn >= 0.0:
        return (lo - angle) % (2.0 * math.pi) < turn
    return (angle - hi) % (2.0 * math.pi) < -turn
