"""Environmental disturbances ``b(t)`` in the body frame (wind, waves, current).

A disturbance is a callable ``b(t) -> (surge [N], sway [N], yaw [N m])``. Components are floats
for one vessel, or arrays of shape ``(n,)`` for a batch (a Gauss-Markov process with one seed per
vessel). The scenario's ``disturbance`` list is summed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from protocol.types import Vec3Like as Vec3
from service.config import fields as val
from service.config.fields import ConfigError

AXES = ("surge", "sway", "yaw")


class Disturbance(Protocol):
    """A disturbance force as a function of time."""

    def __call__(self, t: float) -> Vec3: ...


@dataclass(frozen=True, slots=True)
class NoDisturbance:
    """``b = 0``."""

    def __call__(self, t: float) -> Vec3:
        return (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Sinusoids:
    """A constant plus a sum of sinusoids per axis: ``b_i = bias_i + sum A sin(w t + phase)``.

    ``terms[i]`` is a tuple of ``(A, w, phase)`` triples for axis ``i`` ([N or N m], [rad/s],
    [rad]).
    """

    bias: tuple[float, float, float]
    terms: tuple[tuple[tuple[float, float, float], ...], ...]

    def __call__(self, t: float) -> Vec3:
        sin = math.sin
        b0, b1, b2 = self.bias
        t0, t1, t2 = self.terms
        for a, w, ph in t0:
            b0 += a * sin(w * t + ph)
        for a, w, ph in t1:
            b1 += a * sin(w * t + ph)
        for a, w, ph in t2:
            b2 += a * sin(w * t + ph)
        return (b0, b1, b2)


class GaussMarkov:
    """First-order Gauss-Markov (Ornstein-Uhlenbeck) process per axis, seeded.

    ``b_dot = -b / T + w`` with stationary standard deviation ``sigma``, started from its
    stationary distribution. It is sampled exactly on a grid of step ``dt`` and linearly
    interpolated between knots, so ``b(t)`` is a continuous, deterministic function of ``t`` for
    a given seed. Knots are generated forward in blocks; only the latest blocks are kept, so a
    long batch run stays small in memory (asking for an earlier time regenerates from the start).

    Parameters
    ----------
    time_constant : (3,)
        Correlation time T per axis [s].
    sigma : (3,)
        Stationary standard deviation per axis [N, N, N m].
    seed : int or sequence of int
        One seed gives float components; a sequence of ``n`` seeds gives arrays of shape (n,).
    dt : float
        Grid step [s]; the simulator uses its control period.
    """

    _BLOCK = 2048  # knots per block

    def __init__(
        self,
        time_constant: Sequence[float],
        sigma: Sequence[float],
        seed: int | Sequence[int],
        dt: float,
    ) -> None:
        self._a = np.exp(-dt / np.asarray(time_constant, dtype=float))  # per-step correlation
        self._sigma = np.asarray(sigma, dtype=float)
        self._q = self._sigma * np.sqrt(1.0 - self._a * self._a)  # innovation std per step
        self._batch = not isinstance(seed, int)
        seeds = [seed] if isinstance(seed, int) else list(seed)
        self._seeds = seeds
        self._dt = dt
        self._restart()

    def _restart(self) -> None:
        self._rngs = [np.random.default_rng(s) for s in self._seeds]
        first = np.stack([g.standard_normal(3) for g in self._rngs], axis=-1)  # (3, n)
        self._last = first * self._sigma[:, None]
        self._blocks: dict[int, np.ndarray] = {}
        self._next_block = 0

    def _generate(self) -> None:
        n = self._BLOCK
        noise = np.stack([g.standard_normal((n, 3)) for g in self._rngs], axis=-1)  # (n, 3, m)
        out = np.empty((n + 1, 3, len(self._seeds)))
        out[0] = self._last
        a, q = self._a[:, None], self._q[:, None]
        for k in range(n):
            out[k + 1] = a * out[k] + q * noise[k]
        self._blocks[self._next_block] = out
        self._blocks.pop(self._next_block - 2, None)
        self._last = out[-1]
        self._next_block += 1

    def __call__(self, t: float) -> Vec3:
        pos = t / self._dt
        k = math.floor(pos)
        if k < 0:
            raise ValueError(f"time must not be negative, got {t} s")
        block, i = divmod(k, self._BLOCK)
        if block < self._next_block - 2:
            self._restart()
        while block >= self._next_block:
            self._generate()
        knots = self._blocks[block]
        frac = pos - k
        val_ = knots[i] * (1.0 - frac) + knots[i + 1] * frac  # (3, n)
        if self._batch:
            return (val_[0], val_[1], val_[2])
        return (float(val_[0, 0]), float(val_[1, 0]), float(val_[2, 0]))


class Sum:
    """The sum of several disturbances."""

    def __init__(self, parts: Sequence[Disturbance]) -> None:
        self.parts = tuple(parts)

    def __call__(self, t: float) -> Vec3:
        b0: Any = 0.0
        b1: Any = 0.0
        b2: Any = 0.0
        for part in self.parts:
            c0, c1, c2 = part(t)
            b0, b1, b2 = b0 + c0, b1 + c1, b2 + c2
        return (b0, b1, b2)


DISTURBANCE_TYPES = ("none", "sinusoids", "gauss_markov")


def disturbance_from_list(
    data: Any, path: str, dt: float, seeds: Sequence[int] | None = None
) -> Disturbance:
    """Build the summed disturbance of a scenario's ``disturbance`` list.

    ``seeds``, when given, replaces the seed of every Gauss-Markov part with one seed per vessel
    (a batch); part ``j`` then uses ``seed + j`` offsets so parts stay independent.
    """
    if data is None:
        return NoDisturbance()
    if isinstance(data, dict):
        data = [data]
    if not isinstance(data, list):
        raise ConfigError(path, "expected a list of disturbance parts")
    parts: list[Disturbance] = []
    for j, item in enumerate(data):
        parts.append(_part(item, val.join(path, j), dt, seeds, j))
    if not parts:
        return NoDisturbance()
    return parts[0] if len(parts) == 1 else Sum(parts)


def _part(data: Any, path: str, dt: float, seeds: Sequence[int] | None, j: int) -> Disturbance:
    data = val.mapping(data, path)
    kind = val.text(data.get("type"), val.join(path, "type"), DISTURBANCE_TYPES)
    if kind == "none":
        val.check_keys(data, path, ("type",))
        return NoDisturbance()
    if kind == "sinusoids":
        val.check_keys(data, path, ("type",), ("bias", "terms"))
        bias = val.vec3(data.get("bias", [0.0, 0.0, 0.0]), val.join(path, "bias"))
        terms_raw = val.mapping(data.get("terms", {}), val.join(path, "terms"))
        val.check_keys(terms_raw, val.join(path, "terms"), (), AXES)
        terms = []
        for axis in AXES:
            tp = val.join(path, f"terms.{axis}")
            items = terms_raw.get(axis, [])
            if not isinstance(items, list):
                raise ConfigError(tp, "expected a list of [amplitude, omega, phase] triples")
            terms.append(tuple(val.vec3(x, val.join(tp, i)) for i, x in enumerate(items)))
        return Sinusoids(bias, tuple(terms))
    val.check_keys(data, path, ("type", "time_constant", "sigma"), ("seed",))
    tc = val.vec3(data["time_constant"], val.join(path, "time_constant"), positive=True)
    sigma = val.vec3(data["sigma"], val.join(path, "sigma"), nonnegative=True)
    seed = val.integer(data.get("seed", 0), val.join(path, "seed"), minimum=0)
    if seeds is not None:
        return GaussMarkov(tc, sigma, [s * 1000 + seed + j for s in seeds], dt)
    return GaussMarkov(tc, sigma, seed, dt)
