"""The guidance session's state estimator: sensor readings in, the state a tick uses out.

With ``guidance.estimator`` the vehicle's ODOMETRY are sensor readings (`SensorReading`):
some of the state, each with its noise, stamped with the time it was taken. A reading goes in
at that time on the node clock (TIMESYNC's offset in real time; in lockstep the node clock is
the vehicle's), late ones included: :class:`~service.core.estimator.StateEstimator` puts them
in where they belong. At each tick the estimate at the tick's time is the state the law, the
observer and the prediction start from; after it, the force sent and ``b_hat`` carry the
estimate to the next tick.

The estimate starts from the first readings of x, y and psi (velocities from a reading of them
if one came, else zero) with the settings' initial uncertainty. It coasts through gaps; a gap
longer than the settings' ``gap_limit`` is the session's failsafe (`Trigger.UNMEASURED`).
Readings rejected by the innovation gate are counted and reported once per kind.
"""

from __future__ import annotations

import math

from protocol.types import STATE_FIELDS, SensorReading, State, Vec3
from service.config.guidance import GuidanceConfig
from service.core.estimator import EstimatorSettings, Observation, StateEstimator
from service.reporting import Reports

__all__ = ["OUTLIER", "Estimation"]

OUTLIER = "sensor reading beyond the estimator's gate, rejected"  # the report's kind
_POSE = (0, 1, 2)  # x, y, psi: what the estimate needs to start


class Estimation:
    """The session's estimator (module notes).

    Parameters
    ----------
    config : GuidanceConfig
        The nominal model and the control period.
    settings : EstimatorSettings
    reports : Reports
        Where an outlier is said, once per kind of reading.
    """

    def __init__(self, config: GuidanceConfig, settings: EstimatorSettings, reports: Reports):
        self.config, self.settings, self.reports = config, settings, reports
        self.filter: StateEstimator | None = None
        self._pending: list[Observation] = []
        self._seen: dict[int, float] = {}  # newest value of each component, before the start
        self._rejected = 0  # the filter's outliers already reported

    @property
    def ready(self) -> bool:
        """Whether the estimate can start (or has): x, y and psi have been measured."""
        return self.filter is not None or all(i in self._seen for i in _POSE)

    def observe(self, reading: SensorReading, taken_at: float) -> None:
        """A reading taken at ``taken_at`` [s, node clock]; a sigma it does not say is the
        settings' ``reading_sigma``, or exact (the filter's floor) without one."""
        measured = reading.measured
        if not measured:
            return
        values = tuple(reading.values[i] for i in measured)
        unsaid = self.settings.reading_sigma or (0.0,) * len(STATE_FIELDS)
        sigma = tuple(unsaid[i] if math.isnan(reading.sigma[i]) else reading.sigma[i]
                      for i in measured)  # fmt: skip
        if self.filter is None:
            self._seen.update(zip(measured, values, strict=True))
        self._pending.append(Observation(taken_at, measured, values, sigma))

    def estimate(self, now: float) -> State | None:
        """The readings so far fused, the estimate at the tick at ``now`` [s, node clock];
        None until it can start."""
        if self.filter is None:
            if not self.ready:
                return None
            seen = self._seen
            x0 = tuple(seen.get(i, 0.0) for i in range(len(STATE_FIELDS)))
            self.filter = StateEstimator(
                self.config.nominal, self.config.period,
                (x0[0], x0[1], x0[2], x0[3], x0[4], x0[5]), t0=now, settings=self.settings,
            )  # fmt: skip
            self._pending = [o for o in self._pending if o.taken_at >= now]
        f = self.filter
        f.coast_to(now)
        f.fuse(self._pending)
        self._pending = []
        for n in range(self._rejected + 1, f.rejected + 1):  # each counted, the first said
            self.reports.add(OUTLIER, f"{n} so far, {f.restarts} restarts of the estimate")
        self._rejected = f.rejected
        return f.output

    @property
    def newest_reading(self) -> float | None:
        """When the newest reading accepted was taken [s, node clock]; None before one."""
        f = self.filter
        return f.last_accepted if f is not None and math.isfinite(f.last_accepted) else None

    def acted(self, tau: Vec3, b_hat: Vec3, until: float) -> None:
        """The tick's force sent and ``b_hat`` act until the next tick, at ``until`` [s]."""
        f = self.filter
        if f is not None:
            f.advance(tau, b_hat, max(until, f.t + 1e-6))

    def unmeasured(self, now: float) -> bool:
        """Whether no reading has been accepted for longer than the gap limit by ``now``."""
        f = self.filter
        if f is None:
            return False
        last = max(f.last_accepted, f.t0)
        return now - last > self.settings.gap_limit

    def forget(self) -> None:
        """A new vehicle process (its clock went back): start again from its readings."""
        self.filter, self._pending, self._seen, self._rejected = None, [], {}, 0
