"""The loop with the estimator in it, linearised (service.core.estimated_loop), against the
loop without it and against the nonlinear simulation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant_sim.scenario import load_scenario
from plant_sim.simulate import simulate
from service.core.estimated_loop import ReadingPattern, estimated_loop_radius, noise_margin
from service.core.sample_rate import spectral_radius
from service.core.vec3 import as_mat3
from service.record.timeseries import summary
from tests.conftest import ROOT

SCENARIOS = ROOT / "deploy" / "scenarios"


def _loop_and_readings(name: str):
    sc = load_scenario(SCENARIOS / name)
    g = sc.guidance
    assert sc.sensors is not None and g.estimator is not None
    names = ("x", "y", "psi", "u", "v", "r")
    readings = [
        ReadingPattern(tuple(names.index(q) for q in s.measures), s.sigma, round(g.rate / s.rate))
        for s in sc.sensors.streams.values()
    ]
    return sc, g.sampled_loop(sc.truth), readings


def test_an_exact_full_state_every_tick_gives_the_loop_without_the_estimator():
    sc, loop, _ = _loop_and_readings("paper-mocap.yaml")
    g = sc.guidance
    exact = [ReadingPattern((0, 1, 2, 3, 4, 5), (1e-6,) * 6, 1)]
    with_filter = estimated_loop_radius(loop, g.estimator, exact)
    without = spectral_radius(g.nominal, g.C1, g.C2, g.K0, g.rate)
    assert with_filter == pytest.approx(without, abs=1e-6)


def test_the_shipped_scenarios_margins():
    """mocap (the filter on the observer's b_hat): stable to between 2 and 4 times its sensors'
    noise; gnss (its own b): throughout; gnss on b_hat with K0 5 (where it first diverged in
    process): unstable."""
    sc, loop, readings = _loop_and_readings("paper-mocap.yaml")
    assert 2.0 < noise_margin(loop, sc.guidance.estimator, readings) < 4.0
    sc, loop, readings = _loop_and_readings("paper-gnss.yaml")
    assert math.isinf(noise_margin(loop, sc.guidance.estimator, readings))
    on_b_hat = dataclasses.replace(sc.guidance.estimator, disturbance_noise=None)
    k0 = dataclasses.replace(loop, K0=as_mat3(np.diag([5.0, 5.0, 5.0])))
    assert noise_margin(k0, on_b_hat, readings) == 0.0


@pytest.mark.slow  # two 150 s runs in process
def test_the_simulation_crosses_the_margin_where_the_analysis_puts_it():
    """mocap's sensors twice as noisy track; four times (beyond the 2.6x margin) diverge."""
    sc = load_scenario(SCENARIOS / "paper-mocap.yaml")
    assert sc.sensors is not None
    rms = {}
    for factor in (2.0, 4.0):
        streams = {
            n: dataclasses.replace(s, sigma=tuple(factor * v for v in s.sigma))
            for n, s in sc.sensors.streams.items()
        }
        noisy = dataclasses.replace(
            sc, sensors=dataclasses.replace(sc.sensors, streams=streams), duration=150.0
        )
        rms[factor] = summary(simulate(noisy), (100.0, 150.0))["steady_rms"]["position_m"]
    assert rms[2.0] < 0.05 and rms[4.0] > 0.2, rms


def test_the_analysis_holds_corrections_back_as_the_filter_does():
    """``output_tau`` enters the linearised loop: a tiny one is none at all, and on gnss fed
    the observer's b_hat with K0 5 (unstable, above) it moves the radius."""
    sc, loop, readings = _loop_and_readings("paper-gnss.yaml")
    on_b_hat = dataclasses.replace(sc.guidance.estimator, disturbance_noise=None)
    k0 = dataclasses.replace(loop, K0=as_mat3(np.diag([5.0, 5.0, 5.0])))
    radius = {
        tau: estimated_loop_radius(k0, dataclasses.replace(on_b_hat, output_tau=tau), readings)
        for tau in (None, 1e-6, 0.2)
    }
    assert radius[1e-6] == pytest.approx(radius[None], rel=1e-9)
    assert abs(radius[0.2] - radius[None]) > 1e-4, radius
