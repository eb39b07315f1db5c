"""The state estimator: ``eta_hat`` and ``nu_hat`` at the control rate from sampled, noisy,
late measurements.

An extended Kalman filter on the nominal model (eqs. 1-2). Between ticks it predicts with the
force the vessel applies and the disturbance observer's ``b_hat`` as known inputs, so that its
velocity estimate does not lag as a model-free filter's does: the paper's C2 = 120 makes a yaw
velocity loop of about 43 rad/s, which a lagging velocity destabilises. Each measurement goes
in at the time it was taken: the filter keeps its last ticks (state, covariance, the force over
the tick), puts a late measurement in at its time and predicts forward again with the forces
that acted. An innovation beyond the gate (a chi-square quantile) is rejected and counted.

Why a Kalman filter rather than the nonlinear passive observer of ship positioning (Fossen and
Strand, 1999): that observer's fixed gains are tuned for one sensor set at one rate; the
filter's covariance weighs streams of different rates and noise as they come, grows through a
gap (so that the first measurement after it is trusted more), and gives the innovation's
covariance the outlier gate needs. Its prediction is the same nominal model the law uses.

The filter's state is ``(x, y, psi, u, v, r)``; process noise is white acceleration on
``(u, v, r)`` (`EstimatorSettings.accel_noise`), the knob that trades tracking against force
chatter.

With ``output_tau`` the law does not get the filter's estimate but `output`: the filter's
less the corrections the measurements made that are still held back. Of what is held back and
each tick's new corrections, ``exp(-dt / output_tau)`` stays held, so a correction reaches
the law over about ``output_tau`` instead of in the tick it is made (ArduPilot's EKF3 spreads
its corrections over its output predictor in the same spirit). Sparse fixes (10 Hz GNSS) each
move the velocity estimate, which the paper's C2 = 120 turns into a force step; spread, they
are a ramp. The filter itself is unchanged by it; a restart passes on at once.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from protocol.types import State, Vec3
from service.core.model import VesselParameters, damping_coefficients, vessel_derivative

__all__ = ["EstimatorSettings", "Observation", "StateEstimator"]

_PSI = 2  # index of the heading in the state
_SIGMA_FLOOR = 1e-6  # [m, rad, m/s, rad/s] an exact measurement is taken as this good


class Observation(NamedTuple):
    """One measurement of some of the state's components."""

    taken_at: float  # [s, node clock] when it was taken
    components: tuple[int, ...]  # which of (x, y, psi, u, v, r)
    values: tuple[float, ...]  # their measured values [m, rad, m/s, rad/s]
    sigma: tuple[float, ...]  # the standard deviation of each one's noise


@dataclass(frozen=True)
class EstimatorSettings:
    """How much the filter trusts its model, and what it keeps."""

    accel_noise: Vec3 = (0.05, 0.05, 0.05)  # [m/s^2, m/s^2, rad/s^2] white, per root second
    initial_sigma: State = (0.01, 0.01, 0.01, 0.05, 0.05, 0.05)  # [m, m, rad, m/s, m/s, rad/s]
    gate: float = 0.999  # chi-square probability beyond which an innovation is an outlier
    history: int = 32  # ticks kept to put late measurements in at their time
    rejections_before_reset: int = 10  # outliers of one kind in a row: the estimate is off
    # None: the disturbance observer's b_hat is a known input. Otherwise the filter carries its
    # own disturbance, a random walk of this density [N, N, N m per root second], and predicts
    # with it instead (module notes).
    disturbance_noise: Vec3 | None = None
    initial_disturbance_sigma: Vec3 = (2.0, 2.0, 2.0)  # [N, N, N m]
    gap_limit: float = 1.0  # [s] without a reading accepted: the service's failsafe
    # [m, m, rad, m/s, m/s, rad/s] the noise of a reading that does not say it (an autopilot's
    # filtered state: the estimator then smooths it); None: such a reading is exact
    reading_sigma: State | None = None
    # [s] None: the law gets the filter's estimate. Otherwise each correction the measurements
    # make reaches the law's estimate (`StateEstimator.output`) spread over this time constant,
    # not in one tick (module notes).
    output_tau: float | None = None


