"""The sensor models (plant_sim.sensors): statistics against their configuration, timing,
occlusions, reproducibility, and one-line errors for bad configuration."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

import plant_sim.__main__
from plant_sim.scenario import load_scenario
from plant_sim.sensors import (
    PROFILES,
    QUANTITIES,
    Measurement,
    SensorConfig,
    sensors_from_mapping,
)
from plant_sim.simulate import simulate
from service.config.fields import ConfigError
from service.config.guidance import load_guidance
from service.record.timeseries import summary
from tests.conftest import ROOT

PHYSICS_RATE = 200.0  # [Hz] twice the fastest stream's rate
DT = 1.0 / PHYSICS_RATE  # [s]


def truth(t: float) -> tuple[float, ...]:
    """A moving state, so that a measurement's time matters."""
    return (4.0 * math.sin(0.02 * t), 2.5 * (1 - math.cos(0.02 * t)), 0.02 * t, 0.08, 0.0, 0.02)


def run(config: SensorConfig, seconds: float) -> list[tuple[float, Measurement]]:
    """(delivery time, measurement) for ``seconds`` of physics steps."""
    suite, out = config.suite(), []
    for k in range(round(seconds * PHYSICS_RATE) + 1):
        t = k * DT
        out += [(t, m) for m in suite.step(t, truth(t))]
    return out


def errors(delivered: list[tuple[float, Measurement]], stream: str) -> np.ndarray:
    """Measured minus true at the time taken, one row a measurement."""
    rows = []
    for _, m in delivered:
        if m.stream == stream:
            true = truth(m.taken_at)
            pairs = zip(m.measures, m.values, strict=True)
            rows.append([v - true[QUANTITIES.index(q)] for q, v in pairs])
    return np.array(rows)


def test_ideal_is_the_exact_state_at_every_step():
    delivered = run(sensors_from_mapping({"profile": "ideal"}, "sensors", PHYSICS_RATE), 1.0)
    assert len(delivered) == PHYSICS_RATE + 1
    assert all(at == m.taken_at and m.values == truth(at) for at, m in delivered)


def test_mocap_has_its_sigma_rate_and_latency_and_no_velocity():
    suite = sensors_from_mapping(
        {"profile": "mocap", "seed": 3, "streams": {"pose": {"occlusion_rate": 0.0}}},
        "sensors", PHYSICS_RATE,
    )  # fmt: skip
    delivered = run(suite, 60.0)
    spec = PROFILES["mocap"]["pose"]
    assert {m.measures for _, m in delivered} == {("x", "y", "psi")}
    assert len(delivered) == pytest.approx(60.0 * spec.rate, abs=2)
    assert all(at - m.taken_at == pytest.approx(spec.latency, abs=DT / 2) for at, m in delivered)
    std = errors(delivered, "pose").std(axis=0)
    np.testing.assert_allclose(std, spec.sigma, rtol=0.05)  # 6000 samples: within 2 % at 3 sigma


def test_gnss_imu_streams_and_the_gyro_bias_walk():
    spec = PROFILES["gnss_imu"]
    delivered = run(sensors_from_mapping({"profile": "gnss_imu"}, "s", PHYSICS_RATE), 100.0)
    counts = {name: sum(m.stream == name for _, m in delivered) for name in spec}
    assert counts == pytest.approx({"gnss": 1000, "heading": 1000, "gyro": 10000}, abs=2)
    for name in ("gnss", "heading"):
        np.testing.assert_allclose(errors(delivered, name).std(axis=0), spec[name].sigma, rtol=0.1)
        assert all(
            at - m.taken_at == pytest.approx(0.05, abs=DT / 2)
            for at, m in delivered
            if m.stream == name
        )
    # The bias after T seconds spreads as walk * sqrt(T) across seeds.
    ends = []
    for seed in range(100):
        suite = sensors_from_mapping(
            {"profile": "gnss_imu", "seed": seed, "streams": {"gyro": {"sigma": [0.0]}}},
            "s", PHYSICS_RATE,
        )  # fmt: skip
        ends.append(errors(run(suite, 9.0), "gyro")[-1, 0])
    assert np.std(ends) == pytest.approx(spec["gyro"].bias_walk[0] * 3.0, rel=0.25)


