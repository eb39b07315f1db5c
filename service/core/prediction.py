"""Guidance on a delayed link: the state predicted to the moment the force acts (issue 11).

The paper's law (eqs. 15-26) and observer (eqs. 7-8) assume that the state is measured at the
instant the force it produces starts to act. On a real link it is not: the vehicle samples its
state at ``t_s``, the state reaches the service ``d_up`` later, waits for the next tick, and the
force computed from it acts at ``t_a`` after ``d_down`` more. With ``h = t_a - t_s`` (the
*horizon*), the law must be evaluated on the state at ``t_a``, not at ``t_s``.

Prediction (on the node clock, all times [s])::

    x_hat(t_s) = x(t_s)                                     the measured state
    x_hat_dot  = f_nominal(x_hat, tau(t) + b_hat(t_s))      eqs. 1-2, t in [t_s, t_a]
    tau(t)     = tau_i  for act_i <= t < act_(i+1)          forces already sent (zero-order hold)

is integrated with classical RK4 (sub-steps no longer than the control period and split at the
instants the force changes), and the law runs on ``x_hat(t_a)`` and the reference at ``t_a``.
The disturbance estimate is held over the horizon: it is the observer's best guess of ``b``,
and ``b`` changes slowly compared with ``h``.

Observer on sample times. The observer stays a function of what was measured: ``beta`` is kept
at the sample time of the latest state used, and between two samples ``t_(k-1)`` and ``t_k``
(any interval ``T_k``, which varies on a real link) eq. 8 is integrated exactly with the
velocity part of the bracket held at ``nu(t_(k-1))`` (as :mod:`service.core.observer` does) and the
force the vehicle actually had over the interval (from the history, piecewise constant)::

    w(s)     = -n(nu_(k-1)) + K0 M nu_(k-1) + tau(s)
    beta_k   = Phi(T_k) beta_(k-1) + Gamma(T_k) w(t_(k-1))
               + sum_j Gamma(t_k - a_j) (tau_j - tau_(j-1))      steps of tau at a_j in the interval
    Phi(s)   = expm(-K0 s),   Gamma(s) = Phi(s) - I

(``d/ds Phi(t_k - s) = Phi(t_k - s) K0``, so a force step ``D`` at ``a`` adds
``int_a^t_k Phi(t_k - s) (-K0) D ds = Gamma(t_k - a) D``). With one force over a whole control
period this is exactly :meth:`DisturbanceObserver.propagate`, and the code calls it then, so
that a lockstep run (``t_s = t_a``, one force per period) is bit-for-bit the undelayed loop.
``Phi(s)`` for other intervals comes from the eigen-decomposition of the symmetric ``K0``
(``Phi = V diag(exp(-lambda s)) V^T``), a few microseconds in floats, cached per interval.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.types import Mat3, State, Vec3
from service.core.model import VesselParameters, coriolis_damping_force
from service.core.observer import DisturbanceObserver
from service.core.vec3 import matvec

Segment = tuple[float, float, Vec3]  # (start [s], end [s], force acting [N, N, N m])
Stepper = Callable[[State, float, float, float, float], State]

DEFAULT_MAX_HORIZON = 0.5  # [s] longest prediction; a longer horizon is clipped and reported
HISTORY_CAPACITY = 4096  # [-] forces kept at most (40 s at 100 Hz), whatever the horizon
PERIOD_TOLERANCE = 1e-9  # [s] an interval this close to the control period uses its own expm
PHI_CACHE_SIZE = 256  # [-] intervals whose expm is kept
PHI_KEY_DIGITS = 9  # [-] intervals are cached to 1 ns
STEP_SLACK = 1e-9  # [-] relative: a segment this much longer than the sub-step is one step
ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class PredictionSettings:
    """``guidance.prediction`` of a scenario or guidance file.

    Attributes
    ----------
    enabled : bool
        Predict the state to the moment the force acts when the runtime gives the times.
    max_horizon : float
        Longest horizon ``act_at - sampled_at`` predicted over [s]; longer ones are clipped.
    """

    enabled: bool = True
    max_horizon: float = DEFAULT_MAX_HORIZON  # [s]


class ForceHistory:
    """The forces sent to the vehicle, each with the time it starts to act (zero-order hold).

    Before the first entry the vehicle is taken to apply no force. A force recorded with an
    ``act_at`` not after the latest entry supersedes the entries from that time on (the vehicle
    applies setpoints in sequence order).
    """

    __slots__ = ("forces", "times")

    def __init__(self) -> None:
        self.times: list[float] = []  # act_at, increasing [s]
        self.forces: list[Vec3] = []  # [N, N, N m]

    def __len__(self) -> int:
        return len(self.times)

    def clear(self) -> None:
        """Forget every force."""
        self.times.clear()
        self.forces.clear()

    def record(self, act_at: float, tau: Vec3) -> None:
        """The force ``tau`` acts from ``act_at`` [s] on, until the next one."""
        times = self.times
        if times and act_at <= times[-1]:
            i = bisect.bisect_left(times, act_at)
            del times[i:], self.forces[i:]
        times.append(act_at)
        self.forces.append(tau)
        if len(times) > HISTORY_CAPACITY:
            del times[0], self.forces[0]

    def acting(self, t: float) -> Vec3:
        """The force acting at ``t`` [s]."""
        i = bisect.bisect_right(self.times, t) - 1
        return self.forces[i] if i >= 0 else ZERO

    def segments(self, start: float, end: float) -> list[Segment]:
        """The pieces of constant force covering ``[start, end]`` (``end > start``)."""
        times, forces = self.times, self.forces
        i = bisect.bisect_right(times, start) - 1
        tau = forces[i] if i >= 0 else ZERO
        out: list[Segment] = []
        a = start
        i += 1
        n = len(times)
        while i < n and times[i] < end:
            out.append((a, times[i], tau))
            a, tau = times[i], forces[i]
            i += 1
        out.append((a, end, tau))
        return out

    def forget_before(self, t: float) -> None:
        """Drop the forces that stopped acting before ``t`` [s] (keeps the one acting at t)."""
        i = bisect.bisect_right(self.times, t) - 1
        if i > 0:
            del self.times[:i], self.forces[:i]


def substeps(length: float, max_step: float) -> int:
    """RK4 steps for a segment of ``length`` [s] with steps no longer than ``max_step`` [s]."""
    return max(1, math.ceil(length / max_step - STEP_SLACK))


def vessel_rk4(p: VesselParameters) -> Stepper:
    """One RK4 step of the vessel (eqs. 1-2) under a constant total force, on floats.

    Returns ``step(x, f0, f1, f2, h)``. The derivative is
    :func:`service.core.model.vessel_derivative` written out with the coefficients bound once (a
    prediction takes tens of steps per tick; tests check it against the model's function to
    rounding).
    """
    X_u, X_uu, X_uuu = p.X_u, p.X_uu, p.X_uuu
    Y_v, Y_vv, Y_rv, Y_r, Y_vr, Y_rr = p.Y_v, p.Y_vv, p.Y_rv, p.Y_r, p.Y_vr, p.Y_rr
    N_v, N_vv, N_rv, N_r, N_vr, N_rr = p.N_v, p.N_vv, p.N_rv, p.N_r, p.N_vr, p.N_rr
    m11, m22, m23 = p.m11, p.m22, p.m23
    i11, i22, i23, i33 = p.inv11, p.inv22, p.inv23, p.inv33
    cos, sin = math.cos, math.sin

    def deriv(psi: float, u: float, v: float, r: float, f0: float, f1: float, f2: float) -> State:
        c, s = cos(psi), sin(psi)
        au, av, ar = abs(u), abs(v), abs(r)
        c13 = -m22 * v - m23 * r  # C(nu)[0, 2], eq. 5
        mu = m11 * u  # C(nu)[1, 2]
        g0 = f0 - (c13 * r + (-X_u - X_uu * au - X_uuu * u * u) * u)  # f - C nu - D nu, eq. 6
        g1 = f1 - (mu * r + (-Y_v - Y_vv * av - Y_rv * ar) * v + (-Y_r - Y_vr * av - Y_rr * ar) * r)
        g2 = f2 - (
            -c13 * u
            - mu * v
            + (-N_v - N_vv * av - N_rv * ar) * v
            + (-N_r - N_vr * av - N_rr * ar) * r
        )
        return (c * u - s * v, s * u + c * v, r, i11 * g0, i22 * g1 + i23 * g2, i23 * g1 + i33 * g2)

    def step(x: State, f0: float, f1: float, f2: float, h: float) -> State:
        x0, x1, x2, x3, x4, x5 = x
        h2 = 0.5 * h
        a = deriv(x2, x3, x4, x5, f0, f1, f2)
        b = deriv(x2 + h2 * a[2], x3 + h2 * a[3], x4 + h2 * a[4], x5 + h2 * a[5], f0, f1, f2)
        c = deriv(x2 + h2 * b[2], x3 + h2 * b[3], x4 + h2 * b[4], x5 + h2 * b[5], f0, f1, f2)
        d = deriv(x2 + h * c[2], x3 + h * c[3], x4 + h * c[4], x5 + h * c[5], f0, f1, f2)
        h6 = h / 6.0
        return (
            x0 + h6 * (a[0] + 2.0 * (b[0] + c[0]) + d[0]),
            x1 + h6 * (a[1] + 2.0 * (b[1] + c[1]) + d[1]),
            x2 + h6 * (a[2] + 2.0 * (b[2] + c[2]) + d[2]),
            x3 + h6 * (a[3] + 2.0 * (b[3] + c[3]) + d[3]),
            x4 + h6 * (a[4] + 2.0 * (b[4] + c[4]) + d[4]),
            x5 + h6 * (a[5] + 2.0 * (b[5] + c[5]) + d[5]),
        )

    return step


class Predictor:
    """The nominal model integrated over the horizon with the forces already sent.

    Parameters
    ----------
    model : VesselParameters
        The controller's nominal model.
    max_step : float
        Longest RK4 sub-step [s]; the node uses its control period.
    """

    def __init__(self, model: VesselParameters, max_step: float) -> None:
        if not max_step > 0.0:
            raise ValueError(f"max_step must be positive, got {max_step}")
        self.model = model
        self.max_step = max_step
        self.step = vessel_rk4(model)

    def predict(self, x: State, segments: Sequence[Segment], b_hat: Vec3) -> State:
        """The state at the end of ``segments`` from ``x`` at their start (see module notes)."""
        step, max_step = self.step, self.max_step
        b0, b1, b2 = b_hat
        for a, b, tau in segments:
            n = substeps(b - a, max_step)
            h = (b - a) / n
            f0, f1, f2 = tau[0] + b0, tau[1] + b1, tau[2] + b2
            for _ in range(n):
                x = step(x, f0, f1, f2, h)
        return x


class SampledObserver:
    """Eq. 8 integrated exactly between sample times of any spacing, with the force piecewise
    constant (see module notes)."""

    def __init__(self, observer: DisturbanceObserver) -> None:
        self.observer = observer
        lam, vec = np.linalg.eigh(np.array(observer.K0, dtype=float))
        self._lam = tuple(float(v) for v in lam)  # eigenvalues of K0 [1/s]
        self._vec = tuple(tuple(float(v) for v in row) for row in vec)
        self._cache: dict[float, tuple[Mat3, Mat3]] = {}

    def matrices(self, s: float) -> tuple[Mat3, Mat3]:
        """``(Phi(s), Gamma(s))`` for an interval ``s`` [s]."""
        obs = self.observer
        if abs(s - obs.period) <= PERIOD_TOLERANCE:
            return obs.phi, obs.gamma
        key = round(s, PHI_KEY_DIGITS)
        hit = self._cache.get(key)
        if hit is None:
            if len(self._cache) >= PHI_CACHE_SIZE:
                self._cache.clear()
            hit = self._cache[key] = self._expm(key)
        return hit

    def _expm(self, s: float) -> tuple[Mat3, Mat3]:
        """``Phi(s) = V diag(exp(-lambda s)) V^T`` and ``Gamma(s) = Phi(s) - I``."""
        e0, e1, e2 = (math.exp(-lam * s) for lam in self._lam)
        v = self._vec

        def entry(i: int, j: int) -> float:
            return v[i][0] * v[j][0] * e0 + v[i][1] * v[j][1] * e1 + v[i][2] * v[j][2] * e2

        p00, p01, p02, p11, p12, p22 = (entry(0, 0), entry(0, 1), entry(0, 2), entry(1, 1),
                                        entry(1, 2), entry(2, 2))  # fmt: skip
        phi = ((p00, p01, p02), (p01, p11, p12), (p02, p12, p22))
        gamma = ((p00 - 1.0, p01, p02), (p01, p11 - 1.0, p12), (p02, p12, p22 - 1.0))
        return phi, gamma

    def advance(self, beta: Vec3, nu: Vec3, segments: Sequence[Segment]) -> Vec3:
        """``beta`` at the end of ``segments`` from its value at their start, with the velocity
        part of the bracket held at ``nu`` [m/s, m/s, rad/s] (eq. 8)."""
        obs = self.observer
        start, _, tau = segments[0]
        end = segments[-1][1]
        if len(segments) == 1 and abs(end - start - obs.period) <= PERIOD_TOLERANCE:
            return obs.propagate(beta, nu, tau)  # one force over one period: the undelayed form
        phi, gamma = self.matrices(end - start)
        u, v, r = nu
        n0, n1, n2 = coriolis_damping_force(obs.model, u, v, r)
        k0, k1, k2 = matvec(obs.K0M, u, v, r)
        w0, w1, w2 = tau[0] - n0 + k0, tau[1] - n1 + k1, tau[2] - n2 + k2
        p0, p1, p2 = matvec(phi, beta[0], beta[1], beta[2])
        g0, g1, g2 = matvec(gamma, w0, w1, w2)
        b0, b1, b2 = p0 + g0, p1 + g1, p2 + g2
        prev = tau
        for a, _, tau_j in segments[1:]:
            gj = self.matrices(end - a)[1]
            d0, d1, d2 = matvec(gj, tau_j[0] - prev[0], tau_j[1] - prev[1], tau_j[2] - prev[2])
            b0, b1, b2 = b0 + d0, b1 + d1, b2 + d2
            prev = tau_j
        return (b0, b1, b2)


def clip_horizon(horizon: float, max_horizon: float) -> tuple[float, bool]:
    """``horizon`` [s] clipped to ``[0, max_horizon]`` and whether it was clipped."""
    if horizon < 0.0:
        return 0.0, True
    if horizon > max_horizon:
        return max_horizon, True
    return horizon, False


def as_state(x: Any) -> State:
    """Six floats ``(x, y, psi, u, v, r)``."""
    return (float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(x[4]), float(x[5]))
