"""Run a scenario in one process and record its timeseries."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from plant_sim.closed_loop import Measurement, TickRecord, run_scenario, tick_count
from plant_sim.scenario import Scenario
from service.record.timeseries import COLUMNS, Timeseries, row


class TimeseriesRecorder:
    """A :data:`~plant_sim.closed_loop.Recorder` that fills the rows of :data:`COLUMNS`."""

    def __init__(self, ticks: int) -> None:
        self.data = np.empty((ticks, len(COLUMNS)))
        self.count = 0

    def __call__(self, tick: TickRecord) -> None:
        self.data[tick.k] = row(
            t=tick.t, state=tick.x, reference=tick.ref.pos, tau=tick.out.tau, b=tick.b,
            b_hat=tick.out.b_hat,
        )  # fmt: skip
        self.count = tick.k + 1

    def timeseries(self) -> Timeseries:
        """The rows recorded so far."""
        return Timeseries(self.data[: self.count].copy())


def simulate(
    scenario: Scenario,
    *,
    measure: Measurement | None = None,
    progress: Callable[[int], None] | None = None,
) -> Timeseries:
    """Run the scenario's closed loop in process and return one row per control tick."""
    recorder = TimeseriesRecorder(tick_count(scenario.duration, scenario.guidance.period))
    run_scenario(scenario, recorder, measure=measure, progress=progress)
    return recorder.timeseries()
