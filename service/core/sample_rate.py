"""The slowest control rate at which the sampled closed loop is stable.

With the paper's gains the velocity loop is fast (about ``lambda_max(M^-1 C2) + K0``, some
46 rad/s for CyberShip II), so zero-order hold at a low rate destabilises it long before the
slow position loop notices. This module linearises the *implemented* closed loop (the same
:class:`~service.core.controller.GuidanceController` and :mod:`service.core.model` code,
nominal model as the plant) at rest about a constant reference, discretises the plant exactly with
the zero-order hold, and finds the rate at which the spectral radius of the one-period map drops
below one:

* ``zoh``: the state is measured at the tick and the force applied at once (the in-process
  simulator and the lockstep SITL);
* ``one_sample_delay``: the state used at a tick is one period old (a real-time link).

On a delayed link (issue 11) :func:`delayed_spectral_radius` takes any state age at action, a
plant (``truth``) other than the controller's nominal model, and the loop with or without the
prediction of :mod:`service.core.prediction`; :func:`delay_limits` finds the age at which each loop
goes unstable.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from protocol.types import Mat3
from service.core.backstepping import backstepping
from service.core.controller import GuidanceController
from service.core.model import VesselParameters, vessel_derivative
from service.core.observer import DisturbanceObserver
from service.core.prediction import DEFAULT_MAX_HORIZON, Predictor, SampledObserver, substeps
from service.core.reference import ReferencePoint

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
    e = _expm(aug)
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


@functools.lru_cache(maxsize=64)  # a config check, repeated for every load of the same gains
def rate_limits(model: VesselParameters, C1: Mat3, C2: Mat3, K0: Mat3) -> RateLimits:
    """Slowest stable rates with the state fresh and with it one period old [Hz]."""
    return RateLimits(
        zoh=_slowest_stable_rate(model, C1, C2, K0, 0),
        one_sample_delay=_slowest_stable_rate(model, C1, C2, K0, 1),
    )


# The loop on a delayed link (issue 11) ---------------------------------------------------------

DELAY_RESOLUTION = 1e-4  # [s] precision of a computed delay limit
DELAY_SEARCH = 1.0  # [s] longest state age searched for a delay limit
_INTEGER_SLACK = 1e-9  # [-] an age within this many periods of a whole number is whole


@dataclass(frozen=True, slots=True)
class DelayLimits:
    """Smallest state ages at action at which the linearised loop is unstable [s].

    The *state age at action* ``h`` is the time from the vehicle's sampling of a state to the
    moment the force computed from it starts to act: the link's delay both ways plus the wait
    for the tick. ``inf`` means stable over the whole search (``search`` [s]).
    """

    rate: float  # [Hz]
    without_prediction: float  # [s]
    with_prediction: float  # [s]
    max_horizon: float  # [s] the prediction's clip
    search: float  # [s]


def _zoh(a: np.ndarray, b: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``(Phi, Gamma)`` of ``x' = a x + b u`` over
    ``length`` [s]."""
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = a * length, b * length
    e = _expm(aug)
    return e[:n, :n], e[:n, n:]


def _expm(a: np.ndarray) -> np.ndarray:
    """The matrix exponential (scipy.linalg imported on first use, as in `observer`)."""
    import scipy.linalg

    return np.asarray(scipy.linalg.expm(a))


def _plant_jacobian(model: VesselParameters) -> tuple[np.ndarray, np.ndarray]:
    def plant(z: np.ndarray) -> tuple[float, ...]:
        return vessel_derivative(model, tuple(z[:6]), (z[6], z[7], z[8]))

    jac = _jacobian(plant, np.zeros(9))
    return jac[:, :6], jac[:, 6:]


@dataclass(frozen=True)
class SampledLoop:
    """The loop a delay analysis linearises: the plant, the controller's model and gains, and
    the rate it runs at."""

    truth: VesselParameters  # the plant
    nominal: VesselParameters  # the controller's model of it
    C1: Mat3  # [1/s] eq. 21
    C2: Mat3  # eq. 26
    K0: Mat3  # [1/s] eq. 8
    rate: float  # [Hz]


