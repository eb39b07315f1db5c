"""The actuators study (issue 19): the paper's scenario in process through each shipped
actuator set's allocation, beside the ideal-actuator run of the same invocation.

Per run: the steady position RMS, the observer's RMS error (after ``observer_after``), max
|tau| applied, the ticks whose request the allocation could not give (any axis beyond its
tolerance) over the whole run and over the steady window, the largest shortfall, and azimuth
commands inside a forbidden sector (must be none). Targets: steady RMS and observer error
within 1.5x the ideal run's, no allocation failure in the steady window.

    python bench/study_actuators.py                      # the paper's scenario, 400 s
    python bench/study_actuators.py --scenario FILE      # another (its own guidance.actuators
                                                         # replaced by each shipped set)
    python bench/study_actuators.py --scenario FILE --lose   # each of the scenario's own
        # actuators fails on the vessel at LOSS[0] and works again at LOSS[1]; the operator
        # tells the service REPORT_AFTER later (and that it is back at once), or never: the
        # position RMS before, during and after
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from plant_sim.actuators import ActuatorFault  # noqa: E402
from plant_sim.closed_loop import TickRecord, run_scenario, tick_count  # noqa: E402
from plant_sim.scenario import Scenario, load_scenario  # noqa: E402
from plant_sim.simulate import TimeseriesRecorder  # noqa: E402
from service.config.actuators import load_actuator_set  # noqa: E402
from service.core.actuation import AllocatedActuation  # noqa: E402
from service.core.actuators import ActuatorKind  # noqa: E402
from service.core.allocation import Allocator  # noqa: E402
from service.operator import OperatorRequest, reconfigure  # noqa: E402
from service.record.timeseries import summary  # noqa: E402

PAPER = ROOT / "deploy" / "scenarios" / "paper.yaml"
LOSS = (200.0, 300.0)  # [s] an actuator lost, then back
REPORT_AFTER = 1.0  # [s] from the failure to the operator's report (`service.operator`)
SETS = ("cybership2-as-built", "four-azimuth-dp")
ACTUATORS = ROOT / "deploy" / "actuators"


class Result(NamedTuple):
    name: str
    rms_mm: float
    observer_rms: tuple[float, float, float]
    max_tau: tuple[float, float, float]
    short_ticks: int
    short_steady: int
    worst_short: tuple[float, float, float]
    in_forbidden: int


class _Counting(TimeseriesRecorder):
    """The timeseries, and what the allocation could not give."""

    def __init__(self, ticks: int, window: tuple[float, float]) -> None:
        super().__init__(ticks)
        self.window = window
        self.short_ticks = self.short_steady = self.in_forbidden = 0
        self.worst = np.zeros(3)
        self.actuators: Any = None

    def __call__(self, tick: TickRecord) -> None:
        super().__call__(tick)
        a = tick.allocated
        if a is None:
            return
        if any(a.shortfall):
            self.short_ticks += 1
            self.short_steady += self.window[0] <= tick.t <= self.window[1]
            self.worst = np.maximum(self.worst, np.abs(a.shortfall))
        if self.actuators is not None:
            for act, c in zip(self.actuators.actuators, a.commands, strict=True):
                self.in_forbidden += act.kind is ActuatorKind.AZIMUTH and act.in_forbidden(c.angle)


def run(scenario_path: Path, actuators: str | None) -> Result:
    scenario: Scenario = load_scenario(scenario_path)
    g = scenario.guidance
    chosen = None if actuators is None else load_actuator_set(ACTUATORS / f"{actuators}.yaml")
    scenario = dataclasses.replace(scenario, guidance=dataclasses.replace(g, actuators=chosen))
    rec = _Counting(tick_count(scenario.duration, g.period), scenario.steady_window)
    rec.actuators = chosen
    run_scenario(scenario, rec)
    s = summary(rec.timeseries(), scenario.steady_window, scenario.observer_after)
    obs, tau = s["observer_rms_error"], s["max_abs_tau"]
    return Result(
        actuators or "ideal actuators", 1e3 * s["steady_rms"]["position_m"],
        (obs["surge"], obs["sway"], obs["yaw"]), (tau["surge"], tau["sway"], tau["yaw"]),
        rec.short_ticks, rec.short_steady, (rec.worst[0], rec.worst[1], rec.worst[2]),
        rec.in_forbidden,
    )  # fmt: skip


def run_loss(
    scenario_path: Path, name: str | None, told: bool = True
) -> tuple[str, bool, list[float], list[str], int]:
    """The scenario with actuator ``name`` failed on the vessel over LOSS (None: none), the
    service ``told`` REPORT_AFTER later (else never): the position RMS [mm] over the 50 s
    before, the loss, and the rest after; the axes the allocation said it could not give
    without it; the ticks short of the request during the loss."""
    scenario: Scenario = load_scenario(scenario_path)
    g = scenario.guidance
    assert g.actuators is not None, "--lose needs a scenario with guidance.actuators"
    if name is not None:
        fault = ActuatorFault(name, LOSS[0], LOSS[1])
        scenario = dataclasses.replace(scenario, actuator_faults=(fault,))
    allocation = AllocatedActuation(Allocator(g.actuators, g.period))
    lost_axes: list[str] = []
    short = [0]
    report_at = round((LOSS[0] + REPORT_AFTER) / g.period)  # the tick the service is told

    def recorder(tick: TickRecord) -> None:
        rec(tick)
        if name is not None and told and tick.k == report_at:  # the operator's report
            reply, _ = reconfigure(allocation, OperatorRequest("lose", name), tick.k + 1)
            lost_axes.extend(reply["not_alone"])
        if name is not None and tick.k == round(LOSS[1] / g.period):
            reconfigure(allocation, OperatorRequest("restore", name), tick.k + 1)
        a = tick.allocated
        short[0] += a is not None and LOSS[0] < tick.t <= LOSS[1] and any(a.shortfall)

    rec = TimeseriesRecorder(tick_count(scenario.duration, g.period))
    run_scenario(scenario, recorder, actuation=allocation)
    ts = rec.timeseries()
    err = np.hypot(ts["x"] - ts["x_d"], ts["y"] - ts["y_d"])
    t = ts["t"]
    windows = ((LOSS[0] - 50.0, LOSS[0]), LOSS, (LOSS[1], scenario.duration))
    rms = [1e3 * float(np.sqrt(np.mean(err[(t > a) & (t <= b)] ** 2))) for a, b in windows]
    return (name or "none lost", told, rms, lost_axes, short[0])


def main_loss(scenario_path: Path, workers: int) -> int:
    sc = load_scenario(scenario_path)
    assert sc.guidance.actuators is not None, "--lose needs a scenario with guidance.actuators"
    names: list[str | None] = [a.name for a in sc.guidance.actuators.actuators]
    cases = [(None, True), *((n, told) for n in names for told in (True, False))]
    with ProcessPoolExecutor(workers) as pool:
        results = list(pool.map(run_loss, [scenario_path] * len(cases), *zip(*cases, strict=True)))
    print(f"{sc.name}: each actuator fails on the vessel at {LOSS[0]:g} s and works again at "
          f"{LOSS[1]:g} s; the service told {REPORT_AFTER:g} s after the failure, or never; "
          f"position RMS [mm] over {LOSS[0] - 50:g}-{LOSS[0]:g} s, the loss, {LOSS[1]:g}-"
          f"{sc.duration:g} s\n")  # fmt: skip
    print("| failed | service told | before | during | after | axes not alone | ticks short "
          "(loss) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, told, (before, during, after), axes, short in results:
        said = "-" if name == "none lost" else f"after {REPORT_AFTER:g} s" if told else "never"
        print(f"| {name} | {said} | {before:.2f} | {during:.2f} | {after:.2f} | "
              f"{', '.join(axes) or 'none'} | {short} |")  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, default=PAPER)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--lose", action="store_true", help="lose each actuator in turn")
    args = parser.parse_args(argv)
    if args.lose:
        return main_loss(args.scenario, args.workers)
    names: list[str | None] = [None, *SETS]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run, [args.scenario] * len(names), names))
    sc = load_scenario(args.scenario)
    print(f"{sc.name}: {sc.duration:g} s in process, steady {sc.steady_window[0]:g}-"
          f"{sc.steady_window[1]:g} s, observer after {sc.observer_after:g} s\n")  # fmt: skip
    print(
        "| actuators | RMS [mm] | observer RMS error [N, N, N m] | max abs tau [N, N, N m] "
        "| ticks short (steady) | worst shortfall [N, N, N m] | in a forbidden sector |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        f3 = ", ".join
        print(f"| {r.name} | {r.rms_mm:.2f} | {f3(f'{v:.3f}' for v in r.observer_rms)} | "
              f"{f3(f'{v:.2f}' for v in r.max_tau)} | {r.short_ticks} ({r.short_steady}) | "
              f"{f3(f'{v:.2f}' for v in r.worst_short)} | {r.in_forbidden} |")  # fmt: skip
    ideal = results[0]
    print()
    for r in results[1:]:
        rms_ok = r.rms_mm <= 1.5 * ideal.rms_mm
        obs_ok = all(a <= 1.5 * b for a, b in zip(r.observer_rms, ideal.observer_rms, strict=True))
        print(f"{r.name}: RMS {r.rms_mm:.2f} <= 1.5 x {ideal.rms_mm:.2f}: "
              f"{'met' if rms_ok else 'MISSED'}; observer within 1.5x: "
              f"{'met' if obs_ok else 'MISSED'}; no allocation failure in steady state: "
              f"{'met' if r.short_steady == 0 else 'MISSED'}; forbidden sectors: "
              f"{'none' if r.in_forbidden == 0 else r.in_forbidden}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
