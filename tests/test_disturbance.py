"""Disturbances b(t): the paper's sinusoids as printed, the Gauss-Markov process's statistics,
sums, and the scenario's ``disturbance`` list."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant_sim.disturbance import (
    GaussMarkov,
    NoDisturbance,
    Sinusoids,
    Sum,
    disturbance_from_list,
)
from service.config.fields import ConfigError
from tests import independent as ind

PAPER_SPEC = [
    {
        "type": "sinusoids",
        "bias": [1.3, -0.9, 0.0],
        "terms": {
            "surge": [[2.0, 0.02, 0.0], [1.5, 0.1, 0.0]],
            "sway": [[2.0, 0.02, -math.pi / 6], [1.5, 0.3, 0.0]],
            "yaw": [[-1.0, 0.09, math.pi / 3], [-3.0, 0.01, 0.0], [-1.0, 0.01, 0.0]],
        },
    }
]


@given(st.floats(0.0, 1000.0, allow_nan=False))
def test_paper_disturbance_as_printed(t):
    """b(t) of Section IV, typed in control.md's form:
    [1.3 + 2 sin(0.02 t) + 1.5 sin(0.1 t), -0.9 + 2 sin(0.02 t - pi/6) + 1.5 sin(0.3 t),
    -sin(0.09 t + pi/3) - 3 sin(0.01 t) - sin(0.01 t)]."""
    b = disturbance_from_list(PAPER_SPEC, "d", 0.01)(t)
    s = math.sin
    expected = (
        1.3 + 2.0 * s(0.02 * t) + 1.5 * s(0.1 * t),
        -0.9 + 2.0 * s(0.02 * t - math.pi / 6) + 1.5 * s(0.3 * t),
        -s(0.09 * t + math.pi / 3) - 3.0 * s(0.01 * t) - s(0.01 * t),
    )
    assert b == pytest.approx(expected, abs=1e-12)
    assert b == pytest.approx(tuple(ind.paper_disturbance(np.array(t))), abs=1e-12)


def test_paper_scenario_disturbance(paper):
    """deploy/scenarios/paper.yaml's disturbance is the one printed (at a few times)."""
    b = paper.disturbance()
    for t in (0.0, 12.3, 77.7, 314.0, 399.99):
        assert b(t) == pytest.approx(tuple(ind.paper_disturbance(np.array(t))), abs=1e-12)


def test_no_disturbance_and_sum():
    assert NoDisturbance()(3.0) == (0.0, 0.0, 0.0)
    a = Sinusoids((1.0, 2.0, 3.0), ((), (), ()))
    b = Sinusoids((0.0, 0.0, 0.0), (((2.0, 1.0, 0.5),), (), ((1.0, 2.0, 0.0),)))
    t = 0.7
    got = Sum([a, b])(t)
    assert got == pytest.approx((1.0 + 2.0 * math.sin(1.0 * t + 0.5), 2.0, 3.0 + math.sin(2 * t)))
    assert disturbance_from_list(None, "d", 0.01)(1.0) == (0.0, 0.0, 0.0)
    assert disturbance_from_list([], "d", 0.01)(1.0) == (0.0, 0.0, 0.0)
    two = disturbance_from_list([{"type": "sinusoids", "bias": [1, 2, 3]}] * 2, "d", 0.01)
    assert two(5.0) == pytest.approx((2.0, 4.0, 6.0))
    one = disturbance_from_list({"type": "none"}, "d", 0.01)
    assert one(5.0) == (0.0, 0.0, 0.0)


def test_gauss_markov_statistics():
    """b_dot = -b / T + w, stationary std sigma: sampled at dt, the lag-1 correlation is
    exp(-dt / T) and the variance sigma^2 from the first sample on (it starts stationary).

    With N = 20000 samples of correlation time T / dt = 50 samples, the variance estimate has
    about N / (2 * 50) = 200 effective samples: relative error of the std about
    1 / sqrt(2 * 200) = 5 %; the bounds take 4 standard errors (20 %). The lag-1 correlation's
    error is far smaller (1 - rho^2 small): +-0.005."""
    dt, tc, sigma = 0.1, (5.0, 2.0, 10.0), (0.5, 1.0, 2.0)
    g = GaussMarkov(tc, sigma, seed=3, dt=dt)
    x = np.array([g(k * dt) for k in range(20000)])
    for i in range(3):
        std = float(np.std(x[:, i]))
        assert 0.8 * sigma[i] <= std <= 1.2 * sigma[i], f"std of axis {i}: {std}"
        rho = float(np.corrcoef(x[:-1, i], x[1:, i])[0, 1])
        assert rho == pytest.approx(math.exp(-dt / tc[i]), abs=0.005), f"lag-1 rho of axis {i}"
    # The first value is already stationary: across seeds its std is sigma (200 seeds: 5 %).
    first = np.array(GaussMarkov(tc, sigma, seed=range(400), dt=dt)(0.0))  # (3, 400), batched
    for i in range(3):
        assert 0.85 * sigma[i] <= float(np.std(first[i])) <= 1.15 * sigma[i]


