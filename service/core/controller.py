"""One sampled guidance step: observer estimate, backstepping law, saturation, observer update.

The controller is a pure function of its constants, its state ``beta`` (the observer's
auxiliary vector) and its inputs (measured ``eta``, ``nu`` and the reference sample); it returns
the force to hold until the next tick and the next ``beta``.

:meth:`GuidanceController.command` is the one home of "the law, then the saturation". Its
callers: :meth:`GuidanceController.step` (the whole step on an ideal vehicle: the in-process
simulator and the batch study), and the service's two tick paths in :mod:`service.node` (the
undelayed tick and the predicted one), which put the vehicle's model of what it applies
(:mod:`service.core.actuation`) between the saturation and the observer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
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


class LawOutput(NamedTuple):
    """The law's force and its saturation (:meth:`GuidanceController.command`)."""

    tau: Vec3  # after saturation [N, N, N m]
    tau_requested: Vec3  # what the law asked for [N, N, N m]
    eta_e: Vec3  # tracking error, yaw wrapped [m, m, rad]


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

    def command(self, eta: Vec3, nu: Vec3, ref: ReferencePoint, b_hat: Vec3) -> LawOutput:
        """The backstepping law (eqs. 21, 26) with the estimate ``b_hat``, then the per-axis
        saturation to `limits`."""
        out = backstepping(self.law, eta, nu, ref, b_hat)
        return LawOutput(saturate(out.tau, self.limits), out.tau, out.eta_e)

    def step(
        self,
        beta: Vec3,
        eta: Vec3,
        nu: Vec3,
        ref: ReferencePoint,
        apply: Callable[[Vec3], Vec3] | None = None,
    ) -> StepOutput:
        """Compute the force for this tick and advance the observer one period with the force
        applied: the law's (a vehicle that applies what it is sent), or what ``apply`` says
        the vehicle makes of it (its actuators, `service.core.allocation`): eq. 8 integrates
        the force on the hull."""
        obs = self.observer
        b_hat = obs.estimate(beta, nu)
        law = self.command(eta, nu, ref, b_hat)
        applied = law.tau if apply is None else apply(law.tau)
        beta_next = obs.propagate(beta, nu, applied)
        return StepOutput(applied, law.tau_requested, b_hat, law.eta_e, beta_next)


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
