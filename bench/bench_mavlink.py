"""MAVLink SITL benchmarks: lockstep speed and real-time loop timing, with a loopback baseline.

Prints:

* the loopback UDP round trip of this machine (two processes, plain sockets), the baseline;
* the paper's 400 s scenario in process (no MAVLink), the floor the lockstep SITL is measured
  against;
* one tick's messages through the codec (ODOMETRY and GUIDANCE_FORCE_SETPOINT with its
  context, as the service sends it: our validated encode, pymavlink's pack and parse, our
  validated decode), the rest of that floor;
* a tick's work (codec and maths, without the link or the sessions) in its two halves, back to
  back and each after a wait blocked in select, as a process of the lockstep pair does it (it
  comes back to cold caches): the floors a tick is compared with, printed as ratios;
* the same in lockstep over MAVLink: wall time and speed-up over real time, end to end
  (process start to outputs; target >= 50x) and of the loop alone, and the cost per tick of
  both processes together (target <= 120 us, telemetry on as the SITL runs it), beside the
  in-process cost per tick and the loopback round trip;
* 60 s in real time at the default rate: tick jitter p50/p99/max, overruns, age of the state
  at use p50/p99, and the setpoint round trip p50/p99 (ODOMETRY sent by the vehicle to the
  setpoint computed from it received back), beside the baseline.

Usage: ``python bench/bench_mavlink.py [--quick]`` (``--quick``: 40 s lockstep, 10 s real time).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import yaml

from plant_sim.closed_loop import plant_rhs
from plant_sim.integrator import integrate
from plant_sim.scenario import Scenario, load_scenario
from plant_sim.simulate import simulate
from plant_sim.sitl import run_sitl, telemetry_args
from protocol import mapping
from protocol.mavlink import GUIDANCE_COMPONENT, new_mav
from protocol.types import ForceSetpoint, GuidanceContext, VesselState

LOOP_GAP = 300e-6  # [s] how long a lockstep process blocks between its messages, about
ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "deploy" / "scenarios" / "paper.yaml"


def loopback_round_trip(rounds: int = 3000) -> np.ndarray:
    """Round trips [ms] of an 80-byte datagram between two processes over 127.0.0.1."""
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b.bind(("127.0.0.1", 0))
    pid = os.fork()
    if pid == 0:  # echo
        for _ in range(rounds):
            select.select([b], [], [], 2.0)
            data, _addr = b.recvfrom(512)
            b.sendto(data, a.getsockname())
        os._exit(0)
    out = np.empty(rounds)
    payload = b"x" * 80
    for i in range(rounds):
        t0 = time.perf_counter()
        a.sendto(payload, b.getsockname())
        select.select([a], [], [], 2.0)
        a.recvfrom(512)
        out[i] = (time.perf_counter() - t0) * 1e3
        time.sleep(0.0005)  # like a 100 Hz loop, not a tight spin
    os.waitpid(pid, 0)
    a.close()
    b.close()
    return out


def codec_per_tick(rounds: int = 3000) -> dict[str, float]:
    """Median cost [us] of each step one lockstep tick puts its two messages through."""
    vehicle, service = new_mav(1, 1), new_mav(1, GUIDANCE_COMPONENT)
    state = VesselState(12.34, 1.0, 2.0, 0.5, 0.1, 0.02, 0.01)
    context = GuidanceContext(1.0, 2.0, 0.5, 0.1, -0.1, 0.01)  # the service sends one
    setpoint = ForceSetpoint(
        time_s=12.34,
        state_time_s=12.34,
        seq=7,
        surge=1.0,
        sway=2.0,
        yaw=0.5,
        failsafe=False,
        context=context,
    )
    odometry = mapping.encode_odometry(vehicle, state)
    odometry_bytes = odometry.pack(vehicle)
    command = mapping.encode_force_setpoint(service, setpoint, target_system=1, target_component=1)
    command_bytes = command.pack(service)
    steps: dict[str, Callable[[], object]] = {
        "ODOMETRY encode": lambda: mapping.encode_odometry(vehicle, state),
        "ODOMETRY pack": lambda: odometry.pack(vehicle),
        "ODOMETRY parse": lambda: service.parse_char(odometry_bytes),
        "ODOMETRY decode": lambda: mapping.decode_odometry(odometry),
        "setpoint encode": lambda: mapping.encode_force_setpoint(
            service, setpoint, target_system=1, target_component=1
        ),
        "setpoint pack": lambda: command.pack(service),
        "setpoint parse": lambda: vehicle.parse_char(command_bytes),
        "setpoint decode": lambda: mapping.decode_force_setpoint(command),
    }
    out = {}
    for name, step in steps.items():
        times = np.empty(rounds)
        for i in range(rounds):
            t0 = time.perf_counter_ns()
            step()
            times[i] = time.perf_counter_ns() - t0
        out[name] = float(np.median(times)) * 1e-3
    return out


class TickWork(NamedTuple):
    """[us] medians of one lockstep tick's two halves of work, each as one process does it."""

    vehicle: float  # setpoint parsed and decoded, the plant stepped, ODOMETRY encoded and packed
    service: float  # ODOMETRY parsed and decoded, the controller stepped, the setpoint packed


