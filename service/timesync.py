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

A clock need not keep ours (NTP's and PTP's frequency estimate): a simulator the machine holds
back runs slow, an autopilot's clock can jump (a reboot, a GPS time fix, a SITL paused). The
*skew* is the slope of the offset over our time, fitted to the less-delayed half of the recent
samples once they span `MIN_SPAN`; the offset is carried along it from the least-delayed sample.
The clock *keeps time* while the skew stays within `MAX_SKEW` (and again once back within
`RESUME_SKEW`). A sample whose offset no rate from 0 to twice ours explains, or a state stamped
later than our now (`check_state`), each beyond `JUMP_TOLERANCE`, means the clock jumped: the
estimate is dropped and rebuilt from fast requests, the jump counted, and the clock keeps time
again only once its new rate has been judged.
A clock that does not keep time gives no sample times: the state's age on it is not its age.

`PhaseLock` places the fixed-rate tick just after a state is due: it tracks the phase of the
state arrivals modulo their period and nudges the tick schedule, a little each time, so that the
tick comes `PhaseLock.lead` after the arrival. The rate stays the configured one; only the phase
moves, by at most `PhaseLock.max_step` per arrival. A stream that answers our ticks (a simulator
stepping once per setpoint, on its own clock) moves with every nudge, so chasing it would only
stretch our period (by 2 %, measured): once its arrivals have moved by our own shifts for
`FOLLOW_ARRIVALS` in a row, the lock lets its phase be.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

from protocol.constants import NS_PER_S

__all__ = ["ClockSync", "PhaseLock", "SyncFigures"]

REQUEST_LIFETIME = 2.0  # [s] an answer later than this after its request is ignored
FAST_REQUESTS = 10  # [-] requests sent at `FAST_PERIOD` after a (re)start, to converge quickly
FAST_PERIOD = 0.1  # [s]
SLOW_PERIOD = 1.0  # [s] then one a second
WINDOW = 16  # [-] round-trip samples kept
PENDING = 32  # [-] outstanding requests remembered
FOLLOW_ARRIVALS = 16  # [-] arrivals over which a stream that follows our ticks is told
MIN_SPAN = 4.0  # [s] of samples before the skew is judged (the fast start spans 1 s)
MAX_SKEW = 0.01  # [-] rate off ours beyond this: not keeping time (a crystal is off 1e-4)
RESUME_SKEW = 0.005  # [-] and within this to keep time again (hysteresis)
# [s] a clock step smaller than this is left to the estimate: a simulator stepping on its own
# clock (lockstep, 10 ms a step) jitters that much against ours without jumping
JUMP_TOLERANCE = 0.05


class _Sample(NamedTuple):
    """One TIMESYNC round trip."""

    rtt: float  # [s]
    offset: float  # [s] vehicle clock minus ours
    at: float  # [s] our clock, midway between request and answer


