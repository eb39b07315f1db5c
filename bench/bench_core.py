"""Benchmarks of the guidance core: one controller step, one scenario run, a batch of vessels.

Run from the repository root::

    python bench/bench_core.py                 # everything (a minute or two)
    python bench/bench_core.py --quick         # short durations, a smoke run
    python bench/bench_core.py --skip-batch    # controller step and one scenario only

Prints one table with each figure, its target and PASS/MISS (targets are judged only at the
full durations), then the cost growth of the batch with the number of vessels.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from plant_sim.batch import batch_run  # noqa: E402
from plant_sim.closed_loop import TickRecord, run_scenario, tick_count  # noqa: E402
from plant_sim.scenario import Scenario, load_scenario  # noqa: E402
from plant_sim.simulate import simulate  # noqa: E402
from protocol.types import wrap_angle  # noqa: E402
from service.config.actuators import load_actuator_set  # noqa: E402
from service.core.allocation import Allocator  # noqa: E402
from service.core.controller import GuidanceController, StepOutput  # noqa: E402
from service.core.estimator import Observation, StateEstimator  # noqa: E402
from service.core.model import (  # noqa: E402
    coriolis_matrix,
    damping_matrix,
    mass_matrix,
    rotation,
)
from service.core.reference import ReferencePoint  # noqa: E402

PAPER = ROOT / "deploy" / "scenarios" / "paper.yaml"
STEP_TARGET_US = 10.0  # [us] per controller step
ESTIMATOR_TARGET_US = 50.0  # [us] per estimator tick (issue 18)
ALLOCATION_TARGET_US = 200.0  # [us] per allocation tick (issue 19)
ACTUATORS = ROOT / "deploy" / "actuators"
SPEEDUP_TARGET = 2.0  # over the NumPy matrix-form baseline
SCENARIO_TARGET_S = 2.0  # [s] wall time of the paper's 400 s scenario
BATCH_TARGET_S = 60.0  # [s] wall time of 1000 vessels x 400 s
BATCH_VESSELS = 1000
GROWTH_VESSELS = (1, 10, 100, 1000)
EXTRA_GM = {"time_constant": 30.0, "sigma": 0.3}  # [s], [N, N, N m] per axis
QUICK_DURATION = 20.0  # [s] scenario duration with --quick


class Row(NamedTuple):
    """One line of the results table."""

    name: str
    figure: str
    target: str = ""
    status: str = ""


class StepInputs(NamedTuple):
    """A controller's inputs at one tick of a real run."""

    beta: tuple[float, float, float]
    eta: tuple[float, float, float]
    nu: tuple[float, float, float]
    ref: ReferencePoint


# The baseline: the same equations in matrix form with NumPy arrays.


