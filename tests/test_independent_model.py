"""The project's model, observer and law against the independent matrix form in
``tests/independent.py`` (written from the paper and Skjetne 2004, values typed in there).

The project computes on components for speed; here every entry of M, C(nu) and D(nu), chi1,
chi1_dot, eq. 26's tau and the observer's eqs. 7-8 are compared with the matrix form to
rounding, at random states that include negative and large velocities (|u|, |v| up to 5 m/s,
|r| up to 3 rad/s: four times what the ship ever does, where a wrong |.| or sign shows at once).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.types import wrap_angle
from service.config.vessel import load_vessel
from service.core.backstepping import BacksteppingLaw, backstepping, stabilising_function
from service.core.controller import NO_LIMITS, GuidanceController, saturate
from service.core.model import (
    body_acceleration,
    coriolis_damping_force,
    coriolis_matrix,
    damping_coefficients,
    damping_matrix,
    mass_matrix,
    mass_times,
    rotation,
    vessel_derivative,
)
from service.core.observer import DisturbanceObserver
from service.core.reference import Ellipse, ReferencePoint
from tests import independent as ind
from tests.conftest import CYBERSHIP2, examples

MODEL = load_vessel(CYBERSHIP2)
RTOL = 1e-12  # rounding: the two forms add the same terms in different orders
ATOL = 1e-10  # [N] on forces of up to ~1e3 N at the largest velocities

big_speed = st.floats(-5.0, 5.0, allow_nan=False)
big_rate = st.floats(-3.0, 3.0, allow_nan=False)
velocities = st.tuples(big_speed, big_speed, big_rate)
position = st.floats(-50.0, 50.0, allow_nan=False)
heading = st.floats(-20.0, 20.0, allow_nan=False)
poses = st.tuples(position, position, heading)
small = st.floats(-2.0, 2.0, allow_nan=False)
vec3 = st.tuples(small, small, small)
forces = st.tuples(*(st.floats(-20.0, 20.0, allow_nan=False),) * 3)
references = st.tuples(poses, vec3, vec3)
matrix_entries = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=9, max_size=9)


def spd(entries: list[float], scale: float, floor: float) -> np.ndarray:
    """A symmetric positive definite matrix ``scale (A A^T) + floor I`` from nine numbers."""
    a = np.array(entries).reshape(3, 3)
    return scale * (a @ a.T) + floor * np.eye(3)


def as_mat3(a: np.ndarray):
    return tuple(tuple(float(x) for x in row) for row in a)


def close(actual, expected, what: str, atol: float = ATOL) -> None:
    np.testing.assert_allclose(
        np.asarray(actual, dtype=float), expected, rtol=RTOL, atol=atol, err_msg=what
    )


def test_vessel_file_is_skjetne_2004():
    """deploy/vessels/cybership2.yaml holds the values of control.md's table, typed in here."""
    expected = {
        "m": ind.M_RB, "Iz": ind.IZ, "xg": ind.XG,
        "X_udot": ind.X_UDOT, "Y_vdot": ind.Y_VDOT, "Y_rdot": ind.Y_RDOT,
        "N_vdot": ind.N_VDOT, "N_rdot": ind.N_RDOT,
        "X_u": ind.X_U, "X_uu": ind.X_AUU, "X_uuu": ind.X_UUU,
        "Y_v": ind.Y_V, "Y_vv": ind.Y_AVV, "Y_rv": ind.Y_ARV,
        "Y_r": ind.Y_R, "Y_vr": ind.Y_AVR, "Y_rr": ind.Y_ARR,
        "N_v": ind.N_V, "N_vv": ind.N_AVV, "N_rv": ind.N_ARV,
        "N_r": ind.N_R, "N_vr": ind.N_AVR, "N_rr": ind.N_ARR,
    }  # fmt: skip
    model = load_vessel(CYBERSHIP2)
    for name, value in expected.items():
        assert getattr(model, name) == value, f"cybership2.yaml: {name} = {getattr(model, name)}"


def test_mass_matrix_and_its_inverse():
    model = load_vessel(CYBERSHIP2)  # derived entries are computed on construction
    close(mass_matrix(model), ind.mass_matrix(), "M")
    close((model.m11, model.m22, model.m23, model.m33), (25.8, 33.8, 23.8 * 0.046, 2.76), "m_ij")
    inv = np.array(
        [[model.inv11, 0, 0], [0, model.inv22, model.inv23], [0, model.inv23, model.inv33]]
    )
    close(inv, np.linalg.inv(ind.mass_matrix()), "M^-1")
    # M a, component form
    a = np.array([0.3, -1.2, 2.5])
    close(mass_times(model, *a), ind.mass_matrix() @ a, "M a")