def delayed_spectral_radius(
    loop: SampledLoop,
    age: float,
    *,
    prediction: bool = True,
    max_horizon: float = DEFAULT_MAX_HORIZON,
) -> float:
    """Spectral radius of the linearised loop whose state is ``age`` [s] old at action.

    The plant is ``loop.truth`` (linearised at rest, discretised exactly under the zero-order hold);
    the controller (law, observer and predictor, with the nominal model ``loop.nominal``) is
    linearised from the implemented code, as :func:`spectral_radius` does. Tick ``k``'s force
    acts over ``[k T, (k + 1) T)``; its state was sampled at ``s_k = k T - age`` (any real
    ``age >= 0``: a fraction of a period splits the plant's and the observer's interval at the
    instant the force changes).

    * ``prediction=False``: the undelayed node on a delayed link (law on the sampled state,
      observer advanced with its own force as if it acted at once). With ``age = d T`` this is
      :func:`spectral_radius` with ``delay=d``.
    * ``prediction=True``: :mod:`service.core.prediction`: the state predicted from ``s_k`` to
      ``s_k + min(age, max_horizon)`` with the forces already sent and ``b_hat`` held; the
      observer advanced at the sample times with the force that acted.

    Loop state: ``x(s_k)``, ``beta(s_k)`` and the forces ``tau_(k-1) .. tau_(k-n-1)``
    (``age = (n + f) T``, ``0 <= f < 1``).
    """
    if age < 0.0:
        raise ValueError(f"age must not be negative, got {age}")
    truth, nominal, rate = loop.truth, loop.nominal, loop.rate
    period = 1.0 / rate
    periods = _age_in_periods(age, period)
    n, f = periods.whole, periods.fraction
    parts = _LoopState(forces=n + 1)  # tau_(k-1) .. tau_(k-n-1)
    ctrl = GuidanceController.create(nominal, loop.C1, loop.C2, loop.K0, period)
    obs = ctrl.observer
    xs, nu, beta = parts.select(0, 6), parts.select(3, 3), parts.select(6, 3)
    k0m = np.array(obs.K0M)
    b_hat = beta + k0m @ nu  # eq. 7
    lx, lb = _law_jacobian(ctrl)  # tau = lx x_hat + lb b_hat
    if prediction:
        x_hat = _predicted_state(nominal, period, age, min(age, max_horizon), n, parts.dim, b_hat)
    else:
        x_hat = xs
    tau = lx @ x_hat + lb @ b_hat
    tau_kn = parts.force(n - 1) if n >= 1 else tau  # tau_(k-n): acts from s_k + f T
    tau_kn1 = parts.force(n)  # tau_(k-n-1): acts over [s_k, s_k + f T)
    x_next = _plant_next(truth, period, f, xs, tau_kn, tau_kn1)
    if prediction:
        beta_next = _sampled_observer_next(obs, period, f, beta, nu, tau_kn, tau_kn1)
    else:
        beta_next = _observer_next(obs, beta, nu, tau)
    rows = [x_next, beta_next, tau] + [parts.force(i - 1) for i in range(1, parts.forces)]
    closed = np.vstack(rows)
    return float(np.max(np.abs(np.linalg.eigvals(closed))))


class _Periods(NamedTuple):
    """A state age as ``(whole + fraction)`` control periods."""

    whole: int  # [-] n
    fraction: float  # [-] f, 0 <= f < 1


def _age_in_periods(age: float, period: float) -> _Periods:
    """``age`` [s] in periods of ``period`` [s]; within `_INTEGER_SLACK` of a whole number it
    is that number (a float quotient must not split a period into a sliver and the rest)."""
    ratio = age / period
    n = math.floor(ratio + _INTEGER_SLACK)
    f = ratio - n
    return _Periods(whole=n, fraction=0.0 if f < _INTEGER_SLACK else f)


@dataclass(frozen=True, slots=True)
class _LoopState:
    """The delayed loop's state ``(x(s_k), beta(s_k), tau_(k-1) .. tau_(k-forces))``: rows that
    pick its parts."""

    forces: int  # [-] the forces held in the state

    @property
    def dim(self) -> int:
        """The length of the state."""
        return 9 + 3 * self.forces

    def select(self, start: int, rows: int) -> np.ndarray:
        """The ``rows`` components from ``start`` (a rows x dim map)."""
        m = np.zeros((rows, self.dim))
        m[:, start : start + rows] = np.eye(rows)
        return m

    def force(self, i: int) -> np.ndarray:
        """``tau_(k-1-i)`` (3 x dim)."""
        return self.select(9 + 3 * i, 3)


def _law_jacobian(ctrl: GuidanceController) -> tuple[np.ndarray, np.ndarray]:
    """The backstepping law linearised at rest: ``(d tau / d x, d tau / d b_hat)``."""

    def law(z: np.ndarray) -> tuple[float, ...]:
        out = backstepping(ctrl.law, (z[0], z[1], z[2]), (z[3], z[4], z[5]), _AT_REST,
                           (z[6], z[7], z[8]))  # fmt: skip
        return out.tau

    lg = _jacobian(law, np.zeros(9))
    return lg[:, :6], lg[:, 6:]


def _plant_next(
    truth: VesselParameters,
    period: float,
    fraction: float,
    xs: np.ndarray,
    tau_kn: np.ndarray,
    tau_kn1: np.ndarray,
) -> np.ndarray:
    """``x(s_(k+1))`` as a map of the loop state: the true plant over a period from ``s_k``,
    ``tau_kn1`` acting over its first ``fraction`` and ``tau_kn`` over the rest."""
    a, b = _plant_jacobian(truth)
    phi_t, gam_t = _zoh(a, b, period)
    x_next = phi_t @ xs
    if fraction > 0.0:
        phi_b, gam_b = _zoh(a, b, (1.0 - fraction) * period)
        gam_a = _zoh(a, b, fraction * period)[1]
        return x_next + phi_b @ gam_a @ tau_kn1 + gam_b @ tau_kn
    return x_next + gam_t @ tau_kn