class _Node(NamedTuple):
    """A kept tick: the estimate at its start before any measurement of its interval, the
    force over it, and the measurements taken within it, in order."""

    t: float  # [s] the tick
    end: float  # [s] the next tick (the interval's end)
    x: np.ndarray  # the estimate at t before the interval's measurements, (6,)
    P: np.ndarray  # its covariance, (6, 6)
    force: Vec3  # [N, N, N m] the known force over [t, end): tau, plus b_hat (module notes)
    observations: tuple[Observation, ...]  # taken in [t, end)


def _inverse(S: np.ndarray) -> np.ndarray:
    """The inverse of an innovation covariance: by hand up to 3 x 3 (NumPy's call costs more
    than the arithmetic), else `numpy.linalg.inv`."""
    n = S.shape[0]
    if n == 1:
        return 1.0 / S
    if n == 2:
        (a, b), (c, d) = S.tolist()
        det = a * d - b * c
        return np.array([[d / det, -b / det], [-c / det, a / det]])
    if n == 3:
        (a, b, c), (d, e, f), (g, h, i) = S.tolist()
        A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
        det = a * A + b * B + c * C
        return np.array([
            [A, c * h - b * i, b * f - c * e],
            [B, a * i - c * g, c * d - a * f],
            [C, b * g - a * h, a * e - b * d],
        ]) / det  # fmt: skip
    return np.linalg.inv(S)


def _taken_at(obs: Observation) -> float:
    return obs.taken_at


def hydrodynamic_rows(p: VesselParameters, u: float, v: float, r: float) -> tuple[Vec3, ...]:
    """d n / d(u, v, r) of the hydrodynamic force n(nu) = C(nu) nu + D(nu) nu (eqs. 5, 6;
    `coriolis_damping_force`), row by row; |.| differentiates to its sign."""
    su, sv, sr = math.copysign(1.0, u), math.copysign(1.0, v), math.copysign(1.0, r)
    d11, d22, d23, d32, d33 = damping_coefficients(p, u, v, r)
    m11, m22, m23 = p.m11, p.m22, p.m23
    return (
        (d11 - u * (p.X_uu * su + 2.0 * p.X_uuu * u), -m22 * r, -m22 * v - 2.0 * m23 * r),
        (m11 * r, d22 - (p.Y_vv * v + p.Y_vr * r) * sv,
         m11 * u + d23 - (p.Y_rv * v + p.Y_rr * r) * sr),
        ((m22 - m11) * v + m23 * r, (m22 - m11) * u + d32 - (p.N_vv * v + p.N_vr * r) * sv,
         m23 * u + d33 - (p.N_rv * v + p.N_rr * r) * sr),
    )  # fmt: skip


