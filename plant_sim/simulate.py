"""Run a scenario in one process and record its timeseries."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from plant_sim.closed_loop import Measurement, run_closed_loop
from plant_sim.scenario import Scenario
from protocol.types import StateLike
from service.core.controller import StepOutput
from service.core.reference import ReferencePoint
from service.record.timeseries import COLUMNS, Timeseries, row


class TimeseriesRecorder:
    """A :data:`~plant_sim.closed_loop.Recorder` that fills the rows of :data:`COLUMNS`."""

    def __init__(self, ticks: int) -> None:
        self.data = np.empty((ticks, len(COLUMNS)))
        self.count = 0

    def __call__(
        self,
        k: int,
        t: float,
        x: StateLike,
        ref: ReferencePoint,
        out: StepOutput,
        b: tuple[Any, Any, Any],
    ) -> None:
        self.data[k] = row(t=t, state=x, reference=ref.pos, tau=out.tau, b=b, b_hat=out.b_hat)
        self.count = k + 1

    def timeseries(self) -> Timeseries:
        """The rows recorded so far."""
        return Timeseries(self.data[: self.count].copy())


def tick_count(duration: float, period: float) -> int:
    """Ticks at ``t = 0, T, ..., duration`` (both ends included)."""
    return round(duration / period) + 1


def simulate(
    scenario: Scenario,
    *,
    measure: Measurement | None = None,
    progress: Callable[[int], None] | None = None,
) -> Timeseries:
    """Run the scenario's closed loop in process and return one row per control tick."""
    g = scenario.guidance
    ticks = tick_count(scenario.duration, g.period)
    recorder = TimeseriesRecorder(ticks)
    run_closed_loop(
        g.controller(),
        g.reference,
        scenario.truth,
        scenario.disturbance(),
        (*scenario.eta0, *scenario.nu0),
        scenario.b_hat0,
        ticks,
        recorder,
        substeps=scenario.substeps,
        measure=measure,
        progress=progress,
    )
    return recorder.timeseries()
