"""What the simulated vessel's instruments give: sampled, noisy, late, now and then missing.

A stream samples the true state at its own rate on the vehicle's clock, adds white Gaussian
noise (and, for a gyro, a bias that walks at random), and delivers each measurement
``latency`` later, stamped with the time it was taken. An optical system loses sight of its
markers now and then: occlusions start at random (a Poisson process of ``occlusion_rate``) and
last ``occlusion_duration``. Every stream draws from its own generator, seeded from the
scenario's seed and the stream's name, so that a run is reproducible and one stream's settings
do not change another's noise.

Profiles (`PROFILES`; a stream's fields are overridden under ``sensors.streams``)::

    ideal     the full state at every step, exact (the paper's setting)
    mocap     camera motion capture: x, y, psi at 100 Hz, sigma 1 mm, 1 mm, 0.1 deg, 5 ms
              late, a 0.5 s occlusion every 30 s on average; no velocity
    gnss_imu  RTK GNSS x, y at 10 Hz (1 cm, 50 ms late); dual-antenna heading at 10 Hz
              (0.2 deg, 50 ms late); a gyro's yaw rate at 100 Hz (0.005 rad/s, its bias a
              random walk of 1e-4 rad/s per root second)

Schema (a scenario's ``sensors:``; units SI, angles in rad)::

    sensors:
      profile: mocap              # ideal, mocap or gnss_imu
      seed: 1                     # optional, default 0
      streams:                    # optional: fields of the profile's streams to override
        pose: {rate: 100.0, sigma: [0.001, 0.001, 0.0017], latency: 0.005,
               occlusion_rate: 0.033, occlusion_duration: 0.5,
               outages: [[20.0, 21.0]]}  # [s] from, to of the scenario's time: nothing
                                         # taken (a rehearsed loss)

Sampling happens on the physics' steps: a stream can be no faster than the physics, and the
reader (`sensors_from_mapping`) says so in one line.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from protocol.constants import EstimatorType
from protocol.types import STATE_FIELDS, SensorReading, StateLike
from service.config import fields as val

__all__ = [
    "PROFILES",
    "QUANTITIES",
    "Measurement",
    "SensorConfig",
    "SensorSuite",
    "StreamSpec",
    "sensors_from_mapping",
]

QUANTITIES = STATE_FIELDS  # what a stream may measure, in state order (protocol.types)
_INDEX = {q: i for i, q in enumerate(QUANTITIES)}
_STEP_SLACK = 1e-9  # [s] a sample due within this of a step is taken at it (float steps)


@dataclass(frozen=True)
class StreamSpec:
    """One sensor stream (module notes)."""

    measures: tuple[str, ...]  # of QUANTITIES
    rate: float  # [Hz]
    sigma: tuple[float, ...]  # white noise, one per quantity [m, rad, m/s, rad/s]
    latency: float = 0.0  # [s] from taking a measurement to its delivery
    source: EstimatorType = EstimatorType.NAIVE  # what it is on the wire (ODOMETRY)
    bias_walk: tuple[float, ...] = ()  # [unit/sqrt(s)] random-walk bias per quantity; () none
    occlusion_rate: float = 0.0  # [1/s] occlusions start at this mean rate
    occlusion_duration: float = 0.0  # [s] each lasts this long
    outages: tuple[tuple[float, float], ...] = ()  # [s] (from, to): scheduled, nothing taken


class Measurement(NamedTuple):
    """One delivered measurement."""

    stream: str  # its stream's name
    taken_at: float  # [s, vehicle clock] when it was taken
    measures: tuple[str, ...]  # which quantities
    values: tuple[float, ...]  # their measured values
    sigma: tuple[float, ...]  # the white noise's standard deviation of each
    source: EstimatorType = EstimatorType.NAIVE  # its stream's kind of sensor

    def reading(self) -> SensorReading:
        """As the wire carries it: every component, NaN where not measured."""
        values, sigma = [math.nan] * 6, [math.nan] * 6
        for q, value, s in zip(self.measures, self.values, self.sigma, strict=True):
            values[_INDEX[q]], sigma[_INDEX[q]] = value, s
        v, n = values, sigma
        return SensorReading(
            time_s=self.taken_at, values=(v[0], v[1], v[2], v[3], v[4], v[5]),
            sigma=(n[0], n[1], n[2], n[3], n[4], n[5]),
        )  # fmt: skip


_MOCAP_PSI = math.radians(0.1)  # [rad]
_GNSS_PSI = math.radians(0.2)  # [rad]
PROFILES: dict[str, dict[str, StreamSpec]] = {
    "ideal": {"state": StreamSpec(QUANTITIES, math.inf, (0.0,) * 6)},
    "mocap": {
        "pose": StreamSpec(("x", "y", "psi"), 100.0, (0.001, 0.001, _MOCAP_PSI), latency=0.005,
                           occlusion_rate=1.0 / 30.0, occlusion_duration=0.5,
                           source=EstimatorType.MOCAP),
    },
    "gnss_imu": {
        "gnss": StreamSpec(("x", "y"), 10.0, (0.01, 0.01), latency=0.05,
                           source=EstimatorType.GPS),
        "heading": StreamSpec(("psi",), 10.0, (_GNSS_PSI,), latency=0.05,
                              source=EstimatorType.GPS),
        "gyro": StreamSpec(("r",), 100.0, (0.005,), bias_walk=(1e-4,)),
    },
}  # fmt: skip


class _Stream:
    """A stream's state: its generator, next sample, bias, occlusion and what is in flight."""

    def __init__(self, name: str, spec: StreamSpec, seed: int) -> None:
        self.name, self.spec = name, spec
        self.rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
        self.index = [_INDEX[q] for q in spec.measures]
        self.next_sample = 0.0  # [s]
        self.last_sample = math.nan  # [s]
        self.bias = np.zeros(len(spec.measures))
        self.occluded_from, self.occluded_until = self._next_occlusion(0.0), -math.inf
        self.in_flight: deque[tuple[float, Measurement]] = deque()  # (delivery time, it)

    def _next_occlusion(self, after: float) -> float:
        if self.spec.occlusion_rate <= 0.0 or self.spec.occlusion_duration <= 0.0:
            return math.inf
        return after + float(self.rng.exponential(1.0 / self.spec.occlusion_rate))

    def _occluded(self, t: float) -> bool:
        if t >= self.occluded_from:  # an occlusion starts: the next is drawn after its end
            self.occluded_until = self.occluded_from + self.spec.occlusion_duration
            self.occluded_from = self._next_occlusion(self.occluded_until)
        return t < self.occluded_until

    def sample(self, t: float, x: StateLike, scenario_t: float) -> None:
        """Take a measurement at ``t`` [s] of the true state ``x`` if one is due (none in a
        scheduled outage of the scenario's time ``scenario_t``)."""
        spec = self.spec
        if t + _STEP_SLACK < self.next_sample:
            return
        self.next_sample = t + 1.0 / spec.rate if math.isfinite(spec.rate) else t
        if spec.bias_walk:
            dt = 0.0 if math.isnan(self.last_sample) else t - self.last_sample
            self.bias += self.rng.normal(0.0, 1.0, self.bias.size) * np.sqrt(dt) * spec.bias_walk
        self.last_sample = t
        noise = self.rng.normal(0.0, 1.0, self.bias.size) * spec.sigma + self.bias
        if self._occluded(t) or any(lo <= scenario_t < hi for lo, hi in spec.outages):
            return  # drawn all the same: an occlusion does not shift the noise after it
        values = tuple(float(x[i]) + float(n) for i, n in zip(self.index, noise, strict=True))
        measurement = Measurement(self.name, t, spec.measures, values, spec.sigma, spec.source)
        self.in_flight.append((t + spec.latency, measurement))

    def delivered(self, t: float) -> list[Measurement]:
        """The measurements that have arrived by ``t`` [s], oldest first."""
        out = []
        while self.in_flight and self.in_flight[0][0] <= t + _STEP_SLACK:
            out.append(self.in_flight.popleft()[1])
        return out


