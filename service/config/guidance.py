"""The guidance part of a scenario file: nominal model, gains, rate, reference, limits.

A scenario file (``deploy/scenarios/*.yaml``) holds a top-level ``vessel`` (the simulator's
truth), a ``guidance`` section (read here) and a ``simulation`` section (read by
:mod:`plant_sim.scenario`). A guidance-only file for a real vehicle has the same schema without
``simulation``. Paths inside a file are relative to that file's directory.

The rate is checked against the gains: a rate at which the sampled loop is unstable under
zero-order hold is refused with the computed limit.

``prediction`` (issue 11, :mod:`service.core.prediction`)::

    prediction:
      enabled: true        # predict the state to the moment the force acts (default true)
      max_horizon: 0.5     # [s] longest prediction; a longer act_at - sampled_at is clipped

The delay the loop tolerates with and without prediction (:attr:`GuidanceConfig.delay_limits`)
is computed on request: it takes about a second.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from protocol.types import Mat3, State
from service.config import fields as val
from service.config.actuators import load_actuator_set
from service.config.fields import ConfigError
from service.config.frame import load_frame
from service.config.reference import reference_from_mapping
from service.config.vessel import load_vessel
from service.core.actuators import ActuatorSet
from service.core.controller import NO_LIMITS, GuidanceController
from service.core.estimator import EstimatorSettings
from service.core.model import VesselParameters
from service.core.prediction import DEFAULT_MAX_HORIZON, PredictionSettings
from service.core.reference import Reference
from service.core.sample_rate import (
    DelayLimits,
    RateLimits,
    SampledLoop,
    delay_limits,
    rate_limits,
)
from service.core.thrusters import ThrusterFrame

DEFAULT_RATE = 100.0  # [Hz]: 2.2x the 45 Hz one-sample-delay limit of the paper's gains
RATE_MARGIN = 2.0  # recommended ratio of the rate to the one-sample-delay limit
TOP_LEVEL_KEYS = ("name", "description", "vessel", "guidance", "simulation", "sensors")
MAX_HORIZON_LIMIT = 2.0  # [s] largest prediction.max_horizon (200 RK4 steps a tick at 100 Hz)


@dataclass(frozen=True)
class GuidanceConfig:
    """Everything the guidance controller needs, validated."""

    nominal: VesselParameters
    C1: Mat3  # [1/s]
    C2: Mat3  # [kg/s ...]
    K0: Mat3  # [1/s]
    rate: float  # control rate [Hz]
    reference: Reference
    limits: tuple[float, float, float]  # |tau| per axis [N, N, N m]; inf = none
    rate_limits: RateLimits
    raw: dict[str, Any]  # the guidance section as written, for reports
    b_hat0: tuple[float, float, float] = (0.0, 0.0, 0.0)  # initial estimate [N, N, N m]
    prediction: PredictionSettings = field(default_factory=PredictionSettings)
    # The state estimator between the vehicle's measurements and the law; None: none, the
    # states are used as the vehicle sends them.
    estimator: EstimatorSettings | None = None
    # The vessel's actuators the law's force is allocated to (an actuator file,
    # service.config.actuators); None: the vehicle applies the force it is sent.
    actuators: ActuatorSet | None = None
    # The boat's thrusters (the vessel file's frame: section), for profiles that command
    # actuators rather than a force (ArduPilot's RC overrides); None: the file has none.
    frame: ThrusterFrame | None = None
    # [deg] latitude, longitude of the reference's x = y = 0 (the document's
    # simulation.origin), for profiles whose local frame starts elsewhere (ArduPilot's EKF
    # origin); None: the file gives none.
    origin: tuple[float, float] | None = None

    @cached_property
    def delay_limits(self) -> DelayLimits:
        """State ages at action [s] at which the loop goes unstable, with the nominal model as
        the plant (:func:`service.core.sample_rate.delay_limits`; about a second, then cached)."""
        return delay_limits(self.sampled_loop(self.nominal), self.prediction.max_horizon)

    def sampled_loop(self, truth: VesselParameters) -> SampledLoop:
        """This controller at its rate on the plant ``truth`` (for the delay analysis)."""
        return SampledLoop(truth, self.nominal, self.C1, self.C2, self.K0, self.rate)

    @property
    def period(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate

    def controller(self) -> GuidanceController:
        """The controller these settings describe."""
        return GuidanceController.create(
            self.nominal, self.C1, self.C2, self.K0, self.period, self.limits
        )

    def rate_warning(self) -> str | None:
        """A one-line warning when the rate keeps less than the recommended margin."""
        limit = self.rate_limits.one_sample_delay
        if self.rate < RATE_MARGIN * limit:
            text = (
                f"guidance.rate: {self.rate:g} Hz keeps only {self.rate / limit:.2f}x over the "
                f"{limit:.1f} Hz one-sample-delay stability limit (recommended >= {RATE_MARGIN:g}x)"
            )
            if self.prediction.enabled:
                # The node runs without prediction until the runtime knows the link's times.
                text += "; it applies while the link's times are unknown (no prediction)"
            return text
        return None


def load_guidance(path: Path) -> GuidanceConfig:
    """Read the guidance part of a scenario or guidance file.

    Raises
    ------
    ConfigError
        One line naming the file and field.
    """

    def build(doc: dict[str, Any]) -> GuidanceConfig:
        val.check_keys(doc, "", ("guidance",), [k for k in TOP_LEVEL_KEYS if k != "guidance"])
        truth = doc_vessel(doc, path.parent)
        config = guidance_from_mapping(doc["guidance"], path.parent, truth)
        return dataclasses.replace(
            config, frame=doc_frame(doc, path.parent), origin=doc_origin(doc)
        )

    return val.load_file(path, build)


def doc_origin(doc: dict[str, Any]) -> tuple[float, float] | None:
    """The document's ``simulation.origin`` [deg] (latitude, longitude), if it has one."""
    sim = doc.get("simulation")
    if not isinstance(sim, dict) or "origin" not in sim:
        return None
    lat, lon = val.vector(sim["origin"], "simulation.origin", 2)
    if not -85.0 < lat < 85.0:
        raise ConfigError("simulation.origin[0]", f"latitude must be within +-85 deg, got {lat:g}")
    if not -180.0 <= lon <= 180.0:
        raise ConfigError(
            "simulation.origin[1]", f"longitude must be within +-180 deg, got {lon:g}"
        )
    return (lat, lon)


