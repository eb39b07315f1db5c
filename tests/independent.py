"""A test-only, matrix-form statement of the paper's model, observer and law, and an independent
prediction of the paper's figures.

Written from the paper (Yang, Du, Guo, Li, eqs. 1-8, 15-26 and Section IV) and from Skjetne,
Smogeli, Fossen (2004) for CyberShip II, with every value typed in here: nothing is read from
``deploy/`` and nothing is imported from ``service`` or ``plant_sim``. The project's code works
on components (``u, v, r`` apart) for speed; this module works on matrices, the way the paper
writes the equations, so the two can be compared to rounding.

Every function takes a leading batch axis: ``nu`` of shape ``(3,)`` or ``(n, 3)``.

The figure predictor (:func:`predict_paper_figures`) does not simulate the ship at all. With the
nominal model equal to the truth, substituting eq. 26 into eq. 2 cancels ``C(nu) nu``,
``D(nu) nu`` and ``M chi1_dot`` exactly and leaves the paper's closed-loop error dynamics
(eqs. 22-25 and 10-11)::

    eta_e_dot   = -C1 eta_e + R(psi) chi_e
    M chi_e_dot = -R(psi)^T eta_e - C2 chi_e + b~                 b~ = b - b_hat
    b~_dot      = -K0 b~ + b_dot

with ``psi = psi_d(t) + psi_e``. Nine linear-in-the-error equations driven by the known ``b_dot``,
integrated here to 1e-10 in continuous time. The project's loop runs the full nonlinear ship at
100 Hz with a zero-order hold; its figures may differ from these only by sampling effects, which
are O(T) and small for the slow figures (see the tolerances in ``test_paper_figures.py``). A
wrong term in the project's model, observer or law (a missing ``M chi1_dot``, a wrong gain, a
nominal model that is not the truth) breaks the cancellation and moves the figures away from
this prediction.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp

# --- CyberShip II, Skjetne, Smogeli, Fossen (2004), typed in (control.md's table) -------------
M_RB = 23.8  # m [kg]
IZ = 1.760  # [kg m^2]
XG = 0.046  # [m]
X_UDOT, Y_VDOT, Y_RDOT, N_VDOT, N_RDOT = -2.0, -10.0, 0.0, 0.0, -1.0
X_U, X_AUU, X_UUU = -0.72253, -1.32742, -5.86643
Y_V, Y_AVV, Y_ARV, Y_R, Y_AVR, Y_ARR = -0.88965, -36.47287, -0.805, -7.250, -0.845, -3.450
N_V, N_AVV, N_ARV, N_R, N_AVR, N_ARR = 0.03130, 3.95645, 0.130, -1.900, 0.080, -0.750

# --- The paper's Section IV -------------------------------------------------------------------
PAPER_C1 = np.diag([0.05, 0.05, 0.05])  # [1/s]
PAPER_C2 = np.diag([120.0, 120.0, 120.0])
PAPER_K0 = np.diag([2.0, 2.0, 2.0])  # [1/s]
PAPER_RATE = 100.0  # [Hz], the project's default (the paper gives none)
PAPER_ETA0 = np.array([1.0, 1.0, math.pi / 4])  # [m, m, rad]
PAPER_NU0 = np.zeros(3)
PAPER_DURATION = 400.0  # [s]
W = 0.02  # [rad/s] of the ellipse


def mass_matrix(scale: float = 1.0) -> np.ndarray:
    """M = M_RB + M_A (Skjetne 2004, eq. 4 of the paper)."""
    m11 = M_RB - X_UDOT
    m22 = M_RB - Y_VDOT
    m23 = M_RB * XG - Y_RDOT
    m32 = M_RB * XG - N_VDOT
    m33 = IZ - N_RDOT
    return scale * np.array([[m11, 0.0, 0.0], [0.0, m22, m23], [0.0, m32, m33]])


def coriolis_matrix(nu: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """C(nu) = C_RB(nu) + C_A(nu) in the skew form of Skjetne (2004), shape (..., 3, 3)."""
    m = mass_matrix(scale)
    u, v, r = np.moveaxis(np.asarray(nu, dtype=float), -1, 0)
    zero = np.zeros_like(u)
    c13 = -m[1, 1] * v - 0.5 * (m[1, 2] + m[2, 1]) * r
    c23 = m[0, 0] * u
    rows = [[zero, zero, c13], [zero, zero, c23], [-c13, -c23, zero]]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def damping_matrix(nu: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """D(nu) = D_L + D_NL(nu), Skjetne (2004), shape (..., 3, 3)."""
    u, v, r = np.moveaxis(np.asarray(nu, dtype=float), -1, 0)
    au, av, ar = np.abs(u), np.abs(v), np.abs(r)
    zero = np.zeros_like(u)
    d11 = -X_U - X_AUU * au - X_UUU * u**2
    d22 = -Y_V - Y_AVV * av - Y_ARV * ar
    d23 = -Y_R - Y_AVR * av - Y_ARR * ar
    d32 = -N_V - N_AVV * av - N_ARV * ar
    d33 = -N_R - N_AVR * av - N_ARR * ar
    rows = [[d11, zero, zero], [zero, d22, d23], [zero, d32, d33]]
    return scale * np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def rotation(psi: np.ndarray) -> np.ndarray:
    """R(psi), shape (..., 3, 3)."""
    psi = np.asarray(psi, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    one, zero = np.ones_like(psi), np.zeros_like(psi)
    rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def skew(r: np.ndarray) -> np.ndarray:
    """S(r), with R_dot = R S(r)."""
    r = np.asarray(r, dtype=float)
    zero = np.zeros_like(r)
    rows = [[zero, -r, zero], [r, zero, zero], [zero, zero, zero]]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def mv(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Matrix (..., 3, 3) times vector (..., 3)."""
    return np.einsum("...ij,...j->...i", a, x)


def tr(a: np.ndarray) -> np.ndarray:
    """Transpose of the last two axes."""
    return np.swapaxes(a, -1, -2)


def hydro_force(nu: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """C(nu) nu + D(nu) nu."""
    return mv(coriolis_matrix(nu, scale) + damping_matrix(nu, scale), nu)


def acceleration(nu: np.ndarray, force: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """nu_dot from eq. 2 for the total force tau + b."""
    rhs = np.asarray(force, dtype=float) - hydro_force(nu, scale)
    return np.linalg.solve(mass_matrix(scale), rhs[..., None])[..., 0]


def wrap(a: np.ndarray) -> np.ndarray:
    """An angle on (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


@dataclass(frozen=True)
class Reference:
    """eta_d, eta_d_dot, eta_d_ddot, each of shape (..., 3)."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray


def paper_reference(t: np.ndarray) -> Reference:
    """Eq. 38: x_d = 4 sin(0.02 t), y_d = 2.5 (1 - cos(0.02 t)), psi_d = 0.02 t."""
    t = np.asarray(t, dtype=float)
    s, c = np.sin(W * t), np.cos(W * t)
    one = np.ones_like(t)
    pos = np.stack([4.0 * s, 2.5 * (1.0 - c), W * t], axis=-1)
    vel = np.stack([4.0 * W * c, 2.5 * W * s, W * one], axis=-1)
    acc = np.stack([-4.0 * W * W * s, 2.5 * W * W * c, 0.0 * one], axis=-1)
    return Reference(pos, vel, acc)


# The paper's b(t) as printed: [amplitude, omega, phase] per axis, and the biases.
PAPER_B_BIAS = np.array([1.3, -0.9, 0.0])
PAPER_B_TERMS = (
    ((2.0, 0.02, 0.0), (1.5, 0.1, 0.0)),
    ((2.0, 0.02, -math.pi / 6), (1.5, 0.3, 0.0)),
    ((-1.0, 0.09, math.pi / 3), (-3.0, 0.01, 0.0), (-1.0, 0.01, 0.0)),
)


def paper_disturbance(t: np.ndarray, derivative: int = 0) -> np.ndarray:
    """b(t) of Section IV (``derivative=1``: b_dot), shape (..., 3)."""
    t = np.asarray(t, dtype=float)
    axes = []
    for i, terms in enumerate(PAPER_B_TERMS):
        acc = PAPER_B_BIAS[i] * np.ones_like(t) if derivative == 0 else np.zeros_like(t)
        for a, w, ph in terms:
            acc = acc + (a * np.sin(w * t + ph) if derivative == 0 else a * w * np.cos(w * t + ph))
        axes.append(acc)
    return np.stack(axes, axis=-1)


def observer_filter_error(t: np.ndarray, k0: float) -> np.ndarray:
    """The steady-state b - b_hat of b_hat_dot = k0 (b - b_hat) (eq. 10) for the paper's b.

    ``s / (s + k0)`` on each sinusoid: gain ``w / sqrt(k0^2 + w^2)``, phase ``pi/2 - atan(w/k0)``;
    the bias is removed entirely. Shape (..., 3).
    """
    t = np.asarray(t, dtype=float)
    axes = []
    for terms in PAPER_B_TERMS:
        acc = np.zeros_like(t)
        for a, w, ph in terms:
            gain = w / math.hypot(k0, w)
            acc = acc + a * gain * np.sin(w * t + ph + math.pi / 2 - math.atan2(w, k0))
        axes.append(acc)
    return np.stack(axes, axis=-1)


def chi1_and_derivative(
    c1: np.ndarray, eta: np.ndarray, nu: np.ndarray, ref: Reference
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """eta_e (yaw wrapped), chi1 (eq. 21) and chi1_dot (derived here from d/dt R^T = -S R^T)."""
    eta_e = np.asarray(eta, dtype=float) - ref.pos
    eta_e[..., 2] = wrap(eta_e[..., 2])
    rot = rotation(eta[..., 2])
    chi1 = mv(tr(rot), -mv(c1, eta_e) + ref.vel)
    eta_e_dot = mv(rot, nu) - ref.vel
    chi1_dot = -mv(skew(nu[..., 2]), chi1) + mv(tr(rot), -mv(c1, eta_e_dot) + ref.acc)
    return eta_e, chi1, chi1_dot


def law(
    c1: np.ndarray,
    c2: np.ndarray,
    eta: np.ndarray,
    nu: np.ndarray,
    ref: Reference,
    b_hat: np.ndarray,
    scale: float = 1.0,
) -> np.ndarray:
    """Eq. 26: tau = C nu + D nu + M chi1_dot - R^T eta_e - C2 chi_e - b_hat."""
    eta_e, chi1, chi1_dot = chi1_and_derivative(c1, eta, nu, ref)
    rot = rotation(eta[..., 2])
    chi_e = nu - chi1
    m = mass_matrix(scale)
    return (
        hydro_force(nu, scale)
        + mv(m, chi1_dot)
        - mv(tr(rot), eta_e)
        - mv(c2, chi_e)
        - np.asarray(b_hat, dtype=float)
    )


def observer_beta_dot(
    k0: np.ndarray, beta: np.ndarray, nu: np.ndarray, tau: np.ndarray, scale: float = 1.0
) -> np.ndarray:
    """Eq. 8: beta_dot = -K0 beta - K0 (-C nu - D nu + tau + K0 M nu)."""
    m = mass_matrix(scale)
    inner = -hydro_force(nu, scale) + tau + mv(k0 @ m, nu)
    return -mv(k0, beta) - mv(k0, inner)


def observer_estimate(k0: np.ndarray, beta: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Eq. 7: b_hat = beta + K0 M nu."""
    return beta + mv(k0 @ mass_matrix(), nu)


@dataclass(frozen=True)
class Figures:
    """The summary's figures of a run (SI units)."""

    settling_time: float  # [s] after which |position error| < 5 cm
    rms_x: float  # [m] over 200-400 s
    rms_y: float
    rms_psi: float  # [rad]
    rms_position: float  # [m]
    steady_position_error: float  # [m] max over 200-400 s
    max_tau: tuple[float, float, float]  # [N, N, N m] over the whole run
    observer_rms: tuple[float, float, float]  # [N, N, N m] after 50 s
    error_at_50: float  # [m]


def figures_of(
    t: np.ndarray,
    pos_err: np.ndarray,
    e: np.ndarray,
    tau: np.ndarray,
    b_err: np.ndarray,
) -> Figures:
    """The figures from the time grid, |position error|, (x_e, y_e, psi_e), tau, b - b_hat."""
    above = np.nonzero(pos_err >= 0.05)[0]
    settle = float(t[above[-1] + 1]) if above.size else float(t[0])
    w = (t >= 200.0) & (t <= 400.0)
    obs = t >= 50.0

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x * x)))

    k50 = int(np.argmin(np.abs(t - 50.0)))
    return Figures(
        settling_time=settle,
        rms_x=rms(e[w, 0]),
        rms_y=rms(e[w, 1]),
        rms_psi=rms(e[w, 2]),
        rms_position=rms(pos_err[w]),
        steady_position_error=float(np.max(pos_err[w])),
        max_tau=(
            float(np.max(np.abs(tau[:, 0]))),
            float(np.max(np.abs(tau[:, 1]))),
            float(np.max(np.abs(tau[:, 2]))),
        ),
        observer_rms=(rms(b_err[obs, 0]), rms(b_err[obs, 1]), rms(b_err[obs, 2])),
        error_at_50=float(pos_err[k50]),
    )


@functools.cache
def predict_paper_figures(dt: float = 0.01) -> Figures:
    """The paper's figures from the continuous-time closed-loop error dynamics (module notes).

    ``tau`` along the predicted trajectory comes from the matrix-form law (eq. 26) evaluated at
    the predicted state ``eta = eta_d + eta_e``, ``nu = chi1 + chi_e``, ``b_hat = b - b~``.
    """
    m = mass_matrix()
    m_inv = np.linalg.inv(m)
    c1, c2, k0 = PAPER_C1, PAPER_C2, PAPER_K0

    terms = [(a * w, w, ph) for axis in PAPER_B_TERMS for a, w, ph in axis]
    counts = [len(axis) for axis in PAPER_B_TERMS]
    owner = np.repeat(np.arange(3), counts)
    amp_w = np.array([x[0] for x in terms])
    omega = np.array([x[1] for x in terms])
    phase = np.array([x[2] for x in terms])

    def rhs(t: float, z: np.ndarray) -> np.ndarray:
        eta_e, chi_e, bt = z[0:3], z[3:6], z[6:9]
        c, s = math.cos(W * t + eta_e[2]), math.sin(W * t + eta_e[2])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        b_dot = np.bincount(owner, amp_w * np.cos(omega * t + phase), minlength=3)
        return np.concatenate(
            [
                -c1 @ eta_e + rot @ chi_e,
                m_inv @ (-rot.T @ eta_e - c2 @ chi_e + bt),
                -k0 @ bt + b_dot,
            ]
        )

    ref0 = paper_reference(np.array(0.0))
    eta_e0 = PAPER_ETA0 - ref0.pos
    chi1_0 = rotation(PAPER_ETA0[2]).T @ (-c1 @ eta_e0 + ref0.vel)
    z0 = np.concatenate([eta_e0, PAPER_NU0 - chi1_0, paper_disturbance(0.0)])
    n = round(PAPER_DURATION / dt) + 1
    t = np.arange(n) * dt
    sol = solve_ivp(rhs, (0.0, t[-1]), z0, method="DOP853", t_eval=t, rtol=1e-10, atol=1e-12)
    z = sol.y.T
    eta_e, chi_e, bt = z[:, 0:3], z[:, 3:6], z[:, 6:9]
    ref = paper_reference(t)
    eta = ref.pos + eta_e
    _, chi1, _ = chi1_and_derivative(c1, eta, np.zeros_like(eta), ref)  # chi1 needs no nu
    nu = chi1 + chi_e
    b_hat = paper_disturbance(t) - bt
    tau = law(c1, c2, eta, nu, ref, b_hat)
    pos_err = np.hypot(eta_e[:, 0], eta_e[:, 1])
    e = np.column_stack([eta_e[:, 0], eta_e[:, 1], wrap(eta_e[:, 2])])
    return figures_of(t, pos_err, e, tau, bt)


def linear_sampled_loop(
    rate: float,
    delay: int = 0,
    c1: np.ndarray = PAPER_C1,
    c2: np.ndarray = PAPER_C2,
    k0: np.ndarray = PAPER_K0,
) -> np.ndarray:
    """The one-period map of the paper's loop linearised at rest, written out by hand.

    At nu = 0 the Coriolis term is quadratic and the |.| damping terms have zero slope, so the
    plant is eta_dot = nu, M nu_dot = -D(0) nu + tau. Linearised at rest about a reference at
    rest, eq. 21 gives chi1 = -C1 eta, chi1_dot = -C1 nu, and eq. 26
    tau = D(0) nu - M C1 nu - eta - C2 (nu + C1 eta) - b_hat. The observer (eqs. 7-8, sampled
    with its bracket w = -D(0) nu + tau + K0 M nu held) keeps beta. The plant is discretised
    with the zero-order hold; the controller sees the state ``delay`` periods old. State:
    (x_k, x_{k-1}, ..., x_{k-delay}, beta_k), x = (eta, nu).
    """
    t = 1.0 / rate
    m = mass_matrix()
    m_inv = np.linalg.inv(m)
    d0 = damping_matrix(np.zeros(3))
    eye, zero = np.eye(3), np.zeros((3, 3))
    a = np.block([[zero, eye], [zero, -m_inv @ d0]])
    b = np.vstack([zero, m_inv])
    aug = np.zeros((9, 9))
    aug[:6, :6], aug[:6, 6:] = a * t, b * t
    e = scipy.linalg.expm(aug)
    ad, bd = e[:6, :6], e[:6, 6:]
    # tau = kx x_used + kb beta,  with b_hat = beta + K0 M nu_used
    kx = np.hstack([-eye - c2 @ c1, d0 - m @ c1 - c2 - k0 @ m])
    kb = -eye
    phi = scipy.linalg.expm(-k0 * t)
    # beta' = phi beta + (phi - I) (-D(0) nu + tau + K0 M nu)
    wx = np.hstack([zero, -d0 + k0 @ m]) + kx
    bx, bb = (phi - eye) @ wx, phi + (phi - eye) @ kb
    # Built from Kronecker products (the service fills index ranges): the chain of states
    # shifts down one place a period, the newest is integrated, and the law sees the oldest.
    first = np.eye(delay + 1)[:, :1]  # column selecting x_k
    oldest = np.eye(delay + 1)[delay:, :]  # row selecting x_{k-delay}
    chain = (
        np.kron(np.eye(delay + 1, k=-1), np.eye(6))
        + np.kron(first @ first.T, ad)
        + np.kron(first @ oldest, bd @ kx)
    )
    top = np.hstack([chain, np.kron(first, bd @ kb)])
    return np.vstack([top, np.hstack([np.kron(oldest, bx), bb])])


def loop_radius(rate: float, delay: int = 0, **gains: np.ndarray) -> float:
    """Spectral radius of :func:`linear_sampled_loop`."""
    return float(np.max(np.abs(np.linalg.eigvals(linear_sampled_loop(rate, delay, **gains)))))


def slowest_stable_rate(
    delay: int = 0, lo: float = 5.0, hi: float = 500.0, **gains: np.ndarray
) -> float:
    """The rate [Hz] at which the spectral radius of :func:`linear_sampled_loop` crosses 1
    (bisection to 1e-4 relative; unstable at ``lo``, stable at ``hi``)."""

    def radius(f: float) -> float:
        return loop_radius(f, delay, **gains)

    assert radius(lo) > 1.0 > radius(hi)
    while hi - lo > 1e-4 * hi:
        mid = 0.5 * (lo + hi)
        if radius(mid) < 1.0:
            hi = mid
        else:
            lo = mid
    return hi