@settings(max_examples=examples(300))
@given(velocities)
def test_coriolis_matrix_entries(nu):
    """C(nu) entry by entry (not only its skew-symmetry), and C(nu) nu."""
    expected = ind.coriolis_matrix(np.array(nu))
    close(coriolis_matrix(MODEL, np.array(nu)), expected, "C(nu)")
    assert np.array(nu) @ expected @ np.array(nu) == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=examples(300))
@given(velocities)
def test_damping_matrix_entries(nu):
    """D(nu) entry by entry at negative and large velocities (the |.| and u^2 terms)."""
    close(damping_matrix(MODEL, np.array(nu)), ind.damping_matrix(np.array(nu)), "D(nu)")
    d = ind.damping_matrix(np.array(nu))
    close(
        damping_coefficients(MODEL, *nu),
        [d[0, 0], d[1, 1], d[1, 2], d[2, 1], d[2, 2]],
        "d11, d22, d23, d32, d33",
    )


@settings(max_examples=examples(300))
@given(velocities)
def test_hydrodynamic_force_and_acceleration(nu):
    """n(nu) = C(nu) nu + D(nu) nu and nu_dot of eq. 2, component form against matrix form."""
    close(coriolis_damping_force(MODEL, *nu), ind.hydro_force(np.array(nu)), "C nu + D nu")
    f = np.array([3.0, -7.0, 1.5])
    close(body_acceleration(MODEL, *nu, *f), ind.acceleration(np.array(nu), f), "nu_dot")


@settings(max_examples=examples(300))
@given(velocities)
def test_damping_dissipates_where_the_model_says_it_must(nu):
    """nu^T D(nu) nu > 0 wherever the symmetric part of the independent D(nu) is positive
    definite; in pure surge, pure sway or pure yaw it always is (d11, d22, d33 > 0 for these
    coefficients while |v| < 23 m/s), so those are checked for every sample too. The
    symmetric part is indefinite near rest (d23 + d32 = 7.2 against d22 d33 = 1.7): there the
    sign is not prescribed, and only agreement with the independent form is asserted."""
    v = np.array(nu)
    d_proj = damping_matrix(MODEL, v)
    d_ind = ind.damping_matrix(v)
    close(v @ d_proj @ v, v @ d_ind @ v, "nu' D nu", atol=1e-9)
    if np.all(np.linalg.eigvalsh(0.5 * (d_ind + d_ind.T)) > 0.0) and v @ v > 1e-12:
        assert v @ d_proj @ v > 0.0, f"nu' D nu <= 0 at {nu} where D + D' > 0"
    for i in range(3):
        axis = np.zeros(3)
        axis[i] = v[i]
        if abs(axis[i]) > 1e-6:
            power = axis @ damping_matrix(MODEL, axis) @ axis
            assert power > 0.0, f"nu' D nu = {power} <= 0 on axis {i} at {axis}"


def test_damping_symmetric_part_is_definite_at_speed_and_indefinite_at_rest():
    """The dissipativity test above covers both regions (it would pass vacuously otherwise)."""
    sym = lambda nu: 0.5 * (ind.damping_matrix(nu) + ind.damping_matrix(nu).T)  # noqa: E731
    assert np.min(np.linalg.eigvalsh(sym(np.zeros(3)))) < 0.0
    assert np.min(np.linalg.eigvalsh(sym(np.array([1.0, 1.0, 1.0])))) > 0.0


@given(velocities, st.sampled_from([0.7, 1.3]))
def test_scaled_nominal_model(nu, factor):
    """scaled(k) multiplies M, C and D by k (the mismatch study's nominal model)."""
    s = MODEL.scaled(factor)
    close(mass_matrix(s), ind.mass_matrix(factor), "k M")
    close(coriolis_damping_force(s, *nu), ind.hydro_force(np.array(nu), factor), "k n(nu)")


@given(st.tuples(position, position, heading, big_speed, big_speed, big_rate), forces)
def test_kinematics_and_kinetics(x, f):
    """vessel_derivative = (R(psi) nu, M^-1 (f - n(nu)))."""
    psi, nu = x[2], np.array(x[3:])
    d = vessel_derivative(MODEL, x, f)
    close(d[:3], ind.rotation(psi) @ nu, "eta_dot")
    close(d[3:], ind.acceleration(nu, np.array(f)), "nu_dot")
    close(rotation(psi), ind.rotation(psi), "R(psi)")


@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_matches(a):
    assert wrap_angle(a) == pytest.approx(float(ind.wrap(a)), abs=1e-9)


@given(st.floats(0.0, 2000.0, allow_nan=False))
def test_paper_ellipse_is_eq_38(t):
    ref = Ellipse(center=(0.0, 2.5), semi_axes=(4.0, 2.5), rate=0.02)(t)
    exp = ind.paper_reference(np.array(t))
    close(ref.pos, exp.pos, "eta_d", atol=1e-12)
    close(ref.vel, exp.vel, "eta_d_dot", atol=1e-12)
    close(ref.acc, exp.acc, "eta_d_ddot", atol=1e-12)


