"""Run one scenario for a batch of vessels in one process, vectorised over the vessels.

Every vessel starts from the scenario's initial state and follows the same reference under the
scenario's disturbance; vessels differ only in the seeds of their Gauss-Markov disturbance parts.
State components are NumPy arrays of shape ``(n,)`` and the loop is the same
:func:`~plant_sim.closed_loop.run_closed_loop` (and so the same
:meth:`~service.core.controller.GuidanceController.step`) as a single-vessel run.

Nothing is stored per tick: a streaming recorder keeps, per vessel, the last tick at which the
position error was at or above the tolerance, the sums of squares of the tracking errors over
the scenario's steady window and the largest ``|tau|`` per axis. Memory is ``O(n)`` whatever the
duration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.closed_loop import Estimation, TickRecord, run_scenario
from plant_sim.disturbance import Disturbance, disturbance_from_list
from plant_sim.scenario import Scenario
from plant_sim.simulate import estimation_of
from protocol.types import StateLike, wrap_angle
from service.config.fields import ConfigError
from service.core.controller import StepOutput
from service.record.timeseries import POSITION_TOLERANCE

AXES = ("surge", "sway", "yaw")


@dataclass(frozen=True)
class BatchResult:
    """Per-vessel figures of a batch run (arrays of length ``n``, vessel ``i`` at index ``i``).

    Attributes
    ----------
    seeds : ndarray of int, shape (n,)
        The disturbance seed of each vessel.
    ticks : int
        Control ticks run (``t = 0, T, ..., duration``).
    period : float
        Control period T [s].
    steady_window : (float, float)
        Window of the steady-state sums [s], as in the scenario.
    settling_time : ndarray, shape (n,)
        Time after which the position error stays below :data:`POSITION_TOLERANCE` (5 cm) [s];
        NaN where it is still at or above it at the last tick. Same definition as
        :func:`service.record.timeseries.settling_time`.
    last_above : ndarray of int, shape (n,)
        Last tick index at which the position error was >= the tolerance; -1 if never.
    steady_count : int
        Ticks inside the steady window (the same for every vessel).
    steady_ss_x, steady_ss_y, steady_ss_psi : ndarray, shape (n,)
        Sums over the steady window of ``x_e^2`` [m^2], ``y_e^2`` [m^2] and the wrapped
        ``psi_e^2`` [rad^2].
    steady_max_position : ndarray, shape (n,)
        Largest position error ``hypot(x_e, y_e)`` inside the steady window [m].
    max_abs_tau : ndarray, shape (n, 3)
        Largest ``|tau|`` per axis (surge [N], sway [N], yaw [N m]) over the whole run, of the
        force actually applied (after saturation).
    """

    seeds: np.ndarray
    ticks: int
    period: float
    steady_window: tuple[float, float]
    settling_time: np.ndarray
    last_above: np.ndarray
    steady_count: int
    steady_ss_x: np.ndarray
    steady_ss_y: np.ndarray
    steady_ss_psi: np.ndarray
    steady_max_position: np.ndarray
    max_abs_tau: np.ndarray

    @property
    def n(self) -> int:
        """Number of vessels."""
        return int(self.seeds.shape[0])

    def steady_rms(self) -> dict[str, np.ndarray]:
        """Steady-window RMS per vessel, keyed as ``summary()["steady_rms"]``.

        Returns
        -------
        dict
            ``x_e_m``, ``y_e_m``, ``psi_e_rad`` and ``position_m`` arrays of shape (n,); NaN
            when the window holds no tick.
        """
        c = self.steady_count
        if c == 0:
            nan = np.full(self.n, np.nan)
            return {"x_e_m": nan, "y_e_m": nan, "psi_e_rad": nan, "position_m": nan}
        return {
            "x_e_m": np.sqrt(self.steady_ss_x / c),
            "y_e_m": np.sqrt(self.steady_ss_y / c),
            "psi_e_rad": np.sqrt(self.steady_ss_psi / c),
            "position_m": np.sqrt((self.steady_ss_x + self.steady_ss_y) / c),
        }

    def vessel_summary(self, i: int) -> dict[str, Any]:
        """The figures of vessel ``i`` in the layout of :func:`service.record.timeseries.summary`.

        Only the keys a streaming run can fill: ``ticks``, ``settling_time_5cm_s`` (None for
        never), ``steady_window_s``, ``steady_rms``, ``steady_max_position_error_m`` and
        ``max_abs_tau``.
        """
        settle = float(self.settling_time[i])
        rms = self.steady_rms()
        return {
            "ticks": self.ticks,
            "settling_time_5cm_s": None if math.isnan(settle) else settle,
            "steady_window_s": list(self.steady_window),
            "steady_rms": {k: _opt(v[i]) for k, v in rms.items()},
            "steady_max_position_error_m": (
                _opt(self.steady_max_position[i]) if self.steady_count else None
            ),
            "max_abs_tau": {a: float(self.max_abs_tau[i, j]) for j, a in enumerate(AXES)},
        }


def _opt(x: Any) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


class StreamingRecorder:
    """A :data:`~plant_sim.closed_loop.Recorder` that keeps per-vessel running figures only.

    Parameters
    ----------
    n : int
        Number of vessels.
    steady_window : (float, float)
        Window [s] (inclusive at both ends) of the steady-state sums.
    tolerance : float
        Position-error tolerance of the settling time [m].
    """

    def __init__(
        self, n: int, steady_window: tuple[float, float], tolerance: float = POSITION_TOLERANCE
    ) -> None:
        self.steady_window = steady_window
        self.tolerance = tolerance  # [m]
        self.last_above = np.full(n, -1, dtype=np.int64)  # tick index
        self.steady_count = 0
        self.ss_x = np.zeros(n)  # [m^2]
        self.ss_y = np.zeros(n)  # [m^2]
        self.ss_psi = np.zeros(n)  # [rad^2]
        self.max_pos = np.zeros(n)  # [m]
        self.max_tau = np.zeros((3, n))  # [N, N, N m]
        self.ticks = 0

    def __call__(self, tick: TickRecord) -> None:
        k, t, x, out = tick.k, tick.t, tick.x, tick.out
        xd, yd, psid = tick.ref.pos
        ex = x[0] - xd  # [m]
        ey = x[1] - yd  # [m]
        pos = np.hypot(ex, ey)  # [m]
        np.copyto(self.last_above, k, where=pos >= self.tolerance)
        lo, hi = self.steady_window
        if lo <= t <= hi:
            self.steady_count += 1
            self.ss_x += ex * ex
            self.ss_y += ey * ey
            epsi = wrap_angle(x[2] - psid)  # [rad]
            self.ss_psi += epsi * epsi
            np.maximum(self.max_pos, pos, out=self.max_pos)
        m = self.max_tau
        for j in range(3):
            np.maximum(m[j], np.abs(out.tau[j]), out=m[j])
        self.ticks = k + 1


def batch_disturbance(
    scenario: Scenario,
    seeds: Sequence[int],
    extra_gauss_markov: Mapping[str, Any] | None = None,
) -> Disturbance:
    """The scenario's disturbance for a batch, with an optional extra Gauss-Markov part.

    Parameters
    ----------
    scenario : Scenario
    seeds : sequence of int
        One non-negative seed per vessel.
    extra_gauss_markov : mapping, optional
        ``time_constant`` [s] and ``sigma`` [N, N, N m], each a number (all axes) or three
        numbers, and optionally ``seed`` (int, default 0). The part is appended to the
        scenario's ``disturbance`` list, so it is seeded per vessel exactly as a
        ``gauss_markov`` part written in the scenario file would be.

    Returns
    -------
    Disturbance
        ``b(t)`` with components of shape (n,) when any part is seeded per vessel.

    Raises
    ------
    ConfigError
        For an invalid extra part (the path starts with ``extra_gauss_markov``).
    """
    spec = scenario.disturbance_spec
    parts: list[Any] = [] if spec is None else [spec] if isinstance(spec, dict) else list(spec)
    if extra_gauss_markov is not None:
        extra = dict(extra_gauss_markov)
        if extra.pop("type", "gauss_markov") != "gauss_markov":
            raise ConfigError("extra_gauss_markov.type", "must be gauss_markov (or left out)")
        for key in ("time_constant", "sigma"):
            if isinstance(extra.get(key), int | float) and not isinstance(extra[key], bool):
                extra[key] = [extra[key]] * 3
        parts.append({"type": "gauss_markov", **extra})
    try:
        return disturbance_from_list(parts, "disturbance", scenario.guidance.period, seeds)
    except ConfigError as exc:
        prefix = f"disturbance[{len(parts) - 1}]"
        if extra_gauss_markov is not None and exc.path.startswith(prefix):
            raise ConfigError("extra_gauss_markov" + exc.path[len(prefix) :], exc.message) from None
        raise


def _seed_array(seeds: Sequence[int]) -> np.ndarray:
    """``seeds`` as an int64 array, checked: one non-negative seed per vessel."""
    seeds_arr = np.asarray(seeds, dtype=np.int64)
    if seeds_arr.ndim != 1 or seeds_arr.size == 0:
        raise ValueError("seeds must be a non-empty sequence of integers")
    if np.any(seeds_arr < 0):
        raise ValueError("seeds must not be negative")
    return seeds_arr


def sensor_seed(scenario: Scenario, seed: int) -> int:
    """The sensors' seed of the batch's vessel with disturbance seed ``seed``: drawn from the
    scenario's ``sensors.seed`` and it, so that each vessel's noise is its own and
    reproducible (run it alone with this as its ``sensors.seed`` to see the same)."""
    base = scenario.sensors.seed if scenario.sensors is not None else 0
    return int(np.random.SeedSequence([base, seed]).generate_state(1)[0])


class VesselEstimations:
    """The sensors and the estimator of each vessel of a batch, as :class:`Estimation` runs
    them for one (the filter is not vectorised: about 0.1 ms a vessel and tick)."""

    def __init__(self, each: list[Estimation]) -> None:
        self.each = each
        nan = np.full(len(each), math.nan)
        self.measured: tuple[np.ndarray, ...] = (nan, nan, nan)

    def sample(self, t: float, x: StateLike) -> None:
        """The sensors at physics step ``t`` [s] of the vessels' true states ``x``."""
        for i, e in enumerate(self.each):
            e.sample(t, tuple(float(c[i]) for c in x))

    def estimate(self) -> StateLike:
        """Each vessel's estimate for the tick, as arrays over the vessels."""
        rows = np.array([e.estimate() for e in self.each])
        self.measured = tuple(np.array([e.measured for e in self.each]).T)
        return tuple(rows.T)

    def advance(self, out: StepOutput) -> None:
        """The tick's applied force and disturbance estimate, per vessel."""
        tau, b_hat = np.asarray(out.tau), np.asarray(out.b_hat)
        for i, e in enumerate(self.each):
            e.estimator.advance(
                (float(tau[0, i]), float(tau[1, i]), float(tau[2, i])),
                (float(b_hat[0, i]), float(b_hat[1, i]), float(b_hat[2, i])),
            )


