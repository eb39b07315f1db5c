"""The sampled closed loop in one process: controller at a fixed rate, plant integrated between.

At tick ``k`` (``t_k = k T``) the controller sees the state, computes ``tau_k``, and the plant
is integrated over ``[t_k, t_k + T]`` with ``tau_k`` held (zero-order hold) under the true,
time-varying disturbance. This is how a real controller runs, and the same sequence the lockstep
SITL reproduces over MAVLink.

The loop works for one vessel (float components) and for a batch (array components, shape (n,))
with the same controller code.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol

from plant_sim.actuators import ActuatorFault, ActuatorPlant
from plant_sim.disturbance import Disturbance
from plant_sim.integrator import integrate, rk4_step
from plant_sim.scenario import Scenario
from plant_sim.sensors import QUANTITIES, SensorSuite
from protocol.types import StateLike, Vec3
from service.core.actuation import AllocatedActuation
from service.core.allocation import Allocated, Allocator
from service.core.controller import GuidanceController, StepOutput
from service.core.estimator import Observation, StateEstimator
from service.core.model import VesselParameters, vessel_derivative
from service.core.reference import Reference, ReferencePoint


class TickRecord(NamedTuple):
    """What a recorder is given once per tick."""

    k: int  # tick index
    t: float  # [s] its time
    x: StateLike  # the true state at the tick
    ref: ReferencePoint  # the reference sample
    out: StepOutput  # the controller's output
    b: tuple[Any, Any, Any]  # [N, N, N m] the true disturbance at the tick
    estimate: StateLike | None = None  # what the controller saw, with an estimator
    measured: tuple[float, float, float] | None = None  # the pose measured for it (NaN: none)
    allocated: Allocated | None = None  # the actuators' commands for it, with actuators


Recorder = Callable[[TickRecord], None]
Measurement = Callable[[StateLike], StateLike]


class Estimating(Protocol):
    """What the loop sees the vessel through: :class:`Estimation` for one vessel, one per
    vessel for a batch (``plant_sim.batch``)."""

    measured: Any  # the tick's newest x, y, psi measured (NaN where none)

    def sample(self, t: float, x: StateLike) -> None: ...
    def estimate(self) -> StateLike: ...
    def advance(self, out: StepOutput) -> None: ...


def plant_rhs(
    truth: VesselParameters, disturbance: Disturbance, tau: tuple[Any, Any, Any]
) -> Callable[[float, StateLike], StateLike]:
    """``x_dot = f(t, x)`` of the true vessel with ``tau`` held and ``b(t)`` added."""

    def f(t: float, x: StateLike) -> StateLike:
        b0, b1, b2 = disturbance(t)
        return vessel_derivative(truth, x, (tau[0] + b0, tau[1] + b1, tau[2] + b2))

    return f


def run_closed_loop(
    controller: GuidanceController,
    reference: Reference,
    truth: VesselParameters,
    disturbance: Disturbance,
    x0: StateLike,
    b_hat0: tuple[Any, Any, Any],
    ticks: int,
    recorder: Recorder,
    *,
    substeps: int = 1,
    measure: Measurement | None = None,
    estimation: Estimating | None = None,
    actuation: AllocatedActuation | None = None,
    actuator_faults: Sequence[ActuatorFault] = (),
    progress: Callable[[int], None] | None = None,
) -> StateLike:
    """Run ``ticks`` control ticks (``t = 0 .. (ticks - 1) T``) and return the state after.

    Parameters
    ----------
    measure : callable, optional
        Maps the true state to what the controller sees (e.g. a heading in [0, 2 pi)).
    estimation : Estimation, optional
        Sensors sampled at every physics step and the estimator the controller sees through
        (instead of ``measure``).
    actuation : AllocatedActuation, optional
        The service's allocation: the hull gets what the actuators make following its
        commands (`plant_sim.actuators`), less those ``actuator_faults`` fail.
    progress : callable, optional
        Called with the tick index every 1000 ticks.
    """
    period = controller.period
    plant = (
        None if actuation is None else ActuatorPlant(actuation.allocator.actuators, actuator_faults)
    )
    h = period / substeps
    x = tuple(x0)
    y = measure(x) if measure else x
    beta = controller.initial_beta(y[3:6], b_hat0)
    for k in range(ticks):
        t = k * period
        if estimation is not None:
            estimation.sample(t, x)
            y = estimation.estimate()
        else:
            y = measure(x) if measure else x
        ref = reference(t)
        apply = None if actuation is None else _applying(actuation, float(y[3]))
        out = controller.step(beta, y[0:3], y[3:6], ref, apply)
        recorder(TickRecord(
            k=k, t=t, x=x, ref=ref, out=out, b=disturbance(t),
            estimate=None if estimation is None else y,
            measured=None if estimation is None else estimation.measured,
            allocated=None if actuation is None else actuation.last,
        ))  # fmt: skip
        beta = out.beta
        f = plant_rhs(truth, disturbance, out.tau)
        if estimation is None and plant is None:
            x = integrate(f, t, x, period, substeps)
        else:
            if estimation is not None:
                estimation.advance(out)
            if plant is not None and actuation is not None and actuation.last is not None:
                plant.command(actuation.last.commands)
            for s in range(substeps):  # the sensors see every physics step
                ts = t + s * h
                if s > 0 and estimation is not None:
                    estimation.sample(ts, x)
                if plant is not None:  # the force the actuators make as they follow
                    f = plant_rhs(truth, disturbance, plant.step(ts, h, float(x[3])))
                x = rk4_step(f, ts, x, h)
        if progress is not None and k % 1000 == 0:
            progress(k)
    return x


class Estimation:
    """Sensors on the true vessel and the service's estimator on what they deliver.

    Parameters
    ----------
    sensors : SensorSuite
        What the vessel's instruments give.
    estimator : StateEstimator
        The service's filter, started at the run's initial estimate.
    """

    def __init__(self, sensors: SensorSuite, estimator: StateEstimator) -> None:
        self.sensors, self.estimator = sensors, estimator
        self._arrived: list[Observation] = []
        self.measured = (math.nan, math.nan, math.nan)  # the tick's newest x, y, psi measured

    def sample(self, t: float, x: StateLike) -> None:
        """The sensors at physics step ``t`` [s] of the true state ``x``."""
        for m in self.sensors.step(t, x):
            components = tuple(QUANTITIES.index(q) for q in m.measures)
            self._arrived.append(Observation(m.taken_at, components, m.values, m.sigma))

    def estimate(self) -> StateLike:
        """What arrived since the last tick fused: the estimate the tick uses."""
        pose = [math.nan, math.nan, math.nan]
        for obs in sorted(self._arrived, key=lambda o: o.taken_at):
            for i, value in zip(obs.components, obs.values, strict=True):
                if i < len(pose):
                    pose[i] = value
        self.measured = (pose[0], pose[1], pose[2])
        self.estimator.fuse(self._arrived)
        self._arrived = []
        return self.estimator.output

    def advance(self, out: StepOutput) -> None:
        """The tick's applied force and disturbance estimate act until the next tick."""
        self.estimator.advance(out.tau, out.b_hat)