@dataclasses.dataclass(frozen=True)
class MatrixController:
    """Observer (eqs. 7-8) and law (eqs. 15-26) written with 3x3 NumPy matrices and ``@``.

    The constants are precomputed once, as the component implementation does; the observer uses
    the same discretisation (``Phi = expm(-K0 T)``, ``w`` held over the period).
    """

    p: Any  # VesselParameters of the nominal model
    M: np.ndarray  # [kg, kg m, kg m^2]
    C1: np.ndarray  # [1/s]
    C2: np.ndarray
    K0M: np.ndarray  # [kg/s]
    phi: np.ndarray
    gamma: np.ndarray  # Phi - I
    limits: np.ndarray  # [N, N, N m]

    @classmethod
    def create(cls, controller: GuidanceController) -> MatrixController:
        """Matrix constants for the same model, gains, period and limits as ``controller``."""
        law, obs = controller.law, controller.observer
        p = law.model
        M = mass_matrix(p)
        K0 = np.array(obs.K0)
        phi = scipy.linalg.expm(-K0 * obs.period)
        return cls(
            p=p,
            M=M,
            C1=np.array(law.C1),
            C2=np.array(law.C2),
            K0M=K0 @ M,
            phi=phi,
            gamma=phi - np.eye(3),
            limits=np.array(controller.limits),
        )

    def step(
        self, beta: np.ndarray, eta: np.ndarray, nu: np.ndarray, ref: ReferencePoint
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(tau, beta_next)`` for one tick."""
        eta_d, eta_d1, eta_d2 = np.array(ref.pos), np.array(ref.vel), np.array(ref.acc)
        b_hat = beta + self.K0M @ nu  # eq. 7
        R = rotation(eta[2])
        eta_e = eta - eta_d  # eq. 15
        eta_e[2] = wrap_angle(eta_e[2])
        chi1 = R.T @ (-self.C1 @ eta_e + eta_d1)  # eq. 21
        chi_e = nu - chi1  # eq. 16
        r = nu[2]
        S = np.array([[0.0, -r, 0.0], [r, 0.0, 0.0], [0.0, 0.0, 0.0]])
        chi1_dot = -S @ chi1 + R.T @ (-self.C1 @ (R @ nu - eta_d1) + eta_d2)
        n = coriolis_matrix(self.p, nu) @ nu + damping_matrix(self.p, nu) @ nu
        tau = n + self.M @ chi1_dot - R.T @ eta_e - self.C2 @ chi_e - b_hat  # eq. 26
        tau = np.clip(tau, -self.limits, self.limits)
        w = -n + tau + self.K0M @ nu  # bracket of eq. 8
        return tau, self.phi @ beta + self.gamma @ w


# Measurements.


def realistic_inputs(scenario: Scenario, seconds: float = 150.0) -> StepInputs:
    """The controller's inputs after ``seconds`` of the scenario's closed loop."""
    g = scenario.guidance
    ticks = tick_count(seconds, g.period)
    last: list[StepOutput] = []

    def keep(tick: TickRecord) -> None:
        if tick.k == ticks - 1:
            last.append(tick.out)

    x = run_scenario(scenario, keep, seconds=seconds)
    beta = last[0].beta
    return StepInputs(
        (beta[0], beta[1], beta[2]),
        (x[0], x[1], x[2]),
        (x[3], x[4], x[5]),
        g.reference(ticks * g.period),
    )


def median_us(fns: Sequence[Callable[[], Any]], batches: int, reps: int) -> list[float]:
    """Median time of one call of each of ``fns`` [us], batches interleaved, GC off."""
    samples: list[list[float]] = [[] for _ in fns]
    clock = time.perf_counter_ns
    enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(batches):
            for fn, out in zip(fns, samples, strict=True):
                start = clock()
                for _ in range(reps):
                    fn()
                out.append((clock() - start) / reps / 1000.0)
    finally:
        if enabled:
            gc.enable()
    return [statistics.median(s) for s in samples]


def bench_step(scenario: Scenario) -> list[Row]:
    """Median time of ``GuidanceController.step`` beside the NumPy matrix-form baseline."""
    controller = scenario.guidance.controller()
    baseline = MatrixController.create(controller)
    beta, eta, nu, ref = realistic_inputs(scenario)
    out = controller.step(beta, eta, nu, ref)
    a_beta, a_eta, a_nu = np.array(beta), np.array(eta), np.array(nu)
    tau_m, beta_m = baseline.step(a_beta, a_eta, a_nu, ref)
    # The baseline is the same law: same force and observer update to rounding.
    np.testing.assert_allclose(tau_m, out.tau, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(beta_m, out.beta, rtol=1e-10, atol=1e-12)

    def component() -> None:
        controller.step(beta, eta, nu, ref)

    def matrix() -> None:  # inputs already arrays: conversion is not charged to the baseline
        baseline.step(a_beta, a_eta, a_nu, ref)

    median_us([component, matrix], 20, 200)  # warm-up
    t_comp, t_mat = median_us([component, matrix], 300, 200)
    ratio = t_mat / t_comp
    return [
        Row(
            "controller step (GuidanceController.step)",
            f"{t_comp:.2f} us",
            f"<= {STEP_TARGET_US:g} us",
            _status(t_comp <= STEP_TARGET_US),
        ),
        Row("  NumPy matrix-form baseline (same equations)", f"{t_mat:.2f} us"),
        Row(
            "  speed-up over the baseline",
            f"{ratio:.1f}x",
            f">= {SPEEDUP_TARGET:g}x",
            _status(ratio >= SPEEDUP_TARGET),
        ),
    ]


def bench_estimator(scenario: Scenario) -> list[Row]:
    """Median time of one estimator tick as mocap feeds it: a pose measurement 5 ms late
    (put in at its time: one kept tick replayed) and the prediction to the next tick."""
    g = scenario.guidance
    est = StateEstimator(g.nominal, g.period, (*scenario.eta0, *scenario.nu0))
    force = (0.5, 0.2, 0.05)  # [N, N, N m]
    sigma = (0.001, 0.001, 0.0017)  # [m, m, rad]

    pose = [scenario.eta0]  # the pose seen at the previous tick: what the next reading says

    def tick() -> None:  # as the service's tick: the readings in, the estimate, the force
        est.fuse([Observation(est.t - 0.005, (0, 1, 2), pose[0], sigma)])
        x = est.state
        pose[0] = (x[0], x[1], x[2])
        est.advance(force, (0.0, 0.0, 0.0))

    median_us([tick], 20, 50)  # warm-up
    (t_tick,) = median_us([tick], 100, 50)
    return [
        Row(
            "estimator tick, mocap 5 ms late (StateEstimator.fuse + advance)",
            f"{t_tick:.1f} us",
            f"<= {ESTIMATOR_TARGET_US:g} us",
            _status(t_tick <= ESTIMATOR_TARGET_US),
        )
    ]


def bench_allocation(scenario: Scenario) -> list[Row]:
    """One allocation tick per shipped actuator set, fed the paper's force of each tick of
    its in-process run (the rates and the changing request as a run gives them): median and
    worst of the ticks."""
    ts = simulate(dataclasses.replace(scenario, duration=60.0))
    taus = list(zip(ts["tau_surge"], ts["tau_sway"], ts["tau_yaw"], strict=True))
    rows = []
    for name in ("cybership2-as-built", "four-azimuth-dp"):
        alloc = Allocator(load_actuator_set(ACTUATORS / f"{name}.yaml"), scenario.guidance.period)
        for tau in taus[:200]:  # warm-up
            alloc.allocate(tau)
        alloc.reset()
        times = []
        clock = time.perf_counter_ns
        for tau in taus:
            start = clock()
            alloc.allocate(tau)
            times.append((clock() - start) / 1000.0)
        median, worst = statistics.median(times), max(times)
        rows.append(
            Row(
                f"allocation tick, {name} (Allocator.allocate, median; worst {worst:.0f} us)",
                f"{median:.1f} us",
                f"<= {ALLOCATION_TARGET_US:g} us",
                _status(median <= ALLOCATION_TARGET_US),
            )
        )
    return rows


def bench_scenario(scenario: Scenario, judged: bool) -> list[Row]:
    """Wall time of ``simulate`` for the scenario, median of 3."""
    walls = []
    for _ in range(3):
        start = time.perf_counter()
        simulate(scenario)
        walls.append(time.perf_counter() - start)
    wall = statistics.median(walls)
    ticks = tick_count(scenario.duration, scenario.guidance.period)
    return [
        Row(
            f"{scenario.name} scenario {scenario.duration:g} s at "
            f"{scenario.guidance.rate:g} Hz (simulate)",
            f"{wall:.3f} s (median of 3)",
            f"<= {SCENARIO_TARGET_S:g} s",
            _status(wall <= SCENARIO_TARGET_S) if judged else "not judged",
        ),
        Row("  per tick (controller + RK4 + recorder)", f"{1e6 * wall / ticks:.1f} us"),
    ]


def timed_batch(scenario: Scenario, n: int) -> tuple[float, Any]:
    """Wall time [s] and result of a batch of ``n`` vessels with distinct seeds."""
    start = time.perf_counter()
    result = batch_run(scenario, list(range(n)), EXTRA_GM)
    return time.perf_counter() - start, result


def bench_batch(scenario: Scenario, judged: bool) -> tuple[list[Row], list[str]]:
    """The 1000-vessel batch against its target, and the growth over 1 to 1000 vessels."""
    ticks = tick_count(scenario.duration, scenario.guidance.period)
    walls: dict[int, float] = {}
    wall, result = timed_batch(scenario, BATCH_VESSELS)
    walls[BATCH_VESSELS] = wall
    for n in GROWTH_VESSELS:
        if n not in walls:
            walls[n] = timed_batch(scenario, n)[0]
    settle = result.settling_time
    never = int(np.count_nonzero(np.isnan(settle)))
    settled = settle[~np.isnan(settle)]
    spread = (
        f"median {np.median(settled):.1f} s, max {np.max(settled):.1f} s"
        if settled.size
        else "none settled"
    )
    rows = [
        Row(
            f"batch {BATCH_VESSELS} vessels x {scenario.duration:g} s "
            f"(GM tc {EXTRA_GM['time_constant']:g} s, sigma {EXTRA_GM['sigma']:g})",
            f"{wall:.2f} s",
            f"<= {BATCH_TARGET_S:g} s",
            _status(wall <= BATCH_TARGET_S) if judged else "n/a (quick)",
        ),
        Row(
            "  per vessel-tick",
            f"{1e6 * wall / (BATCH_VESSELS * ticks):.3f} us",
        ),
        Row(
            "  settling below 5 cm",
            f"{spread}; {never} of {BATCH_VESSELS} not settled",
        ),
    ]
    growth = [
        f"batch cost growth ({scenario.duration:g} s, {ticks} ticks; "
        f"the {BATCH_VESSELS}-vessel run is the one above):",
        f"  {'vessels':>8}  {'wall [s]':>9}  {'us per vessel-tick':>19}  {'ms per tick':>11}",
    ]
    for n in GROWTH_VESSELS:
        w = walls[n]
        growth.append(
            f"  {n:>8}  {w:>9.2f}  {1e6 * w / (n * ticks):>19.3f}  {1e3 * w / ticks:>11.3f}"
        )
    return rows, growth


def _status(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def format_table(rows: Sequence[Row]) -> str:
    """The rows as an aligned text table."""
    head = Row("benchmark", "figure", "target", "status")
    widths = [max(len(r[i]) for r in (head, *rows)) for i in range(4)]
    lines = []
    for j, r in enumerate((head, *rows)):
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def environment() -> list[str]:
    """Lines describing the machine and the settings that change the figures."""
    core = os.environ.get("OPENBLAS_CORETYPE")
    return [
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"{platform.machine()}, {os.cpu_count()} CPUs",
        "OPENBLAS_CORETYPE: " + (f"set ({core})" if core is not None else "not set"),
    ]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmarks and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"shorten the scenario to {QUICK_DURATION:g} s (targets are not judged)",
    )
    parser.add_argument("--skip-batch", action="store_true", help="skip the batch benchmarks")
    parser.add_argument("--scenario", type=Path, default=PAPER, help="scenario YAML file")
    parser.add_argument(
        "--yardstick",
        action="store_true",
        help="only the scenario run in process, not judged: the hour's yardstick that other "
        "timings (the test suite's, in .ci/run) are read against",
    )
    args = parser.parse_args(argv)

    scenario = load_scenario(args.scenario)
    if args.quick:
        lo, hi = scenario.steady_window
        scale = QUICK_DURATION / scenario.duration
        scenario = dataclasses.replace(
            scenario, duration=QUICK_DURATION, steady_window=(lo * scale, hi * scale)
        )
    if args.yardstick:
        print(format_table(bench_scenario(scenario, judged=False)))
        return 0
    judged = not args.quick
    for line in environment():
        print(line)
    if args.quick:
        print(f"--quick: duration {QUICK_DURATION:g} s; scenario and batch targets not judged")
    print(flush=True)

    rows = bench_step(scenario)
    rows += bench_estimator(scenario)
    rows += bench_allocation(scenario)
    rows += bench_scenario(scenario, judged)
    growth: list[str] = []
    if args.skip_batch:
        rows.append(Row("batch benchmarks", "skipped (--skip-batch)"))
    else:
        batch_rows, growth = bench_batch(scenario, judged)
        rows += batch_rows
    print(format_table(rows))
    if growth:
        print()
        print("\n".join(growth))
    misses = sum(r.status == "MISS" for r in rows)
    print()
    print("all judged targets met" if misses == 0 else f"{misses} target(s) missed")
    return 0 if misses == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
