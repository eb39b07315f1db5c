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
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from scipy.stats import chi2

from protocol.types import State, Vec3
from service.core.model import VesselParameters, coriolis_damping_force, vessel_derivative

__all__ = ["EstimatorSettings", "Observation", "StateEstimator"]

_PSI = 2  # index of the heading in the state
_SIGMA_FLOOR = 1e-6  # [m, rad, m/s, rad/s] an exact measurement is taken as this good
_JACOBIAN_STEP = 1e-6  # [m/s, rad/s] finite-difference step of the hydrodynamic force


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


class _Node(NamedTuple):
    """A kept tick: the estimate at its start before any measurement of its interval, the
    force over it, and the measurements taken within it, in order."""

    t: float  # [s] the tick
    end: float  # [s] the next tick (the interval's end)
    x: np.ndarray  # the estimate at t before the interval's measurements, (6,)
    P: np.ndarray  # its covariance, (6, 6)
    force: Vec3  # [N, N, N m] the known force over [t, end): tau, plus b_hat (module notes)
    observations: tuple[Observation, ...]  # taken in [t, end)


def _taken_at(obs: Observation) -> float:
    return obs.taken_at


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
        self.x = np.array([*x0, *((0.0,) * 3 * self._own_disturbance)], dtype=float)
        self._P0 = np.diag(np.square(
            (*settings.initial_sigma, *(settings.initial_disturbance_sigma if own else ()))
        ))  # fmt: skip
        self.P = self._P0
        self._prior = (self.x, self.P)  # the estimate at t before this tick's measurements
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
        self._gates = {n: float(chi2.ppf(settings.gate, n)) for n in range(1, 7)}
        self.accepted = 0  # measurements used
        self.rejected = 0  # beyond the gate
        self.too_old = 0  # taken before the history kept
        self.restarts = 0  # times the estimate started again from a measurement (see _update)
        self._rejected_in_a_row: dict[tuple[int, ...], int] = {}  # per kind of measurement
        self.last_accepted = -math.inf  # [s] when the newest used measurement was taken

    @property
    def state(self) -> State:
        """The estimate at ``t``."""
        x = self.x
        return (x[0], x[1], x[2], x[3], x[4], x[5])

    @property
    def disturbance(self) -> Vec3 | None:
        """The filter's own disturbance estimate [N, N, N m], if it carries one."""
        x = self.x
        return (x[6], x[7], x[8]) if self._own_disturbance else None

    # The tick -------------------------------------------------------------------------------

    def fuse(self, observations: list[Observation]) -> None:
        """Put in what arrived since the last tick, each at the time it was taken: a late one
        from the kept tick it was taken in, predicting forward again after with the forces
        that acted and the measurements already in."""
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
                start = max(i for i, node in enumerate(kept) if node.t <= late[0].taken_at)
                self._replay(kept, start, late)
        for obs in (o for o in pending if o.taken_at >= self.t):  # this tick's
            self.x, self.P = self._update(self.x, self.P, obs, first=True)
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
        prior_x, prior_P = self._prior
        self._history.append(_Node(self.t, end, prior_x, prior_P, force, tuple(self._now)))
        self.x, self.P = self._predict(self.x, self.P, force, end - self.t)
        self.t = end
        self._prior, self._now = (self.x, self.P), []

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
        self.x, self.P = x, P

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
        """I + dt d(x_dot)/dx of eqs. 1-2 at ``x`` (the force held)."""
        _, _, psi, u, v, r = x
        c, s = math.cos(psi), math.sin(psi)
        m, h = self.model, _JACOBIAN_STEP
        n0 = coriolis_damping_force(m, u, v, r)
        cols = [
            coriolis_damping_force(m, *nu) for nu in ((u + h, v, r), (u, v + h, r), (u, v, r + h))
        ]
        dn = np.array([[(col[i] - n0[i]) / h for col in cols] for i in range(3)])
        dnu = self._m_inv @ dn  # d(nu_dot)/d(nu) = -M^-1 dn/dnu
        return np.array([
            [1.0, 0.0, dt * (-s * u - c * v), dt * c, -dt * s, 0.0],
            [0.0, 1.0, dt * (c * u - s * v), dt * s, dt * c, 0.0],
            [0.0, 0.0, 1.0, 0.0, 0.0, dt],
            [0.0, 0.0, 0.0, 1.0 - dt * dnu[0, 0], -dt * dnu[0, 1], -dt * dnu[0, 2]],
            [0.0, 0.0, 0.0, -dt * dnu[1, 0], 1.0 - dt * dnu[1, 1], -dt * dnu[1, 2]],
            [0.0, 0.0, 0.0, -dt * dnu[2, 0], -dt * dnu[2, 1], 1.0 - dt * dnu[2, 2]],
        ])  # fmt: skip

    def _update(
        self, x: np.ndarray, P: np.ndarray, obs: Observation, first: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """The Kalman update with one observation, unless its innovation is beyond the gate.
        ``first``: it has just arrived (counted; a replay puts it in again uncounted)."""
        idx, R, heading = self._measurement_model(obs)
        y = np.array(obs.values) - x[idx]
        if heading is not None:  # a heading's innovation is an angle
            y[heading] = math.remainder(y[heading], 2.0 * math.pi)
        S_inv = np.linalg.inv(P[np.ix_(idx, idx)] + R)
        if float(y @ S_inv @ y) > self._gates[len(idx)]:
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

    def _measurement_model(self, obs: Observation) -> tuple[list[int], np.ndarray, int | None]:
        """The components, noise covariance and heading position of ``obs``'s kind (kept)."""
        key = (obs.components, obs.sigma)
        model = self._models.get(key)
        if model is None:
            idx = list(obs.components)
            R = np.diag(np.square(np.maximum(obs.sigma, _SIGMA_FLOOR)))
            model = self._models[key] = (idx, R, idx.index(_PSI) if _PSI in idx else None)
        return model
