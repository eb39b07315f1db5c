"""The sampled closed loop with the state estimator in it: is it stable, and by how much.

:mod:`service.core.sample_rate` linearises the law and the observer on the true state. With
sensors the law and the observer run on the estimate of :mod:`service.core.estimator`, and
unless that filter carries its own disturbance it predicts with the observer's ``b_hat``,
which the observer computes from the filter's velocity: two estimators that feed each other.
This module linearises that loop at rest, as the implemented code runs it:

* the plant (``loop.truth``), exact under the zero-order hold over a period;
* the filter: the nominal model's one-period transition (with ``tau + b_hat``, or ``tau`` and
  its own random-walk ``b``), corrected at each tick by the readings due then with its gain
  ``K_k``. The readings come in a pattern that repeats (a 10 Hz fix every tenth 100 Hz tick),
  and the gains are those the filter settles to on that pattern: its covariance iterated over
  the pattern until it repeats;
* with ``output_tau``, the corrections held back from the law's estimate: of them and each
  tick's new ones, ``exp(-T / output_tau)`` stays held;
* the observer (eqs. 7-8) and the law (eqs. 21-26) on the estimate.

The loop is periodic with the pattern; it is stable when the spectral radius of its map over
one pattern is below one. The readings' latency is left out (it shifts a reading within its
period, which the filter puts in where it belongs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from service.core.controller import GuidanceController
from service.core.estimator import EstimatorSettings
from service.core.sample_rate import (
    SampledLoop,
    _jacobian,
    _law_jacobian,
    _plant_jacobian,
    _zoh,
)

__all__ = ["NOISE_MARGIN_LIMIT", "ReadingPattern", "estimated_loop_radius", "noise_margin"]

_SETTLE_PATTERNS = 2000  # [-] most patterns the covariance is iterated over to settle
_SETTLED = 1e-12  # [-] relative change of the covariance over a pattern: settled
NOISE_MARGIN_LIMIT = 64.0  # [-] the noise factors searched: beyond it, "stable throughout"
_MARGIN_TOL = 0.02  # [-] relative precision of a noise margin


class ReadingPattern(NamedTuple):
    """One stream of readings as the filter sees them at the control rate."""

    components: tuple[int, ...]  # of (x, y, psi, u, v, r)
    sigma: tuple[float, ...]  # noise of each [m, rad, m/s, rad/s]
    every: int  # [ticks] one reading every this many ticks


def estimated_loop_radius(
    loop: SampledLoop, settings: EstimatorSettings, readings: Sequence[ReadingPattern]
) -> float:
    """Spectral radius of the linearised loop with the estimator over one pattern of readings,
    raised to the power 1 / (pattern length): the per-tick growth, comparable to
    :func:`~service.core.sample_rate.spectral_radius` (module notes)."""
    if not readings:
        raise ValueError("readings: at least one stream is needed")
    period = 1.0 / loop.rate
    ctrl = GuidanceController.create(loop.nominal, loop.C1, loop.C2, loop.K0, period)
    obs = ctrl.observer
    own = settings.disturbance_noise is not None
    nf = 9 if own else 6  # the filter's state
    a_t, b_t = _plant_jacobian(loop.truth)
    phi, gam = _zoh(a_t, b_t, period)  # the plant
    a_n, b_n = _plant_jacobian(loop.nominal)
    if own:  # nu_dot = M^-1 (tau + b - n), b a random walk
        a_n = np.block([[a_n, b_n], [np.zeros((3, 9))]])
        b_n = np.vstack([b_n, np.zeros((3, 3))])
    phi_f, gam_f = _zoh(a_n, b_n, period)  # the filter's model
    q = np.square([0.0, 0.0, 0.0, *settings.accel_noise, *(settings.disturbance_noise or ())])
    # The process noise over a period (white acceleration integrated, first order).
    Q = np.diag(q) * period

    lx, lb = _law_jacobian(ctrl)  # tau = lx x_hat + lb b_hat

    def propagate(z: np.ndarray) -> tuple[float, ...]:
        return obs.propagate((z[0], z[1], z[2]), (z[3], z[4], z[5]), (z[6], z[7], z[8]))

    og = _jacobian(propagate, np.zeros(9))  # beta' = og [beta; nu; tau]
    k0m = np.array(obs.K0M)  # b_hat = beta + K0 M nu (eq. 7)

    length = math.lcm(*(r.every for r in readings))
    Hs, Rs = [], []
    for k in range(length):
        rows = [
            (i, s)
            for r in readings
            if k % r.every == 0
            for i, s in zip(r.components, r.sigma, strict=True)
        ]
        H = np.zeros((len(rows), nf))
        for j, (i, _) in enumerate(rows):
            H[j, i] = 1.0
        Hs.append(H)
        Rs.append(np.diag([max(s, 1e-6) ** 2 for _, s in rows]))
    sigma0 = (*settings.initial_sigma, *(settings.initial_disturbance_sigma if own else ()))
    gains = _settled_gains(phi_f, Q, Hs, Rs, np.diag(np.square(sigma0)))

    # Loop state z = (x, x_hat (after the tick's readings), held back, beta): 6 + nf + nh + 3.
    nh = 0 if settings.output_tau is None else 6
    decay = 0.0 if settings.output_tau is None else math.exp(-period / settings.output_tau)
    n = 6 + nf + nh + 3
    X, XH = slice(0, 6), slice(6, 6 + nf)
    HB, B = slice(6 + nf, 6 + nf + nh), slice(6 + nf + nh, n)
    monodromy = np.eye(n)
    for k in range(length):
        x_hat = _pick(n, XH)
        beta = _pick(n, B)
        held = _pick(n, HB)
        out = x_hat[:6] - held if nh else x_hat[:6]  # what the law and the observer get
        nu_hat = out[3:6]
        b_hat = beta + k0m @ nu_hat
        tau = lx @ out + lb @ b_hat
        x_next = phi @ _pick(n, X) + gam @ tau
        prior = phi_f @ x_hat + gam_f @ (tau if own else tau + b_hat)
        H, K = Hs[(k + 1) % length], gains[(k + 1) % length]
        correction = K @ (H[:, :6] @ x_next - H @ prior) if H.shape[0] else np.zeros_like(prior)
        x_hat_next = prior + correction
        beta_next = og[:, :3] @ beta + og[:, 3:6] @ nu_hat + og[:, 6:9] @ tau
        rows = [x_next, x_hat_next]
        if nh:
            rows.append(decay * (held + correction[:6]))
        step = np.vstack([*rows, beta_next])
        monodromy = step @ monodromy
    radius = float(np.max(np.abs(np.linalg.eigvals(monodromy))))
    return radius ** (1.0 / length)


def _pick(n: int, part: slice) -> np.ndarray:
    m = np.zeros((part.stop - part.start, n))
    m[:, part] = np.eye(part.stop - part.start)
    return m


def _settled_gains(
    phi: np.ndarray, Q: np.ndarray, Hs: list[np.ndarray], Rs: list[np.ndarray], P0: np.ndarray
) -> list[np.ndarray]:
    """The filter's gain at each tick of the pattern once its covariance repeats: tick ``k``'s
    prior from tick ``k - 1``'s posterior, then the readings of tick ``k``."""
    P = P0
    length = len(Hs)
    for _ in range(_SETTLE_PATTERNS):
        start = P
        gains = []
        for k in range(length):
            P = phi @ P @ phi.T + Q
            H, R = Hs[k], Rs[k]
            if H.shape[0]:
                K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
                P = (np.eye(P.shape[0]) - K @ H) @ P
            else:
                K = np.zeros((P.shape[0], 0))
            gains.append(K)
        if np.linalg.norm(P - start) <= _SETTLED * np.linalg.norm(P):
            break
    return gains


def noise_margin(
    loop: SampledLoop, settings: EstimatorSettings, readings: Sequence[ReadingPattern]
) -> float:
    """The largest factor on every reading's noise for which the loop with the estimator stays
    stable (the filter, tuned as it is, then trusts its model more against the readings): 0
    when it is unstable as it is, ``inf`` when stable up to `NOISE_MARGIN_LIMIT`."""

    def stable(factor: float) -> bool:
        scaled = [r._replace(sigma=tuple(factor * s for s in r.sigma)) for r in readings]
        return estimated_loop_radius(loop, settings, scaled) < 1.0

    if not stable(1.0):
        return 0.0
    if stable(NOISE_MARGIN_LIMIT):
        return math.inf  # (a loop unstable between 1 and the limit only is not looked for)
    lo, hi = 1.0, NOISE_MARGIN_LIMIT
    while hi - lo > _MARGIN_TOL * lo:
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo
