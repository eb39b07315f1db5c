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
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from plant_sim.closed_loop import plant_rhs
from plant_sim.integrator import rk4_step
from plant_sim.scenario import Scenario
from protocol.types import VesselState
from service.node import DEFAULT_STATE_TIMEOUT_TICKS, GuidanceNode, TickOutput
from service.phases import TICK_SENDS, TRANSITIONS, Effect, Phase, Sends, tick_trigger
from service.record.timeseries import COLUMNS, Timeseries, row

NS = 1_000_000_000  # [ns/s]
_SETPOINT, _PROBE, _TIMEOUT, _SAMPLE, _STATE, _TICK = range(6)  # event order at one instant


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
    ticker = _Ticker(node)
    rng = random.Random(link.seed)
    truth, disturbance = scenario.truth, scenario.disturbance()
    period_ns = _ns(g.period)
    sample_ns = _ns(1.0 / (link.state_rate or scenario.state_rate))
    end_ns = _ns(scenario.duration if duration is None else duration)
    max_step = g.period / scenario.substeps  # [s]
    timeout_ns = _ns(scenario.setpoint_timeout)

    def delay_ns(nominal: float) -> int | None:
        if link.loss > 0.0 and rng.random() < link.loss:
            return None
        jitter = rng.uniform(-link.jitter, link.jitter) if link.jitter > 0.0 else 0.0
        return _ns(max(0.0, nominal + jitter))

    events: list[tuple[int, int, int, Any]] = []
    counter = 0

    def push(t: int, kind: int, data: Any = None) -> None:
        nonlocal counter
        counter += 1
        heapq.heappush(events, (t, kind, counter, data))

    push(0, _SAMPLE)
    push(_ns(link.phase), _TICK)
    x: tuple[float, ...] = (*scenario.eta0, *scenario.nu0)
    now_ns = 0
    force = (0.0, 0.0, 0.0)  # applied by the vehicle [N, N, N m]
    held_seq = 0
    latest: VesselState | None = None
    rows: list[tuple[float, ...]] = []
    horizons: list[float] = []
    errors: list[float] = []
    probes: dict[int, tuple[int, float, float]] = {}  # seq -> (row index, x_hat, y_hat)
    timeouts = lost_states = lost_setpoints = 0
    while events:
        t_ns, kind, _, data = heapq.heappop(events)
        if t_ns > end_ns:
            break
        if t_ns > now_ns:
            x = _integrate(truth, disturbance, force, x, now_ns / NS, t_ns / NS, max_step)
            now_ns = t_ns
        t = t_ns / NS
        if kind == _SETPOINT:
            seq, tau = data
            if seq > held_seq:
                held_seq, force = seq, tau
                push(t_ns + timeout_ns, _TIMEOUT, seq)
        elif kind == _TIMEOUT:
            if data == held_seq and force != (0.0, 0.0, 0.0):
                force = (0.0, 0.0, 0.0)
                timeouts += 1
        elif kind == _PROBE:
            k_row, xh, yh = probes.pop(data)
            errors[k_row] = math.hypot(x[0] - xh, x[1] - yh)
        elif kind == _SAMPLE:
            push(t_ns + sample_ns, _SAMPLE)
            d = delay_ns(link.up)
            if d is None:
                lost_states += 1
            else:
                push(t_ns + d, _STATE, VesselState(t, *x))
        elif kind == _STATE:
            if latest is None or data.time_s > latest.time_s:
                latest = data
        elif kind == _TICK:
            push(t_ns + period_ns, _TICK)
            act_ns = t_ns + _ns(link.down)
            if latest is None:
                continue
            out = ticker.tick(latest, t, act_ns / NS)
            sp = out.setpoint
            tau = (0.0, 0.0, 0.0) if sp.failsafe else (sp.surge, sp.sway, sp.yaw)
            d = delay_ns(link.down)
            if d is None:
                lost_setpoints += 1
            else:
                push(t_ns + d, _SETPOINT, (sp.seq, tau))
            assert node.reference_start is not None  # set by the first tick that sends
            ref = config.reference(t - node.reference_start)
            b = disturbance(t)
            b_hat = out.step.b_hat if out.step is not None else (math.nan,) * 3
            rows.append(row(t=t, state=x, reference=ref.pos, tau=force, b=b, b_hat=b_hat))
            horizons.append(out.horizon)
            errors.append(math.nan)
            if out.predicted is not None and d is not None:
                probes[sp.seq] = (len(rows) - 1, out.predicted.x, out.predicted.y)
                push(act_ns, _PROBE, sp.seq)
    data = np.array(rows, dtype=float).reshape(-1, len(COLUMNS))
    return DelayedRun(
        timeseries=Timeseries(data),
        horizon=np.array(horizons),
        prediction_error=np.array(errors),
        failsafes=ticker.failsafes,
        timeouts=timeouts,
        horizon_clips=node.horizon_clips,
        lost_states=lost_states,
        lost_setpoints=lost_setpoints,
    )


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
