"""The guidance service's behaviour, free of sockets and clocks.

:class:`GuidanceNode` decides, at each control tick, what to send the vehicle: nothing while it
waits for the vehicle and its first valid state, a force setpoint while tracking, a zero-force
failsafe setpoint when the state has gone stale. Times are passed in (the service's monotonic
clock in real time, the vehicle's clock in lockstep), so the same logic is tested without a
network and runs unchanged in both modes.

Failsafe and resume: with no new valid state for ``state_timeout_ticks`` ticks the node
commands zero force and stops updating the observer (it would integrate against a state it does
not have). When fresh state returns, the observer is restarted from the estimate it held, at
the new velocity (``beta = b_hat - K0 M nu``), so the force does not jump by ``K0 M`` times the
velocity change that happened during the outage.

Delayed link (issue 11, :mod:`service.core.prediction`): when the runtime tells a tick when
its state was sampled (``sampled_at``) and when its force will act (``act_at``), both on the node
clock, and ``guidance.prediction.enabled`` is set, the law runs on the state predicted from
``sampled_at`` to ``act_at`` with the nominal model and the forces already sent, against the
reference at ``act_at``; the observer is then kept at the sample times, with the force that was
acting on the vehicle. Without the times (lockstep, clocks not yet synced) or with prediction
off, the tick is exactly the undelayed one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.types import (
    ForceSetpoint,
    GuidanceContext,
    GuidanceMode,
    GuidanceStatus,
    GuidanceStatusFlags,
    Vec3,
    VesselState,
)
from service.config.guidance import GuidanceConfig
from service.core.backstepping import backstepping
from service.core.controller import GuidanceController, StepOutput, saturate
from service.core.prediction import (
    ForceHistory,
    Predictor,
    SampledObserver,
    Segment,
    State,
    clip_horizon,
)
from service.core.reference import ReferencePoint

DEFAULT_STATE_TIMEOUT_TICKS = 10  # ticks without a new valid state before failsafe


@dataclass(frozen=True, slots=True)
class TickOutput:
    """What a tick produced: the setpoint to send and, while tracking, the controller's step."""

    setpoint: ForceSetpoint
    step: StepOutput | None  # None for a failsafe setpoint
    reference: ReferencePoint | None
    reference_time: float  # time since the reference started [s]
    state: VesselState
    predicted: VesselState | None = None  # the state the law ran on, at act_at (prediction)
    horizon: float = math.nan  # horizon predicted over [s]; NaN without prediction
    horizon_clipped: bool = False  # act_at - sampled_at was outside [0, max_horizon]