def _ref(r) -> tuple[ReferencePoint, ind.Reference]:
    pos, vel, acc = r
    return ReferencePoint(pos, vel, acc), ind.Reference(np.array(pos), np.array(vel), np.array(acc))


@settings(max_examples=examples(300))
@given(poses, velocities, references, matrix_entries)
def test_chi1_and_its_derivative(eta, nu, r, c1_entries):
    """chi1 (eq. 21), chi1_dot and the wrapped eta_e, for a full SPD C1."""
    c1 = spd(c1_entries, 0.1, 0.01)
    ref, iref = _ref(r)
    chi1, chi1_dot, eta_e, c, s = stabilising_function(as_mat3(c1), eta, nu, ref)
    e_exp, chi1_exp, chi1_dot_exp = ind.chi1_and_derivative(c1, np.array(eta), np.array(nu), iref)
    close(eta_e, e_exp, "eta_e", atol=1e-9)
    close(chi1, chi1_exp, "chi1")
    close(chi1_dot, chi1_dot_exp, "chi1_dot")
    assert (c, s) == pytest.approx((math.cos(eta[2]), math.sin(eta[2])))


@settings(max_examples=examples(300))
@given(poses, velocities, references, forces, matrix_entries, matrix_entries)
def test_eq26_tau(eta, nu, r, b_hat, c1_entries, c2_entries):
    """tau of eq. 26 and chi_e = nu - chi1, for full SPD C1 and C2."""
    c1, c2 = spd(c1_entries, 0.1, 0.01), spd(c2_entries, 50.0, 10.0)
    ref, iref = _ref(r)
    out = backstepping(BacksteppingLaw(MODEL, as_mat3(c1), as_mat3(c2)), eta, nu, ref, b_hat)
    expected = ind.law(c1, c2, np.array(eta), np.array(nu), iref, np.array(b_hat))
    close(out.tau, expected, "tau (eq. 26)", atol=1e-8)
    _, chi1, _ = ind.chi1_and_derivative(c1, np.array(eta), np.array(nu), iref)
    close(out.chi_e, np.array(nu) - chi1, "chi_e")


@settings(max_examples=examples(200))
@given(velocities, forces, forces, matrix_entries)
def test_observer_eqs_7_and_8(nu, beta, tau, k0_entries):
    """b_hat (eq. 7), beta_dot (eq. 8) and one sampled period, for a full SPD K0.

    Over a period with nu and tau held, eq. 8 is beta_dot = -K0 (beta + w) with w constant, so
    beta(T) + w = expm(-K0 T) (beta(0) + w): the exact sampled update, derived here."""
    k0 = spd(k0_entries, 1.0, 0.5)
    period = 0.01
    obs = DisturbanceObserver.create(MODEL, as_mat3(k0), period)
    v, b, f = np.array(nu), np.array(beta), np.array(tau)
    close(obs.estimate(beta, nu), b + k0 @ ind.mass_matrix() @ v, "b_hat (eq. 7)", atol=1e-9)
    close(
        obs.beta_derivative(beta, nu, tau),
        ind.observer_beta_dot(k0, b, v, f),
        "beta_dot (eq. 8)",
        atol=1e-8,
    )
    w = -ind.hydro_force(v) + f + k0 @ ind.mass_matrix() @ v
    expected = scipy.linalg.expm(-k0 * period) @ (b + w) - w
    close(obs.propagate(beta, nu, tau), expected, "beta after one period", atol=1e-8)
    # Starting the estimate at b_hat0 (here the tau sample): beta = b_hat0 - K0 M nu (eq. 7).
    beta0 = obs.initial_beta(nu, tau)
    close(beta0, f - k0 @ ind.mass_matrix() @ v, "initial beta", atol=1e-9)
    close(obs.estimate(beta0, nu), f, "estimate at the initial beta", atol=1e-9)