class StateEstimator:
    """The filter (module notes).

    Parameters
    ----------
    model : VesselParameters
        The nominal model.
    period : float
        The control period [s].
    x0 : State
        The initial estimate, at ``t0`` [s].
    settings : EstimatorSettings, optional
    """

    def __init__(
        self,
        model: VesselParameters,
        period: float,
        x0: State,
        t0: float = 0.0,
        settings: EstimatorSettings | None = None,
    ) -> None:
        self.model, self.period = model, period
        self.settings = settings = settings if settings is not None else EstimatorSettings()
        self.t0, self.t = t0, t0
        own = settings.disturbance_noise
        self._own_disturbance = own is not None
        self._x = np.array([*x0, *((0.0,) * 3 * self._own_disturbance)], dtype=float)
        self._P0 = np.diag(np.square(
            (*settings.initial_sigma, *(settings.initial_disturbance_sigma if own else ()))
        ))  # fmt: skip
        self._P = self._P0
        self._prior = (self._x, self._P)  # the estimate at t before this tick's measurements
        # The prediction to t, not yet made: (x, P, force, dt) from the previous tick. Made
        # when the estimate is asked for, or at once by a replay (a late measurement), which
        # would otherwise make it again.
        self._unsettled: tuple[np.ndarray, np.ndarray, Vec3, float] | None = None
        self._now: list[Observation] = []  # this tick's measurements, in
        q = np.square(settings.accel_noise)
        qb = np.square(own) if own is not None else ()
        self._q = np.diag([0.0, 0.0, 0.0, *q, *qb])  # [per s] continuous process noise density
        self._history: deque[_Node] = deque(maxlen=settings.history)
        m = model
        self._m_inv = np.array(
            [[m.inv11, 0.0, 0.0], [0.0, m.inv22, m.inv23], [0.0, m.inv23, m.inv33]]
        )
        self._models: dict[tuple[tuple[int, ...], tuple[float, ...]], Any] = {}
        # The chi-square quantile at `gate` for n degrees of freedom (chdtri: its inverse
        # survival). Imported here: scipy.special costs a process 0.3 s, scipy.stats 0.8-1.4 s,
        # and only a run with sensors needs it.
        from scipy.special import chdtri

        self._gates = {n: float(chdtri(n, 1.0 - settings.gate)) for n in range(1, 7)}
        self.accepted = 0  # measurements used
        self.rejected = 0  # beyond the gate
        self.too_old = 0  # taken before the history kept
        self.restarts = 0  # times the estimate started again from a measurement (see _update)
        self._rejected_in_a_row: dict[tuple[int, ...], int] = {}  # per kind of measurement
        self.last_accepted = -math.inf  # [s] when the newest used measurement was taken
        # The filter's estimate minus the law's (`output`): the corrections not yet passed on,
        # as of the tick at `_passed_at` [s].
        self._held_back = np.zeros(6)
        self._passed_at = t0

    @property
    def x(self) -> np.ndarray:
        """The estimate at ``t``: (x, y, psi, u, v, r), then b if the filter carries it."""
        self._settle()
        return self._x

    @property
    def P(self) -> np.ndarray:
        """Its covariance."""
        self._settle()
        return self._P

    @property
    def state(self) -> State:
        """The estimate at ``t``."""
        x = self.x
        return (x[0], x[1], x[2], x[3], x[4], x[5])

    @property
    def output(self) -> State:
        """The estimate the law uses: ``state`` less the corrections still held back (all of
        them passed on at once without ``output_tau``)."""
        x = self.x[:6] - self._held_back
        return (x[0], x[1], x[2], x[3], x[4], x[5])

    @property
    def disturbance(self) -> Vec3 | None:
        """The filter's own disturbance estimate [N, N, N m], if it carries one."""
        x = self.x
        return (x[6], x[7], x[8]) if self._own_disturbance else None

    def _settle(self) -> None:
        """Make the prediction to ``t`` if it is still to be made."""
        if self._unsettled is not None:
            x, P, force, dt = self._unsettled
            self._unsettled = None
            self._x, self._P = self._predict(x, P, force, dt)
            self._prior = (self._x, self._P)

    # The tick -------------------------------------------------------------------------------

    def fuse(self, observations: list[Observation]) -> None:
        """Put in what arrived since the last tick, each at the time it was taken: a late one
        from the kept tick it was taken in, predicting forward again after with the forces
        that acted and the measurements already in. Called each tick (with none, too): with
        ``output_tau`` it passes the corrections on to `output`."""
        tau = self.settings.output_tau
        if tau is None:
            self._fuse(observations)
            return
        before, restarts = self.x[:6].copy(), self.restarts
        self._fuse(observations)
        if self.restarts != restarts:
            self._held_back[:] = 0.0  # passed on at once (a restart: the estimate was off)
        else:  # of what is held back and this tick's corrections, 1 - exp(-dt / tau) passes
            kept = math.exp(-(self.t - self._passed_at) / tau)
            self._held_back = kept * (self._held_back + (self._x[:6] - before))
        self._passed_at = self.t

    def _fuse(self, observations: list[Observation]) -> None:
        if not observations:
            return
        pending = sorted(observations, key=_taken_at)
        late = [o for o in pending if o.taken_at < self.t]
        if late:
            kept = list(self._history)
            if not kept or late[0].taken_at < kept[0].t:  # before the history kept
                old = [o for o in late if not kept or o.taken_at < kept[0].t]
                self.too_old += len(old)
                late = late[len(old) :]
            if late:
                start = len(kept) - 1  # the kept tick it was taken in: mostly the last
                while kept[start].t > late[0].taken_at:
                    start -= 1
                self._replay(kept, start, late)
        self._settle()
        for obs in (o for o in pending if o.taken_at >= self.t):  # this tick's
            self._x, self._P = self._update(self._x, self._P, obs, first=True)
            self._now.append(obs)

    def advance(self, tau: Vec3, b_hat: Vec3, until: float | None = None) -> None:
        """The tick's applied force ``tau`` and the observer's ``b_hat`` act until the next
        tick, at ``until`` [s] (default a period on): keep this tick, and predict to the next."""
        if self._own_disturbance:
            force = tau
        else:
            force = (tau[0] + b_hat[0], tau[1] + b_hat[1], tau[2] + b_hat[2])
        end = self.t + self.period if until is None else until
        if not end > self.t:
            raise ValueError(f"until: the next tick must come after {self.t!r} s, got {end!r}")
        self._settle()
        prior_x, prior_P = self._prior
        self._history.append(_Node(self.t, end, prior_x, prior_P, force, tuple(self._now)))
        self._unsettled = (self._x, self._P, force, end - self.t)
        self.t = end
        self._now = []

    def coast_to(self, t: float) -> None:
        """The tick comes at ``t`` [s], later than the one predicted (a late tick in real time):
        the last interval, its force held, runs on to ``t``."""
        if t <= self.t or not self._history:
            return
        last = self._history[-1]
        observations = tuple(sorted((*last.observations, *self._now), key=_taken_at))
        self._history[-1] = last._replace(end=t, observations=observations)
        self._now, self.t = [], t
        kept = list(self._history)
        self._replay(kept, len(kept) - 1, [])

    # Inside ---------------------------------------------------------------------------------

    def _replay(self, kept: list[_Node], start: int, late: list[Observation]) -> None:
        """Run again from kept tick ``start`` to now with the ``late`` measurements among
        those already in; then this tick's."""
        self._unsettled = None  # the replay makes the last interval's prediction
        x, P = kept[start].x, kept[start].P
        queue = deque(late)
        for i in range(start, len(kept)):
            node, end = kept[i], kept[i].end
            here = []
            while queue and queue[0].taken_at < end:
                here.append(queue.popleft())
            observations = tuple(sorted((*node.observations, *here), key=_taken_at))
            self._history[i - len(kept)] = node._replace(x=x, P=P, observations=observations)
            t = node.t
            for obs in observations:
                x, P = self._predict(x, P, node.force, obs.taken_at - t)
                x, P = self._update(x, P, obs, first=any(obs is h for h in here))
                t = obs.taken_at
            x, P = self._predict(x, P, node.force, end - t)
        self._prior = (x, P)
        for obs in self._now:
            x, P = self._update(x, P, obs)
        self._x, self._P = x, P

    def _predict(
        self, x: np.ndarray, P: np.ndarray, force: Vec3, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean by the midpoint rule on the nominal model, covariance by its Jacobian."""
        if dt <= 0.0:
            return x, P
        model, xs = self.model, x.tolist()
        if self._own_disturbance:
            b, xs = xs[6:], xs[:6]
            force = (force[0] + b[0], force[1] + b[1], force[2] + b[2])
        k1 = vessel_derivative(model, tuple(xs), force)
        mid = tuple(xi + 0.5 * dt * ki for xi, ki in zip(xs, k1, strict=True))
        k2 = vessel_derivative(model, mid, force)
        x_next = np.array([xi + dt * ki for xi, ki in zip(xs, k2, strict=True)])
        F = self._jacobian(xs, dt)
        if self._own_disturbance:  # the random walk holds b; nu_dot = M^-1 (... + b)
            x_next = np.concatenate((x_next, x[6:]))
            F = np.block([[F, np.zeros((6, 3))], [np.zeros((3, 6)), np.eye(3)]])
            F[3:6, 6:9] = dt * self._m_inv
        return x_next, F @ P @ F.T + self._q * dt

    def _jacobian(self, x: list[float], dt: float) -> np.ndarray:
        """I + dt d(x_dot)/dx of eqs. 1-2 at ``x`` (the force held): eq. 1's rotation and
        eq. 2's d(nu_dot)/d(nu) = -M^-1 dn/dnu, with n(nu) = C(nu) nu + D(nu) nu (eqs. 5, 6)
        differentiated by hand (`hydrodynamic_jacobian`). In floats, one array at the end:
        NumPy's calls cost more than the arithmetic at this size."""
        _, _, psi, u, v, r = x
        c, s = math.cos(psi), math.sin(psi)
        m = self.model
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = hydrodynamic_rows(m, u, v, r)
        a, b, e, f = dt * m.inv11, dt * m.inv22, dt * m.inv23, dt * m.inv33  # dt M^-1
        return np.array([
            1.0, 0.0, dt * (-s * u - c * v), dt * c, -dt * s, 0.0,
            0.0, 1.0, dt * (c * u - s * v), dt * s, dt * c, 0.0,
            0.0, 0.0, 1.0, 0.0, 0.0, dt,
            0.0, 0.0, 0.0, 1.0 - a * j00, -a * j01, -a * j02,
            0.0, 0.0, 0.0, -b * j10 - e * j20, 1.0 - b * j11 - e * j21, -b * j12 - e * j22,
            0.0, 0.0, 0.0, -e * j10 - f * j20, -e * j11 - f * j21, 1.0 - e * j12 - f * j22,
        ]).reshape(6, 6)  # fmt: skip

    def _update(
        self, x: np.ndarray, P: np.ndarray, obs: Observation, first: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """The Kalman update with one observation, unless its innovation is beyond the gate.
        ``first``: it has just arrived (counted; a replay puts it in again uncounted)."""
        idx, block, R, heading = self._measurement_model(obs)
        y = np.array(obs.values) - x[idx]
        if heading is not None:  # a heading's innovation is an angle
            y[heading] = math.remainder(y[heading], 2.0 * math.pi)
        S_inv = _inverse(P[block] + R)
        if float(y @ S_inv @ y) > self._gates[R.shape[0]]:
            if not first:
                return x, P
            streak = self._rejected_in_a_row.get(obs.components, 0) + 1
            self._rejected_in_a_row[obs.components] = streak
            if streak < self.settings.rejections_before_reset:
                self.rejected += 1
                return x, P
            # So many in a row: the estimate is off, not the sensors. Start again from this
            # measurement, with the initial uncertainty.
            self.restarts += 1
            self._rejected_in_a_row[obs.components] = 0
            x = x.copy()
            x[idx] += y
            return x, self._P0
        if first:
            self._rejected_in_a_row[obs.components] = 0
            self.accepted += 1
            self.last_accepted = max(self.last_accepted, obs.taken_at)
        PHt = P[:, idx]
        K = PHt @ S_inv
        P_next = P - K @ PHt.T
        return x + K @ y, 0.5 * (P_next + P_next.T)  # kept symmetric against rounding

    def _measurement_model(self, obs: Observation) -> tuple[Any, Any, np.ndarray, int | None]:
        """How ``obs``'s kind reads the state (kept): its components (a slice when they are
        contiguous, as every stream's are: a view, not a copy), their block of P, the noise
        covariance and the heading's position."""
        key = (obs.components, obs.sigma)
        model = self._models.get(key)
        if model is None:
            c = list(obs.components)
            contiguous = c == list(range(c[0], c[0] + len(c)))
            idx: Any = slice(c[0], c[0] + len(c)) if contiguous else c
            block = (idx, idx) if contiguous else np.ix_(c, c)
            R = np.diag(np.square(np.maximum(obs.sigma, _SIGMA_FLOOR)))
            heading = c.index(_PSI) if _PSI in c else None
            model = self._models[key] = (idx, block, R, heading)
        return model
