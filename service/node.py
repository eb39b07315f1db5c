"""The control maths of the guidance service's tick, free of sockets, clocks and link flags.

:class:`GuidanceNode` holds what the law needs from one tick to the next: the reference's
start, the observer's state, the forces sent with the time each acts (for the prediction), and
the vehicle's model of what it applies (:mod:`service.core.actuation`). Whether a tick tracks or
holds zero force is the session's decision (:mod:`service.phases`); the node is told, and times
are passed in (the service's monotonic clock in real time, the vehicle's in lockstep).

Each tracking tick: the observer's estimate (eq. 7), the law then its saturation
(:meth:`~service.core.controller.GuidanceController.command`), then the vehicle's model of what
it applies; the observer, the force history and the setpoint all get the applied force, so that
eq. 8 integrates the force that acts on the hull. A disarmed vehicle applies none.

Failsafe and resume: while the session holds zero force the observer is frozen (it would
integrate against a state it does not have). On `resume` it restarts from the estimate it held,
at the new velocity (``beta = b_hat - K0 M nu``), so the force does not jump by ``K0 M`` times the
velocity change that happened meanwhile.

Delayed link (:mod:`service.core.prediction`): given when the state was sampled
(``sampled_at``) and when the force will act (``act_at``), both on the node clock, and with
``guidance.prediction.enabled``, the law runs on the state predicted from ``sampled_at`` to
``act_at`` with the nominal model and the forces already sent, against the reference at
``act_at``; the observer is then kept at the sample times, with the force that was acting on the
vehicle. Without the times (lockstep, clocks not synced or not keeping time) or with prediction
off, the tick is exactly the undelayed one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.types import ForceSetpoint, GuidanceContext, State, Vec3, VesselState
from service.config.guidance import GuidanceConfig
from service.core.actuation import Actuation, AllocatedCommands, Applied, ForceActuation
from service.core.controller import GuidanceController, LawOutput, StepOutput
from service.core.prediction import ForceHistory, Predictor, SampledObserver, clip_horizon
from service.core.reference import ReferencePoint
from service.core.thrusters import RcOverride

DEFAULT_STATE_TIMEOUT_TICKS = 10  # ticks without a new valid state before failsafe
ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class TickOutput:
    """What a tick produced: the setpoint to send and, while tracking, the controller's step.

    The setpoint's force is the one the vehicle applies (its `Actuation`); ``command`` is the
    profile's own command for it (None: the force goes on the wire).
    """

    setpoint: ForceSetpoint
    step: StepOutput | None  # None for a zero-force (failsafe) setpoint
    reference: ReferencePoint | None
    reference_time: float  # time since the reference started [s]
    state: VesselState
    predicted: VesselState | None = None  # the state the law ran on, at act_at (prediction)
    horizon: float = math.nan  # horizon predicted over [s]; NaN without prediction
    horizon_clipped: bool = False  # act_at - sampled_at was outside [0, max_horizon]
    command: RcOverride | AllocatedCommands | None = None
    scaled: bool = False  # the vehicle applies less than the law asked (after saturation)


class GuidanceNode:
    """The law, the observer, the prediction and the forces sent (module notes).

    Parameters
    ----------
    config : GuidanceConfig
        Nominal model, gains, rate, reference and limits.
    b_hat0 : (3,), optional
        Initial disturbance estimate [N, N, N m]; default the configuration's.
    actuation : Actuation, optional
        What the vehicle applies of a force; default all of it (`ForceActuation`).
    """

    def __init__(
        self,
        config: GuidanceConfig,
        b_hat0: Vec3 | None = None,
        actuation: Actuation | None = None,
    ) -> None:
        self.config = config
        self.controller: GuidanceController = config.controller()
        self.actuation: Actuation = actuation if actuation is not None else ForceActuation()
        self._b_hat: Vec3 = config.b_hat0 if b_hat0 is None else b_hat0
        self._beta: Vec3 | None = None  # None: restart from the estimate held at the next tick
        self._eta_e: Vec3 = (math.nan, math.nan, math.nan)
        self._t0: float | None = None  # node clock when the reference started [s]
        self.saturated = False  # the latest tick's force was cut (limits or the vehicle)
        self._law_cut = False  # the latest tick's law force was cut by the limits
        self.seq = 0  # the latest setpoint's sequence number
        self.horizon_clips = 0  # ticks whose horizon was clipped
        # Prediction (issue 11): forces sent with the time they act, observer at sample times.
        self.prediction = config.prediction
        self.history = ForceHistory()
        self._predictor = Predictor(config.nominal, config.period)
        self._sampled_observer = SampledObserver(self.controller.observer)
        self._obs_time: float | None = None  # node-clock sample time of beta (prediction) [s]
        self._obs_nu: Vec3 = ZERO  # velocity sampled then [m/s, m/s, rad/s]

    # What the session tells it -------------------------------------------------------------

    @property
    def reference_start(self) -> float | None:
        """Node clock at which the reference started [s]; None before `start`."""
        return self._t0

    @property
    def started(self) -> bool:
        """True once the reference has started."""
        return self._t0 is not None

    @property
    def b_hat(self) -> Vec3:
        """The latest disturbance estimate [N, N, N m]."""
        return self._b_hat

    @property
    def eta_e(self) -> Vec3:
        """The latest tracking error [m, m, rad] (NaN before tracking)."""
        return self._eta_e

    def start(self, at: float) -> None:
        """The reference starts at node time ``at`` [s]; the observer at the first tick."""
        self._t0 = at
        self.resume()

    def resume(self) -> None:
        """Restart the observer at the next tracking tick from the estimate held."""
        self._beta = None
        self._obs_time = None

    def forget_vehicle(self, *, node_clock_went_back: bool) -> None:
        """The vehicle's clock went back (a new process, or its clock reset): the observer
        restarts from the estimate held; the forces sent are forgotten only where the node
        clock is the vehicle's (lockstep), whose times went back with it. The reference and
        the estimate carry on."""
        self.resume()
        if node_clock_went_back:
            self.history.clear()

    # The tick -------------------------------------------------------------------------------

    def track(
        self,
        state: VesselState,
        now: float,
        *,
        fresh: bool,
        armed: bool,
        sampled_at: float | None = None,
        act_at: float | None = None,
    ) -> TickOutput:
        """A tracking tick at node time ``now`` [s] on ``state`` (``fresh``: newer than the
        previous tick's). With ``sampled_at`` and ``act_at`` [s, node clock] and prediction on,
        the law runs on the state predicted to ``act_at`` (module notes)."""
        assert self._t0 is not None, "track before start"
        if self.prediction.enabled and sampled_at is not None and act_at is not None:
            return self._predicted(state, fresh, armed, now, sampled_at, act_at)
        nu = (state.u, state.v, state.r)
        obs = self.controller.observer
        beta = self._beta if self._beta is not None else obs.initial_beta(nu, self._b_hat)
        self._obs_time = None  # an undelayed tick moves beta to the next tick, not a sample
        t_ref = now - self._t0
        ref = self.config.reference(t_ref)
        b_hat = obs.estimate(beta, nu)
        law = self.controller.command((state.x, state.y, state.psi), nu, ref, b_hat)
        applied = self._apply(law, armed, state.u)
        self._beta = obs.propagate(beta, nu, applied.force)
        self._record(now if act_at is None else act_at, applied.force)
        step = StepOutput(applied.force, law.tau_requested, b_hat, law.eta_e, self._beta)
        return self._emit(now, state, step, applied, ref, t_ref)

    def _predicted(
        self,
        state: VesselState,
        fresh: bool,
        armed: bool,
        now: float,
        sampled_at: float,
        act_at: float,
    ) -> TickOutput:
        """The tracking tick with prediction (module notes of :mod:`service.core.prediction`)."""
        assert self._t0 is not None
        obs = self.controller.observer
        nu = (state.u, state.v, state.r)
        beta = self._beta
        if beta is None or self._obs_time is None:
            # First predicted tick, after a hold or after undelayed ticks: restart the observer
            # at this sample from the estimate held (eq. 7), as on a resume.
            beta = obs.initial_beta(nu, self._b_hat)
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
            x = self._predictor.predict(
                x, self.history.segments(sampled_at, sampled_at + horizon), b_hat
            )
        t_ref = sampled_at + horizon - self._t0
        ref = self.config.reference(t_ref)
        law = self.controller.command((x[0], x[1], x[2]), (x[3], x[4], x[5]), ref, b_hat)
        applied = self._apply(law, armed, x[3])
        self._record(act_at, applied.force)
        self.history.forget_before(self._obs_time if self._obs_time is not None else sampled_at)
        step = StepOutput(applied.force, law.tau_requested, b_hat, law.eta_e, beta)
        predicted = VesselState.of(state.time_s + horizon, x)
        return self._emit(now, state, step, applied, ref, t_ref, predicted, horizon, clipped)

    def hold(self, state: VesselState, now: float, act_at: float | None = None) -> TickOutput:
        """A zero-force tick, flagged failsafe; the observer is frozen until `resume`."""
        self._obs_time = None
        self.seq += 1
        self._record(now if act_at is None else act_at, ZERO)
        t_ref = math.nan if self._t0 is None else now - self._t0
        setpoint = ForceSetpoint.zero_failsafe(now, state.time_s, self.seq)
        return TickOutput(
            setpoint=setpoint, step=None, reference=None, reference_time=t_ref, state=state
        )

    def failsafe_setpoint(self, now: float, state_time: float) -> ForceSetpoint:
        """A zero-force failsafe setpoint with the next ``seq``, outside the tick (e.g. on stop):
        nothing else changes."""
        self.seq += 1
        return ForceSetpoint.zero_failsafe(now, state_time, self.seq)

    # Helpers --------------------------------------------------------------------------------

    def _apply(self, law: LawOutput, armed: bool, surge_speed: float) -> Applied:
        """What the vehicle applies of the law's saturated force (none while disarmed) at
        ``surge_speed`` [m/s]."""
        self._law_cut = armed and law.tau != law.tau_requested
        return self.actuation.apply(law.tau if armed else ZERO, surge_speed)

    def _record(self, act_at: float, tau: Vec3) -> None:
        """Keep the force sent with the time it acts; bound what undelayed ticks keep."""
        self.history.record(act_at, tau)
        if self._obs_time is None:
            self.history.forget_before(act_at - 2.0 * self.prediction.max_horizon)

    def _emit(
        self,
        now: float,
        state: VesselState,
        step: StepOutput,
        applied: Applied,
        ref: ReferencePoint,
        t_ref: float,
        predicted: VesselState | None = None,
        horizon: float = math.nan,
        clipped: bool = False,
    ) -> TickOutput:
        self._b_hat = step.b_hat
        self._eta_e = step.eta_e
        # Cut by the limits, or beyond what the vehicle can make (an allocation's effort weight
        # leaves a hair off the request on every tick: that is not a cut).
        self.saturated = self._law_cut or applied.scaled
        self.seq += 1
        (rx, ry, rpsi), b_hat = ref.pos, step.b_hat
        context = GuidanceContext(
            ref_x=rx, ref_y=ry, ref_psi=rpsi, bhat_surge=b_hat[0], bhat_sway=b_hat[1],
            bhat_yaw=b_hat[2], est_x=state.x, est_y=state.y, est_psi=state.psi, est_u=state.u,
            est_v=state.v, est_r=state.r,
        )  # fmt: skip
        surge, sway, yaw = applied.force
        setpoint = ForceSetpoint(
            time_s=now,
            state_time_s=state.time_s,
            seq=self.seq,
            surge=surge,
            sway=sway,
            yaw=yaw,
            failsafe=False,
            context=context,
            actuators=isinstance(applied.command, AllocatedCommands),
        )
        return TickOutput(
            setpoint=setpoint,
            step=step,
            reference=ref,
            reference_time=t_ref,
            state=state,
            predicted=predicted,
            horizon=horizon,
            horizon_clipped=clipped,
            command=applied.command,
            scaled=applied.scaled,
        )
