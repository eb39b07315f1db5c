"""Run a scenario in one process and record its timeseries."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from plant_sim.closed_loop import Estimation, Measurement, TickRecord, run_scenario, tick_count
from plant_sim.scenario import Scenario
from plant_sim.sensors import PROFILES, SensorConfig, SensorSuite
from service.core.estimator import StateEstimator
from service.record.timeseries import COLUMNS, ESTIMATION_COLUMNS, Timeseries, row

IDEAL = SensorConfig("ideal", PROFILES["ideal"])  # the exact state at every physics step


class TimeseriesRecorder:
    """A :data:`~plant_sim.closed_loop.Recorder` that fills the rows of :data:`COLUMNS`."""

    def __init__(self, ticks: int, estimating: bool = False) -> None:
        self.columns = COLUMNS + (ESTIMATION_COLUMNS if estimating else ())
        self.data = np.empty((ticks, len(self.columns)))
        self.count = 0

    def __call__(self, tick: TickRecord) -> None:
        line = row(
            t=tick.t, state=tick.x, reference=tick.ref.pos, tau=tick.out.tau, b=tick.b,
            b_hat=tick.out.b_hat,
        )  # fmt: skip
        if tick.estimate is not None and tick.measured is not None:
            line = (*line, *tick.measured, *tick.estimate)
        self.data[tick.k] = line
        self.count = tick.k + 1

    def timeseries(self) -> Timeseries:
        """The rows recorded so far."""
        return Timeseries(self.data[: self.count].copy(), self.columns)


def simulate(
    scenario: Scenario,
    *,
    measure: Measurement | None = None,
    progress: Callable[[int], None] | None = None,
) -> Timeseries:
    """Run the scenario's closed loop in process and return one row per control tick. With a
    ``guidance.estimator``, the law sees the vessel through its sensors (the exact state at
    every step without a ``sensors:`` section) and the estimator."""
    estimation = estimation_of(scenario)
    ticks = tick_count(scenario.duration, scenario.guidance.period)
    recorder = TimeseriesRecorder(ticks, estimating=estimation is not None)
    run_scenario(scenario, recorder, measure=measure, estimation=estimation, progress=progress)
    return recorder.timeseries()


def estimation_of(scenario: Scenario, seed: int | None = None) -> Estimation | None:
    """The scenario's sensors (seeded with ``seed``, default ``sensors.seed``) and its
    guidance's estimator, fresh; None without an estimator."""
    g = scenario.guidance
    if g.estimator is None:
        return None
    sensors = scenario.sensors if scenario.sensors is not None else IDEAL
    suite = sensors.suite() if seed is None else SensorSuite(sensors.streams, seed)
    x0 = (*scenario.eta0, *scenario.nu0)
    return Estimation(suite, StateEstimator(g.nominal, g.period, x0, settings=g.estimator))