class SensorSuite:
    """The vessel's sensors: ``step(t, x)`` at every physics step returns what arrives then.

    Parameters
    ----------
    streams : mapping of str to StreamSpec
        The streams, by name.
    seed : int
        The suite's seed; each stream's generator is seeded from it and the stream's name.
    """

    def __init__(self, streams: Mapping[str, StreamSpec], seed: int = 0) -> None:
        self.streams = dict(streams)
        self._streams = [_Stream(name, spec, seed) for name, spec in self.streams.items()]
        # [s] where the scenario's time 0 is on this suite's clock, for the scheduled outages
        # (ArduPilot's physics runs before the scenario starts: inf until it does)
        self.outage_origin = 0.0

    def step(self, t: float, x: StateLike) -> list[Measurement]:
        """Sample what is due at ``t`` [s] of the true state ``x``; return what arrives by
        ``t``, in the order the streams were given."""
        out: list[Measurement] = []
        for stream in self._streams:
            stream.sample(t, x, t - self.outage_origin)
            out += stream.delivered(t)
        return out


@dataclass(frozen=True)
class SensorConfig:
    """A validated ``sensors:`` section; each run builds its own `suite` (they hold state)."""

    profile: str
    streams: Mapping[str, StreamSpec]
    seed: int = 0

    def suite(self) -> SensorSuite:
        """Fresh sensors, seeded as configured."""
        return SensorSuite(self.streams, self.seed)


