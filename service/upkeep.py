"""The guidance session's duties on the link besides the tick, each a small sans-IO object.

`Beacon`
    Our HEARTBEAT (1 Hz) and GUIDANCE_STATUS (``status_rate``), on the wall clock.
`Configurator`
    What the vehicle must show before and while we track, each retried until it does: the
    profile's mode (ArduPilot's MANUAL), arming, the state streams at the control rate
    (MAV_CMD_SET_MESSAGE_INTERVAL, one at a time, since COMMAND_ACK does not say which message
    it answers) and, for a profile whose frame starts at an EKF origin, GPS_GLOBAL_ORIGIN. The
    vehicle's refusals are quoted in one line each, with its latest STATUSTEXT as the reason.
`ClockWatch`
    Says when the vehicle's clock jumps, or stops or starts keeping ours (`ClockSync`).

Times are the service's monotonic clock [s]; each object says when it next has something to do.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from protocol.constants import NS_PER_S, MavCmd, MavResult, ModeFlag, MsgId, Severity
from service.events import (
    Command,
    CommandAck,
    Heartbeat,
    Ignored,
    Output,
    Status,
    TimesyncReceived,
    TimesyncSend,
    VehicleText,
)
from service.options import ServiceOptions, VehicleTraits
from service.reporting import Reports, milestone
from service.timesync import ClockSync

__all__ = [
    "ARM_RETRY_PERIOD",
    "HEARTBEAT_PERIOD",
    "INTERVAL_RETRY_PERIOD",
    "INTERVAL_TRIES",
    "Beacon",
    "ClockWatch",
    "Configurator",
]

HEARTBEAT_PERIOD = 1.0  # [s] our HEARTBEAT interval (MAVLink's 1 Hz)
ARM_RETRY_PERIOD = 0.5  # [s] between ARM (and mode) commands until the vehicle shows it
INTERVAL_RETRY_PERIOD = 0.5  # [s] between MAV_CMD_SET_MESSAGE_INTERVAL tries until answered
INTERVAL_TRIES = 10  # [-] tries per stream before giving up (an autopilot that never answers)
ORIGIN_RETRY_PERIOD = 1.0  # [s] between GPS_GLOBAL_ORIGIN requests until one comes
NO_PARAMS = (0.0, 0.0, 0.0, 0.0, 0.0)


class Beacon:
    """Our HEARTBEAT and GUIDANCE_STATUS, each when due."""

    def __init__(self, status_rate: float) -> None:
        self.status_rate = status_rate
        self._next_heartbeat = -math.inf
        self._next_status = -math.inf

    def poll(self, now: float, system_status: int, status: Status | None) -> list[Output]:
        """What is due at ``now``; ``status`` is the GUIDANCE_STATUS to send if one is due."""
        out: list[Output] = []
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD
            out.append(Heartbeat(system_status))
        if self.status_due(now) and status is not None:
            self._next_status = now + 1.0 / self.status_rate
            out.append(status)
        return out

    def status_due(self, now: float) -> bool:
        return self.status_rate > 0.0 and now >= self._next_status

    def next_wakeup(self) -> float:
        t = self._next_heartbeat
        return min(t, self._next_status) if self.status_rate > 0.0 else t


@dataclass(slots=True)
class _Retry:
    """A request repeated every ``period`` until ``pending`` is cleared."""

    period: float
    pending: bool = False
    attempts: int = 0
    next_at: float = -math.inf

    def due(self, now: float) -> bool:
        return self.pending and now >= self.next_at

    def sent(self, now: float) -> int:
        """Record a try at ``now``; return its confirmation number (0 first, then 1, 2, ...)."""
        self.next_at = now + self.period
        self.attempts += 1
        return min(self.attempts - 1, 255)

    def restart(self, pending: bool) -> None:
        self.pending, self.attempts, self.next_at = pending, 0, -math.inf


@dataclass(slots=True)
class _StreamRequests:
    """The state streams still to be asked for, head first, with the head's tries."""

    queue: list[tuple[MsgId, str, float]] = field(default_factory=list)  # id, name, [s]
    tries: int = 0
    next_at: float = -math.inf


