"""The paper's scenario through ArduPilot Rover in lockstep, beside the direct SITL (issue 12).

Prints, for each run of the same scenario one after the other:

* the direct SITL (our vehicle, lockstep over MAVLink);
* ArduPilot Rover SITL with CyberShip II as its physics, in lockstep with the hold
  (``plant_sim.ardupilot.gate``), with the scenario's gains;

the speed (x real time, end to end: start, arming, run, outputs), the steady RMS position
error against the truth, the control error (ArduPilot's estimate against the reference) and
the estimation error (estimate against truth), the observer's RMS error after
``observer_after`` (N, N, N m), the delay from a tick's state to the thrust it changed, and the
failsafes. The in-process run of the scenario is timed first, as the machine's yardstick.

Usage: ``python bench/bench_ardupilot.py [--scenario FILE] [--ardurover PATH] [--speedup X]``.

``--loop-rates 200,300,400 [--duration S]`` instead runs the scenario through ArduPilot once per
SCHED_LOOP_RATE (SIM_RATE_HZ twice it) and prints the trade-off: speed end to end, ArduPilot's
CPU time per second of its time, the delay from a tick's state to its thrust, the steady RMS.
Needs an ``ardurover`` binary (``ARDUROVER``, else the build script's default place); without
one it says how to build it and exits 2. Targets (issue 12): at least 20x real time, steady RMS
within a few cm, no failsafe.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from plant_sim.ardupilot.sitl import (
    ardurover_binary,
    build_hint,
    run_ardupilot_sitl,
)
from plant_sim.scenario import load_scenario
from plant_sim.simulate import simulate
from plant_sim.sitl import run_sitl

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "deploy" / "scenarios" / "paper.yaml"
SPEED_TARGET = 20.0  # [x real time] issue 12, lockstep


def _mm(x: float | None) -> str:
    return "-" if x is None else f"{1e3 * x:.1f} mm"


def _row(name: str, s: dict[str, Any], duration: float) -> str:
    obs = s.get("observer_rms_error") or {}
    b = " / ".join(f"{obs[a]:.3g}" if obs.get(a) is not None else "-"
                   for a in ("surge", "sway", "yaw"))  # fmt: skip
    control = (s.get("control_error_rms") or {}).get("position_m")
    estimation = (s.get("estimation_error_rms") or {}).get("position_m")
    ap = s.get("ardupilot") or {}
    delay = ap.get("tick_to_thrust") or {}
    delay_s = (
        f"{delay['p50_ms']:.1f} / {delay['p99_ms']:.1f} ms"
        if delay.get("count")
        else "0 (lockstep)"
    )
    failsafes = ap.get("failsafe_events", 0)
    speed = duration / s["wall_time_s"]
    return (
        f"{name:<28} {speed:6.1f}x  {_mm(s['steady_rms']['position_m']):>9}  {_mm(control):>9}  "
        f"{_mm(estimation):>9}  {b:>22}  {delay_s:>16}  {failsafes}"
    )


def main(argv: list[str] | None = None) -> int:
    """Run both, print the table; exit 1 if a target is missed, 2 without ardurover."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", type=Path, default=PAPER)
    p.add_argument("--ardurover", type=Path)
    p.add_argument("--speedup", type=float, default=10.0, help="ArduPilot's --speedup")
    p.add_argument("--loop-rates", help="SCHED_LOOP_RATE values [Hz], comma-separated")
    p.add_argument("--duration", type=float, help="[s] of the scenario (default its own)")
    a = p.parse_args(argv)
    binary = ardurover_binary(a.ardurover)
    if binary is None:
        print(build_hint(a.ardurover), file=sys.stderr)
        return 2
    scenario = load_scenario(a.scenario)
    if a.loop_rates:
        return _loop_rates(scenario, binary, a)
    t0 = time.perf_counter()
    simulate(scenario)
    in_process = time.perf_counter() - t0
    print(f"{scenario.name}, {scenario.duration:g} s; in process (the machine's yardstick): "
          f"{in_process:.2f} s = {scenario.duration / in_process:.0f}x real time")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench-ardupilot-") as tmp:
        direct, _ = run_sitl(scenario, Path(tmp) / "direct")
        through, _ = run_ardupilot_sitl(scenario, Path(tmp) / "ardupilot", binary,
                                        speedup=a.speedup)  # fmt: skip
    print(f"{'run':<28} {'speed':>7}  {'steady RMS':>9}  {'control':>9}  {'estimation':>9}  "
          f"{'observer N, N, N m':>22}  {'tick to thrust':>16}  failsafes")  # fmt: skip
    print(_row("direct SITL, lockstep", direct, scenario.duration))
    print(_row(f"ArduPilot, lockstep x{a.speedup:g}", through, scenario.duration))
    speed = scenario.duration / through["wall_time_s"]
    ok = speed >= SPEED_TARGET and through["ardupilot"]["failsafe_events"] == 0
    print(f"ArduPilot in lockstep: {speed:.1f}x real time (target >= {SPEED_TARGET:g}x: "
          f"{'PASS' if speed >= SPEED_TARGET else 'MISS'}); failsafes "
          f"{through['ardupilot']['failsafe_events']} (target 0)")  # fmt: skip
    return 0 if ok else 1


def _loop_rates(scenario: Any, binary: Path, a: argparse.Namespace) -> int:
    """One run through ArduPilot per SCHED_LOOP_RATE; the trade-off table."""
    duration = a.duration if a.duration is not None else scenario.duration
    if a.duration is not None:  # the steady window: the second half
        scenario = dataclasses.replace(scenario, steady_window=(duration / 2, duration))
    print(f"{scenario.name}, {duration:g} s through ArduPilot, lockstep x{a.speedup:g}; steady "
          f"{scenario.steady_window[0]:g}-{scenario.steady_window[1]:g} s")  # fmt: skip
    print(f"{'SCHED_LOOP_RATE':>15}  {'speed':>7}  {'ArduPilot CPU':>14}  {'tick to thrust':>16}  "
          f"{'steady RMS':>10}  failsafes")  # fmt: skip
    for rate in (float(r) for r in a.loop_rates.split(",")):
        with tempfile.TemporaryDirectory(prefix="bench-ardupilot-") as tmp:
            s, _ = run_ardupilot_sitl(scenario, Path(tmp), binary, speedup=a.speedup,
                                      duration=duration, figures=False, loop_rate=rate)  # fmt: skip
        ap = s["ardupilot"]
        delay = ap.get("tick_to_thrust") or {}
        span = s["ardupilot"]["armed_and_tracking_at_s"] + duration  # ArduPilot's time, boot on
        cpu = ap.get("cpu_s")
        cpu_s = "-" if cpu is None else f"{1e3 * cpu / span:.0f} ms/s"
        print(f"{rate:>15g}  {s['speed_x_realtime']:6.1f}x  {cpu_s:>14}  "
              f"{delay.get('p50_ms', math.nan):.1f} / {delay.get('p99_ms', math.nan):.1f} ms  "
              f"{_mm(s['steady_rms']['position_m']):>10}  {ap['failsafe_events']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
