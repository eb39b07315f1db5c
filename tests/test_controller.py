"""Tests that would catch a wrong controller: observer, law, Lyapunov function, sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.types import wrap_angle
from service.core.backstepping import BacksteppingLaw, backstepping, stabilising_function
from service.core.controller import GuidanceController, saturate
from service.core.model import (
    body_acceleration,
    mass_matrix,
    rotation,
)
from service.core.observer import DisturbanceObserver
from service.core.reference import Ellipse, ReferencePoint
from service.core.sample_rate import rate_limits, spectral_radius
from tests import independent as ind
from tests.conftest import CYBERSHIP2, examples

DIAG = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def diag(a: float, b: float, c: float):
    return ((a, 0.0, 0.0), (0.0, b, 0.0), (0.0, 0.0, c))


C1 = diag(0.05, 0.05, 0.05)
C2 = diag(120.0, 120.0, 120.0)
K0 = diag(2.0, 2.0, 2.0)
# A full (non-diagonal) SPD gain, to exercise the off-diagonal terms.
C1_FULL = ((0.08, 0.01, 0.0), (0.01, 0.05, 0.005), (0.0, 0.005, 0.06))
K0_FULL = ((2.0, 0.3, 0.1), (0.3, 1.5, 0.0), (0.1, 0.0, 2.5))
PAPER_REF = Ellipse(center=(0.0, 2.5), semi_axes=(4.0, 2.5), rate=0.02)

pos = st.floats(-20.0, 20.0, allow_nan=False)
ang = st.floats(-10.0, 10.0, allow_nan=False)
vel = st.floats(-1.0, 1.0, allow_nan=False)
yaw_rate = st.floats(-0.5, 0.5, allow_nan=False)
force = st.floats(-10.0, 10.0, allow_nan=False)
times = st.floats(0.0, 1000.0, allow_nan=False)
states = st.tuples(pos, pos, ang, vel, vel, yaw_rate)
forces = st.tuples(force, force, force)


def _model():
    from service.config.vessel import load_vessel

    return load_vessel(CYBERSHIP2)


MODEL = _model()


@settings(max_examples=examples(200))
@given(states, times, st.sampled_from([C1, C1_FULL]))
def test_chi1_dot_matches_finite_difference(x, t, c1):
    """chi1_dot (analytic, no acceleration needed) against a central difference along the
    motion eta_dot = R(psi) nu, with the reference moving in time."""
    eta, nu = np.array(x[:3]), np.array(x[3:])
    eta_dot = rotation(eta[2]) @ nu
    h = 1e-5  # [s]

    def chi1_at(dt: float) -> np.ndarray:
        e = eta + dt * eta_dot
        chi1, _, _, _, _ = stabilising_function(c1, tuple(e), tuple(nu), PAPER_REF(t + dt))
        return np.array(chi1)

    numeric = (chi1_at(h) - chi1_at(-h)) / (2 * h)
    _, analytic, _, _, _ = stabilising_function(c1, tuple(eta), tuple(nu), PAPER_REF(t))
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-8)


@settings(max_examples=examples(200))
@given(states, forces, forces, forces, st.sampled_from([K0, K0_FULL]))
def test_observer_identity(x, beta, tau, b, k0):
    """b_hat_dot = K0 (b - b_hat) (eq. 10) with the true acceleration, no acceleration measured."""
    obs = DisturbanceObserver.create(MODEL, k0, 0.01)
    nu = x[3:]
    b_hat = np.array(obs.estimate(beta, nu))
    nu_dot = np.array(body_acceleration(MODEL, *nu, *(np.array(tau) + np.array(b))))
    beta_dot = np.array(obs.beta_derivative(beta, nu, tau))
    b_hat_dot = beta_dot + np.array(k0) @ mass_matrix(MODEL) @ nu_dot
    expected = np.array(k0) @ (np.array(b) - b_hat)
    np.testing.assert_allclose(b_hat_dot, expected, rtol=1e-9, atol=1e-9)


def test_sampled_observer_integrates_eq8_exactly():
    """With nu and tau held, propagate() equals eq. 8 integrated by a tight ODE solver."""
    from scipy.integrate import solve_ivp

    obs = DisturbanceObserver.create(MODEL, K0_FULL, 0.05)
    beta0, nu, tau = (0.3, -0.2, 0.1), (0.2, 0.05, -0.03), (1.0, -2.0, 0.5)
    sol = solve_ivp(
        lambda t, b: obs.beta_derivative(tuple(b), nu, tau),
        (0.0, 0.05),
        beta0,
        rtol=1e-12,
        atol=1e-14,
    )
    np.testing.assert_allclose(obs.propagate(beta0, nu, tau), sol.y[:, -1], atol=1e-11)


def _v2_and_derivative(x, b_hat, t, c1=C1, k0=K0):
    """V2 = 1/2 eta_e' eta_e + 1/2 chi_e' M chi_e + 1/2 b~' b~ (eq. 24), its time derivative
    along the continuous closed loop with b = 0 (so b~ = -b_hat), and eq. 27's closed form of
    that derivative, -eta_e' C1 eta_e - chi_e' C2 chi_e + chi_e' b~ - b~' K0 b~.

    eta_e, chi1 and chi1_dot come from the independent matrix form (tests/independent.py), so a
    term missing from the project's law (M chi1_dot, say) leaves V2_dot != eq. 27 instead of
    cancelling against the same omission."""
    eta, nu = np.array(x[:3]), np.array(x[3:])
    ref = PAPER_REF(t)
    law = BacksteppingLaw(MODEL, c1, C2)
    out = backstepping(law, tuple(eta), tuple(nu), ref, b_hat)
    m = mass_matrix(MODEL)
    iref = ind.Reference(np.array(ref.pos), np.array(ref.vel), np.array(ref.acc))
    c1m = np.array(c1)
    eta_e, chi1, chi1_dot = ind.chi1_and_derivative(c1m, eta, nu, iref)
    chi_e = nu - chi1
    bt = -np.array(b_hat)
    v2 = 0.5 * eta_e @ eta_e + 0.5 * chi_e @ m @ chi_e + 0.5 * bt @ bt
    nu_dot = np.array(body_acceleration(MODEL, *nu, *out.tau))  # b = 0
    eta_e_dot = rotation(eta[2]) @ nu - np.array(ref.vel)
    chi_e_dot = nu_dot - chi1_dot
    bt_dot = -np.array(k0) @ bt  # eq. 11 with b_dot = 0
    v2_dot = eta_e @ eta_e_dot + chi_e @ m @ chi_e_dot + bt @ bt_dot
    eq27 = -eta_e @ c1m @ eta_e - chi_e @ np.array(C2) @ chi_e + chi_e @ bt - bt @ np.array(k0) @ bt
    return v2, v2_dot, eq27


@settings(max_examples=examples(300))
@given(states, forces, times, st.sampled_from([C1, C1_FULL]))
def test_lyapunov_v2_decreases_without_disturbance(x, b_hat, t, c1):
    """With b = 0, dV2/dt equals eq. 27 exactly (the law cancels every other term) and is
    negative away from the origin."""
    v2, v2_dot, eq27 = _v2_and_derivative(x, b_hat, t, c1)
    assert v2_dot == pytest.approx(eq27, rel=1e-8, abs=1e-9), (
        f"dV2/dt = {v2_dot} is not eq. 27's {eq27}: a term of eq. 26 is missing or wrong"
    )
    assert v2_dot <= 1e-9 * max(1.0, v2)
    if v2 > 1e-6:
        assert v2_dot < 0.0


def test_lyapunov_v2_decreases_along_sampled_run():
    """The implemented sampled loop at the paper's gains and 100 Hz, b = 0: V2 decreases."""
    from plant_sim.closed_loop import run_closed_loop
    from plant_sim.disturbance import NoDisturbance

    ctrl = GuidanceController.create(MODEL, C1, C2, K0, 0.01)
    v2s: list[float] = []

    def record(tick):
        v2, _, _ = _v2_and_derivative(tick.x, tick.out.b_hat, tick.t)
        v2s.append(v2)

    run_closed_loop(
        ctrl,
        PAPER_REF,
        MODEL,
        NoDisturbance(),
        (1.0, 1.0, math.pi / 4, 0.0, 0.0, 0.0),
        (0.5, -0.5, 0.2),
        2000,
        record,
    )
    v = np.array(v2s)
    assert v[-1] < 0.2 * v[0]
    # Sampling adds a small O(T) perturbation; allow 1e-6 relative wiggle, no growth.
    assert np.all(np.diff(v) <= 1e-6 * v[:-1])