def doc_frame(doc: dict[str, Any], base: Path) -> ThrusterFrame | None:
    """The thruster frame of the document's vessel: the nominal model's file if it names one,
    else the top-level ``vessel``'s; None if that file has no ``frame`` section."""
    nominal = doc.get("guidance", {}).get("nominal_model") or {}
    if isinstance(nominal, dict) and "vessel" in nominal:
        where, raw = "guidance.nominal_model.vessel", nominal["vessel"]
    elif "vessel" in doc:
        where, raw = "vessel", doc["vessel"]
    else:
        return None
    vessel_path = val.relative_path(raw, where, base)
    try:
        return load_frame(vessel_path)
    except ConfigError as exc:
        raise ConfigError(where, str(exc)) from None


def doc_vessel(doc: dict[str, Any], base: Path) -> VesselParameters | None:
    """The top-level ``vessel`` of a document, if any."""
    if "vessel" not in doc:
        return None
    vessel_path = val.relative_path(doc["vessel"], "vessel", base)
    try:
        return load_vessel(vessel_path)
    except ConfigError as exc:
        raise ConfigError("vessel", str(exc)) from None


def guidance_from_mapping(data: Any, base: Path, truth: VesselParameters | None) -> GuidanceConfig:
    """Validate a ``guidance`` section; ``truth`` is the default nominal model."""
    path = "guidance"
    data = val.mapping(data, path)
    optional = (
        "nominal_model", "rate", "actuator_limits", "initial_b_hat", "prediction", "estimator",
        "actuators",
    )  # fmt: skip
    val.check_keys(data, path, ("gains", "reference"), optional)
    nominal = _nominal(data.get("nominal_model"), base, truth)
    gains = val.mapping(data["gains"], "guidance.gains")
    val.check_keys(gains, "guidance.gains", ("C1", "C2", "K0"))
    C1 = val.spd_matrix(gains["C1"], "guidance.gains.C1")
    C2 = val.spd_matrix(gains["C2"], "guidance.gains.C2")
    K0 = val.spd_matrix(gains["K0"], "guidance.gains.K0")
    rate = val.number(data.get("rate", DEFAULT_RATE), "guidance.rate", positive=True)
    reference = reference_from_mapping(data["reference"], "guidance.reference")
    limits = _limits(data.get("actuator_limits"))
    b_hat0 = val.vec3(data.get("initial_b_hat", [0.0, 0.0, 0.0]), "guidance.initial_b_hat")
    prediction = _prediction(data.get("prediction"))
    estimator = _estimator(data.get("estimator"))
    actuators = _actuators(data.get("actuators"), base)
    lim = rate_limits(nominal, C1, C2, K0)
    if rate <= lim.zoh:
        raise ConfigError(
            "guidance.rate",
            f"{rate:g} Hz is unstable with these gains under zero-order hold: the loop needs "
            f"more than {lim.zoh:.1f} Hz ({lim.one_sample_delay:.1f} Hz with one sample of delay)",
        )
    return GuidanceConfig(
        nominal=nominal, C1=C1, C2=C2, K0=K0, rate=rate, reference=reference, limits=limits,
        rate_limits=lim, raw=dict(data), b_hat0=b_hat0, prediction=prediction,
        estimator=estimator, actuators=actuators,
    )  # fmt: skip


