"""Disturbance observer (paper eqs. 7-8), sampled.

::

    b_hat    = beta + K0 M nu                                        (7)
    beta_dot = -K0 beta - K0 ( -C(nu) nu - D(nu) nu + tau + K0 M nu )  (8)

so that ``b_hat_dot = K0 (b - b_hat)`` (eq. 10) without measuring acceleration.

Sampled implementation: between two control ticks the bracket ``w = -n(nu) + tau + K0 M nu`` is
held at its value at the tick (tau is held by the zero-order hold anyway), and eq. 8 is then a
linear ODE in beta that is integrated exactly::

    beta[k+1] = Phi beta[k] + (Phi - I) w[k],     Phi = expm(-K0 T)

``Phi`` is computed once per (K0, T). ``tau`` must be the force actually applied over the
interval, after any saturation; otherwise the estimate absorbs the saturation error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.types import Mat3
from protocol.types import Vec3Like as Vec3
from service.core.model import VesselParameters, coriolis_damping_force, mass_matrix
from service.core.vec3 import as_mat3, matvec


@dataclass(frozen=True, slots=True)
class DisturbanceObserver:
    """Observer constants for one nominal model, gain and sample period.

    Use :meth:`create`; the fields are derived once there.
    """

    model: VesselParameters
    K0: Mat3  # observer gain [1/s]
    period: float  # sample period T [s]
    K0M: Mat3  # K0 M [kg/s]
    phi: Mat3  # expm(-K0 T)
    gamma: Mat3  # expm(-K0 T) - I

    @classmethod
    def create(cls, model: VesselParameters, K0: Mat3, period: float) -> DisturbanceObserver:
        """Precompute the observer's constants."""
        # Imported here: scipy.linalg is a third of a command's start-up, which a mistake in
        # its arguments or files should not wait for.
        import scipy.linalg

        k0 = np.array(K0, dtype=float)
        phi = scipy.linalg.expm(-k0 * period)
        return cls(
            model=model,
            K0=K0,
            period=period,
            K0M=as_mat3(k0 @ mass_matrix(model)),
            phi=as_mat3(phi),
            gamma=as_mat3(phi - np.eye(3)),
        )

    def initial_beta(self, nu: Vec3, b_hat: Vec3) -> Vec3:
        """The ``beta`` that makes the estimate equal ``b_hat`` at velocity ``nu`` (eq. 7)."""
        k0, k1, k2 = matvec(self.K0M, nu[0], nu[1], nu[2])
        return (b_hat[0] - k0, b_hat[1] - k1, b_hat[2] - k2)

    def estimate(self, beta: Vec3, nu: Vec3) -> Vec3:
        """``b_hat = beta + K0 M nu`` (eq. 7) [N, N, N m]."""
        k0, k1, k2 = matvec(self.K0M, nu[0], nu[1], nu[2])
        return (beta[0] + k0, beta[1] + k1, beta[2] + k2)

    def propagate(self, beta: Vec3, nu: Vec3, tau_applied: Vec3) -> Vec3:
        """``beta`` one period later, eq. 8 integrated with ``w`` held (see module notes)."""
        w0, w1, w2 = self._bracket(nu, tau_applied)
        p0, p1, p2 = matvec(self.phi, beta[0], beta[1], beta[2])
        g0, g1, g2 = matvec(self.gamma, w0, w1, w2)
        return (p0 + g0, p1 + g1, p2 + g2)

    def _bracket(self, nu: Vec3, tau_applied: Vec3) -> Vec3:
        """``w = -C(nu) nu - D(nu) nu + tau + K0 M nu``, the bracket of eq. 8."""
        u, v, r = nu
        n0, n1, n2 = coriolis_damping_force(self.model, u, v, r)
        k0, k1, k2 = matvec(self.K0M, u, v, r)
        return (tau_applied[0] - n0 + k0, tau_applied[1] - n1 + k1, tau_applied[2] - n2 + k2)

    def beta_derivative(self, beta: Vec3, nu: Vec3, tau_applied: Vec3) -> Vec3:
        """``beta_dot`` of eq. 8 in continuous time (what :meth:`propagate` integrates)."""
        w0, w1, w2 = self._bracket(nu, tau_applied)
        a0, a1, a2 = matvec(self.K0, beta[0] + w0, beta[1] + w1, beta[2] + w2)
        return (-a0, -a1, -a2)
