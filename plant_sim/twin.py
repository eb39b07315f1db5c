"""The ideal twin of a SITL record: the same start, no link.

A real-time SITL run starts tracking whenever its processes are ready, so its initial error,
and with the slow position loop (``C1``) most of a short run's tracking error, varies from run
to run. :func:`ideal_twin` removes that variation: from the record's first tick under guidance
it runs the in-process sampled loop (:func:`plant_sim.closed_loop.run_closed_loop`: the state
measured at the tick, the force applied at once and held for a period) from the recorded state,
with the reference and the disturbance on the record's clocks. The distance between the record
and its twin is what the link (latency, loss, delay, outages) did to the trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.closed_loop import TickRecord, run_closed_loop
from plant_sim.scenario import Scenario
from service.core.reference import ReferencePoint
from service.record.timeseries import Timeseries

BISECTIONS = 80  # [-] steps of the reference-time search (far below 1 us on any bracket)
SEARCH_MARGIN = 10.0  # [s] searched before 0 and after twice the duration


@dataclass(frozen=True)
class TwinComparison:
    """A record beside its ideal twin, from the first tick under guidance.

    Attributes
    ----------
    start : float
        Vehicle time of the first row with a guidance reference [s].
    reference_start : float
        The reference's own time at that row [s] (0 if the service started with the row).
    t : ndarray
        The record's (vehicle) times from ``start`` on [s].
    record_error, twin_error : ndarray
        Position error of the record and of the twin against the record's reference [m].
    deviation : ndarray
        Distance between the record's and the twin's positions [m].
    """

    start: float
    reference_start: float
    t: np.ndarray
    record_error: np.ndarray
    twin_error: np.ndarray
    deviation: np.ndarray

    def window(self, lo: float, hi: float = math.inf) -> np.ndarray:
        """Boolean mask of the rows with ``lo <= t <= hi`` [s, vehicle time]."""
        return (self.t >= lo) & (self.t <= hi)


def reference_time(scenario: Scenario, heading: float) -> float:
    """The reference's time at which its heading is ``heading`` [rad] (by bisection).

    Raises
    ------
    ValueError
        If the reference's heading does not increase over the searched interval (the twin
        needs a reference whose heading tells its time, such as the paper's ellipse).
    """
    ref = scenario.guidance.reference
    lo, hi = -SEARCH_MARGIN, 2.0 * scenario.duration + SEARCH_MARGIN
    if not ref(lo).pos[2] < heading < ref(hi).pos[2]:
        raise ValueError("the reference's heading does not tell its time (it must increase)")
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        if ref(mid).pos[2] < heading:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def ideal_twin(ts: Timeseries, scenario: Scenario) -> TwinComparison:
    """Compare a SITL record with the in-process loop started from its first guided row.

    Parameters
    ----------
    ts : Timeseries
        The vehicle's record (``x_d``, ``y_d``, ``psi_d`` from the setpoints' context).
    scenario : Scenario
        The run's scenario (truth, guidance, disturbance; the disturbance must be a function
        of time, as sinusoids are).

    Raises
    ------
    ValueError
        If no row has a reference, or the reference's heading does not tell its time.
    """
    guided = np.nonzero(np.isfinite(ts["x_d"]))[0]
    if guided.size == 0:
        raise ValueError("the record has no row under guidance")
    i0 = int(guided[0])
    t_rec = ts["t"][i0:]
    start = float(t_rec[0])
    t_ref0 = reference_time(scenario, float(ts["psi_d"][i0]))
    g = scenario.guidance
    disturbance = scenario.disturbance()
    n = t_rec.size
    xy = np.empty((n, 2))

    def reference(t: float) -> ReferencePoint:
        return g.reference(t + t_ref0)

    def shifted(t: float) -> tuple[Any, Any, Any]:
        return disturbance(t + start)

    def record(tick: TickRecord) -> None:
        xy[tick.k] = tick.x[0], tick.x[1]

    x0 = tuple(float(ts[c][i0]) for c in ("x", "y", "psi", "u", "v", "r"))
    run_closed_loop(
        g.controller(), reference, scenario.truth, shifted, x0, g.b_hat0, n, record,
        substeps=scenario.substeps,
    )  # fmt: skip
    xd, yd = ts["x_d"][i0:], ts["y_d"][i0:]
    x, y = ts["x"][i0:], ts["y"][i0:]
    return TwinComparison(
        start=start,
        reference_start=t_ref0,
        t=t_rec,
        record_error=np.hypot(x - xd, y - yd),
        twin_error=np.hypot(xy[:, 0] - xd, xy[:, 1] - yd),
        deviation=np.hypot(x - xy[:, 0], y - xy[:, 1]),
    )