@settings(max_examples=examples(200))
@given(poses, velocities, references, forces)
def test_controller_step_composes_the_equations(eta, nu, r, beta):
    """One GuidanceController.step at the paper's gains with limits: b_hat from eq. 7, tau from
    eq. 26 clipped per axis, and beta propagated with the clipped (applied) tau."""
    limits = (6.0, 5.0, 4.0)
    ctrl = GuidanceController.create(
        MODEL, as_mat3(ind.PAPER_C1), as_mat3(ind.PAPER_C2), as_mat3(ind.PAPER_K0), 0.01, limits
    )
    ref, iref = _ref(r)
    out = ctrl.step(beta, eta, nu, ref)
    v = np.array(nu)
    b_hat = np.array(beta) + ind.PAPER_K0 @ ind.mass_matrix() @ v
    requested = ind.law(ind.PAPER_C1, ind.PAPER_C2, np.array(eta), v, iref, b_hat)
    close(out.b_hat, b_hat, "b_hat", atol=1e-9)
    e_exp, _, _ = ind.chi1_and_derivative(ind.PAPER_C1, np.array(eta), v, iref)
    close(out.eta_e, e_exp, "eta_e", atol=1e-9)
    close(out.tau_requested, requested, "tau requested", atol=1e-8)
    applied = np.clip(requested, -np.array(limits), np.array(limits))
    close(out.tau, applied, "tau applied", atol=1e-8)
    w = -ind.hydro_force(v) + applied + ind.PAPER_K0 @ ind.mass_matrix() @ v
    expected = scipy.linalg.expm(-ind.PAPER_K0 * 0.01) @ (np.array(beta) + w) - w
    close(out.beta, expected, "beta with the applied tau", atol=1e-8)


def test_first_command_of_the_paper_scenario(paper):
    """tau(0) of Section IV: the largest sway command of the run (the figure tests' max |tau|
    in sway rests on it), computed from the matrix form at the initial state."""
    ctrl = paper.guidance.controller()
    beta = ctrl.initial_beta(paper.nu0, paper.b_hat0)
    out = ctrl.step(beta, paper.eta0, paper.nu0, paper.guidance.reference(0.0))
    expected = ind.law(
        ind.PAPER_C1, ind.PAPER_C2, ind.PAPER_ETA0, ind.PAPER_NU0,
        ind.paper_reference(np.array(0.0)), np.zeros(3),
    )  # fmt: skip
    close(out.tau, expected, "tau(0)")
    # By hand, sway: nu(0) = 0 and b_hat(0) = 0, so n(nu) = 0, chi_e = -chi1 and
    # tau_v = m22 chi1_dot_v + m23 chi1_dot_r - (R^T eta_e)_v + C2 chi1_v, with
    # eta_e(0) = (1, 1, pi/4), eta_d_dot(0) = (0.08, 0, 0.02), eta_d_ddot(0) = (0, 0.001, 0).
    c = s = math.sqrt(0.5)  # psi(0) = pi/4
    w0, w1 = -0.05 * 1.0 + 0.08, -0.05 * 1.0 + 0.0  # -C1 eta_e + eta_d_dot, x and y
    chi1_v = -s * w0 + c * w1
    re_v = -s * 1.0 + c * 1.0  # (R^T eta_e)_v = 0 at pi/4 with ex = ey
    h0, h1, h2 = 0.05 * 0.08 + 0.0, 0.05 * 0.0 + 0.001, 0.05 * 0.02  # C1 eta_d_dot + eta_d_ddot
    chi1_dot_v, chi1_dot_r = -s * h0 + c * h1, h2
    m = ind.mass_matrix()
    tau_v = m[1, 1] * chi1_dot_v + m[1, 2] * chi1_dot_r - re_v + 120.0 * chi1_v
    assert out.tau[1] == pytest.approx(tau_v, rel=1e-12), "tau_sway(0) by hand"
    assert -6.9 < out.tau[1] < -6.8, f"first sway command moved: {out.tau[1]} N"


def test_component_forms_accept_a_batch():
    """The batch (array) path of the component code equals the matrix form per vessel: the
    force, the vessel's derivative (the NumPy branch of the heading's cos/sin) and saturation
    with a different limit per axis."""
    rng = np.random.default_rng(7)
    nu = rng.uniform(-3.0, 3.0, size=(50, 3))
    got = np.column_stack(coriolis_damping_force(MODEL, nu[:, 0], nu[:, 1], nu[:, 2]))
    close(got, ind.hydro_force(nu), "batch C nu + D nu")
    psi = rng.uniform(-7.0, 7.0, size=50)
    force = rng.uniform(-20.0, 20.0, size=(50, 3))
    state = (rng.uniform(-5, 5, 50), rng.uniform(-5, 5, 50), psi, nu[:, 0], nu[:, 1], nu[:, 2])
    d = np.column_stack(vessel_derivative(MODEL, state, tuple(force.T)))
    close(d[:, :3], ind.mv(ind.rotation(psi), nu), "batch eta_dot")
    close(d[:, 3:], ind.acceleration(nu, force), "batch nu_dot")
    limits = (3.0, 5.0, 7.0)
    clipped = np.column_stack(saturate(tuple(force.T), limits))
    close(clipped, np.clip(force, -np.array(limits), np.array(limits)), "batch saturation")
    assert saturate((4.0, -6.0, 7.5), limits) == (3.0, -5.0, 7.0)
    assert saturate((1.0, 2.0, 3.0), NO_LIMITS) == (1.0, 2.0, 3.0)