def test_gauss_markov_is_deterministic_continuous_and_batched():
    dt = 0.01
    a = GaussMarkov((1.0, 1.0, 1.0), (1.0, 2.0, 3.0), seed=11, dt=dt)
    b = GaussMarkov((1.0, 1.0, 1.0), (1.0, 2.0, 3.0), seed=11, dt=dt)
    c = GaussMarkov((1.0, 1.0, 1.0), (1.0, 2.0, 3.0), seed=12, dt=dt)
    ts = [0.0, 0.005, 0.013, 25.0, 50.0, 123.456]
    assert [a(t) for t in ts] == [b(t) for t in ts]
    assert a(10.0) != c(10.0)
    # Linear between knots.
    k0, k1 = np.array(a(0.37)), np.array(a(0.38))
    np.testing.assert_allclose(a(0.3725), 0.75 * k0 + 0.25 * k1, atol=1e-12)
    # Asking for an earlier time after a long run regenerates the same values.
    late = a(200.0)
    assert a(0.013) == b(0.013)
    assert a(200.0) == late
    # A batch of seeds gives, per vessel, what that seed gives alone.
    batch = GaussMarkov((1.0, 1.0, 1.0), (1.0, 2.0, 3.0), seed=[11, 12], dt=dt)
    got = batch(7.77)
    assert (got[0][0], got[1][0], got[2][0]) == pytest.approx(a(7.77), abs=1e-12)
    assert (got[0][1], got[1][1], got[2][1]) == pytest.approx(c(7.77), abs=1e-12)
    with pytest.raises(ValueError, match="time must not be negative"):
        a(-1.0)


def test_batch_seeds_differ_per_part():
    spec = [
        {"type": "gauss_markov", "time_constant": [1, 1, 1], "sigma": [1, 1, 1], "seed": 5},
        {"type": "gauss_markov", "time_constant": [1, 1, 1], "sigma": [1, 1, 1], "seed": 5},
    ]
    d = disturbance_from_list(spec, "d", 0.01, seeds=[1, 2])
    single = GaussMarkov((1, 1, 1), (1, 1, 1), 1 * 1000 + 5 + 0, 0.01)
    other = GaussMarkov((1, 1, 1), (1, 1, 1), 1 * 1000 + 5 + 1, 0.01)
    got = d(3.0)
    assert got[0][0] == pytest.approx(single(3.0)[0] + other(3.0)[0], abs=1e-12)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("nope", r"d: expected a list of disturbance parts"),
        ([{"type": "wind"}], r"d\[0\]\.type"),
        ([{"type": "none", "x": 1}], r"d\[0\]\.x: unknown field"),
        ([{"type": "sinusoids", "terms": {"heave": []}}], r"terms\.heave: unknown field"),
        ([{"type": "sinusoids", "terms": {"surge": 3}}], r"terms\.surge: expected a list"),
        ([{"type": "sinusoids", "bias": [1, 2]}], r"d\[0\]\.bias"),
        ([{"type": "gauss_markov", "time_constant": [1, 0, 1], "sigma": [1, 1, 1]}],
         r"time_constant"),
        ([{"type": "gauss_markov", "time_constant": [1, 1, 1], "sigma": [1, -1, 1]}], r"sigma"),
        ([{"type": "gauss_markov", "time_constant": [1, 1, 1], "sigma": [1, 1, 1], "seed": -1}],
         r"seed"),
    ],
)  # fmt: skip
def test_bad_disturbance_names_the_field(spec, match):
    with pytest.raises(ConfigError, match=match):
        disturbance_from_list(spec, "d", 0.01)