def _actuators(value: Any, base: Path) -> ActuatorSet | None:
    """``guidance.actuators``: an actuator file (relative to this one) the law's force is
    allocated to; absent: the vehicle applies the force it is sent."""
    if value is None:
        return None
    path = val.relative_path(value, "guidance.actuators", base)
    try:
        return load_actuator_set(path)
    except ConfigError as exc:
        raise ConfigError("guidance.actuators", str(exc)) from None


def _estimator(data: Any) -> EstimatorSettings | None:
    """``guidance.estimator``: the state estimator's settings; absent: states used as sent."""
    path = "guidance.estimator"
    if data is None:
        return None
    data = val.mapping(data, path)
    val.check_keys(data, path, (), ("accel_noise", "initial_sigma", "gate", "history",
                                    "disturbance_noise", "initial_disturbance_sigma",
                                    "gap_limit", "reading_sigma", "output_tau"))  # fmt: skip
    d = EstimatorSettings()
    own, said = data.get("disturbance_noise"), data.get("reading_sigma")
    tau = data.get("output_tau")
    return EstimatorSettings(
        output_tau=None if tau is None else val.number(tau, f"{path}.output_tau", positive=True),
        reading_sigma=None if said is None else _state6(said, f"{path}.reading_sigma"),
        disturbance_noise=None if own is None else val.vec3(
            own, f"{path}.disturbance_noise", positive=True),
        initial_disturbance_sigma=val.vec3(
            data.get("initial_disturbance_sigma", d.initial_disturbance_sigma),
            f"{path}.initial_disturbance_sigma", positive=True),
        accel_noise=val.vec3(data.get("accel_noise", d.accel_noise), f"{path}.accel_noise",
                             positive=True),
        initial_sigma=_state6(data.get("initial_sigma", d.initial_sigma), f"{path}.initial_sigma"),
        gate=val.number(data.get("gate", d.gate), f"{path}.gate", positive=True, maximum=1.0),
        history=val.integer(data.get("history", d.history), f"{path}.history", minimum=1),
        gap_limit=val.number(data.get("gap_limit", d.gap_limit), f"{path}.gap_limit",
                             positive=True),
    )  # fmt: skip


def _state6(value: Any, path: str) -> State:
    x = val.vector(value, path, 6, positive=True)
    return (x[0], x[1], x[2], x[3], x[4], x[5])


def _prediction(data: Any) -> PredictionSettings:
    path = "guidance.prediction"
    if data is None:
        return PredictionSettings()
    data = val.mapping(data, path)
    val.check_keys(data, path, (), ("enabled", "max_horizon"))
    enabled = val.boolean(data.get("enabled", True), f"{path}.enabled")
    horizon = val.number(
        data.get("max_horizon", DEFAULT_MAX_HORIZON),
        f"{path}.max_horizon",
        positive=True,
        maximum=MAX_HORIZON_LIMIT,
    )
    return PredictionSettings(enabled, horizon)


def _nominal(data: Any, base: Path, truth: VesselParameters | None) -> VesselParameters:
    path = "guidance.nominal_model"
    if data is None:
        if truth is None:
            raise ConfigError(path, "missing: give nominal_model.vessel or a top-level vessel")
        return truth
    data = val.mapping(data, path)
    val.check_keys(data, path, (), ("vessel", "scale"))
    model = truth
    if "vessel" in data:
        vessel_path = val.relative_path(data["vessel"], f"{path}.vessel", base)
        try:
            model = load_vessel(vessel_path)
        except ConfigError as exc:
            raise ConfigError(f"{path}.vessel", str(exc)) from None
    if model is None:
        raise ConfigError(f"{path}.vessel", "missing: no top-level vessel to default to")
    scale = val.number(data.get("scale", 1.0), f"{path}.scale", positive=True)
    return model if scale == 1.0 else model.scaled(scale)


def _limits(data: Any) -> tuple[float, float, float]:
    path = "guidance.actuator_limits"
    if data is None:
        return NO_LIMITS
    data = val.mapping(data, path)
    val.check_keys(data, path, (), ("surge", "sway", "yaw"))
    out = tuple(
        val.number(data[k], f"{path}.{k}", positive=True) if k in data else math.inf
        for k in ("surge", "sway", "yaw")
    )
    return NO_LIMITS if all(math.isinf(x) for x in out) else (out[0], out[1], out[2])
