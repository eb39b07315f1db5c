"""The 3-DOF nonlinear surface-vessel model (paper eqs. 1-6, Fossen's notation).

::

    eta_dot = R(psi) nu                                  (1)
    M nu_dot + C(nu) nu + D(nu) nu = tau + b             (2)

with ``eta = [x, y, psi]`` earth-fixed (x north, y east, psi heading) and ``nu = [u, v, r]`` in
the body frame. This module is the one place that owns these equations: the simulator uses it
as the truth, the observer and the backstepping law use it as their nominal model.

The functions work on components (``u, v, r`` as separate values), so the same code serves a
single vessel (Python floats, which is what makes one controller step a few microseconds) and a
batch of vessels (NumPy arrays of shape ``(n,)``). Matrix-form versions (:func:`mass_matrix`,
:func:`coriolis_matrix`, :func:`damping_matrix`, :func:`rotation`) exist for tests, analysis and
the benchmark's baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from protocol.types import Vec3Like as Vec3
from service.core.errors import ParameterError

"""Three components: floats for one vessel, arrays of shape (n,) for a batch."""

ADDED_MASS = ("X_udot", "Y_vdot", "Y_rdot", "N_vdot", "N_rdot")
DAMPING = (
    "X_u", "X_uu", "X_uuu",
    "Y_v", "Y_vv", "Y_rv", "Y_r", "Y_vr", "Y_rr",
    "N_v", "N_vv", "N_rv", "N_r", "N_vr", "N_rr",
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class VesselParameters:
    """Rigid-body, added-mass and damping coefficients of a 3-DOF vessel (SNAME notation).

    Damping names drop the absolute-value bars: ``X_uu`` is X_|u|u, ``Y_rv`` is Y_|r|v, and so
    on. Derived quantities (the entries of M and of its inverse) are computed once here.
    """

    name: str
    m: float  # mass [kg]
    Iz: float  # yaw moment of inertia [kg m^2]
    xg: float  # longitudinal centre of gravity [m]
    X_udot: float  # [kg]
    Y_vdot: float  # [kg]
    Y_rdot: float  # [kg m]
    N_vdot: float  # [kg m]
    N_rdot: float  # [kg m^2]
    X_u: float  # [kg/s]
    X_uu: float  # [kg/m]
    X_uuu: float  # [kg s/m^2]
    Y_v: float  # [kg/s]
    Y_vv: float  # [kg/m]
    Y_rv: float  # [kg]
    Y_r: float  # [kg m/s]
    Y_vr: float  # [kg]
    Y_rr: float  # [kg m]
    N_v: float  # [kg m/s]
    N_vv: float  # [kg]
    N_rv: float  # [kg m]
    N_r: float  # [kg m^2/s]
    N_vr: float  # [kg m]
    N_rr: float  # [kg m^2]
    source: str = ""
    m11: float = field(init=False)  # m - X_udot [kg]
    m22: float = field(init=False)  # m - Y_vdot [kg]
    m23: float = field(init=False)  # m xg - Y_rdot [kg m]
    m33: float = field(init=False)  # Iz - N_rdot [kg m^2]
    inv11: float = field(init=False)  # entries of M^-1
    inv22: float = field(init=False)
    inv23: float = field(init=False)
    inv33: float = field(init=False)

    def __post_init__(self) -> None:
        m11 = self.m - self.X_udot
        m22 = self.m - self.Y_vdot
        m23 = self.m * self.xg - self.Y_rdot
        m32 = self.m * self.xg - self.N_vdot
        m33 = self.Iz - self.N_rdot
        if abs(m23 - m32) > 1e-12 * max(1.0, abs(m23)):
            raise ParameterError("added_mass", "M must be symmetric: Y_rdot must equal N_vdot")
        det = m22 * m33 - m23 * m23
        if m11 <= 0.0 or m22 <= 0.0 or det <= 0.0:
            raise ParameterError("added_mass", "the inertia matrix M is not positive definite")
        for name, value in (
            ("m11", m11), ("m22", m22), ("m23", m23), ("m33", m33),
            ("inv11", 1.0 / m11), ("inv22", m33 / det), ("inv23", -m23 / det),
            ("inv33", m22 / det),
        ):  # fmt: skip
            object.__setattr__(self, name, value)

    def scaled(self, factor: float) -> VesselParameters:
        """Every mass, inertia, added-mass and damping coefficient multiplied by ``factor``.

        Used to give the controller a nominal model that differs from the truth.
        """
        names = ("m", "Iz", *ADDED_MASS, *DAMPING)
        changes: dict[str, Any] = {n: getattr(self, n) * factor for n in names}
        return replace(self, name=f"{self.name} x{factor:g}", **changes)


def coriolis_damping_force(p: VesselParameters, u: Any, v: Any, r: Any) -> Vec3:
    """The hydrodynamic force ``n(nu) = C(nu) nu + D(nu) nu`` (eqs. 5, 6).

    Returns
    -------
    tuple
        Surge [N], sway [N] and yaw [N m] components.
    """
    d11, d22, d23, d32, d33 = damping_coefficients(p, u, v, r)
    c13 = -p.m22 * v - p.m23 * r  # C(nu)[0, 2]; C[2, 0] = -c13
    mu = p.m11 * u  # C(nu)[1, 2]; C[2, 1] = -mu
    return (
        c13 * r + d11 * u,
        mu * r + d22 * v + d23 * r,
        -c13 * u - mu * v + d32 * v + d33 * r,
    )


def damping_coefficients(p: VesselParameters, u: Any, v: Any, r: Any) -> tuple[Any, ...]:
    """The nonzero entries ``(d11, d22, d23, d32, d33)`` of D(nu) (eq. 6, control.md)."""
    au, av, ar = abs(u), abs(v), abs(r)
    return (
        -p.X_u - p.X_uu * au - p.X_uuu * u * u,
        -p.Y_v - p.Y_vv * av - p.Y_rv * ar,
        -p.Y_r - p.Y_vr * av - p.Y_rr * ar,
        -p.N_v - p.N_vv * av - p.N_rv * ar,
        -p.N_r - p.N_vr * av - p.N_rr * ar,
    )


def mass_times(p: VesselParameters, a0: Any, a1: Any, a2: Any) -> Vec3:
    """``M a`` for a body-frame vector ``a``."""
    return (p.m11 * a0, p.m22 * a1 + p.m23 * a2, p.m23 * a1 + p.m33 * a2)


def body_acceleration(
    p: VesselParameters, u: Any, v: Any, r: Any, f0: Any, f1: Any, f2: Any
) -> Vec3:
    """``nu_dot = M^-1 (f - n(nu))`` (eq. 2) for a total external force ``f = tau + b``."""
    n0, n1, n2 = coriolis_damping_force(p, u, v, r)
    g0, g1, g2 = f0 - n0, f1 - n1, f2 - n2
    return (p.inv11 * g0, p.inv22 * g1 + p.inv23 * g2, p.inv23 * g1 + p.inv33 * g2)


def vessel_derivative(
    p: VesselParameters, state: tuple[Any, ...], force: Vec3
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """Time derivative of ``(x, y, psi, u, v, r)`` under the total force ``tau + b`` (eqs. 1-2)."""
    _, _, psi, u, v, r = state
    c, s = trig(psi)
    a0, a1, a2 = body_acceleration(p, u, v, r, force[0], force[1], force[2])
    return (c * u - s * v, s * u + c * v, r, a0, a1, a2)


def trig(psi: Any) -> tuple[Any, Any]:
    """``(cos psi, sin psi)`` for a float (math) or an array (NumPy)."""
    if isinstance(psi, float):
        return math.cos(psi), math.sin(psi)
    return np.cos(psi), np.sin(psi)


# Matrix forms, for tests, analysis and the benchmark's baseline.


def rotation(psi: float) -> np.ndarray:
    """R(psi), eq. 3."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mass_matrix(p: VesselParameters) -> np.ndarray:
    """M, eq. 4."""
    return np.array([[p.m11, 0.0, 0.0], [0.0, p.m22, p.m23], [0.0, p.m23, p.m33]])


def coriolis_matrix(p: VesselParameters, nu: np.ndarray) -> np.ndarray:
    """C(nu), eq. 5 (skew-symmetric)."""
    u, v, r = nu
    c13 = -p.m22 * v - p.m23 * r
    return np.array([[0.0, 0.0, c13], [0.0, 0.0, p.m11 * u], [-c13, -p.m11 * u, 0.0]])


def damping_matrix(p: VesselParameters, nu: np.ndarray) -> np.ndarray:
    """D(nu), eq. 6."""
    d11, d22, d23, d32, d33 = damping_coefficients(p, *nu)
    return np.array([[d11, 0.0, 0.0], [0.0, d22, d23], [0.0, d32, d33]])
