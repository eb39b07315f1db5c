"""Scenario files: the vessel truth, the guidance settings and the simulation set-up.

Schema (paths relative to the scenario file)::

    vessel: ../vessels/cybership2.yaml     # the truth the simulator integrates
    guidance: {...}                         # see service.config.guidance
    simulation:
      duration: 400.0                       # [s]
      initial_state: {eta: [x, y, psi], nu: [u, v, r]}
      disturbance: [ {type: sinusoids, ...}, {type: gauss_markov, ...} ]
      substeps: 1                           # RK4 steps per control period
      steady_window: [200, 400]             # [s] for the summary's steady-state RMS
      observer_after: 50.0                  # [s] for the summary's observer RMS
      state_rate: 200.0                     # [Hz] ODOMETRY rate of the SITL vehicle (real time)
      gcs_rate: 4.0                         # [Hz] ATTITUDE, positions, SYS_STATUS for a GCS
      setpoint_timeout: 0.5                 # [s] older setpoints give zero force
      origin: [63.4389, 10.3990]            # [deg] lat, lon of the local frame's origin
      actuator_faults: [{actuator: bow, start: 200, end: 300}]  # no thrust then (no end: for good)

:attr:`Scenario.delay_limits` and :meth:`Scenario.delay_report` give the delay margin: the
state age at action (link delay both ways plus the wait for the tick) at which the linearised
loop, with the scenario's truth as the plant, goes unstable without and with prediction
(issue 11; computed on request, about a second).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, NamedTuple

from plant_sim.actuators import ActuatorFault, faults_from_list
from plant_sim.disturbance import Disturbance, disturbance_from_list
from plant_sim.sensors import QUANTITIES, SensorConfig, sensors_from_mapping
from service.config import fields as val
from service.config.fields import ConfigError
from service.config.guidance import (
    TOP_LEVEL_KEYS,
    GuidanceConfig,
    doc_vessel,
    guidance_from_mapping,
)
from service.core.errors import ParameterError
from service.core.estimated_loop import NOISE_MARGIN_LIMIT, ReadingPattern, noise_margin
from service.core.model import VesselParameters
from service.core.passthrough import channel_count
from service.core.sample_rate import DelayLimits, delay_limits


@dataclass(frozen=True)
class Scenario:
    """A validated scenario."""

    name: str
    path: Path
    truth: VesselParameters
    guidance: GuidanceConfig
    duration: float  # [s]
    eta0: tuple[float, float, float]  # [m, m, rad]
    nu0: tuple[float, float, float]  # [m/s, m/s, rad/s]
    b_hat0: tuple[float, float, float]  # [N, N, N m]
    disturbance_spec: Any  # the validated ``simulation.disturbance`` list
    substeps: int
    steady_window: tuple[float, float]  # [s]
    observer_after: float  # [s]
    state_rate: float = 200.0  # [Hz]
    gcs_rate: float = 4.0  # [Hz]
    setpoint_timeout: float = 0.5  # [s]
    origin: tuple[float, float] = (63.4389, 10.3990)  # [deg] latitude, longitude
    # What the vessel's instruments give (plant_sim.sensors); None: the exact state each step
    sensors: SensorConfig | None = None
    actuator_faults: tuple[ActuatorFault, ...] = ()  # the plant's (the guidance is not told)

    @cached_property
    def delay_limits(self) -> DelayLimits:
        """State ages at action at which the loop goes unstable [s], truth as the plant."""
        g = self.guidance
        return delay_limits(g.sampled_loop(self.truth), g.prediction.max_horizon)

    def delay_report(self) -> str:
        """One line: the delay the loop tolerates, without and with prediction."""
        lim, g = self.delay_limits, self.guidance

        def ms(x: float) -> str:
            return f"beyond {lim.search * 1e3:.0f} ms" if math.isinf(x) else f"{x * 1e3:.1f} ms"

        active = "on" if g.prediction.enabled else "off"
        return (
            f"delay margin at {g.rate:g} Hz: the loop goes unstable once the state is "
            f"{ms(lim.without_prediction)} old when its force acts without prediction, "
            f"{ms(lim.with_prediction)} with prediction (max_horizon "
            f"{lim.max_horizon * 1e3:.0f} ms; prediction is {active})"
        )

    def estimator_report(self) -> str | None:
        """One line: how much noisier than its sensors the loop with the estimator tolerates
        (`service.core.estimated_loop`); None without an estimator."""
        g = self.guidance
        if g.estimator is None:
            return None
        sensors = self.sensors
        if sensors is None or sensors.profile == "ideal":
            return None  # the exact state, every step: nothing to margin against
        readings = [
            ReadingPattern(
                tuple(QUANTITIES.index(q) for q in spec.measures),
                spec.sigma,
                max(1, round(g.rate / spec.rate)),
            )
            for spec in sensors.streams.values()
        ]
        margin = noise_margin(g.sampled_loop(self.truth), g.estimator, readings)
        if margin == 0.0:
            verdict = "UNSTABLE with these sensors (linearised at rest)"
        elif math.isinf(margin):
            verdict = f"stable up to {NOISE_MARGIN_LIMIT:g}x the sensors' noise and beyond"
        else:
            verdict = f"stable up to {margin:.2f}x the sensors' noise, unstable beyond"
        own = "its own b" if g.estimator.disturbance_noise is not None else "the observer's b_hat"
        return f"estimator margin (the filter predicting with {own}): {verdict}"

    def disturbance(self, seeds: Sequence[int] | None = None) -> Disturbance:
        """The true disturbance (a fresh instance; one Gauss-Markov seed per vessel if given)."""
        return disturbance_from_list(
            self.disturbance_spec, "simulation.disturbance", self.guidance.period, seeds
        )


def load_scenario(path: Path) -> Scenario:
    """Read and validate a scenario file.

    Raises
    ------
    ConfigError
        One line naming the file and the field that is missing or wrong.
    """
    return val.load_file(path, lambda doc: _scenario(doc, path))


_SIMULATION_OPTIONAL = (
    "disturbance",
    "substeps",
    "steady_window",
    "observer_after",
    "state_rate",
    "gcs_rate",
    "setpoint_timeout",
    "origin",
    "actuator_faults",
)
"""Keys of ``simulation`` that have defaults (``duration`` and ``initial_state`` do not)."""


class _InitialState(NamedTuple):
    """``simulation.initial_state``: the true vessel at time 0."""

    eta: tuple[float, float, float]  # [m, m, rad]
    nu: tuple[float, float, float]  # [m/s, m/s, rad/s]


def _scenario(doc: dict[str, Any], path: Path) -> Scenario:
    """The scenario in ``doc``, read from ``path`` (relative paths and the default name)."""
    base = path.parent
    val.check_keys(doc, "", ("vessel", "guidance", "simulation"), [k for k in TOP_LEVEL_KEYS])
    truth = doc_vessel(doc, base)
    assert truth is not None  # "vessel" is required above
    guidance = guidance_from_mapping(doc["guidance"], base, truth)
    sim = val.mapping(doc["simulation"], "simulation")
    val.check_keys(sim, "simulation", ("duration", "initial_state"), _SIMULATION_OPTIONAL)
    duration = val.number(sim["duration"], "simulation.duration", positive=True)
    initial = _initial_state(sim)
    substeps = val.integer(sim.get("substeps", 1), "simulation.substeps", minimum=1)
    window = _steady_window(sim, duration)
    observer_after = val.number(
        sim.get("observer_after", 50.0), "simulation.observer_after", nonnegative=True
    )
    state_rate = val.number(
        sim.get("state_rate", 2.0 * guidance.rate), "simulation.state_rate", positive=True
    )
    gcs_rate = val.number(sim.get("gcs_rate", 4.0), "simulation.gcs_rate", positive=True)
    timeout = val.number(
        sim.get("setpoint_timeout", 0.5), "simulation.setpoint_timeout", positive=True
    )
    origin = _origin(sim)
    spec = sim.get("disturbance")
    # Build once to validate; runs build their own (stateful Gauss-Markov) instances.
    disturbance_from_list(spec, "simulation.disturbance", guidance.period)
    name = val.text(doc.get("name", path.stem), "name")
    sensors = _sensors(doc, guidance, substeps)
    faults = faults_from_list(
        sim.get("actuator_faults"), "simulation.actuator_faults", guidance.actuators
    )
    return Scenario(
        name=name,
        path=path,
        truth=truth,
        guidance=guidance,
        duration=duration,
        eta0=initial.eta,
        nu0=initial.nu,
        b_hat0=guidance.b_hat0,
        disturbance_spec=spec,
        substeps=substeps,
        steady_window=window,
        observer_after=observer_after,
        state_rate=state_rate,
        gcs_rate=gcs_rate,
        setpoint_timeout=timeout,
        origin=origin,
        sensors=sensors,
        actuator_faults=faults,
    )


def check_runs_through_ardupilot(scenario: Scenario) -> None:
    """Raise `ConfigError` (naming the file) for what the ArduPilot runners cannot run: a sensor
    profile other than ``ideal`` (ArduPilot simulates its own GPS and IMU) or ``mocap`` (the
    lab's poses to ArduPilot's ExternalNav, `plant_sim.ardupilot.extnav`; ArduPilot's EKF gives
    the state either way, and ``guidance.estimator`` smooths it), and more actuators than RC
    passthrough has channels for (`service.core.passthrough`)."""
    if scenario.sensors is not None and scenario.sensors.profile not in ("ideal", "mocap"):
        raise ConfigError(
            "sensors.profile",
            f"{scenario.sensors.profile}: through ArduPilot, ideal (ArduPilot's simulated GPS "
            "and IMU) or mocap (the lab's poses as ExternalNav); the field setup's is not built",
        ).in_file(scenario.path)
    if scenario.guidance.actuators is not None:
        try:
            channel_count(scenario.guidance.actuators)
        except ParameterError as exc:
            raise ConfigError("guidance.actuators", exc.message).in_file(scenario.path) from None


def _sensors(
    doc: Mapping[str, Any], guidance: GuidanceConfig, substeps: int
) -> SensorConfig | None:
    """The ``sensors:`` section; one that does not give the whole state needs an estimator."""
    if "sensors" not in doc:
        return None
    config = sensors_from_mapping(doc["sensors"], "sensors", guidance.rate * substeps)
    if config.profile != "ideal" and guidance.estimator is None:
        raise ConfigError(
            "sensors.profile",
            f"{config.profile} does not measure the whole state: the guidance needs an "
            "estimator (guidance.estimator)",
        )
    return config


def _initial_state(sim: Mapping[str, Any]) -> _InitialState:
    """``simulation.initial_state``: ``eta``, and ``nu`` (default at rest)."""
    init = val.mapping(sim["initial_state"], "simulation.initial_state")
    val.check_keys(init, "simulation.initial_state", ("eta",), ("nu",))
    return _InitialState(
        eta=val.vec3(init["eta"], "simulation.initial_state.eta"),
        nu=val.vec3(init.get("nu", [0.0, 0.0, 0.0]), "simulation.initial_state.nu"),
    )


def _steady_window(sim: Mapping[str, Any], duration: float) -> tuple[float, float]:
    """``simulation.steady_window`` [s]: start and end (default the second half of the run)."""
    window = val.vector(
        sim.get("steady_window", [0.5 * duration, duration]),
        "simulation.steady_window",
        2,
        nonnegative=True,
    )
    if window[1] <= window[0]:
        raise ConfigError("simulation.steady_window", "end must be after start")
    return (window[0], window[1])


def _origin(sim: Mapping[str, Any]) -> tuple[float, float]:
    """``simulation.origin`` [deg]: latitude and longitude of the local frame's origin."""
    origin = val.vector(sim.get("origin", [63.4389, 10.3990]), "simulation.origin", 2)
    if not -85.0 < origin[0] < 85.0:
        raise ConfigError(
            "simulation.origin[0]", f"latitude must be within +-85 deg, got {origin[0]:g}"
        )
    if not -180.0 <= origin[1] <= 180.0:
        raise ConfigError(
            "simulation.origin[1]", f"longitude must be within +-180 deg, got {origin[1]:g}"
        )
    return (origin[0], origin[1])
