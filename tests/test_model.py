"""The vessel model: matrices as in control.md, the component forms agree with them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.model import (
    body_acceleration,
    coriolis_damping_force,
    coriolis_matrix,
    damping_matrix,
    load_vessel,
    mass_matrix,
    rotation,
    vessel_derivative,
    wrap_angle,
)
from service.validation import ConfigError
from tests.conftest import CYBERSHIP2_ALT

speeds = st.floats(-2.0, 2.0, allow_nan=False)
rates = st.floats(-1.5, 1.5, allow_nan=False)


def test_cybership2_mass_matrix(vessel):
    m = mass_matrix(vessel)
    assert m[0, 0] == pytest.approx(25.8)  # 23.8 + 2.0 [kg]
    assert m[1, 1] == pytest.approx(33.8)  # 23.8 + 10.0 [kg]
    assert m[1, 2] == pytest.approx(23.8 * 0.046)  # m xg - Y_rdot [kg m]
    assert m[2, 2] == pytest.approx(2.76)  # 1.76 + 1.0 [kg m^2]
    assert np.all(np.linalg.eigvalsh(m) > 0)
    inv = np.array(
        [[vessel.inv11, 0, 0], [0, vessel.inv22, vessel.inv23], [0, vessel.inv23, vessel.inv33]]
    )
    np.testing.assert_allclose(inv @ m, np.eye(3), atol=1e-12)


def test_damping_at_rest_is_linear_damping(vessel):
    d = damping_matrix(vessel, np.zeros(3))
    np.testing.assert_allclose(
        d, [[0.72253, 0, 0], [0, 0.88965, 7.25], [0, -0.0313, 1.9]], atol=1e-12
    )


@given(speeds, speeds, rates)
def test_coriolis_is_skew_symmetric_and_does_no_work(u, v, r):
    from tests.conftest import CYBERSHIP2

    p = load_vessel(CYBERSHIP2)
    nu = np.array([u, v, r])
    c = coriolis_matrix(p, nu)
    np.testing.assert_allclose(c, -c.T, atol=1e-12)
    assert nu @ c @ nu == pytest.approx(0.0, abs=1e-10)


@settings(max_examples=200)
@given(speeds, speeds, rates)
def test_component_form_matches_matrix_form(u, v, r):
    from tests.conftest import CYBERSHIP2

    p = load_vessel(CYBERSHIP2)
    nu = np.array([u, v, r])
    expected = coriolis_matrix(p, nu) @ nu + damping_matrix(p, nu) @ nu
    np.testing.assert_allclose(coriolis_damping_force(p, u, v, r), expected, atol=1e-10)
    f = np.array([1.0, -2.0, 0.5])
    acc = np.linalg.solve(mass_matrix(p), f - expected)
    np.testing.assert_allclose(body_acceleration(p, u, v, r, *f), acc, atol=1e-10)


def test_kinematics_rotates_body_velocity(vessel):
    psi = 0.7
    x = (0.0, 0.0, psi, 0.3, -0.1, 0.05)
    d = vessel_derivative(vessel, x, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(d[:3], rotation(psi) @ np.array([0.3, -0.1, 0.05]), atol=1e-14)


def test_components_accept_arrays(vessel):
    u = np.array([0.1, -0.2, 0.3])
    v = np.array([0.0, 0.1, -0.1])
    r = np.array([0.01, 0.0, -0.02])
    batch = coriolis_damping_force(vessel, u, v, r)
    for i in range(3):
        single = coriolis_damping_force(vessel, float(u[i]), float(v[i]), float(r[i]))
        assert [b[i] for b in batch] == pytest.approx(single, abs=1e-14)


@given(st.floats(-100.0, 100.0, allow_nan=False))
def test_wrap_angle_range(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_wrap_angle_edges():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(2 * math.pi + 0.1) == pytest.approx(0.1)


def test_alternative_parameter_set_loads_and_differs(vessel):
    alt = load_vessel(CYBERSHIP2_ALT)
    assert alt.N_r == -0.5 and vessel.N_r == -1.9
    assert alt.m11 == vessel.m11


def test_scaled_model(vessel):
    s = vessel.scaled(1.2)
    assert s.m11 == pytest.approx(1.2 * vessel.m11)
    assert s.m23 == pytest.approx(1.2 * vessel.m23)
    assert s.xg == vessel.xg


def test_bad_vessel_file_names_the_field(tmp_path):
    text = CYBERSHIP2_ALT.read_text().replace("m: 23.8", "m: -1.0")
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"bad\.yaml: rigid_body\.m: must be positive"):
        load_vessel(bad)
    text = CYBERSHIP2_ALT.read_text().replace("  N_rr: -0.750", "")
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"damping\.N_rr: missing required field"):
        load_vessel(bad)
    text = CYBERSHIP2_ALT.read_text().replace("N_vdot: 0.0", "N_vdot: 0.5")
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"added_mass: M must be symmetric"):
        load_vessel(bad)
