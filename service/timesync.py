"""The vehicle's clock as the service sees it, and the tick's phase against the state stream.

Both are sans-IO: times are passed in (the service's monotonic clock [s]); nothing here reads a
clock or a socket.

`ClockSync` estimates the offset between the vehicle's clock (the one that stamps ODOMETRY's
``time_usec``, or an autopilot's ``time_boot_ms``) and ours from MAVLink TIMESYNC round trips,
which ArduPilot and PX4 answer and so does the SITL vehicle. A request carries our time in
``ts1`` [ns] and ``tc1 = 0``; the answer mirrors ``ts1`` and carries the vehicle's time in
``tc1`` [ns]. With the request sent at ``t1`` and answered at ``t3`` on our clock, and the
vehicle's time ``tc1`` read in between, the offset is (NTP's estimate, symmetric paths)::

    offset = tc1 - (t1 + t3) / 2        round trip = t3 - t1

The sample with the smallest round trip of the recent ones is the one least delayed by
queueing, so its offset is used; the one-way delay a setpoint meets is half the *median* round
trip (what a typical datagram sees, not the luckiest). An answer that mirrors no request we sent
in the last `REQUEST_LIFETIME` is ignored and counted: a replay, or an answer to someone else.

`PhaseLock` places the fixed-rate tick just after a state is due: it tracks the phase of the
state arrivals modulo their period and nudges the tick schedule, a little each time, so that the
tick comes `PhaseLock.lead` after the arrival. The rate stays the configured one; only the phase
moves, by at most `PhaseLock.max_step` per arrival.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["ClockSync", "PhaseLock", "SyncFigures"]

NS_PER_S = 1e9  # [ns/s]
REQUEST_LIFETIME = 2.0  # [s] an answer later than this after its request is ignored
FAST_REQUESTS = 10  # [-] requests sent at `FAST_PERIOD` after a (re)start, to converge quickly
FAST_PERIOD = 0.1  # [s]
SLOW_PERIOD = 1.0  # [s] then one a second
WINDOW = 16  # [-] round-trip samples kept
PENDING = 32  # [-] outstanding requests remembered


@dataclass(frozen=True, slots=True)
class SyncFigures:
    """What `ClockSync` knows, for status and ``--stats``."""

    synced: bool
    offset: float  # [s] vehicle clock minus ours (NaN before the first answer)
    rtt_min: float  # [s] smallest round trip of the window
    rtt_median: float  # [s]
    samples: int  # answers used since start
    ignored: int  # answers that mirrored no request of ours


class ClockSync:
    """The vehicle's clock from TIMESYNC round trips (see the module docstring).

    Parameters
    ----------
    window : int
        Round-trip samples kept.
    """

    def __init__(self, window: int = WINDOW) -> None:
        if window < 1:
            raise ValueError(f"window must be at least 1, got {window}")
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)  # (rtt, offset) [s]
        self._pending: deque[tuple[int, float]] = deque(maxlen=PENDING)  # (ts1 [ns], sent)
        self._next = -math.inf  # [s] when the next request is due
        self._fast_left = FAST_REQUESTS
        self._last_ts1 = 0  # [ns] strictly increasing request stamps
        self.samples = 0
        self.ignored = 0

    # Requests ---------------------------------------------------------------------------------

    def next_wakeup(self) -> float:
        """When the next request is due [s]."""
        return self._next

    def poll(self, now: float) -> int | None:
        """The ``ts1`` [ns] of a request to send now, or None if none is due."""
        if now < self._next:
            return None
        if self._fast_left > 0:
            self._fast_left -= 1
            self._next = now + FAST_PERIOD
        else:
            self._next = now + SLOW_PERIOD
        ts1 = max(round(now * NS_PER_S), self._last_ts1 + 1)
        self._last_ts1 = ts1
        self._pending.append((ts1, now))
        return ts1

    # Answers ----------------------------------------------------------------------------------

    def receive(self, tc1: int, ts1: int, now: float) -> bool:
        """An answer (``tc1`` the vehicle's time [ns], ``ts1`` mirrored) arrived at ``now``.

        Returns whether it was used (it answered a request of ours, sent at most
        `REQUEST_LIFETIME` ago).
        """
        sent = None
        for stamp, at in self._pending:
            if stamp == ts1:
                sent = at
                break
        if sent is None or not 0.0 <= now - sent <= REQUEST_LIFETIME or tc1 <= 0:
            self.ignored += 1
            return False
        self._pending = deque(((s, a) for s, a in self._pending if s != ts1), maxlen=PENDING)
        rtt = now - sent
        offset = tc1 / NS_PER_S - (sent + now) / 2.0
        self._samples.append((rtt, offset))
        self.samples += 1
        return True

    def reset(self) -> None:
        """Forget the estimate (the vehicle restarted: its clock began again) and resync fast."""
        self._samples.clear()
        self._pending.clear()
        self._fast_left = FAST_REQUESTS
        self._next = -math.inf

    # The estimate -----------------------------------------------------------------------------

    @property
    def synced(self) -> bool:
        """Whether at least one answer has been used since the last reset."""
        return bool(self._samples)

    @property
    def offset(self) -> float:
        """Vehicle clock minus ours [s], from the least-delayed recent sample; NaN unsynced."""
        if not self._samples:
            return math.nan
        return min(self._samples)[1]

    @property
    def one_way(self) -> float:
        """Half the median recent round trip [s]: the delay a datagram to the vehicle meets."""
        return self.rtt_median / 2.0

    @property
    def rtt_median(self) -> float:
        """Median recent round trip [s]; NaN unsynced."""
        if not self._samples:
            return math.nan
        rtts = sorted(rtt for rtt, _ in self._samples)
        n = len(rtts)
        return rtts[n // 2] if n % 2 else 0.5 * (rtts[n // 2 - 1] + rtts[n // 2])

    def to_local(self, vehicle_time: float) -> float:
        """A vehicle time [s] on our clock (NaN unsynced)."""
        return vehicle_time - self.offset

    def figures(self) -> SyncFigures:
        """The estimate and its counts."""
        rtt_min = min(self._samples)[0] if self._samples else math.nan
        return SyncFigures(
            self.synced, self.offset, rtt_min, self.rtt_median, self.samples, self.ignored
        )


class PhaseLock:
    """Nudges a fixed-rate schedule so that each tick comes just after a state arrives.

    Parameters
    ----------
    lead : float
        Wanted time from a state's arrival to the tick [s]: enough for the receive path.
    gain : float
        Fraction of the phase error corrected per arrival [-] (a first-order loop: arrival
        jitter is averaged over about ``1 / gain`` arrivals).
    max_step : float
        Largest shift of the schedule per arrival [s].
    """

    def __init__(self, lead: float = 4e-4, gain: float = 0.2, max_step: float = 2e-4) -> None:
        for name, value in (("lead", lead), ("max_step", max_step)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0 s, got {value!r}")
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain must be in (0, 1], got {gain!r}")
        self.lead = lead
        self.gain = gain
        self.max_step = max_step
        self._last_arrival = math.nan  # [s]
        self._intervals: deque[float] = deque(maxlen=32)  # [s] between fresh arrivals
        self.error = math.nan  # [s] latest phase error, tick minus (arrival + lead)

    def stream_period(self) -> float:
        """The state stream's period [s]: the median of recent intervals (NaN before two)."""
        if not self._intervals:
            return math.nan
        values = sorted(self._intervals)
        return values[len(values) // 2]

    def on_arrival(self, arrival: float, schedule_origin: float, period: float) -> float:
        """A fresh state arrived at ``arrival``; ticks are due at ``schedule_origin + k period``.

        Returns the shift [s] to add to ``schedule_origin`` (0 until the stream's period is
        known, and whenever the stream is not a whole fraction of the tick period: aligning to
        one state in an irregular stream would only chase it).
        """
        if math.isfinite(self._last_arrival) and arrival > self._last_arrival:
            self._intervals.append(arrival - self._last_arrival)
        self._last_arrival = arrival
        stream = self.stream_period()
        if not math.isfinite(stream) or stream <= 0.0:
            return 0.0
        ratio = period / stream
        if abs(ratio - round(ratio)) > 0.05 or round(ratio) < 1:
            return 0.0
        stream = period / round(ratio)  # exact: the measured one only says which fraction
        # Phase of the nearest tick against this arrival, wrapped to [-stream/2, stream/2).
        tick = schedule_origin + round((arrival - schedule_origin) / period) * period
        error = (tick - arrival - self.lead + stream / 2.0) % stream - stream / 2.0
        self.error = error
        return max(-self.max_step, min(self.max_step, -self.gain * error))