def _applying(actuation: AllocatedActuation, surge_speed: float) -> Callable[[Vec3], Vec3]:
    """What the service's allocation makes of a force at ``surge_speed`` [m/s] (the state the
    tick uses): the force its commands make, fed to the observer (eq. 8); the hull gets what
    the actuators make as they follow those commands."""
    return lambda tau: actuation.apply(tau, surge_speed).force


def tick_count(duration: float, period: float) -> int:
    """Ticks at ``t = 0, T, ..., duration`` (both ends included)."""
    return round(duration / period) + 1


def run_scenario(
    scenario: Scenario,
    recorder: Recorder,
    *,
    seconds: float | None = None,
    disturbance: Disturbance | None = None,
    x0: StateLike | None = None,
    measure: Measurement | None = None,
    estimation: Estimating | None = None,
    actuation: AllocatedActuation | None = None,
    progress: Callable[[int], None] | None = None,
) -> StateLike:
    """Run ``scenario``'s closed loop for ``seconds`` (default its duration) and return the
    state after; ``disturbance`` and ``x0`` replace the scenario's (a batch's arrays). With
    ``guidance.actuators`` the law's force goes through the service's allocation
    (`AllocatedActuation`; or ``actuation``'s, to reach it during the run)."""
    g = scenario.guidance
    return run_closed_loop(
        g.controller(),
        g.reference,
        scenario.truth,
        disturbance if disturbance is not None else scenario.disturbance(),
        x0 if x0 is not None else (*scenario.eta0, *scenario.nu0),
        scenario.b_hat0,
        tick_count(scenario.duration if seconds is None else seconds, g.period),
        recorder,
        substeps=scenario.substeps,
        measure=measure,
        estimation=estimation,
        actuation=actuation
        if actuation is not None or g.actuators is None
        else AllocatedActuation(Allocator(g.actuators, g.period)),
        actuator_faults=scenario.actuator_faults,
        progress=progress,
    )