class Configurator:
    """The vehicle's mode, arming, state streams and frame origin, each retried until the
    vehicle shows it (module notes)."""

    def __init__(
        self,
        options: ServiceOptions,
        traits: VehicleTraits,
        period: float,
        *,
        origin_wanted: bool,
        log: logging.Logger,
        reports: Reports,
    ) -> None:
        self.options, self.traits, self.period = options, traits, period
        self.log, self.reports = log, reports
        self._streams_wanted = not options.lockstep or traits.streams_in_lockstep
        self._origin_wanted = origin_wanted
        self.mode = _Retry(ARM_RETRY_PERIOD)
        self.arm = _Retry(ARM_RETRY_PERIOD)
        self.origin = _Retry(ORIGIN_RETRY_PERIOD)
        self.streams = _StreamRequests()
        self.vehicle_mode: int | None = None
        self.last_text = ""  # the vehicle's latest STATUSTEXT (a refusal's reason)

    def begin(self) -> None:
        """A vehicle to configure: its mode and arming (as the options say), its origin and
        its state streams."""
        self.mode.restart(self.traits.mode is not None and self.vehicle_mode != self.traits.mode)
        self.arm.restart(self.options.arm)
        self.origin.restart(self._origin_wanted)
        queue = [(i, name, 1.0 / rate) for i, name, rate in self.traits.health_streams]
        if self._streams_wanted:
            queue = [(i, name, self.period) for i, name in self.traits.state_streams] + queue
        self.streams = _StreamRequests(queue)

    def origin_known(self) -> None:
        self._origin_wanted = False
        self.origin.pending = False

    def on_heartbeat(self, armed: bool, custom_mode: int) -> None:
        """The vehicle shows its mode and arming: stop asking for what it has."""
        mode = self.traits.mode
        if mode is not None:
            if custom_mode == mode and self.vehicle_mode != custom_mode:
                self.log.info(
                    "vehicle in %s",
                    self.traits.mode_name or f"mode {custom_mode}",
                    extra=milestone("vehicle_in_mode"),
                )
            self.mode.pending = custom_mode != mode
        self.vehicle_mode = custom_mode
        if armed:
            self.arm.pending = False

    def poll(self, now: float) -> list[Output]:
        """The requests due at ``now`` (while the vehicle is connected)."""
        out: list[Output] = []
        if self.mode.due(now) and self.traits.mode is not None:
            params = (float(ModeFlag.CUSTOM_MODE_ENABLED), float(self.traits.mode), *NO_PARAMS)
            out.append(Command(MavCmd.DO_SET_MODE, params, self.mode.sent(now), "mode command"))
        elif not self.mode.pending and self.arm.due(now):
            params = (1.0, 0.0, *NO_PARAMS)  # param1: 1 = arm
            out.append(
                Command(MavCmd.COMPONENT_ARM_DISARM, params, self.arm.sent(now), "arm command")
            )
        if self.origin.due(now):
            params = (float(MsgId.GPS_GLOBAL_ORIGIN), 0.0, *NO_PARAMS)
            out.append(
                Command(MavCmd.REQUEST_MESSAGE, params, self.origin.sent(now), "origin request")
            )
        if self.streams.queue and now >= self.streams.next_at:
            out.extend(self._request_stream(now))
        return out

    def next_wakeup(self) -> float:
        t = self.mode.next_at if self.mode.pending else math.inf
        if not self.mode.pending and self.arm.pending:
            t = min(t, self.arm.next_at)
        if self.origin.pending:
            t = min(t, self.origin.next_at)
        if self.streams.queue:
            t = min(t, self.streams.next_at)
        return t

    def on_text(self, event: VehicleText, now: float) -> None:
        """A STATUSTEXT: kept as the reason of the next refusal; a warning is reported."""
        self.last_text = event.text
        if event.severity <= Severity.WARNING:
            self.reports.add(f"vehicle says {event.text}", f"severity {event.severity}")

    def on_ignored(self, event: Ignored, now: float) -> None:
        """A message not for us: reported once per kind."""
        self.reports.add(event.kind, event.detail)

    def on_ack(self, ack: CommandAck, now: float) -> None:
        """A COMMAND_ACK of one of our requests: done, or refused (reported once per kind)."""
        name = ack.result_name or str(ack.result)
        if ack.command == MavCmd.SET_MESSAGE_INTERVAL and self.streams.queue:
            if ack.result != MavResult.IN_PROGRESS:
                self._stream_answered(ack.result == MavResult.ACCEPTED, name)
        elif ack.command == MavCmd.DO_SET_MODE and self.mode.pending:
            if ack.result != MavResult.ACCEPTED:
                self._refused("mode command", name, f"{self.traits.mode_name} refused")
        elif ack.command == MavCmd.COMPONENT_ARM_DISARM and self.arm.pending:
            if ack.result == MavResult.ACCEPTED:
                self.arm.pending = False
                self.log.info("arm command accepted")
            else:
                self._refused("arm command", name, "refused")

    def _refused(self, what: str, result: str, text: str) -> None:
        self.reports.add(
            f"{what} {result}", f"{text}{self._reason()}; retrying every {ARM_RETRY_PERIOD:g} s"
        )

    def _reason(self) -> str:
        return f" ({self.last_text})" if self.last_text else ""

    def _stream_answered(self, accepted: bool, result: str) -> None:
        _, stream, interval = self.streams.queue.pop(0)
        self.streams.tries, self.streams.next_at = 0, -math.inf
        rate = 1.0 / interval
        if accepted:
            self.log.info("vehicle streams %s at %g Hz", stream, rate)
        else:
            self.reports.add(
                f"state rate request {result}",
                f"{stream} at {rate:g} Hz refused{self._reason()}; using the vehicle's own rate",
            )

    def _request_stream(self, now: float) -> list[Output]:
        """Ask for the head stream at its interval: a state stream at the control rate, so that
        one state comes per tick and the phase lock can put the tick just after it."""
        streams = self.streams
        msg_id, name, interval = streams.queue[0]
        if streams.tries >= INTERVAL_TRIES:
            streams.queue.pop(0)
            streams.tries, streams.next_at = 0, -math.inf
            self.reports.add(
                "state rate request unanswered",
                f"no COMMAND_ACK for {name} after "
                f"{INTERVAL_TRIES} tries; using the vehicle's own rate",
            )
            return []
        streams.next_at = now + INTERVAL_RETRY_PERIOD
        params = (float(msg_id), 1e6 * interval, *NO_PARAMS)  # [us] interval
        confirmation = min(streams.tries, 255)  # 0 first, then retransmissions
        streams.tries += 1
        return [Command(MavCmd.SET_MESSAGE_INTERVAL, params, confirmation, "state rate request")]


