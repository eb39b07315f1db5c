"""The batch runner: each vessel of a batch is the single-vessel run with its own disturbance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from plant_sim.batch import BatchResult, batch_run, sensor_seed
from plant_sim.scenario import Scenario, load_scenario
from plant_sim.simulate import simulate
from service.config.fields import ConfigError
from service.record.timeseries import summary
from tests.conftest import ROOT

DURATION = 60.0  # [s]: long enough to settle below 5 cm, short enough for a quick test
WINDOW = (30.0, 60.0)  # [s]
GM_TC = 30.0  # [s]
GM_SIGMA = 0.3  # [N, N, N m]


@pytest.fixture(scope="module")
def short(paper: Scenario) -> Scenario:
    return dataclasses.replace(paper, duration=DURATION, steady_window=WINDOW)


def assert_matches_single(result: BatchResult, i: int, single: dict) -> None:
    """Vessel ``i`` of a batch has the summary figures of a single-vessel run.

    Settling time and peak force are exact; the RMS values agree to rounding only, because the
    batch sums the squares tick by tick while ``summary`` uses NumPy's pairwise mean.
    """
    got = result.vessel_summary(i)
    assert got["ticks"] == single["ticks"]
    assert got["settling_time_5cm_s"] == single["settling_time_5cm_s"]
    assert got["max_abs_tau"] == single["max_abs_tau"]
    assert got["steady_max_position_error_m"] == single["steady_max_position_error_m"]
    for key, value in single["steady_rms"].items():
        assert got["steady_rms"][key] == pytest.approx(value, rel=1e-12, abs=0.0), key


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
def test_zero_sigma_batch_equals_single_vessel_run(short: Scenario) -> None:
    single = summary(simulate(short), short.steady_window, short.observer_after)
    assert single["settling_time_5cm_s"] is not None  # the check below is not vacuous
    result = batch_run(short, [3, 1, 4], {"time_constant": GM_TC, "sigma": 0.0})
    assert result.n == 3
    assert result.steady_count == sum(
        WINDOW[0] <= k * result.period <= WINDOW[1] for k in range(result.ticks)
    )
    for i in range(3):
        assert_matches_single(result, i, single)


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
def test_each_vessel_follows_its_own_seed(short: Scenario) -> None:
    extra = {"time_constant": GM_TC, "sigma": GM_SIGMA, "seed": 0}
    result = batch_run(short, [5, 5, 7], extra)
    tau = result.max_abs_tau
    np.testing.assert_array_equal(tau[0], tau[1])  # same seed, same run
    assert not np.array_equal(tau[0], tau[2])  # another seed, another run
    assert result.steady_ss_x[0] == result.steady_ss_x[1]
    assert result.steady_ss_x[0] != result.steady_ss_x[2]

    # Vessel 2 is the single-vessel run with the Gauss-Markov part written into the scenario,
    # seeded as disturbance_from_list seeds batch vessel s for part j: s * 1000 + seed + j.
    j = len(short.disturbance_spec)
    gm = {
        "type": "gauss_markov",
        "time_constant": [GM_TC] * 3,
        "sigma": [GM_SIGMA] * 3,
        "seed": 7 * 1000 + j,
    }
    own = dataclasses.replace(short, disturbance_spec=[*short.disturbance_spec, gm])
    single = summary(simulate(own), own.steady_window, own.observer_after)
    assert_matches_single(result, 2, single)


def test_bad_extra_part_names_the_field(short: Scenario) -> None:
    with pytest.raises(ConfigError, match=r"extra_gauss_markov\.sigma"):
        batch_run(short, [0], {"time_constant": GM_TC, "sigma": -1.0})
    with pytest.raises(ValueError, match="seeds"):
        batch_run(short, [])


@pytest.mark.slow  # three vessels through the estimator: seconds
def test_a_batch_sees_each_vessel_through_its_own_sensors_and_estimator() -> None:
    """With ``sensors:`` and ``guidance.estimator`` (paper-mocap), each vessel has its own
    noise, drawn from the scenario's seed and its own (`sensor_seed`), and is the
    single-vessel run with that as its ``sensors.seed``."""
    mocap = load_scenario(ROOT / "deploy" / "scenarios" / "paper-mocap.yaml")
    assert mocap.sensors is not None
    short = dataclasses.replace(mocap, duration=20.0, steady_window=(10.0, 20.0))
    result = batch_run(short, [5, 5, 7])
    assert result.steady_ss_x[0] == result.steady_ss_x[1]  # same seed, same noise
    assert result.steady_ss_x[0] != result.steady_ss_x[2]
    alone = dataclasses.replace(
        short, sensors=dataclasses.replace(short.sensors, seed=sensor_seed(short, 7))
    )
    assert_matches_single(result, 2, summary(simulate(alone), alone.steady_window))