class GuidanceNode:
    """Mode logic, observer bookkeeping and setpoint sequencing of the guidance service.

    Parameters
    ----------
    config : GuidanceConfig
        Nominal model, gains, rate, reference and limits.
    state_timeout_ticks : int
        Ticks without a new valid state after which the node fails safe.
    b_hat0 : (3,), optional
        Initial disturbance estimate [N, N, N m]; default the configuration's.
    wait_for_armed : bool
        Start the reference only once the vehicle reports itself armed (when the service arms
        it), so the first ticks are not spent commanding a vehicle that ignores them.
    """

    def __init__(
        self,
        config: GuidanceConfig,
        state_timeout_ticks: int = DEFAULT_STATE_TIMEOUT_TICKS,
        b_hat0: Vec3 | None = None,
        wait_for_armed: bool = False,
    ) -> None:
        if state_timeout_ticks < 1:
            raise ValueError(f"state_timeout_ticks must be at least 1, got {state_timeout_ticks}")
        self.config = config
        self.controller: GuidanceController = config.controller()
        self.state_timeout_ticks = state_timeout_ticks
        self.wait_for_armed = wait_for_armed
        self.mode = GuidanceMode.WAITING_FOR_VEHICLE
        self.vehicle_armed = False
        self.vehicle_connected = False
        self._b_hat0: Vec3 = config.b_hat0 if b_hat0 is None else b_hat0
        self._state: VesselState | None = None
        self._state_received = math.nan  # node clock when the latest state arrived [s]
        self._used_state_time = -math.inf  # time_s of the last state a tick consumed
        self._ticks_without_state = 0
        self._beta: Vec3 | None = None
        self._b_hat: Vec3 = self._b_hat0
        self._eta_e: Vec3 = (math.nan, math.nan, math.nan)
        self._t0: float | None = None  # node clock when the reference started [s]
        self._saturated = False
        self.seq = 0
        self.ticks = 0
        self.overruns = 0
        self.rejected = 0
        self.rejected_signature = 0  # of ``rejected``: by MAVLink 2 signing
        self.failsafe_events = 0
        # Prediction (issue 11): forces sent with the time they act, observer at sample times.
        self.prediction = config.prediction
        self.history = ForceHistory()
        self._predictor = Predictor(config.nominal, config.period)
        self._sampled_observer = SampledObserver(self.controller.observer)
        self._obs_time: float | None = None  # node-clock sample time of beta (prediction) [s]
        self._obs_nu: Vec3 = (0.0, 0.0, 0.0)  # velocity sampled then [m/s, m/s, rad/s]
        self.horizon_clips = 0  # ticks whose horizon was clipped

    # Inputs -------------------------------------------------------------------------------

    def on_vehicle_heartbeat(self, armed: bool) -> None:
        """The target vehicle's HEARTBEAT arrived (``armed`` from its base mode)."""
        self.vehicle_connected = True
        self.vehicle_armed = armed
        if self.mode == GuidanceMode.WAITING_FOR_VEHICLE:
            self.mode = GuidanceMode.WAITING_FOR_STATE

    def on_vehicle_lost(self) -> None:
        """No HEARTBEAT from the vehicle within the link timeout."""
        self.vehicle_connected = False

    def on_vehicle_restart(self) -> None:
        """The vehicle restarted (its clock went back): forget its old states so that states on
        its new clock are accepted. The next one resumes tracking as after a failsafe (the
        observer restarts from its estimate at the new velocity); the reference, the estimate,
        ``seq`` and the counters carry on."""
        self._state = None
        self._state_received = math.nan
        self._used_state_time = -math.inf
        self._beta = None
        self._obs_time = None
        self.history.clear()

    def on_state(self, state: VesselState, now: float) -> bool:
        """A decoded, validated state arrived at node time ``now``.

        Returns False (and counts it) for a state older than the latest one: out of order or
        duplicated on the link.
        """
        if self._state is not None and state.time_s <= self._state.time_s:
            self.rejected += 1
            return False
        self._state = state
        self._state_received = now
        return True

    def on_rejected(self) -> None:
        """A message failed decoding or validation."""
        self.rejected += 1

    def on_signature_rejected(self) -> None:
        """A message failed MAVLink 2 signing (counted in ``rejected`` too)."""
        self.rejected += 1
        self.rejected_signature += 1

    def on_overrun(self, missed: int = 1) -> None:
        """The caller missed ``missed`` tick deadlines."""
        self.overruns += missed

    # The tick ------------------------------------------------------------------------------

    @property
    def reference_start(self) -> float | None:
        """Node clock at which the reference started [s]; None before the first tick."""
        return self._t0

    @property
    def started(self) -> bool:
        """True once the reference has started (at the first valid state)."""
        return self._t0 is not None

    def tick(
        self, now: float, *, sampled_at: float | None = None, act_at: float | None = None
    ) -> TickOutput | None:
        """Run one control tick at node time ``now`` [s]; None when nothing is to be sent.

        Parameters
        ----------
        now : float
            Node clock at the tick [s].
        sampled_at : float, optional
            Node clock when the vehicle sampled the latest state [s].
        act_at : float, optional
            Node clock when this tick's force will start to act on the vehicle [s].

        With both times and ``guidance.prediction.enabled``, the law runs on the state
        predicted to ``act_at`` and the reference at ``act_at - t0`` (module notes); otherwise
        the tick is the undelayed one (law on the measured state, reference at ``now - t0``).
        """
        state = self._state
        if self.mode == GuidanceMode.WAITING_FOR_VEHICLE or state is None:
            return None
        if self._t0 is None and self.wait_for_armed and not self.vehicle_armed:
            return None
        self.ticks += 1
        fresh = state.time_s > self._used_state_time
        self._ticks_without_state = 0 if fresh else self._ticks_without_state + 1
        if self._t0 is None:
            # The reference starts at the first valid state: at its sample time when known.
            self._t0 = now if sampled_at is None else sampled_at
            self._beta = self.controller.initial_beta((state.u, state.v, state.r), self._b_hat0)
        if self._ticks_without_state >= self.state_timeout_ticks:
            if self.mode != GuidanceMode.FAILSAFE:
                self.failsafe_events += 1
            self.mode = GuidanceMode.FAILSAFE
            self.seq += 1
            self._obs_time = None  # the observer is frozen; it restarts on resume
            self._record(now if act_at is None else act_at, (0.0, 0.0, 0.0))
            return TickOutput(
                ForceSetpoint.zero_failsafe(now, state.time_s, self.seq),
                None,
                None,
                now - self._t0,
                state,
            )
        nu = (state.u, state.v, state.r)
        if self.mode == GuidanceMode.FAILSAFE or self._beta is None:
            # Resume: keep the estimate, restart the observer at the new velocity.
            self._beta = self.controller.initial_beta(nu, self._b_hat)
        self.mode = GuidanceMode.TRACKING
        self._used_state_time = state.time_s
        if self.prediction.enabled and sampled_at is not None and act_at is not None:
            return self._predicted_tick(state, fresh, now, sampled_at, act_at)
        self._obs_time = None  # an undelayed tick moves beta to the next tick, not a sample
        t_ref = now - self._t0
        ref = self.config.reference(t_ref)
        out = self.controller.step(self._beta, (state.x, state.y, state.psi), nu, ref)
        tau = out.tau
        if not self.vehicle_armed:
            # A disarmed vehicle applies no force; the observer must see what is applied.
            tau = (0.0, 0.0, 0.0)
            out = out._replace(beta=self.controller.observer.propagate(self._beta, nu, tau))
        self._beta = out.beta
        self._record(now if act_at is None else act_at, tau)
        return self._emit(now, state, out, tau, ref, t_ref)

    def _predicted_tick(
        self, state: VesselState, fresh: bool, now: float, sampled_at: float, act_at: float
    ) -> TickOutput:
        """The tracking tick with prediction (module notes of :mod:`service.core.prediction`)."""
        assert self._t0 is not None
        ctrl, obs = self.controller, self.controller.observer
        nu = (state.u, state.v, state.r)
        beta = self._beta
        if beta is None or self._obs_time is None:
            # First predicted tick, after a failsafe or after undelayed ticks: restart the
            # observer at this sample from the estimate held (eq. 7), as on a resume.
            beta = ctrl.initial_beta(nu, self._b_hat)
            self._obs_time, self._obs_nu = sampled_at, nu
        elif fresh and sampled_at > self._obs_time:
            # Eq. 8 from the previous sample to this one, with the force the vehicle had.
            segments = self.history.segments(self._obs_time, sampled_at)
            beta = self._sampled_observer.advance(beta, self._obs_nu, segments)
            self._obs_time, self._obs_nu = sampled_at, nu
        self._beta = beta
        b_hat = obs.estimate(beta, nu)
        horizon, clipped = clip_horizon(act_at - sampled_at, self.prediction.max_horizon)
        self.horizon_clips += clipped
        x: State = (state.x, state.y, state.psi, state.u, state.v, state.r)
        if horizon > 0.0:
            x = self._predictor.predict(x, self.segments(sampled_at, horizon), b_hat)
        t_ref = sampled_at + horizon - self._t0
        ref = self.config.reference(t_ref)
        law = backstepping(ctrl.law, (x[0], x[1], x[2]), (x[3], x[4], x[5]), ref, b_hat)
        tau = saturate(law.tau, ctrl.limits)
        out = StepOutput(tau, law.tau, b_hat, law.eta_e, beta)
        if not self.vehicle_armed:
            tau = (0.0, 0.0, 0.0)  # a disarmed vehicle applies no force
        self._record(act_at, tau)
        self.history.forget_before(sampled_at if self._obs_time is None else self._obs_time)
        predicted = VesselState(state.time_s + horizon, *x)
        return self._emit(now, state, out, tau, ref, t_ref, predicted, horizon, clipped)

    def segments(self, sampled_at: float, horizon: float) -> list[Segment]:
        """The forces acting over ``[sampled_at, sampled_at + horizon]`` (``horizon > 0``)."""
        return self.history.segments(sampled_at, sampled_at + horizon)

    def _record(self, act_at: float, tau: Vec3) -> None:
        """Keep the force sent with the time it acts; bound what undelayed ticks keep."""
        self.history.record(act_at, tau)
        if self._obs_time is None:
            self.history.forget_before(act_at - 2.0 * self.prediction.max_horizon)

    def _emit(
        self,
        now: float,
        state: VesselState,
        out: StepOutput,
        tau: Vec3,
        ref: ReferencePoint,
        t_ref: float,
        predicted: VesselState | None = None,
        horizon: float = math.nan,
        clipped: bool = False,
    ) -> TickOutput:
        self._b_hat = out.b_hat
        self._eta_e = out.eta_e
        self._saturated = out.tau != out.tau_requested
        self.seq += 1
        (rx, ry, rpsi), b_hat = ref.pos, out.b_hat
        context = GuidanceContext(rx, ry, rpsi, b_hat[0], b_hat[1], b_hat[2])
        sp = ForceSetpoint(now, state.time_s, self.seq, tau[0], tau[1], tau[2], False, context)
        return TickOutput(sp, out, ref, t_ref, state, predicted, horizon, clipped)

    def failsafe_setpoint(self, now: float) -> ForceSetpoint:
        """A zero-force failsafe setpoint with the next ``seq``, outside the tick (e.g. on stop).

        Its ``state_time_s`` is that of the latest state (0 before the first); the mode, the
        observer and the tick count are left as they are.
        """
        self.seq += 1
        state_time = self._state.time_s if self._state is not None else 0.0
        return ForceSetpoint.zero_failsafe(now, state_time, self.seq)

    # Reporting -----------------------------------------------------------------------------

    def state_age(self, now: float) -> float:
        """Age of the latest state on the node clock [s] (NaN before the first)."""
        return now - self._state_received if self._state is not None else math.nan

    def status(self, now: float) -> GuidanceStatus:
        """The GUIDANCE_STATUS to report at node time ``now``."""
        flags = GuidanceStatusFlags(0)
        if self.vehicle_armed:
            flags |= GuidanceStatusFlags.ARMED
        if self.vehicle_connected:
            flags |= GuidanceStatusFlags.VEHICLE_CONNECTED
        if self._state is not None and self.mode == GuidanceMode.TRACKING:
            flags |= GuidanceStatusFlags.STATE_VALID
        if self._saturated:
            flags |= GuidanceStatusFlags.SATURATED
        age = self.state_age(now)
        return GuidanceStatus(
            time_s=now,
            mode=self.mode,
            flags=flags,
            err_x=self._eta_e[0],
            err_y=self._eta_e[1],
            err_psi=self._eta_e[2],
            bhat_surge=self._b_hat[0],
            bhat_sway=self._b_hat[1],
            bhat_yaw=self._b_hat[2],
            overruns=self.overruns,
            state_age=max(age, 0.0) if not math.isnan(age) else age,
            ticks=self.ticks,
            rejected=self.rejected,
            rejected_signature=self.rejected_signature,
        )