class ClockWatch:
    """Reports what `ClockSync` finds about the vehicle's clock, once per change."""

    def __init__(self, clock: ClockSync, log: logging.Logger, reports: Reports) -> None:
        self.clock, self.log, self.reports = clock, log, reports
        self.keeps_time = True  # as last announced
        # Called with the vehicle's time [s] when TIMESYNC shows its clock went back (set by
        # the session).
        self.on_went_back: Callable[[float], None] | None = None

    def on_timesync(self, event: TimesyncReceived, now: float) -> list[Output]:
        """A TIMESYNC from the vehicle: its answer to ours, or its own request (answered with
        our clock, as the protocol asks)."""
        if event.tc1 == 0:
            return [TimesyncSend(round(now * NS_PER_S), event.ts1)]
        jumps = self.clock.jumps
        self.clock.receive(event.tc1, event.ts1, now)
        self.after(jumps)
        if self.clock.take_went_back() and self.on_went_back is not None:
            self.on_went_back(event.tc1 / NS_PER_S)
        return []

    def on_state(self, state_time: float, now: float) -> None:
        """A fresh state stamped ``state_time`` [s, vehicle] arrived at ``now``: check its age."""
        jumps = self.clock.jumps
        self.clock.check_state(state_time, now)
        self.after(jumps)

    def after(self, jumps: int) -> None:
        """Report a jump (``jumps`` were counted before), and say once when the clock stops or
        starts keeping ours again."""
        if self.clock.jumps > jumps:
            self.reports.add(
                "the vehicle's clock jumped",
                "its time no longer fits the TIMESYNC estimate; the sync restarts and the law "
                "uses states as received until it has resynced",
            )
        keeps = self.clock.keeps_time
        if keeps == self.keeps_time:
            return
        self.keeps_time = keeps
        skew = 100.0 * self.clock.skew
        if keeps:
            rate = "" if math.isnan(skew) else f" (rate {skew:+.2f} %)"
            self.log.info(
                "the vehicle's clock keeps ours again%s: predicting from its sample times",
                rate,
                extra=milestone("clock_keeps_time"),
            )
        else:
            self.log.warning(
                "the vehicle's clock runs %+.1f %% off ours: the law uses each state "
                "as received, without prediction, until it keeps time",
                skew,
                extra=milestone("clock_not_keeping_time"),
            )
