"""The slowest control rate at which the sampled closed loop is stable.

With the paper's gains the velocity loop is fast (about ``lambda_max(M^-1 C2) + K0``, some
46 rad/s for CyberShip II), so zero-order hold at a low rate destabilises it long before the
slow position loop notices. This module linearises the *implemented* closed loop (the same
:class:`~service.controller.GuidanceController` and :mod:`service.model` code, nominal model
as the plant) at rest about a constant reference, discretises the plant exactly with the
zero-order hold, and finds the rate at which the spectral radius of the one-period map drops
below one:

* ``zoh``: the state is measured at the tick and the force applied at once (the in-process
  simulator and the lockstep SITL);
* ``one_sample_delay``: the state used at a tick is one period old (a real-time link).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from service.controller import GuidanceController
from service.model import VesselParameters, vessel_derivative
from service.reference import ReferencePoint
from service.validation import Mat3

_AT_REST = ReferencePoint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
_EPS = 1e-6  # finite-difference step, in the units of each state [m, rad, m/s, N]
_SCAN = np.geomspace(0.05, 5000.0, 41)  # candidate rates [Hz], 1.33x apart
_REL_TOL = 1e-3  # relative precision of a computed limit


@dataclass(frozen=True, slots=True)
class RateLimits:
    """Slowest stable control rates [Hz]."""

    zoh: float
    one_sample_delay: float


def _jacobian(f: Callable[[np.ndarray], Any], x0: np.ndarray) -> np.ndarray:
    """Central-difference Jacobian of ``f`` at ``x0``."""
    cols = []
    for i in range(x0.size):
        dx = np.zeros_like(x0)
        dx[i] = _EPS
        cols.append((np.asarray(f(x0 + dx)) - np.asarray(f(x0 - dx))) / (2.0 * _EPS))
    return np.column_stack(cols)


def spectral_radius(
    model: VesselParameters, C1: Mat3, C2: Mat3, K0: Mat3, rate: float, delay: int = 0
) -> float:
    """Spectral radius of the linearised sampled closed loop at ``rate`` [Hz].

    ``delay`` is the age of the state used at a tick, in whole periods (0: fresh).
    """
    period = 1.0 / rate
    ctrl = GuidanceController.create(model, C1, C2, K0, period)

    def plant(z: np.ndarray) -> tuple[float, ...]:
        state, tau = z[:6], z[6:]
        return vessel_derivative(model, tuple(state), (tau[0], tau[1], tau[2]))

    jac = _jacobian(plant, np.zeros(9))
    a, b = jac[:, :6], jac[:, 6:]
    # Exact zero-order-hold discretisation of the linearised plant.
    aug = np.zeros((9, 9))
    aug[:6, :6], aug[:6, 6:] = a * period, b * period
    e = scipy.linalg.expm(aug)
    ad, bd = e[:6, :6], e[:6, 6:]

    def control(z: np.ndarray) -> np.ndarray:
        x, beta = z[:6], z[6:]
        eta = (x[0], x[1], x[2])
        nu = (x[3], x[4], x[5])
        out = ctrl.step((beta[0], beta[1], beta[2]), eta, nu, _AT_REST)
        return np.array([*out.tau, *out.beta])

    g = _jacobian(control, np.zeros(9))
    kx, kb = g[:3, :6], g[:3, 6:]  # tau = kx x + kb beta
    bx, bb = g[3:, :6], g[3:, 6:]  # beta' = bx x + bb beta
    if delay < 0:
        raise ValueError(f"delay must be a whole number of periods >= 0, got {delay}")
    # State (x_k, x_{k-1}, ..., x_{k-delay}, beta_k); the controller sees x_{k-delay}.
    n = 6 * (delay + 1) + 3
    used = slice(6 * delay, 6 * delay + 6)
    closed = np.zeros((n, n))
    closed[:6, :6] = ad
    closed[:6, used] += bd @ kx
    closed[:6, n - 3 :] = bd @ kb
    for j in range(1, delay + 1):
        closed[6 * j : 6 * j + 6, 6 * (j - 1) : 6 * j] = np.eye(6)
    closed[n - 3 :, used] = bx
    closed[n - 3 :, n - 3 :] = bb
    return float(np.max(np.abs(np.linalg.eigvals(closed))))


def _slowest_stable_rate(
    model: VesselParameters, C1: Mat3, C2: Mat3, K0: Mat3, delay: int
) -> float:
    stable = [spectral_radius(model, C1, C2, K0, f, delay) < 1.0 for f in _SCAN]
    if not stable[-1]:
        return float("inf")
    # The highest unstable rate on the scan bounds the limit from below.
    unstable_idx = [i for i, ok in enumerate(stable) if not ok]
    if not unstable_idx:
        return float(_SCAN[0])
    lo, hi = float(_SCAN[unstable_idx[-1]]), float(_SCAN[unstable_idx[-1] + 1])
    while hi - lo > _REL_TOL * hi:
        mid = 0.5 * (lo + hi)
        if spectral_radius(model, C1, C2, K0, mid, delay) < 1.0:
            hi = mid
        else:
            lo = mid
    return hi


def rate_limits(model: VesselParameters, C1: Mat3, C2: Mat3, K0: Mat3) -> RateLimits:
    """Slowest stable rates with the state fresh and with it one period old [Hz]."""
    return RateLimits(
        zoh=_slowest_stable_rate(model, C1, C2, K0, 0),
        one_sample_delay=_slowest_stable_rate(model, C1, C2, K0, 1),
    )