def tick_work(scenario: Scenario, gap: float, rounds: int = 2000) -> TickWork:
    """The work of a lockstep tick without its link or session machinery, each half timed
    after a ``gap`` [s] blocked in select (0: back to back, as a microbenchmark runs it).

    A process of the lockstep pair blocks while the other works, and comes back to cold caches
    and a core that may have slowed: the same work then takes two to four times as long as it
    does back to back. A floor that the loop can reach is measured the way the loop runs."""
    g = scenario.guidance
    controller = g.controller()
    vehicle, service = new_mav(1, 1), new_mav(1, GUIDANCE_COMPONENT)
    x = (*scenario.eta0, *scenario.nu0)
    beta = controller.initial_beta(x[3:6], scenario.b_hat0)
    disturbance = scenario.disturbance()
    idle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    setpoint_bytes = b""
    halves: dict[str, list[float]] = {"vehicle": [], "service": []}
    with idle:
        for k in range(rounds):
            t = k * g.period
            select.select([idle], [], [], gap)
            t0 = time.perf_counter_ns()
            if setpoint_bytes:
                sp = mapping.decode_force_setpoint(vehicle.parse_char(setpoint_bytes))
                tau = (sp.surge, sp.sway, sp.yaw)
                rhs = plant_rhs(scenario.truth, disturbance, tau)
                x = integrate(rhs, t, x, g.period, scenario.substeps)
            state = VesselState.of(t, x)
            odometry = mapping.encode_odometry(vehicle, state).pack(vehicle)
            halves["vehicle"].append(time.perf_counter_ns() - t0)
            select.select([idle], [], [], gap)
            t0 = time.perf_counter_ns()
            seen = mapping.decode_odometry(service.parse_char(odometry))
            eta, nu = (seen.x, seen.y, seen.psi), (seen.u, seen.v, seen.r)
            ref = g.reference(t)
            out = controller.step(beta, eta, nu, ref)
            beta = out.beta
            (rx, ry, rpsi), (bx, by, bz) = ref.pos, out.b_hat
            context = GuidanceContext(
                ref_x=rx, ref_y=ry, ref_psi=rpsi, bhat_surge=bx, bhat_sway=by, bhat_yaw=bz
            )
            setpoint = ForceSetpoint(
                time_s=t, state_time_s=t, seq=k, surge=out.tau[0], sway=out.tau[1],
                yaw=out.tau[2], failsafe=False, context=context,
            )  # fmt: skip
            msg = mapping.encode_force_setpoint(
                service, setpoint, target_system=1, target_component=1
            )
            setpoint_bytes = msg.pack(service)
            halves["service"].append(time.perf_counter_ns() - t0)
    return TickWork(**{k: float(np.median(v[rounds // 10 :])) * 1e-3 for k, v in halves.items()})


def _scenario_copy(tmp: Path, duration: float) -> Path:
    doc = yaml.safe_load(PAPER.read_text())
    doc["vessel"] = str(ROOT / "deploy" / "vessels" / "cybership2.yaml")
    doc["simulation"]["duration"] = duration
    doc["simulation"]["steady_window"] = [0.5 * duration, duration]
    path = tmp / f"paper_{duration:g}s.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _run(
    path: Path, out: Path, realtime: bool, telemetry: bool = True
) -> tuple[dict, dict, dict, float]:
    scenario = load_scenario(path)
    # Telemetry as `python -m plant_sim sitl` runs it, on a free port.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    service_tel, vehicle_tel = telemetry_args(endpoint if telemetry else None, realtime)
    t0 = time.perf_counter()
    summary, _ = run_sitl(
        replace(scenario, path=path),
        out,
        realtime=realtime,
        extra_service=[*service_tel, "--stats", str(out / "service_stats.json")],
        extra_vehicle=[*vehicle_tel, "--stats", str(out / "vehicle_stats.json")],
    )
    wall = time.perf_counter() - t0
    service = json.loads((out / "service_stats.json").read_text())
    vehicle = json.loads((out / "vehicle_stats.json").read_text())
    return summary, service, vehicle, wall


def main() -> None:
    """Run the benchmarks and print their figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="short runs, for a smoke test")
    args = ap.parse_args()
    lock_s, rt_s = (40.0, 10.0) if args.quick else (400.0, 60.0)
    print(f"cpus {os.cpu_count()}; OPENBLAS_CORETYPE {os.environ.get('OPENBLAS_CORETYPE', '-')}")

    base = loopback_round_trip()
    b50, b99 = np.percentile(base, [50, 99])
    print(f"\nbaseline: loopback UDP round trip, 2 processes: p50 {b50:.3f} ms, p99 {b99:.3f} ms")

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        in_process = load_scenario(_scenario_copy(tmp, lock_s))
        t0 = time.perf_counter()
        simulate(in_process)
        wall_in = time.perf_counter() - t0
        ticks_in = round(lock_s * in_process.guidance.rate)
        print(f"\nin process, paper scenario {lock_s:g} s at 100 Hz (no MAVLink): "
              f"{wall_in:.2f} s = {lock_s / wall_in:.0f}x real time, "
              f"{wall_in / ticks_in * 1e6:.0f} us per tick")  # fmt: skip
        codec = codec_per_tick()
        codec_us = sum(codec.values())
        floor = wall_in / ticks_in * 1e6 + codec_us + b50 * 1e3
        print(
            f"\ncodec, one tick's two messages (median): {codec_us:.0f} us = "
            + ", ".join(f"{k} {v:.1f}" for k, v in codec.items())
        )
        pymavlink_us = sum(v for k, v in codec.items() if k.endswith(("pack", "parse")))
        bare = floor - codec_us + pymavlink_us
        print(
            f"floor of a lockstep tick: in process + codec + loopback round trip = {floor:.0f} "
            f"us; {bare:.0f} us with pymavlink's pack and parse alone (no checks of ours); the "
            f"120 us target is {'above' if bare < 120 else 'below'} both"
        )
        hot, cold = tick_work(in_process, 0.0), tick_work(in_process, LOOP_GAP)
        floor_hot = hot.vehicle + hot.service + b50 * 1e3
        floor_loop = cold.vehicle + cold.service + b50 * 1e3
        print(
            f"a tick's work (codec and maths, no link or session machinery), vehicle + service "
            f"half: back to back {hot.vehicle:.0f} + {hot.service:.0f} us; each after "
            f"{LOOP_GAP * 1e6:.0f} us blocked, as the loop runs it, {cold.vehicle:.0f} + "
            f"{cold.service:.0f} us; with the loopback round trip, floors of {floor_hot:.0f} us "
            f"(back to back) and {floor_loop:.0f} us (as the loop runs)"
        )

        summary, svc, veh, wall = _run(_scenario_copy(tmp, lock_s), tmp / "lockstep", False)
        loop = veh["loop_wall_s"]
        per_tick = loop / veh["ticks"] * 1e6  # [us]
        print(f"\nlockstep, paper scenario {lock_s:g} s at 100 Hz over MAVLink/UDP:")
        print(f"  end to end (start, arm, run, stop, outputs): {wall:.2f} s = "
              f"{lock_s / wall:.1f}x real time  (target >= 50x: "
              f"{'PASS' if lock_s / wall >= 50 else 'MISS'})")  # fmt: skip
        print(f"  loop (first setpoint to last):             {loop:.2f} s = "
              f"{lock_s / loop:.1f}x real time")  # fmt: skip
        print(f"  per tick {per_tick:.0f} us (target <= 120 us: "
              f"{'PASS' if per_tick <= 120 else 'MISS'}; in process "
              f"{wall_in / ticks_in * 1e6:.0f} us, codec {codec_us:.0f} us, loopback round "
              f"trip {b50 * 1e3:.0f} us, floor {floor:.0f} us); "
              f"setpoints {veh['setpoints_accepted']}, stale {veh['setpoints_stale']}; "
              f"settled below 5 cm at "
              f"{summary['settling_time_5cm_s']} s")  # fmt: skip
        ratio_hot, ratio_loop = per_tick / floor_hot, per_tick / floor_loop
        print(f"  per tick / floor: {ratio_hot:.2f}x the back-to-back floor, {ratio_loop:.2f}x "
              "the floor as the loop runs (target <= 1.5x)")  # fmt: skip

        _, _, veh, wall = _run(_scenario_copy(tmp, lock_s), tmp / "lockstep-bare", False, False)
        loop = veh["loop_wall_s"]
        print(f"  the same without zenoh telemetry: end to end {wall:.2f} s = "
              f"{lock_s / wall:.1f}x; loop {loop:.2f} s = {lock_s / loop:.1f}x, "
              f"{loop / veh['ticks'] * 1e6:.0f} us per tick = "
              f"{loop / veh['ticks'] * 1e6 / floor_loop:.2f}x the floor as the loop runs"
              )  # fmt: skip

        summary, svc, veh, wall = _run(_scenario_copy(tmp, rt_s), tmp / "realtime", True)
        j, age, late = svc["jitter"], svc["state_age"], svc["lateness"]
        rt = veh["round_trip"]
        print(f"\nreal time, {rt_s:g} s at 100 Hz (ODOMETRY at 100 Hz as the service asks, "
              "tick phase-locked just after it):")  # fmt: skip
        print(f"  ticks {svc['ticks']}, overruns {svc['overruns']}, failsafes "
              f"{svc['failsafe_events']}, vehicle timeouts {veh['timeouts']}")  # fmt: skip
        print(f"  tick jitter      p50 {j['p50_ms']:.3f}  p99 {j['p99_ms']:.3f}  max "
              f"{j['max_ms']:.3f} ms")  # fmt: skip
        print(f"  tick lateness    p50 {late['p50_ms']:.3f}  p99 {late['p99_ms']:.3f}  max "
              f"{late['max_ms']:.3f} ms")  # fmt: skip
        act, sync = svc["time_to_act"], svc["timesync"]
        print(f"  state age at use p50 {age['p50_ms']:.3f}  p99 {age['p99_ms']:.3f} ms "
              "(since the vehicle sampled it, on the TIMESYNC clock)")  # fmt: skip
        print(f"  time to act      p50 {act['p50_ms']:.3f}  p99 {act['p99_ms']:.3f} ms; "
              f"TIMESYNC round trip min {sync['rtt_min'] * 1e3:.3f} / median "
              f"{sync['rtt_median'] * 1e3:.3f} ms over {sync['samples']} answers; phase error "
              f"{svc['phase_error_ms']:.3f} ms")  # fmt: skip
        added = rt["p50_ms"] - b50
        print(f"  setpoint round trip p50 {rt['p50_ms']:.3f}  p99 {rt['p99_ms']:.3f} ms "
              f"(baseline p50 {b50:.3f}, p99 {b99:.3f}; the loop adds "
              f"{added:+.3f} / {rt['p99_ms'] - b99:+.3f} ms; target p50 <= +1 ms: "
              f"{'PASS' if added <= 1.0 else 'MISS'})")  # fmt: skip
        s = summary["steady_rms"]["position_m"]
        print(f"  steady RMS position error {s * 1e3:.2f} mm over the last half")


if __name__ == "__main__":
    main()