def test_yaw_error_is_wrapped():
    law = BacksteppingLaw(MODEL, C1, C2)
    ref = ReferencePoint((0.0, 0.0, 0.02 * 320.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    psi_measured = wrap_angle(0.02 * 320.0) % (2 * math.pi)  # same heading, other branch
    out = backstepping(law, (0.0, 0.0, psi_measured), (0.0, 0.0, 0.0), ref, (0.0, 0.0, 0.0))
    assert abs(out.eta_e[2]) < 1e-9
    assert abs(out.tau[2]) < 1e-6


def test_saturation_clips_and_observer_sees_applied_force():
    limits = (1.0, 2.0, 0.5)
    ctrl = GuidanceController.create(MODEL, C1, C2, K0, 0.01, limits)
    beta = ctrl.initial_beta((0.0, 0.0, 0.0))
    out = ctrl.step(beta, (1.0, 1.0, math.pi / 4), (0.0, 0.0, 0.0), PAPER_REF(0.0))
    assert all(abs(a) <= lim for a, lim in zip(out.tau, limits, strict=True))
    assert any(abs(a) > lim for a, lim in zip(out.tau_requested, limits, strict=True))
    expected = ctrl.observer.propagate(beta, (0.0, 0.0, 0.0), out.tau)
    assert out.beta == pytest.approx(expected)
    assert saturate((5.0, -5.0, 0.1), limits) == (1.0, -2.0, 0.1)


def test_rate_limits_of_paper_gains():
    """The slowest stable rates against tests/independent.py's hand-linearised loop (paper
    gains and Skjetne's values typed in there; control.md says about 22 Hz and 44 Hz)."""
    lim = rate_limits(MODEL, C1, C2, K0)
    # The project bisects to 1e-3 and returns the stable end; the reference to 1e-4.
    for name, got, delay in (("zoh", lim.zoh, 0), ("one_sample_delay", lim.one_sample_delay, 1)):
        exp = ind.slowest_stable_rate(delay)
        assert exp * (1 - 2e-4) <= got <= exp * (1 + 1.2e-3), (
            f"rate limit {name} moved: {got:.4f} Hz, independent {exp:.4f} Hz"
        )
    # The spectral radius itself, on both sides of the limits and with older states.
    for rate in (0.9 * lim.zoh, 1.1 * lim.zoh, 30.0, 100.0, 250.0):
        for delay in (0, 1, 2, 3):
            got = spectral_radius(MODEL, C1, C2, K0, rate, delay=delay)
            exp = float(np.max(np.abs(np.linalg.eigvals(ind.linear_sampled_loop(rate, delay)))))
            assert got == pytest.approx(exp, rel=1e-7), (
                f"spectral radius at {rate:.1f} Hz, delay {delay}: {got} vs independent {exp}"
            )
    assert spectral_radius(MODEL, C1, C2, K0, 0.9 * lim.zoh) > 1.0
    assert spectral_radius(MODEL, C1, C2, K0, 1.1 * lim.zoh) < 1.0
    # At 100 Hz the loop stands a state two periods old, not three (the fault study's finding).
    assert spectral_radius(MODEL, C1, C2, K0, 100.0, delay=2) < 1.0
    assert spectral_radius(MODEL, C1, C2, K0, 100.0, delay=3) > 1.0
    # The default 100 Hz keeps at least 2x over the one-sample-delay limit.
    assert 2.0 * lim.one_sample_delay <= 100.0
    with pytest.raises(ValueError, match="delay must be a whole number of periods"):
        spectral_radius(MODEL, C1, C2, K0, 100.0, delay=-1)


def test_rate_limit_predicts_divergence_of_the_nonlinear_loop():
    """Below the computed limit the real sampled loop blows up; above it, it converges."""
    from plant_sim.closed_loop import run_closed_loop
    from plant_sim.disturbance import NoDisturbance

    lim = rate_limits(MODEL, C1, C2, K0).zoh
    finals = {}
    for rate in (0.85 * lim, 1.2 * lim):
        ctrl = GuidanceController.create(MODEL, C1, C2, K0, 1.0 / rate)
        errs: list[float] = []
        run_closed_loop(
            ctrl,
            PAPER_REF,
            MODEL,
            NoDisturbance(),
            (0.0, 2.5 - 2.5, 0.0, 0.01, 0.0, 0.0),
            (0.0, 0.0, 0.0),
            int(5 * rate),
            lambda tick, errs=errs: errs.append(abs(tick.x[5]) + abs(tick.x[4])),
        )
        finals[rate] = errs[-1]
    slow, fast = sorted(finals)
    assert finals[slow] > 1.0 or not math.isfinite(finals[slow])
    assert finals[fast] < 0.05


def test_rate_limit_scan_edges():
    """A limit between the scan's two highest rates (3750 and 5000 Hz) is still found by
    bisection, and gains no scanned rate can hold give an infinite limit. C2 = 23700 puts the
    hand-linearised loop's limit at 4354 Hz; C2 = 1e6 leaves it unstable even at 5000 Hz."""
    c2 = diag(23700.0, 23700.0, 23700.0)
    got = rate_limits(MODEL, C1, c2, K0).zoh
    exp = ind.slowest_stable_rate(0, lo=1000.0, hi=20000.0, c2=np.array(c2))
    assert exp * (1 - 2e-4) <= got <= exp * (1 + 1.2e-3), f"limit {got} Hz, independent {exp}"
    huge = diag(1e6, 1e6, 1e6)
    assert ind.loop_radius(5000.0, 0, c2=np.array(huge)) > 1.0
    lim = rate_limits(MODEL, C1, huge, K0)
    assert lim.zoh == math.inf and lim.one_sample_delay == math.inf
