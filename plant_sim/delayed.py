"""The closed loop in one process on a delayed, lossy link: what a real-time run does, made exact.

A deterministic model of the two processes and the link between them (issue 11), driving the
very :class:`~service.node.GuidanceNode` the service runs, by the service's own phase table
(:mod:`service.phases`: tracking, and failsafe after ``state_timeout_ticks`` ticks without a
fresh state; the vehicle armed and connected throughout):

* the vehicle samples its state every ``1 / state_rate`` and sends it; it reaches the service
  ``up`` later (plus a seeded jitter, or never with probability ``loss``);
* the service ticks on its own clock at the guidance rate, ``phase`` after the vehicle's first
  sample; each tick uses the latest state received and is told ``sampled_at`` (the state's
  sample time) and ``act_at = now + down`` (the nominal delay; the lead's runtime estimates it
  from TIMESYNC);
* its setpoint reaches the vehicle ``down`` later (plus jitter, or never), which holds the
  newest setpoint by sequence number (zero-order hold), applies zero force before the first and
  once the one it holds is older than ``setpoint_timeout``;
* the true vessel is integrated with RK4 between these events (steps of at most the control
  period over ``substeps``), under the scenario's disturbance.

All event times are whole nanoseconds, so delays that are whole periods line up exactly with
the ticks (no float ties decide which sample a tick sees). With no delay, ``state_rate`` equal
to the guidance rate and ``phase = 0`` the loop is :func:`plant_sim.closed_loop.run_closed_loop`
(the undelayed in-process run) to rounding.
"""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np

from plant_sim.closed_loop import plant_rhs
from plant_sim.disturbance import Disturbance
from plant_sim.integrator import rk4_step
from plant_sim.scenario import Scenario
from protocol.types import VesselState
from service.config.guidance import GuidanceConfig
from service.core.model import VesselParameters
from service.node import DEFAULT_STATE_TIMEOUT_TICKS, GuidanceNode, TickOutput
from service.phases import TICK_SENDS, TRANSITIONS, Effect, Phase, Sends, tick_trigger
from service.record.timeseries import COLUMNS, Timeseries, row

NS = 1_000_000_000  # [ns/s]
_SETPOINT, _PROBE, _TIMEOUT, _SAMPLE, _STATE, _TICK = range(6)  # event order at one instant
_NO_FORCE = (0.0, 0.0, 0.0)  # [N, N, N m]


@dataclass(frozen=True)
class Link:
    """The link between vehicle and service, and the service's clock.

    Attributes
    ----------
    up, down : float
        One-way delay of the state (vehicle to service) and of the setpoint [s].
    jitter : float
        Each message's delay is drawn uniformly within +-jitter of its nominal [s] (never
        below 0; messages may overtake each other: the receivers keep the newest).
    loss : float
        Probability that a message is lost, each direction independently [-].
    seed : int
        Seed of the jitter and the loss.
    phase : float
        The service's first tick after the vehicle's first sample [s].
    state_rate : float, optional
        Vehicle state rate [Hz]; default the scenario's ``state_rate``.
    """

    up: float = 0.0  # [s]
    down: float = 0.0  # [s]
    jitter: float = 0.0  # [s]
    loss: float = 0.0  # [-]
    seed: int = 0
    phase: float = 0.0  # [s]
    state_rate: float | None = None  # [Hz]

    @classmethod
    def symmetric(cls, delay: float, **kwargs: Any) -> Link:
        """The same delay both ways [s]."""
        return cls(up=delay, down=delay, **kwargs)


@dataclass(frozen=True)
class DelayedRun:
    """The record of a delayed run, one row per tick that sent a setpoint.

    Attributes
    ----------
    timeseries : Timeseries
        :data:`~service.record.timeseries.COLUMNS` at each tick: the true state at the tick, the
        reference at the tick (``now - t0``), the force the vehicle applies then, the true
        ``b`` and the estimate.
    horizon : ndarray
        Horizon the tick predicted over [s] (NaN without prediction).
    prediction_error : ndarray
        Distance between the predicted and the true position at ``act_at`` [m] (NaN without
        prediction or when the tick's force never reached the vehicle).
    failsafes, timeouts, horizon_clips, lost_states, lost_setpoints : int
        The node's failsafe events, the vehicle's setpoint timeouts, the node's clipped
        horizons, and the messages the link lost.
    """

    timeseries: Timeseries
    horizon: np.ndarray
    prediction_error: np.ndarray
    failsafes: int
    timeouts: int
    horizon_clips: int
    lost_states: int
    lost_setpoints: int


def _ns(t: float) -> int:
    return round(t * NS)


