"""The vessel model: matrices as in control.md, the component forms agree with them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.types import wrap_angle
from service.config.fields import ConfigError
from service.config.vessel import load_vessel
from service.core.model import (
    body_acceleration,
    coriolis_damping_force,
    coriolis_matrix,
    damping_matrix,
    mass_matrix,
    rotation,
    vessel_derivative,
)
from tests.conftest import CYBERSHIP2_ALT, examples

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


@settings(max_examples=examples(200))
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


def _vessel_doc():
    import yaml

    from tests.conftest import CYBERSHIP2

    return yaml.safe_load(CYBERSHIP2.read_text())


def _set(section, key, value):
    return lambda d: {**d, section: {**d[section], key: value}}


def _drop(section, key):
    return lambda d: {**d, section: {k: v for k, v in d[section].items() if k != key}}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: "x", "P: expected a mapping, got a string ('x')"),
        (lambda d: {k: v for k, v in d.items() if k != "damping"},
         "P.damping: missing required field"),
        (lambda d: {**d, "rigid_body": 3}, "P.rigid_body: expected a mapping, got int (3)"),
        (lambda d: {**d, "added_mass": 3}, "P.added_mass: expected a mapping, got int (3)"),
        (lambda d: {**d, "damping": 3}, "P.damping: expected a mapping, got int (3)"),
        (lambda d: {**d, "colour": 1}, "P.colour: unknown field (expected one of: added_mass,"),
        (_drop("rigid_body", "xg"), "P.rigid_body.xg: missing required field"),
        (_set("added_mass", "N_vdot", 0.5),
         "P.added_mass: M must be symmetric: Y_rdot must equal N_vdot"),
        (_set("added_mass", "X_udot", 30.0),
         "P.added_mass: the inertia matrix M is not positive definite"),
        (_drop("added_mass", "N_rdot"), "P.added_mass.N_rdot: missing required field"),
        (_set("added_mass", "X_udot", "a"), "P.added_mass.X_udot: expected a number"),
        (_drop("damping", "N_rr"), "P.damping.N_rr: missing required field"),
        (_set("damping", "N_rr", "a"), "P.damping.N_rr: expected a number"),
        (_set("rigid_body", "Iz", 0.0), "P.rigid_body.Iz: must be positive"),
        (_set("rigid_body", "m", -1.0), "P.rigid_body.m: must be positive"),
        (_set("rigid_body", "xg", "a"), "P.rigid_body.xg: expected a number"),
        (lambda d: {**d, "name": 3}, "P.name: expected a string, got int (3)"),
        (lambda d: {**d, "source": 3}, "P.source: expected a string, got int (3)"),
    ],
)  # fmt: skip
def test_vessel_mapping_errors_name_the_path(change, message):
    with pytest.raises(ConfigError) as info:
        from service.config.vessel import vessel_from_mapping

        vessel_from_mapping(change(_vessel_doc()), "P")
    assert str(info.value).startswith(message), str(info.value)


def test_vessel_mapping_defaults_and_scaled_name():
    from service.config.vessel import vessel_from_mapping

    doc = _vessel_doc()
    del doc["name"], doc["source"]
    p = vessel_from_mapping(doc)
    assert (p.name, p.source) == ("vessel", "")
    named = vessel_from_mapping(_vessel_doc())
    assert named.name == "CyberShip II (Skjetne 2004)" and "Skjetne" in named.source
    assert named.scaled(1.3).name == "CyberShip II (Skjetne 2004) x1.3"


def _with_added_mass(**changes):
    from service.config.vessel import vessel_from_mapping

    doc = _vessel_doc()
    for key, value in changes.items():
        section = "rigid_body" if key in ("m", "Iz", "xg") else "added_mass"
        doc[section][key] = value
    return vessel_from_mapping(doc, "P")


def test_mass_matrix_with_cross_added_mass():
    """Y_rdot = N_vdot != 0 (zero for CyberShip II, so a sign slip there hides): M's m23 is
    m xg - Y_rdot, and M^-1 is its inverse."""
    p = _with_added_mass(Y_rdot=-0.5, N_vdot=-0.5)
    assert p.m23 == pytest.approx(23.8 * 0.046 + 0.5)
    m = mass_matrix(p)
    inv = np.array([[p.inv11, 0, 0], [0, p.inv22, p.inv23], [0, p.inv23, p.inv33]])
    np.testing.assert_allclose(inv @ m, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("changes", "positive"),
    [
        ({"X_udot": 23.8}, False),  # m11 = 0
        ({"X_udot": 23.3}, True),  # m11 = 0.5
        ({"Y_vdot": 23.8}, False),  # m22 = 0
        ({"Y_vdot": 23.3, "xg": 0.0}, True),  # m22 = 0.5
        ({"N_rdot": 1.76, "xg": 0.0}, False),  # m33 = 0, m23 = 0: det = 0
        ({"N_rdot": 1.74, "xg": 0.0}, True),  # det = 33.8 * 0.02 = 0.676
        ({"N_rdot": 1.74}, False),  # det = 0.676 - (23.8 * 0.046)^2 < 0
    ],
)
def test_mass_matrix_must_be_positive_definite(changes, positive):
    if positive:
        p = _with_added_mass(**changes)
        assert np.all(np.linalg.eigvalsh(mass_matrix(p)) > 0.0)
    else:
        with pytest.raises(ConfigError, match=r"^P\.added_mass: the inertia matrix M is not"):
            _with_added_mass(**changes)