def test_occlusions_drop_their_share_in_gaps_of_their_length():
    pose = {"occlusion_rate": 0.1, "occlusion_duration": 0.5}  # [1/s], [s]
    section = {"profile": "mocap", "seed": 1, "streams": {"pose": pose}}
    suite = sensors_from_mapping(section, "s", PHYSICS_RATE)
    taken = np.array([m.taken_at for _, m in run(suite, 600.0)])
    gaps = np.diff(taken)
    long = gaps[gaps > 0.02]
    assert long.size == pytest.approx(60, rel=0.35)  # 0.1 /s over 600 s (Poisson: sd 8)
    assert np.all(long >= 0.5) and np.all(long <= 1.0 + 0.02)  # one 0.5 s gap, or two touching
    assert 1.0 - taken.size / (600.0 * 100.0) == pytest.approx(0.1 * 0.5, rel=0.35)


def test_a_run_is_reproducible_and_one_stream_does_not_move_another():
    def gyro(extra: dict) -> np.ndarray:
        suite = sensors_from_mapping(
            {"profile": "gnss_imu", "seed": 5, "streams": extra}, "s", PHYSICS_RATE
        )
        return errors(run(suite, 5.0), "gyro")

    base = gyro({})
    np.testing.assert_array_equal(base, gyro({}))
    np.testing.assert_array_equal(base, gyro({"gnss": {"sigma": [0.5, 0.5], "rate": 5.0}}))
    other = sensors_from_mapping({"profile": "gnss_imu", "seed": 6}, "s", PHYSICS_RATE)
    assert not np.array_equal(base, errors(run(other, 5.0), "gyro"))


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"profile": "lidar"},
         "sensors.profile: expected one of gnss_imu, ideal, mocap, got 'lidar'"),
        ({"profile": "mocap", "streams": {"pose": {"sigma": [0.001, -0.001, 0.0]}}},
         "sensors.streams.pose.sigma[1]: must not be negative, got -0.001"),
        ({"profile": "mocap", "streams": {"pose": {"rate": 1000.0}}},
         "sensors.streams.pose.rate: 1000 Hz is above the physics rate, 200 Hz"),
        ({"profile": "mocap", "streams": {"gnss": {}}},
         "sensors.streams.gnss: not a stream of mocap (its streams: pose)"),
        ({"profile": "mocap", "streams": {"pose": {"sigma": [0.001]}}},
         "sensors.streams.pose.sigma: expected 3 numbers, got 1"),
        ({"profile": "mocap", "streams": {"pose": {"delay": 0.1}}},
         "sensors.streams.pose.delay: unknown field"),
        ({"profile": "mocap", "seed": -1}, "sensors.seed: must be at least 0, got -1"),
    ],
    ids=["unknown profile", "negative sigma", "rate above physics", "unknown stream",
         "sigma length", "unknown field", "negative seed"],
)  # fmt: skip
def test_bad_sensor_configuration_is_one_line_naming_the_field(section, message):
    with pytest.raises(ConfigError) as info:
        sensors_from_mapping(section, "sensors", PHYSICS_RATE)
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


# -- The shipped scenario, and what does not run it yet --------------------------------------

MOCAP = ROOT / "deploy" / "scenarios" / "paper-mocap.yaml"


def _figures(ts) -> tuple[float, np.ndarray, np.ndarray]:
    """Steady RMS position error [m] (200-400 s), RMS change of tau per tick there, max |tau|."""
    t = ts["t"]
    w = t >= 200.0
    ex, ey = ts["x"] - ts["x_d"], ts["y"] - ts["y_d"]
    tau = np.column_stack([ts["tau_surge"], ts["tau_sway"], ts["tau_yaw"]])
    chatter = np.sqrt(np.mean(np.diff(tau[w], axis=0) ** 2, axis=0))
    return float(np.sqrt(np.mean(ex[w] ** 2 + ey[w] ** 2))), chatter, np.abs(tau).max(axis=0)


