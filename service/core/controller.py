"""One sampled guidance step: observer estimate, backstepping law, saturation, observer update.

The controller is a pure function of its constants, its state ``beta`` (the observer's
auxiliary vector) and its inputs (measured ``eta``, ``nu`` and the reference sample); it returns
the force to hold until the next tick and the next ``beta``. The in-process simulator, the
batch study, the lockstep SITL and the real-time service all call :meth:`GuidanceController.step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from protocol.types import Mat3
from protocol.types import Vec3Like as Vec3
from service.core.backstepping import BacksteppingLaw, backstepping
from service.core.model import VesselParameters
from service.core.observer import DisturbanceObserver
from service.core.reference import ReferencePoint

NO_LIMITS: tuple[float, float, float] = (math.inf, math.inf, math.inf)


class StepOutput(NamedTuple):
    """Result of one controller step."""

    tau: Vec3  # force to apply (after saturation) [N, N, N m]
    tau_requested: Vec3  # force the law asked for [N, N, N m]
    b_hat: Vec3  # disturbance estimate used [N, N, N m]
    eta_e: Vec3  # tracking error, yaw wrapped [m, m, rad]
    beta: Vec3  # observer state for the next tick


@dataclass(frozen=True, slots=True)
class GuidanceController:
    """The disturbance-observer backstepping controller at a fixed sample period."""

    law: BacksteppingLaw
    observer: DisturbanceObserver
    limits: tuple[float, float, float] = NO_LIMITS  # |tau| per axis [N, N, N m]; inf = none

    @classmethod
    def create(
        cls,
        model: VesselParameters,
        C1: Mat3,
        C2: Mat3,
        K0: Mat3,
        period: float,
        limits: tuple[float, float, float] = NO_LIMITS,
    ) -> GuidanceController:
        """Build the controller's constants for a nominal model, gains and period [s]."""
        return cls(
            BacksteppingLaw(model, C1, C2),
            DisturbanceObserver.create(model, K0, period),
            limits,
        )

    @property
    def period(self) -> float:
        """Sample period [s]."""
        return self.observer.period

    def initial_beta(self, nu: Vec3, b_hat: Vec3 = (0.0, 0.0, 0.0)) -> Vec3:
        """Observer state that starts the estimate at ``b_hat``."""
        return self.observer.initial_beta(nu, b_hat)

    def step(self, beta: Vec3, eta: Vec3, nu: Vec3, ref: ReferencePoint) -> StepOutput:
        """Compute the force for this tick and advance the observer one period."""
        obs = self.observer
        b_hat = obs.estimate(beta, nu)
        out = backstepping(self.law, eta, nu, ref, b_hat)
        tau = saturate(out.tau, self.limits)
        return StepOutput(tau, out.tau, b_hat, out.eta_e, obs.propagate(beta, nu, tau))


def saturate(tau: Vec3, limits: tuple[float, float, float]) -> Vec3:
    """Clip each axis of ``tau`` to ``[-limit, limit]`` (no-op for infinite limits)."""
    if limits is NO_LIMITS:
        return tau
    if isinstance(tau[0], float):
        return (
            max(-limits[0], min(limits[0], tau[0])),
            max(-limits[1], min(limits[1], tau[1])),
            max(-limits[2], min(limits[2], tau[2])),
        )
    return (
        np.clip(tau[0], -limits[0], limits[0]),
        np.clip(tau[1], -limits[1], limits[1]),
        np.clip(tau[2], -limits[2], limits[2]),
    )