def sensors_from_mapping(data: Any, path: str, physics_rate: float) -> SensorConfig:
    """Read a ``sensors:`` section (module notes); ``physics_rate`` [Hz] bounds stream rates.

    Raises
    ------
    ConfigError
        Naming the field: an unknown profile or stream, a negative sigma, a rate above the
        physics rate, and the like.
    """
    data = val.mapping(data, path)
    val.check_keys(data, path, ("profile",), ("seed", "streams"))
    profile = val.text(data["profile"], val.join(path, "profile"), sorted(PROFILES))
    seed = val.integer(data.get("seed", 0), val.join(path, "seed"), minimum=0)
    streams = dict(PROFILES[profile])
    overrides = val.mapping(data.get("streams", {}), val.join(path, "streams"))
    for name, fields in overrides.items():
        where = val.join(val.join(path, "streams"), str(name))
        if name not in streams:
            known = ", ".join(sorted(streams))
            raise val.ConfigError(where, f"not a stream of {profile} (its streams: {known})")
        streams[name] = _stream_override(streams[name], fields, where)
    for name, spec in streams.items():
        if math.isfinite(spec.rate) and spec.rate > physics_rate * (1.0 + 1e-9):
            where = val.join(val.join(val.join(path, "streams"), name), "rate")
            raise val.ConfigError(
                where, f"{spec.rate:g} Hz is above the physics rate, {physics_rate:g} Hz"
            )
    return SensorConfig(profile, streams, seed)


_OVERRIDABLE = (
    "rate", "sigma", "latency", "bias_walk", "occlusion_rate", "occlusion_duration", "outages",
)  # fmt: skip


def _stream_override(spec: StreamSpec, data: Any, path: str) -> StreamSpec:
    """``spec`` with the fields ``data`` gives, each checked."""
    data = val.mapping(data, path)
    val.check_keys(data, path, (), _OVERRIDABLE)
    n = len(spec.measures)
    changes: dict[str, Any] = {}
    for key in ("rate", "latency", "occlusion_rate", "occlusion_duration"):
        if key in data:
            where = val.join(path, key)
            changes[key] = val.number(data[key], where, positive=key == "rate", nonnegative=True)
    for key in ("sigma", "bias_walk"):
        if key in data:
            changes[key] = val.vector(data[key], val.join(path, key), n, nonnegative=True)
    if "outages" in data:
        where = val.join(path, "outages")
        if not isinstance(data["outages"], list):
            raise val.ConfigError(where, "expected a list of [from, to] [s]")
        outages = []
        for i, item in enumerate(data["outages"]):
            lo, hi = val.vector(item, val.join(where, i), 2, nonnegative=True)
            if hi <= lo:
                raise val.ConfigError(val.join(where, i), f"ends ({hi:g} s) before it starts")
            outages.append((lo, hi))
        changes["outages"] = tuple(outages)
    return dataclasses.replace(spec, **changes)
