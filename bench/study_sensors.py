"""The sensors study (issue 18, docs/sensors.md): the paper's scenario in process under each
sensor profile's noise scaled 0.5x to 4x, with the shipped scenario's estimator and without
(the noise fed straight to the law, velocities included, as a filtered autopilot state would
come), and the estimator's tuning against the force chatter.

Figures are steady (200-400 s): RMS position error, RMS change of tau per tick, max |tau|
over the run, and the gaps in the pose readings longer than the estimator's gap limit (where
the service fails safe). One 400 s run each, two at a time.

    python bench/study_sensors.py              # the whole study, as markdown tables
    python bench/study_sensors.py --quick      # 150 s runs, steady 100-150 s
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from plant_sim.closed_loop import run_scenario, tick_count  # noqa: E402
from plant_sim.scenario import Scenario, load_scenario  # noqa: E402
from plant_sim.sensors import SensorConfig, StreamSpec  # noqa: E402
from plant_sim.simulate import TimeseriesRecorder, estimation_of, simulate  # noqa: E402
from service.core.estimator import EstimatorSettings  # noqa: E402
from service.record.timeseries import summary  # noqa: E402

SCENARIOS = ROOT / "deploy" / "scenarios"
PROFILES = {"mocap": SCENARIOS / "paper-mocap.yaml", "gnss_imu": SCENARIOS / "paper-gnss.yaml"}
IDEAL = SCENARIOS / "paper.yaml"  # the exact state and the paper's gains: the yardstick
SCALES = (0.5, 1.0, 2.0, 4.0)
# The noise on the whole state with the estimator off, per profile at 1x: the outside
# check (position [m], heading [rad], u and v [m/s], r [rad/s]).
STATE_NOISE = {
    "mocap": (0.001, 0.001, math.radians(0.1), 0.005, 0.005, 0.01),
    "gnss_imu": (0.01, 0.01, math.radians(0.5), 0.02, 0.02, 0.005),
}
MOCAP_TUNING = (0.001, 0.003, 0.01, 0.03, 0.1)  # accel_noise, surge and sway [m/s^2/sqrt(s)]
GNSS_OUTPUT_TAU = (0.0, 0.05, 0.1, 0.2, 0.5)  # [s] gnss tuning; 0: corrections passed at once
# gnss with a body-velocity stream added (10 Hz, 50 ms late, as a receiver's Doppler velocity):
# (its noise [m/s], output_tau [s])
GNSS_VELOCITY = ((0.005, 0.0), (0.005, 0.1), (0.02, 0.0), (0.02, 0.1))


class Case(NamedTuple):
    """One run of the study."""

    profile: str
    scale: float
    estimator: bool
    accel_noise: float | None = None  # mocap tuning: surge and sway, yaw twice it
    output_tau: float | None = None  # [s] None: as shipped; 0: none
    velocity_sigma: float | None = None  # [m/s] a body-velocity stream added to the profile


class Result(NamedTuple):
    case: Case
    rms_mm: float
    chatter: tuple[float, float, float]
    max_tau: tuple[float, float, float]
    long_gaps: int


def _scaled(config: SensorConfig, scale: float) -> SensorConfig:
    streams = {
        name: dataclasses.replace(spec, sigma=tuple(scale * s for s in spec.sigma))
        for name, spec in config.streams.items()
    }
    return dataclasses.replace(config, streams=streams)


def _noisy(sigma: tuple[float, ...], seed: int) -> Callable[[Any], Any]:
    rng = np.random.default_rng(seed)

    def measure(x: Any) -> Any:
        return tuple(float(v) + float(n) for v, n in zip(x, rng.normal(0.0, sigma), strict=True))

    return measure


def run(case: Case, seconds: float, window: tuple[float, float]) -> Result:
    """One case of the study, in process."""
    if case.profile == "ideal":
        ts = simulate(load_scenario(IDEAL))
        s = summary(ts, window) if seconds >= window[1] else summary(ts)
        return _result(case, s, 0)
    scenario: Scenario = load_scenario(PROFILES[case.profile])
    assert scenario.sensors is not None and scenario.guidance.estimator is not None
    scenario = dataclasses.replace(scenario, sensors=_scaled(scenario.sensors, case.scale))
    if case.velocity_sigma is not None:
        s = case.velocity_sigma
        streams = {**scenario.sensors.streams,  # type: ignore[union-attr]
                   "velocity": StreamSpec(("u", "v"), 10.0, (s, s), latency=0.05)}  # fmt: skip
        scenario = dataclasses.replace(
            scenario, sensors=dataclasses.replace(scenario.sensors, streams=streams)
        )
    if case.output_tau is not None:
        tau = case.output_tau or None
        settings = dataclasses.replace(scenario.guidance.estimator, output_tau=tau)
        scenario = dataclasses.replace(
            scenario, guidance=dataclasses.replace(scenario.guidance, estimator=settings)
        )
    if case.accel_noise is not None:
        q = case.accel_noise
        settings = dataclasses.replace(scenario.guidance.estimator, accel_noise=(q, q, 2 * q))
        scenario = dataclasses.replace(
            scenario, guidance=dataclasses.replace(scenario.guidance, estimator=settings)
        )
    recorder = TimeseriesRecorder(tick_count(seconds, scenario.guidance.period), case.estimator)
    if case.estimator:
        run_scenario(scenario, recorder, seconds=seconds, estimation=estimation_of(scenario))
    else:
        sigma = tuple(case.scale * s for s in STATE_NOISE[case.profile])
        run_scenario(scenario, recorder, seconds=seconds, measure=_noisy(sigma, 1))
    ts = recorder.timeseries()
    s = summary(ts, window)
    gaps = 0
    if case.estimator:
        settings_used: EstimatorSettings = scenario.guidance.estimator
        measured = np.isfinite(ts["x_m"])
        run_length = 0
        for m in measured:
            run_length = 0 if m else run_length + 1
            gaps += run_length == round(settings_used.gap_limit / scenario.guidance.period)
    return _result(case, s, gaps)


def _result(case: Case, s: dict[str, Any], gaps: int) -> Result:
    chatter = s["steady_tau_change_rms"]
    tau = s["max_abs_tau"]
    return Result(
        case, 1e3 * s["steady_rms"]["position_m"],
        (chatter["surge"], chatter["sway"], chatter["yaw"]),
        (tau["surge"], tau["sway"], tau["yaw"]), gaps,
    )  # fmt: skip


def _row(r: Result) -> str:
    c = r.case
    chatter = ", ".join(f"{v:.3f}" for v in r.chatter)
    tau = ", ".join(f"{v:.1f}" for v in r.max_tau)
    label = f"accel_noise {c.accel_noise:g}" if c.accel_noise is not None else f"{c.scale:g}x"
    if c.velocity_sigma is not None:
        label += f", velocity {1e3 * c.velocity_sigma:g} mm/s"
    est = "on" if c.estimator else "off"
    if c.output_tau is not None:
        est += f", output_tau {c.output_tau:g} s" if c.output_tau else ", no output_tau"
    return f"| {c.profile} | {label} | {est} | {r.rms_mm:.2f} | {chatter} | {tau} | {r.long_gaps} |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="150 s runs, steady 100-150 s")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    seconds, window = (150.0, (100.0, 150.0)) if args.quick else (400.0, (200.0, 400.0))
    cases = [Case("ideal", 1.0, False)]
    cases += [Case(p, k, e) for p in PROFILES for k in SCALES for e in (True, False)]
    cases += [Case("mocap", 1.0, True, q) for q in MOCAP_TUNING]
    cases += [Case("gnss_imu", 1.0, True, output_tau=tau) for tau in GNSS_OUTPUT_TAU]
    cases += [Case("gnss_imu", 1.0, True, output_tau=tau, velocity_sigma=s)
              for s, tau in GNSS_VELOCITY]  # fmt: skip
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run, cases, [seconds] * len(cases), [window] * len(cases)))
    print(f"steady {window[0]:g}-{window[1]:g} s of {seconds:g} s runs, in process (one seed)\n")
    print("| profile | noise | estimator | RMS [mm] | chatter [N, N, N m a tick] "
          "| max abs tau [N, N, N m] | gaps > gap limit |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        print(_row(r))
    print()
    for line in _targets(results):
        print(line)
    return 0


def _targets(results: list[Result]) -> list[str]:
    """Issue 18's targets at 1x with the estimator, against the ideal run of this invocation
    (the ideal run's figures are over 200-400 s of its own 400 s)."""
    ideal = next(r for r in results if r.case.profile == "ideal")
    at = {r.case.profile: r for r in results
          if r.case.scale == 1.0 and r.case.estimator and r.case.accel_noise is None
          and r.case.output_tau is None and r.case.velocity_sigma is None}  # fmt: skip
    mocap, gnss = at["mocap"], at["gnss_imu"]

    def ok(good: bool) -> str:
        return "met" if good else "MISSED"

    return [
        f"ideal: {ideal.rms_mm:.2f} mm, max |tau| " + ", ".join(f"{v:.2f}" for v in ideal.max_tau),
        f"mocap RMS {mocap.rms_mm:.2f} mm <= 1.25 x {ideal.rms_mm:.2f}: "
        + ok(mocap.rms_mm <= 1.25 * ideal.rms_mm),
        f"mocap chatter {max(mocap.chatter):.3f} <= 0.1: " + ok(max(mocap.chatter) <= 0.1),
        "mocap max |tau| <= 1.5 x ideal's: "
        + ok(all(m <= 1.5 * i for m, i in zip(mocap.max_tau, ideal.max_tau, strict=True))),
        f"gnss RMS {gnss.rms_mm:.2f} mm <= 15: " + ok(gnss.rms_mm <= 15.0),
        f"gnss chatter {max(gnss.chatter):.3f} <= 0.2: " + ok(max(gnss.chatter) <= 0.2),
    ]


if __name__ == "__main__":
    raise SystemExit(main())