def batch_run(
    scenario: Scenario,
    seeds: Sequence[int],
    extra_gauss_markov: Mapping[str, Any] | None = None,
) -> BatchResult:
    """Run ``scenario`` for ``len(seeds)`` vessels at once and return per-vessel figures.

    Parameters
    ----------
    scenario : Scenario
        Truth, guidance, duration, initial state, disturbance and steady window.
    seeds : sequence of int
        One non-negative disturbance seed per vessel. Vessels whose seeds are equal get equal
        results; without any Gauss-Markov part every vessel sees the same disturbance.
    extra_gauss_markov : mapping, optional
        A Gauss-Markov part added to the scenario's disturbance, e.g.
        ``{"time_constant": 30.0, "sigma": 0.3}`` ([s], [N, N, N m]); see
        :func:`batch_disturbance`.

    Returns
    -------
    BatchResult
        Settling time, steady-window sums and peak force per vessel.
    """
    if scenario.guidance.actuators is not None:  # the allocation is not vectorised
        raise ConfigError("guidance.actuators", "batch runs do not allocate yet").in_file(
            scenario.path
        )
    seeds_arr = _seed_array(seeds)
    n = int(seeds_arr.size)
    disturbance = batch_disturbance(scenario, [int(s) for s in seeds_arr], extra_gauss_markov)
    x0 = tuple(np.full(n, float(c)) for c in (*scenario.eta0, *scenario.nu0))
    recorder = StreamingRecorder(n, scenario.steady_window)
    estimation = None
    if scenario.guidance.estimator is not None:
        each = [estimation_of(scenario, sensor_seed(scenario, int(s))) for s in seeds_arr]
        estimation = VesselEstimations([e for e in each if e is not None])  # all of them
    run_scenario(scenario, recorder, disturbance=disturbance, x0=x0, estimation=estimation)
    period, ticks = scenario.guidance.period, recorder.ticks
    last = recorder.last_above.copy()
    settle = np.where(last + 1 >= ticks, np.nan, (last + 1) * period)
    return BatchResult(
        seeds=seeds_arr,
        ticks=ticks,
        period=period,
        steady_window=scenario.steady_window,
        settling_time=settle,
        last_above=last,
        steady_count=recorder.steady_count,
        steady_ss_x=recorder.ss_x.copy(),
        steady_ss_y=recorder.ss_y.copy(),
        steady_ss_psi=recorder.ss_psi.copy(),
        steady_max_position=recorder.max_pos.copy(),
        max_abs_tau=recorder.max_tau.T.copy(),
    )