def run_delayed(
    scenario: Scenario,
    link: Link,
    *,
    prediction: bool = True,
    duration: float | None = None,
) -> DelayedRun:
    """Run the scenario over ``link`` with prediction on or off (see module notes)."""
    g = scenario.guidance
    config = replace(g, prediction=replace(g.prediction, enabled=prediction))
    node = GuidanceNode(config)
    loop = _Loop(
        config=config,
        link=link,
        ticker=_Ticker(node),
        wire=_Wire(link=link, rng=random.Random(link.seed)),
        truth=scenario.truth,
        disturbance=scenario.disturbance(),
        steps=_Steps(
            period=_ns(g.period),
            sample=_ns(1.0 / (link.state_rate or scenario.state_rate)),
            timeout=_ns(scenario.setpoint_timeout),
            max_step=g.period / scenario.substeps,
        ),
        x=(*scenario.eta0, *scenario.nu0),
    )
    loop.events.push(0, _SAMPLE)
    loop.events.push(_ns(link.phase), _TICK)
    loop.run(_ns(scenario.duration if duration is None else duration))
    rec = loop.record
    return DelayedRun(
        timeseries=Timeseries(np.array(rec.rows, dtype=float).reshape(-1, len(COLUMNS))),
        horizon=np.array(rec.horizons),
        prediction_error=np.array(rec.errors),
        failsafes=loop.ticker.failsafes,
        timeouts=rec.timeouts,
        horizon_clips=node.horizon_clips,
        lost_states=rec.lost_states,
        lost_setpoints=rec.lost_setpoints,
    )


class _Steps(NamedTuple):
    """The model's fixed intervals, and the longest integration step."""

    period: int  # [ns] between the service's ticks
    sample: int  # [ns] between the vehicle's states
    timeout: int  # [ns] after which the vehicle drops the setpoint it holds
    max_step: float  # [s] longest RK4 step of the true vessel


@dataclass
class _Events:
    """The events to come, earliest first; at one instant by kind, then in the order pushed."""

    heap: list[tuple[int, int, int, Any]] = field(default_factory=list)
    pushed: int = 0  # events pushed so far: the tie-break that keeps the pushing order

    def __bool__(self) -> bool:
        return bool(self.heap)

    def push(self, t: int, kind: int, data: Any = None) -> None:
        """An event of ``kind`` at ``t`` [ns]."""
        self.pushed += 1
        heapq.heappush(self.heap, (t, kind, self.pushed, data))

    def pop(self) -> tuple[int, int, Any]:
        """The next event: its time [ns], kind and data."""
        t, kind, _, data = heapq.heappop(self.heap)
        return t, kind, data


@dataclass
class _Wire:
    """The link's seeded draws: each message's delay, or its loss."""

    link: Link
    rng: random.Random

    def delay_ns(self, nominal: float) -> int | None:
        """A message's delay [ns] about ``nominal`` [s]; None when it is lost."""
        link = self.link
        if link.loss > 0.0 and self.rng.random() < link.loss:
            return None
        jitter = self.rng.uniform(-link.jitter, link.jitter) if link.jitter > 0.0 else 0.0
        return _ns(max(0.0, nominal + jitter))


@dataclass
class _Record:
    """A row per tick that sent a setpoint, and the run's counts."""

    rows: list[tuple[float, ...]] = field(default_factory=list)
    horizons: list[float] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)  # NaN until the tick's probe
    # seq -> (row index, x_hat, y_hat): the prediction to check once that setpoint acts
    probes: dict[int, tuple[int, float, float]] = field(default_factory=dict)
    timeouts: int = 0
    lost_states: int = 0
    lost_setpoints: int = 0


