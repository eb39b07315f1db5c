"""The sampled closed loop in one process: controller at a fixed rate, plant integrated between.

At tick ``k`` (``t_k = k T``) the controller sees the state, computes ``tau_k``, and the plant
is integrated over ``[t_k, t_k + T]`` with ``tau_k`` held (zero-order hold) under the true,
time-varying disturbance. This is how a real controller runs, and the same sequence the lockstep
SITL reproduces over MAVLink.

The loop works for one vessel (float components) and for a batch (array components, shape (n,))
with the same controller code.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from plant_sim.disturbance import Disturbance
from plant_sim.integrator import integrate
from protocol.types import StateLike
from service.core.controller import GuidanceController, StepOutput
from service.core.model import VesselParameters, vessel_derivative
from service.core.reference import Reference, ReferencePoint

Recorder = Callable[[int, float, StateLike, ReferencePoint, StepOutput, tuple[Any, Any, Any]], None]
"""``recorder(k, t, x, ref, step, b)``: called once per tick with the state at the tick, the
reference sample, the controller's output and the true disturbance at the tick."""
Measurement = Callable[[StateLike], StateLike]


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
    progress: Callable[[int], None] | None = None,
) -> StateLike:
    """Run ``ticks`` control ticks (``t = 0 .. (ticks - 1) T``) and return the state after.

    Parameters
    ----------
    measure : callable, optional
        Maps the true state to what the controller sees (e.g. a heading in [0, 2 pi)).
    progress : callable, optional
        Called with the tick index every 1000 ticks.
    """
    period = controller.period
    x = tuple(x0)
    y = measure(x) if measure else x
    beta = controller.initial_beta(y[3:6], b_hat0)
    for k in range(ticks):
        t = k * period
        y = measure(x) if measure else x
        ref = reference(t)
        out = controller.step(beta, y[0:3], y[3:6], ref)
        recorder(k, t, x, ref, out, disturbance(t))
        beta = out.beta
        x = integrate(plant_rhs(truth, disturbance, out.tau), t, x, period, substeps)
        if progress is not None and k % 1000 == 0:
            progress(k)
    return x