@dataclass(frozen=True, slots=True)
class SyncFigures:
    """What `ClockSync` knows, for status and ``--stats``."""

    synced: bool
    offset: float  # [s] vehicle clock minus ours (NaN before the first answer)
    rtt_min: float  # [s] smallest round trip of the window
    rtt_median: float  # [s]
    samples: int  # answers used since start
    ignored: int  # answers that mirrored no request of ours
    skew: float  # [-] the vehicle clock's rate minus ours (NaN before `MIN_SPAN` of samples)
    keeps_time: bool  # whether the skew is within bounds (no sample times otherwise)
    jumps: int  # times the vehicle's clock jumped and the estimate was rebuilt

    def as_json(self) -> dict[str, float | int | bool | None]:
        """The figures with ``None`` for what is not known yet (JSON has no NaN)."""
        return {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in dataclasses.asdict(self).items()
        }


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
        self._samples: deque[_Sample] = deque(maxlen=window)
        self._pending: deque[tuple[int, float]] = deque(maxlen=PENDING)  # (ts1 [ns], sent)
        self._next = -math.inf  # [s] when the next request is due
        self._fast_left = FAST_REQUESTS
        self._last_ts1 = 0  # [ns] strictly increasing request stamps
        self.samples = 0
        self.ignored = 0
        self.jumps = 0
        self.went_back = False  # a jump took the vehicle's clock back (see `take_went_back`)
        self.skew = math.nan  # [-] see the module notes; NaN until judged
        self._rate_ok = True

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
        at = (sent + now) / 2.0
        sample = _Sample(rtt, tc1 / NS_PER_S - at, at)
        if self._samples and self._stepped(sample):
            self.jumps += 1
            self.went_back = self.went_back or sample.offset < self.offset
            self._restart(now)
        self._samples.append(sample)
        self.samples += 1
        self._judge_rate()
        return True

    def _stepped(self, sample: _Sample) -> bool:
        """Whether ``sample``'s offset is further from the estimate than its round trip and any
        rate from 0 to twice ours could take it since the sample the estimate rests on (the
        least delayed): the clock jumped."""
        best = min(self._samples)
        allowed = (sample.rtt + best.rtt) / 2.0 + JUMP_TOLERANCE + abs(sample.at - best.at)
        return abs(sample.offset - self._offset_at(sample.at)) > allowed

    def ask_now(self, now: float) -> None:
        """Ask at the next poll rather than at the next due time (a state that went back in
        time: has the vehicle's clock?); at most once per `FAST_PERIOD`."""
        if self._next > now + FAST_PERIOD:
            self._next = now

    def take_went_back(self) -> bool:
        """Whether a jump since the last call took the vehicle's clock back (and forget it)."""
        went_back, self.went_back = self.went_back, False
        return went_back

    def _restart(self, now: float) -> None:
        """Drop the estimate and ask again at once, fast (the answers in flight still count).
        After a jump the clock keeps time again only once its new rate is judged and good: a
        clock that jumps once may jump again."""
        self._samples.clear()
        self._fast_left = FAST_REQUESTS
        self._next = now
        self.skew = math.nan
        self._rate_ok = False

    def _judge_rate(self) -> None:
        """Fit the skew to the less-delayed half of the samples; update `keeps_time`."""
        if len(self._samples) < 3 or self._samples[-1].at - self._samples[0].at < MIN_SPAN:
            self.skew = math.nan
            return
        limit = self.rtt_median
        fit = [s for s in self._samples if s.rtt <= limit]
        mean_t = sum(s.at for s in fit) / len(fit)
        mean_o = sum(s.offset for s in fit) / len(fit)
        var = sum((s.at - mean_t) ** 2 for s in fit)
        if var <= 0.0:
            self.skew = math.nan
            return
        self.skew = sum((s.at - mean_t) * (s.offset - mean_o) for s in fit) / var
        if self._rate_ok and abs(self.skew) > MAX_SKEW:
            self._rate_ok = False
        elif not self._rate_ok and abs(self.skew) < RESUME_SKEW:
            self._rate_ok = True

    def check_state(self, vehicle_time: float, now: float) -> bool:
        """Whether a fresh state stamped ``vehicle_time`` [s] (its clock) and received at
        ``now`` [s] (ours) fits the estimate: its age is the measured one-way delay, within
        `JUMP_TOLERANCE`. One from our future, or older than the link explains, means the
        vehicle's clock is not where the estimate has it (it jumped, or stood still, as a
        simulator waiting for its first setpoint does): the estimate is dropped and rebuilt, the
        jump counted, and False returned."""
        if not self._samples:
            return True
        age = now - self.to_local(vehicle_time)
        if -JUMP_TOLERANCE <= age <= self.one_way + JUMP_TOLERANCE:
            return True
        self.jumps += 1
        self._restart(now)
        return False

    def reset(self) -> None:
        """Forget the estimate (the vehicle restarted: its clock began again) and resync fast."""
        self._samples.clear()
        self._pending.clear()
        self._fast_left = FAST_REQUESTS
        self._next = -math.inf
        self.skew = math.nan
        self._rate_ok = True

    # The estimate -----------------------------------------------------------------------------

    @property
    def synced(self) -> bool:
        """Whether at least one answer has been used since the last reset."""
        return bool(self._samples)

    @property
    def keeps_time(self) -> bool:
        """Whether the vehicle's clock runs at our rate (within `MAX_SKEW`; module notes). True
        until the skew can be judged."""
        return self._rate_ok

    @property
    def offset(self) -> float:
        """Vehicle clock minus ours [s] now-ish: at the latest sample, carried along the skew from
        the least-delayed recent one; NaN unsynced."""
        if not self._samples:
            return math.nan
        return self._offset_at(self._samples[-1].at)

    def _offset_at(self, t: float) -> float:
        best = min(self._samples)
        skew = self.skew if math.isfinite(self.skew) else 0.0
        return best.offset + skew * (t - best.at)

    @property
    def one_way(self) -> float:
        """Half the median recent round trip [s]: the delay a datagram to the vehicle meets."""
        return self.rtt_median / 2.0

    @property
    def rtt_median(self) -> float:
        """Median recent round trip [s]; NaN unsynced."""
        if not self._samples:
            return math.nan
        rtts = sorted(s.rtt for s in self._samples)
        n = len(rtts)
        return rtts[n // 2] if n % 2 else 0.5 * (rtts[n // 2 - 1] + rtts[n // 2])

    def to_local(self, vehicle_time: float) -> float:
        """A vehicle time [s] on our clock (NaN unsynced)."""
        if not self._samples:
            return math.nan
        guess = vehicle_time - self.offset
        return vehicle_time - self._offset_at(guess)

    def figures(self) -> SyncFigures:
        """The estimate and its counts."""
        rtt_min = min(self._samples).rtt if self._samples else math.nan
        return SyncFigures(
            synced=self.synced,
            offset=self.offset,
            rtt_min=rtt_min,
            rtt_median=self.rtt_median,
            samples=self.samples,
            ignored=self.ignored,
            skew=self.skew,
            keeps_time=self.keeps_time,
            jumps=self.jumps,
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
        # Arrivals that moved with our own last shift: (shift [s], interval - period [s]).
        self._moves: deque[tuple[float, float]] = deque(maxlen=FOLLOW_ARRIVALS)
        self._shift = 0.0  # [s] the latest shift returned
        self.follows_us = False  # the stream answers our ticks: its phase is ours to keep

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
            interval = arrival - self._last_arrival
            self._intervals.append(interval)
            self._moves.append((self._shift, interval - period))
        self._last_arrival = arrival
        if self.follows_us or self._follows(period):
            self._shift = 0.0
            return 0.0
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
        self._shift = max(-self.max_step, min(self.max_step, -self.gain * error))
        return self._shift

    def _follows(self, period: float) -> bool:
        """Whether the arrivals moved by our own shifts: a stream that answers our ticks (a
        simulator stepping on our setpoints), whose phase would follow every nudge. Latched."""
        if len(self._moves) < FOLLOW_ARRIVALS:
            return False
        shifts = [s for s, _ in self._moves]
        # Chasing a follower keeps the shift at its limit, one way: the target moves with it.
        # An independent stream's error is corrected within a few arrivals, so anything less
        # (a stream held back for a moment by a busy machine, say) is no evidence.
        if not (all(s >= 0.9 * self.max_step for s in shifts)
                or all(s <= -0.9 * self.max_step for s in shifts)):  # fmt: skip
            return False
        shift = sum(shifts) / len(shifts)
        # Averaged, the arrivals' jitter cancels: an independent stream does not move at all.
        move = sum(m for _, m in self._moves) / len(self._moves)
        self.follows_us = abs(move - shift) < 0.25 * abs(shift)
        return self.follows_us