@pytest.mark.slow  # two 400 s runs in process, one through the estimator (about 25 s)
def test_the_mocap_scenario_meets_its_targets_against_the_ideal_run_in_process(paper_run):
    """Issue 18's mocap targets, in process: steady RMS within 1.25x the ideal run's (paper's
    gains), force chatter at most 0.1 a tick, max |tau| within 1.5x the ideal run's."""
    ideal = _figures(paper_run)
    run = simulate(load_scenario(MOCAP))
    mocap = _figures(run)
    assert mocap[0] <= 1.25 * ideal[0], (mocap[0], ideal[0])
    assert np.all(mocap[1] <= 0.1), mocap[1]
    assert np.all(mocap[2] <= 1.5 * ideal[2]), (mocap[2], ideal[2])
    # The occlusions (0.5 s, every 30 s on average): the record shows them as ticks without a
    # pose measured, and the vessel stays within 2 cm of its track through each.
    gaps = summary(run)["measurement_gaps"]
    assert gaps["count"] >= 5 and gaps["longest_s"] == pytest.approx(0.5, abs=0.02), gaps
    assert gaps["max_position_error_m"] <= 0.02, gaps
    measured = np.isfinite(run["x_m"])
    assert 0.9 < measured.mean() < 1.0  # mocap at 100 Hz: a pose each tick but in the gaps
    assert np.all(np.isfinite(run["x_hat"]))  # the estimate coasts through them


def _variant(tmp_path, text: str, drop: str = "") -> Path:
    doc = MOCAP.read_text().replace("../vessels/", f"{ROOT}/deploy/vessels/")
    path = tmp_path / "variant.yaml"
    path.write_text(doc.replace(drop, "") + text)
    return path


def test_sensors_that_miss_velocity_need_an_estimator_in_one_line(tmp_path):
    doc = yaml.safe_load(MOCAP.read_text())
    doc["vessel"] = str(ROOT / "deploy" / "vessels" / "cybership2.yaml")
    del doc["guidance"]["estimator"]
    path = tmp_path / "no-estimator.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert str(info.value).endswith(
        "sensors.profile: mocap does not measure the whole state: the guidance needs an "
        "estimator (guidance.estimator)"
    )


def test_what_does_not_run_through_arduPilot_yet_says_so_in_one_line(capsys):
    """The ArduPilot runners take mocap (the lab's poses as ExternalNav) but not the field's
    GNSS profile yet: one line and status 2, before any process starts. The service reads the
    estimator's settings (it runs it)."""
    gnss = ROOT / "deploy" / "scenarios" / "paper-gnss.yaml"
    args = ["sitl", "--scenario", str(gnss), "--out", "/nonexistent", "--autopilot", "ardupilot"]
    assert plant_sim.__main__.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "sensors.profile: gnss_imu: through ArduPilot, ideal" in err
    settings = load_guidance(MOCAP).estimator
    assert settings is not None and settings.accel_noise == (0.003, 0.003, 0.006)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("    disturbance_noise: [1.0, -1.0, 1.0]\n",
         "guidance.estimator.disturbance_noise[1]: must be positive, got -1"),
        ("    initial_disturbance_sigma: [1.0, 1.0]\n",
         "guidance.estimator.initial_disturbance_sigma: expected 3 numbers, got 2"),
        ("    output_tau: 0\n", "guidance.estimator.output_tau: must be positive, got 0"),
    ],
)  # fmt: skip
def test_bad_estimator_settings_are_one_line_naming_the_field(tmp_path, line, message):
    anchor = "    accel_noise: [0.003, 0.003, 0.006]"
    path = _variant(tmp_path, "")
    path.write_text(path.read_text().replace(anchor, line + anchor))
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_the_gnss_scenario_loads_with_its_own_disturbance_estimate():
    scenario = load_scenario(ROOT / "deploy" / "scenarios" / "paper-gnss.yaml")
    assert scenario.sensors is not None and scenario.sensors.profile == "gnss_imu"
    settings = scenario.guidance.estimator
    assert settings is not None and settings.disturbance_noise == (3.0, 3.0, 3.0)
    assert settings.output_tau == 0.2