@dataclass
class _Loop:
    """The vehicle, the link and the service, advanced from event to event."""

    config: GuidanceConfig
    link: Link
    ticker: _Ticker
    wire: _Wire
    truth: VesselParameters
    disturbance: Disturbance
    steps: _Steps
    x: tuple[float, ...]  # the true vessel at ``now_ns``
    now_ns: int = 0
    force: tuple[float, float, float] = _NO_FORCE  # applied by the vehicle [N, N, N m]
    held_seq: int = 0  # sequence number of the setpoint the vehicle holds
    latest: VesselState | None = None  # the newest state the service has received
    events: _Events = field(default_factory=_Events)
    record: _Record = field(default_factory=_Record)

    def run(self, end_ns: int) -> None:
        """Handle the events up to ``end_ns`` [ns], the true vessel integrated between them."""
        while self.events:
            t_ns, kind, data = self.events.pop()
            if t_ns > end_ns:
                break
            if t_ns > self.now_ns:
                self.x = _integrate(self.truth, self.disturbance, self.force, self.x,
                                    self.now_ns / NS, t_ns / NS, self.steps.max_step)  # fmt: skip
                self.now_ns = t_ns
            _HANDLERS[kind](self, t_ns, data)

    def setpoint(self, t_ns: int, data: tuple[int, tuple[float, float, float]]) -> None:
        """A setpoint reaches the vehicle: held if newer than the one it holds."""
        seq, tau = data
        if seq > self.held_seq:
            self.held_seq, self.force = seq, tau
            self.events.push(t_ns + self.steps.timeout, _TIMEOUT, seq)

    def timeout(self, t_ns: int, seq: int) -> None:
        """The setpoint ``seq`` has timed out: zero force, if it is still the one held."""
        if seq == self.held_seq and self.force != _NO_FORCE:
            self.force = _NO_FORCE
            self.record.timeouts += 1

    def probe(self, t_ns: int, seq: int) -> None:
        """Setpoint ``seq`` acts now: how far the tick's prediction is from the truth [m]."""
        k_row, xh, yh = self.record.probes.pop(seq)
        self.record.errors[k_row] = math.hypot(self.x[0] - xh, self.x[1] - yh)

    def sample(self, t_ns: int, _: None) -> None:
        """The vehicle samples its state and sends it."""
        self.events.push(t_ns + self.steps.sample, _SAMPLE)
        d = self.wire.delay_ns(self.link.up)
        if d is None:
            self.record.lost_states += 1
        else:
            self.events.push(t_ns + d, _STATE, VesselState.of(t_ns / NS, self.x))

    def state(self, t_ns: int, state: VesselState) -> None:
        """A state reaches the service: kept if newer than the latest."""
        if self.latest is None or state.time_s > self.latest.time_s:
            self.latest = state

    def tick(self, t_ns: int, _: None) -> None:
        """The service ticks on the latest state it has and sends its setpoint."""
        self.events.push(t_ns + self.steps.period, _TICK)
        act_ns = t_ns + _ns(self.link.down)
        if self.latest is None:
            return
        t = t_ns / NS
        out = self.ticker.tick(self.latest, t, act_ns / NS)
        sp = out.setpoint
        tau = _NO_FORCE if sp.failsafe else (sp.surge, sp.sway, sp.yaw)
        d = self.wire.delay_ns(self.link.down)
        if d is None:
            self.record.lost_setpoints += 1
        else:
            self.events.push(t_ns + d, _SETPOINT, (sp.seq, tau))
        self._record_tick(t, out)
        if out.predicted is not None and d is not None:
            row_index = len(self.record.rows) - 1
            self.record.probes[sp.seq] = (row_index, out.predicted.x, out.predicted.y)
            self.events.push(act_ns, _PROBE, sp.seq)

    def _record_tick(self, t: float, out: TickOutput) -> None:
        """The row of a tick at ``t`` [s]: the truth, the reference, the force held, b and
        b_hat; its prediction error still unknown."""
        start = self.ticker.node.reference_start
        assert start is not None  # set by the first tick that sends
        ref = self.config.reference(t - start)
        b = self.disturbance(t)
        b_hat = out.step.b_hat if out.step is not None else (math.nan,) * 3
        self.record.rows.append(
            row(t=t, state=self.x, reference=ref.pos, tau=self.force, b=b, b_hat=b_hat)
        )
        self.record.horizons.append(out.horizon)
        self.record.errors.append(math.nan)


_HANDLERS: dict[int, Callable[[_Loop, int, Any], None]] = {
    _SETPOINT: _Loop.setpoint,
    _TIMEOUT: _Loop.timeout,
    _PROBE: _Loop.probe,
    _SAMPLE: _Loop.sample,
    _STATE: _Loop.state,
    _TICK: _Loop.tick,
}
"""What each kind of event does to the loop."""


class _Ticker:
    """The service's tick decision for this model: its phase table, the vehicle armed and
    connected throughout (so the first tick with a state starts the reference)."""

    def __init__(self, node: GuidanceNode) -> None:
        self.node = node
        self.phase = Phase.CONFIGURING
        self.failsafes = 0
        self._used = -math.inf  # [s] time of the latest state a tracking tick used
        self._without = 0  # ticks in a row without a fresh state

    def tick(self, state: VesselState, now: float, act_at: float) -> TickOutput:
        fresh = state.time_s > self._used
        self._without = 0 if fresh else self._without + 1
        stale = self._without >= DEFAULT_STATE_TIMEOUT_TICKS
        trigger = tick_trigger(self.phase, fresh=fresh, stale=stale, ready=True)
        if trigger is not None:
            transition = TRANSITIONS[(self.phase, trigger)]
            self.phase = transition.target
            for effect in transition.effects:
                if effect is Effect.TRACK:
                    self.node.start(state.time_s)
                elif effect is Effect.RESUME:
                    self.node.resume()
                elif effect is Effect.FAILSAFE:
                    self.failsafes += 1
        if TICK_SENDS[self.phase] is Sends.LAW:
            self._used = state.time_s
            return self.node.track(
                state, now, fresh=fresh, armed=True, sampled_at=state.time_s, act_at=act_at
            )
        return self.node.hold(state, now, act_at)


def _integrate(
    truth: Any, disturbance: Any, force: tuple[float, float, float], x: tuple[float, ...],
    t0: float, t1: float, max_step: float,
) -> tuple[float, ...]:  # fmt: skip
    """The true vessel from ``t0`` to ``t1`` [s] with ``force`` held, RK4 steps <= max_step."""
    n = max(1, math.ceil((t1 - t0) / max_step - 1e-9))
    h = (t1 - t0) / n
    f = plant_rhs(truth, disturbance, force)
    for i in range(n):
        x = rk4_step(f, t0 + i * h, x, h)
    return x