def _sampled_observer_next(
    obs: DisturbanceObserver,
    period: float,
    fraction: float,
    beta: np.ndarray,
    nu: np.ndarray,
    tau_kn: np.ndarray,
    tau_kn1: np.ndarray,
) -> np.ndarray:
    """``beta(s_(k+1))`` with prediction: the observer advanced from sample to sample with
    the forces that acted (`SampledObserver`), linearised at rest."""
    sampled = SampledObserver(obs)
    split = fraction * period
    pieces = [(0.0, split), (split, period)] if fraction > 0.0 else [(0.0, period)]

    def advance(z: np.ndarray) -> tuple[float, ...]:
        forces = [(z[6], z[7], z[8]), (z[9], z[10], z[11])][-len(pieces) :]
        segs = [(p0, p1, tq) for (p0, p1), tq in zip(pieces, forces, strict=True)]
        return sampled.advance((z[0], z[1], z[2]), (z[3], z[4], z[5]), segs)

    og = _jacobian(advance, np.zeros(12))
    beta_next = og[:, :3] @ beta + og[:, 3:6] @ nu + og[:, 9:12] @ tau_kn
    if fraction > 0.0:
        beta_next = beta_next + og[:, 6:9] @ tau_kn1
    return beta_next


def _observer_next(
    obs: DisturbanceObserver, beta: np.ndarray, nu: np.ndarray, tau: np.ndarray
) -> np.ndarray:
    """``beta(s_(k+1))`` without prediction: the observer propagated a period with the force
    just computed, as if it acted at once; linearised at rest."""

    def propagate(z: np.ndarray) -> tuple[float, ...]:
        return obs.propagate((z[0], z[1], z[2]), (z[3], z[4], z[5]), (z[6], z[7], z[8]))

    og = _jacobian(propagate, np.zeros(9))
    return og[:, :3] @ beta + og[:, 3:6] @ nu + og[:, 6:9] @ tau


def _predicted_state(
    nominal: VesselParameters,
    period: float,
    age: float,
    horizon: float,
    n: int,
    dim: int,
    b_hat: np.ndarray,
) -> np.ndarray:
    """The linearised predictor: ``x_hat`` as a map of the loop state (rows of 6 x dim).

    Tick ``k`` acts at 0; ``tau_(k-1-i)`` acts over ``[-(i + 1) T, -i T)``; the prediction runs
    from ``-age`` to ``-age + horizon`` through the same segments and RK4 sub-steps as
    :class:`~service.core.prediction.Predictor` (each step linearised at rest from the code).
    """
    max_step = Predictor(nominal, period).max_step
    start, end = -age, -age + horizon
    edges = [-(i * period) for i in range(n + 1, -1, -1)]  # -(n+1) T .. 0
    cuts = sorted({start, end, *[e for e in edges if start < e < end]})
    p = np.zeros((6, dim))
    p[:, :6] = np.eye(6)
    for a, b in itertools.pairwise(cuts):
        i = math.floor(-0.5 * (a + b) / period)  # the force acting: tau_(k-1-i)
        force = np.zeros((3, dim))
        force[:, 9 + 3 * i : 12 + 3 * i] = np.eye(3)
        force = force + b_hat
        count = substeps(b - a, max_step)
        s, r = _rk4_jacobian(nominal, period, (b - a) / count)
        for _ in range(count):
            p = s @ p + r @ force
    return p


@functools.lru_cache(maxsize=256)
def _rk4_jacobian(
    nominal: VesselParameters, period: float, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """One predictor RK4 step of ``h`` [s] linearised at rest: ``(d x' / d x, d x' / d tau)``
    (the same for every age of a delay search: computed once)."""
    step = Predictor(nominal, period).step

    def rk4(z: np.ndarray) -> tuple[float, ...]:
        return step((z[0], z[1], z[2], z[3], z[4], z[5]), z[6], z[7], z[8], h)

    jac = _jacobian(rk4, np.zeros(9))
    s, r = jac[:, :6], jac[:, 6:]
    s.flags.writeable = r.flags.writeable = False  # shared by the cache
    return s, r


def delay_limits(
    loop: SampledLoop, max_horizon: float = DEFAULT_MAX_HORIZON, search: float = DELAY_SEARCH
) -> DelayLimits:
    """The first state age at action [s] at which the loop is unstable, without and with
    prediction (scanned in whole periods, then bisected to :data:`DELAY_RESOLUTION`)."""

    def limit(prediction: bool) -> float:
        def unstable(age: float) -> bool:
            radius = delayed_spectral_radius(
                loop, age, prediction=prediction, max_horizon=max_horizon
            )
            return radius >= 1.0

        period = 1.0 / loop.rate
        if unstable(0.0):
            return 0.0
        k = 1
        while k * period <= search:
            if unstable(k * period):
                lo, hi = (k - 1) * period, k * period
                while hi - lo > DELAY_RESOLUTION:
                    mid = 0.5 * (lo + hi)
                    lo, hi = (lo, mid) if unstable(mid) else (mid, hi)
                return hi
            k += 1
        return math.inf

    return DelayLimits(loop.rate, limit(False), limit(True), max_horizon, search)
