"""Per-tick timing figures of the guidance loop: one record per setpoint, kept for benchmarks.

Sans-IO like the session that fills it: every time is passed in [s, the service's monotonic
clock].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.constants import MS_PER_S

DEFAULT_TIMING_CAPACITY = 2**17  # [ticks] timing figures kept: about 22 min at 100 Hz


@dataclass(frozen=True, slots=True)
class TickTiming:
    """Timing of one tick that produced a setpoint, on the service's monotonic clock.

    Attributes
    ----------
    wake : float
        When the tick ran [s].
    deadline : float
        When it was due [s]; in lockstep, when its state arrived.
    lateness : float
        ``wake - deadline`` [s]: the tick's scheduling jitter (lockstep: receive-to-tick delay).
    jitter : float
        Interval since the previous tick minus the control period [s]; NaN for the first tick
        and in lockstep (the vehicle sets the pace).
    state_age : float
        Time since the state the tick used arrived [s].
    missed : int
        Deadlines skipped just before this tick (a late wake-up).
    overruns : int
        Deadlines skipped since start.
    time_to_act : float
        From the tick to the moment its force acts on the vehicle [s]: half the median TIMESYNC
        round trip in real time (NaN before the clocks are synced), 0 in lockstep (the
        vehicle steps on the setpoint).
    """

    wake: float
    deadline: float
    lateness: float
    jitter: float
    state_age: float
    missed: int
    overruns: int
    time_to_act: float = math.nan


def percentiles_ms(values: np.ndarray) -> dict[str, float | None]:
    """p50, p99 and max of the finite ``values`` [s], in ms (None where there are none)."""
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    p50, p99 = np.percentile(values, [50.0, 99.0]) * MS_PER_S
    return {"p50_ms": float(p50), "p99_ms": float(p99), "max_ms": float(values.max() * MS_PER_S)}


class TimingLog:
    """The latest ``capacity`` ticks' lateness, jitter, state age and time to act.

    Parameters
    ----------
    capacity : int
        Ticks kept (a ring buffer: older ones are overwritten).
    """

    def __init__(self, capacity: int = DEFAULT_TIMING_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.count = 0  # ticks recorded since start
        # rows: lateness, jitter, state age, time to act [s]
        self._data = np.full((4, capacity), np.nan)

    def record(self, timing: TickTiming) -> None:
        """Add one tick."""
        i = self.count % self.capacity
        data = self._data
        data[0, i] = timing.lateness
        data[1, i] = timing.jitter
        data[2, i] = timing.state_age
        data[3, i] = timing.time_to_act
        self.count += 1

    def _column(self, row: int) -> np.ndarray:
        n = min(self.count, self.capacity)
        if self.count <= self.capacity:
            return self._data[row, :n].copy()
        i = self.count % self.capacity
        return np.concatenate((self._data[row, i:], self._data[row, :i]))

    def lateness(self) -> np.ndarray:
        """Lateness of the kept ticks, oldest first [s]."""
        return self._column(0)

    def jitter(self) -> np.ndarray:
        """Interval minus period of the kept ticks, oldest first [s] (NaN where undefined)."""
        return self._column(1)

    def state_age(self) -> np.ndarray:
        """State age at use of the kept ticks, oldest first [s]."""
        return self._column(2)

    def time_to_act(self) -> np.ndarray:
        """Time from tick to action of the kept ticks, oldest first [s] (NaN where unknown)."""
        return self._column(3)

    def figures(self) -> dict[str, Any]:
        """Percentiles (p50, p99, max) of lateness, jitter, state age and time to act [ms]."""
        return {
            "ticks": self.count,
            "lateness": percentiles_ms(self.lateness()),
            "jitter": percentiles_ms(self.jitter()),
            "state_age": percentiles_ms(self.state_age()),
            "time_to_act": percentiles_ms(self.time_to_act()),
        }

    def summary(self) -> str:
        """One line: percentiles of lateness and state age [ms]."""
        if self.count == 0:
            return "no ticks"

        def stats(values: np.ndarray) -> str:
            f = percentiles_ms(values)
            if f["p50_ms"] is None:
                return "n/a"
            return f"p50 {f['p50_ms']:.2f} / p99 {f['p99_ms']:.2f} / max {f['max_ms']:.2f} ms"

        return (
            f"{self.count} ticks; lateness {stats(self.lateness())}; "
            f"state age {stats(self.state_age())}"
        )