def test_gauss_markov_across_blocks():
    """Knots come in blocks of 2048: the process is continuous across a block boundary (each
    block starts at the last knot of the one before, with the same one-step statistics), and
    any earlier block can be asked for again."""
    dt, n = 0.01, GaussMarkov._BLOCK
    # A long correlation time: one step moves the process by q = sigma sqrt(1 - a^2), 0.6 %
    # of sigma, so a block that started anywhere else would show as a jump of ~sigma.
    g = GaussMarkov((500.0, 500.0, 500.0), (1.0, 1.0, 1.0), seed=21, dt=dt)
    q = math.sqrt(1.0 - math.exp(-2.0 * dt / 500.0))
    for boundary in (1, 2, 3):
        t_b = boundary * n * dt
        left, at = np.array(g(t_b - 1e-9)), np.array(g(t_b))
        np.testing.assert_allclose(at, left, atol=1e-6, err_msg=f"jump at block {boundary}")
        step = np.array(g(t_b + dt)) - math.exp(-dt / 500.0) * at
        assert np.all(np.abs(step) < 6.0 * q), f"one step after block {boundary}: {step}"
    # Blocks 4 then 2, then 0: regenerated, the same values.
    h = GaussMarkov((500.0, 500.0, 500.0), (1.0, 1.0, 1.0), seed=21, dt=dt)
    late, mid, early = h(4.5 * n * dt), h(2.5 * n * dt), h(0.5 * n * dt)
    assert (late, mid, early) == (g(4.5 * n * dt), g(2.5 * n * dt), g(0.5 * n * dt))


def test_gauss_markov_axes_are_independent():
    """Each axis draws its own normal numbers: across seeds the first values (and values
    later on) of two axes are uncorrelated (200 seeds: |r| < 4 / sqrt(200) = 0.28)."""
    for t in (0.0, 3.0):
        # Batched (one value per seed, the same as 200 single runs: see the batched test).
        x = np.array(GaussMarkov((1.0, 1.0, 1.0), (1.0, 2.0, 3.0), range(200), 0.01)(t))
        for i, j in ((0, 1), (0, 2), (1, 2)):
            r = float(np.corrcoef(x[i], x[j])[0, 1])
            assert abs(r) < 0.28, f"axes {i} and {j} correlated at t = {t}: r = {r:.3f}"


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (["x"], "P[0]: expected a mapping, got a string ('x')"),
        ([{"type": "none", "x": 1}], "P[0].x: unknown field (expected one of: type)"),
        ([{"type": "sinusoids", "colour": 1}],
         "P[0].colour: unknown field (expected one of: bias, terms, type)"),
        ([{"type": "sinusoids", "bias": [1, 2]}], "P[0].bias: expected 3 numbers, got 2"),
        ([{"type": "sinusoids", "terms": 3}], "P[0].terms: expected a mapping, got int (3)"),
        ([{"type": "sinusoids", "terms": {"heave": []}}],
         "P[0].terms.heave: unknown field (expected one of: surge, sway, yaw)"),
        ([{"type": "sinusoids", "terms": {"sway": 3}}],
         "P[0].terms.sway: expected a list of [amplitude, omega, phase] triples"),
        ([{"type": "sinusoids", "terms": {"yaw": [[1, 2, 3], [1, 2]]}}],
         "P[0].terms.yaw[1]: expected 3 numbers, got 2"),
        ([{"type": "gauss_markov", "sigma": [1, 1, 1]}],
         "P[0].time_constant: missing required field"),
        ([{"type": "gauss_markov", "time_constant": [1, 0, 1], "sigma": [1, 1, 1]}],
         "P[0].time_constant[1]: must be positive, got 0"),
        ([{"type": "gauss_markov", "time_constant": [1, 1, 1], "sigma": [1, -1, 1]}],
         "P[0].sigma[1]: must not be negative, got -1"),
        ([{"type": "gauss_markov", "time_constant": [1, 1, 1], "sigma": [1, 1, 1], "seed": -1}],
         "P[0].seed: must be at least 0, got -1"),
        ([{"type": "none"}, {"type": "gauss_markov", "time_constant": [1, 1, 1], "sigma": [1, 1, 1],
          "seed": 1.5}], "P[1].seed"),
    ],
)  # fmt: skip
def test_disturbance_errors_name_the_field(spec, message):
    with pytest.raises(ConfigError) as info:
        disturbance_from_list(spec, "P", 0.01)
    assert str(info.value).startswith(message), str(info.value)


def test_disturbance_parts_build_what_they_say():
    """Defaults and values of each part, against direct construction."""
    terms_only = disturbance_from_list(
        [{"type": "sinusoids", "terms": {"sway": [[2.0, 0.5, 0.1]]}}], "P", 0.01
    )
    assert terms_only(1.0) == pytest.approx((0.0, 2.0 * math.sin(0.6), 0.0), abs=1e-15)
    spec = {"type": "gauss_markov", "time_constant": [1.0, 2.0, 3.0], "sigma": [0.5, 1.0, 1.5]}
    for seed_spec, seed in (({}, 0), ({"seed": 0}, 0), ({"seed": 4}, 4)):
        got = disturbance_from_list([{**spec, **seed_spec}], "P", 0.01)
        direct = GaussMarkov((1.0, 2.0, 3.0), (0.5, 1.0, 1.5), seed, 0.01)
        for t in (0.0, 0.123, 30.0):
            assert got(t) == direct(t), f"gauss_markov {seed_spec} at {t} s"
