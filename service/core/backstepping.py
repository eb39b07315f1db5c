"""Backstepping trajectory-tracking law (paper eqs. 15-26).

::

    eta_e    = eta - eta_d                        (15)  yaw component wrapped to (-pi, pi]
    chi1     = R(psi)^T ( -C1 eta_e + eta_d_dot )  (21)
    chi_e    = nu - chi1                           (16)
    chi1_dot = -S(r) chi1 + R(psi)^T ( -C1 (R(psi) nu - eta_d_dot) + eta_d_ddot )
    tau      = C(nu) nu + D(nu) nu + M chi1_dot - R(psi)^T eta_e - C2 chi_e - b_hat   (26)

``chi1_dot`` uses ``d/dt R(psi)^T = -S(r) R(psi)^T`` with ``S(r) = [[0, -r, 0], [r, 0, 0],
[0, 0, 0]]`` and needs no acceleration. This is the first line of eq. 26; its expanded second
form in the paper is the same law with ``b_hat = beta + K0 M nu`` substituted (the PDF's
rendering of the expanded form is garbled, so the compact form is the one implemented).

Only the yaw *error* is wrapped: ``psi_d`` grows without bound (0.02 t passes 2 pi at
t = 314 s) while a measured heading usually lies in [0, 2 pi) or (-pi, pi].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

from protocol.types import Mat3, wrap_angle
from protocol.types import Vec3Like as Vec3
from service.core.model import (
    VesselParameters,
    coriolis_damping_force,
    mass_times,
    trig,
)
from service.core.reference import ReferencePoint
from service.core.vec3 import matvec


@dataclass(frozen=True, slots=True)
class BacksteppingLaw:
    """The law's constants: nominal model and the design matrices C1, C2 (symmetric PD)."""

    model: VesselParameters
    C1: Mat3  # [1/s]
    C2: Mat3  # [kg/s, kg/s, kg m^2/s] on the diagonal


class LawOutput(NamedTuple):
    """What the law computes at one tick."""

    tau: Vec3  # requested force [N, N, N m]
    eta_e: Vec3  # tracking error, yaw wrapped [m, m, rad]
    chi_e: Vec3  # velocity error nu - chi1 [m/s, m/s, rad/s]


def backstepping(
    law: BacksteppingLaw, eta: Vec3, nu: Vec3, ref: ReferencePoint, b_hat: Vec3
) -> LawOutput:
    """Evaluate the law (eqs. 15, 16, 21, 26).

    Parameters
    ----------
    law : BacksteppingLaw
    eta : (x, y, psi)
        Measured pose [m, m, rad]; psi on any branch.
    nu : (u, v, r)
        Measured body velocity [m/s, m/s, rad/s].
    ref : ReferencePoint
        ``eta_d`` and its first two derivatives at the same instant.
    b_hat : (3,)
        Disturbance estimate [N, N, N m].
    """
    chi1, chi1_dot, eta_e, c, s = stabilising_function(law.C1, eta, nu, ref)
    u, v, r = nu
    e0, e1, e2 = u - chi1[0], v - chi1[1], r - chi1[2]
    k0, k1, k2 = matvec(law.C2, e0, e1, e2)
    n0, n1, n2 = coriolis_damping_force(law.model, u, v, r)
    a0, a1, a2 = mass_times(law.model, chi1_dot[0], chi1_dot[1], chi1_dot[2])
    ex, ey, epsi = eta_e
    tau = (
        n0 + a0 - (c * ex + s * ey) - k0 - b_hat[0],
        n1 + a1 - (c * ey - s * ex) - k1 - b_hat[1],
        n2 + a2 - epsi - k2 - b_hat[2],
    )
    return LawOutput(tau, eta_e, (e0, e1, e2))


def stabilising_function(
    C1: Mat3, eta: Vec3, nu: Vec3, ref: ReferencePoint
) -> tuple[Vec3, Vec3, Vec3, Any, Any]:
    """``chi1`` (eq. 21), its time derivative, the wrapped error ``eta_e`` and cos/sin psi."""
    x, y, psi = eta
    u, v, r = nu
    (xd, yd, psid), (xd1, yd1, psid1), (xd2, yd2, psid2) = ref
    c, s = trig(psi)
    ex, ey, epsi = x - xd, y - yd, wrap_angle(psi - psid)
    # eq. 21: chi1 = R^T (-C1 eta_e + eta_d_dot)
    a0, a1, a2 = matvec(C1, ex, ey, epsi)
    w0, w1, w2 = xd1 - a0, yd1 - a1, psid1 - a2
    q0, q1 = c * w0 + s * w1, c * w1 - s * w0
    # chi1_dot = -S(r) chi1 + R^T (-C1 (R nu - eta_d_dot) + eta_d_ddot)
    g0, g1, g2 = matvec(C1, c * u - s * v - xd1, s * u + c * v - yd1, r - psid1)
    h0, h1, h2 = xd2 - g0, yd2 - g1, psid2 - g2
    chi1_dot = (r * q1 + c * h0 + s * h1, -r * q0 + c * h1 - s * h0, h2)
    return (q0, q1, w2), chi1_dot, (ex, ey, epsi), c, s
