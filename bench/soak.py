"""Soak: the SITL in real time for a long run at 5 % loss both ways; does anything drift?

Runs the vehicle, the fault relay and the guidance service as processes on 127.0.0.1 for
``--minutes`` (default 30) of wall clock, on the paper's scenario started on the reference
with the observer at b(0), and prints:

* the service's overruns and failsafe events, the vehicle's setpoint timeouts and the relay's
  counts;
* the worst and RMS position error after the start (from 10 s on) and the worst per tenth of
  the run, to show whether tracking degrades over time;
* the resident memory (VmRSS from /proc/PID/status) of the vehicle and the service sampled
  every ``--sample`` seconds; growth = the last sample minus the first one after the warm-up
  (``--warmup``, at most a quarter of the run), and the fitted slope per hour.

Not a test (it takes half an hour by default). Usage:
``python bench/soak.py [--minutes M] [--loss P] [--sample S] [--warmup S] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from study_faults import cell_scenario  # bench/ is on sys.path when run as a script

from plant_sim.processes import free_udp_port, start_ready, stop
from plant_sim.relay import Impairments, RelayConfig
from plant_sim.sitl import commands, relay_command
from service.record.timeseries import Timeseries, tracking_errors

ROOT = Path(__file__).resolve().parent.parent
SETTLE = 10.0  # [s] of vehicle time before errors count
STOP_GRACE = 10.0  # [s] after a signal before SIGKILL
READY_TIMEOUT = 30.0  # [s] for the relay to bind
KB = 1024.0  # [bytes]
MB = 1024.0 * 1024.0  # [bytes]
SLICES = 10  # [-] parts of the run whose worst error is printed


def rss_bytes(pid: int) -> float | None:
    """Resident set size of ``pid`` [bytes] (None once it has gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) * KB
    except OSError:
        return None
    return None


def _popen(
    cmd: list[str], log: Any, env: dict[str, str], pass_fds: tuple[int, ...] = ()
) -> subprocess.Popen[bytes]:
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, pass_fds=pass_fds)


def _ended(done: int) -> bool:
    """The vehicle wrote ``done`` on its end-of-run pipe (``--done-fd``), or closed it."""
    readable, _, _ = select.select([done], [], [], 0.0)
    return bool(readable)


def growth(samples: list[tuple[float, float]], warmup: float) -> tuple[float, float, float]:
    """(value after warm-up, last minus it [bytes], fitted slope [bytes/h]) of (t [s], rss)."""
    after = [(t, v) for t, v in samples if t >= warmup]
    if len(after) < 2:
        return (after[0][1] if after else float("nan")), float("nan"), float("nan")
    t, v = np.array(after).T
    slope = float(np.polyfit(t, v, 1)[0]) * 3600.0
    return float(v[0]), float(v[-1] - v[0]), slope


def soak(a: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Run the soak into ``out``; return its figures."""
    seconds = a.minutes * 60.0
    warmup = min(a.warmup, 0.25 * seconds)
    path = cell_scenario(out, seconds, SETTLE)
    port, listen = free_udp_port(), free_udp_port()
    while listen == port:
        listen = free_udp_port()
    run = commands(
        path, out, port, True,
        ["--no-telemetry", "--stats", str(out / "service_stats.json")],
        ["--no-telemetry", "--stats", str(out / "vehicle_stats.json")],
        service_port=listen,
    )  # fmt: skip
    relay = RelayConfig.symmetric(Impairments(loss=a.loss), seed=a.seed)
    relay_cmd = relay_command(relay, listen, port, out / "relay_stats.json")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    logs = {n: (out / f"{n}.log").open("wb") for n in ("relay", "vehicle", "service")}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    samples: dict[str, list[tuple[float, float]]] = {"vehicle": [], "service": []}
    done_r, done_w = os.pipe()  # the vehicle says "done" on it when its run has ended
    try:
        procs["relay"] = start_ready(relay_cmd, logs["relay"], env, "relay", READY_TIMEOUT)
        vehicle_cmd = [*run.vehicle_cmd, "--done-fd", str(done_w)]
        procs["vehicle"] = _popen(vehicle_cmd, logs["vehicle"], env, pass_fds=(done_w,))
        os.close(done_w)
        done_w = -1
        procs["service"] = _popen(run.service_cmd, logs["service"], env)
        start = time.monotonic()
        next_sample = start
        next_report = start + a.report
        limit = start + seconds + 120.0
        while procs["vehicle"].poll() is None and not _ended(done_r):
            now = time.monotonic()
            if now > limit:
                raise RuntimeError("the vehicle did not finish in time")
            for name in ("service", "relay"):
                if procs[name].poll() is not None:
                    raise RuntimeError(f"the {name} exited early (see {out / f'{name}.log'})")
            if now >= next_sample:
                for name, series in samples.items():
                    rss = rss_bytes(procs[name].pid)
                    if rss is not None:
                        series.append((now - start, rss))
                next_sample += a.sample
            if now >= next_report:
                v, s = samples["vehicle"][-1][1], samples["service"][-1][1]
                print(f"  {(now - start) / 60.0:5.1f} min: RSS vehicle {v / MB:6.1f} MB, "
                      f"service {s / MB:6.1f} MB", flush=True)  # fmt: skip
                next_report += a.report
            time.sleep(0.2)
        wall = time.monotonic() - start
        stop(procs["service"])
        with contextlib.suppress(subprocess.TimeoutExpired):
            procs["vehicle"].wait(STOP_GRACE)
    finally:
        for proc in procs.values():
            stop(proc)
        for fh in logs.values():
            fh.close()
        for fd in (done_r, done_w):
            if fd >= 0:
                os.close(fd)
    svc = json.loads((out / "service_stats.json").read_text())
    veh = json.loads((out / "vehicle_stats.json").read_text())
    rel = json.loads((out / "relay_stats.json").read_text())["counts"]
    ts = Timeseries.read_csv(out / "timeseries.csv")
    ex, ey, _ = tracking_errors(ts)
    pos = np.hypot(ex, ey)
    t = ts["t"]
    w = t >= SETTLE
    edges = np.linspace(SETTLE, float(t[-1]), SLICES + 1)
    slices = [float(np.max(pos[(t >= lo) & (t <= hi)])) for lo, hi in itertools.pairwise(edges)]
    return {
        "minutes": a.minutes,
        "wall_s": wall,
        "loss": a.loss,
        "warmup_s": warmup,
        "ticks": svc["ticks"],
        "overruns": svc["overruns"],
        "failsafe_events": svc["failsafe_events"],
        "rejected": svc["rejected"],
        "lateness_max_ms": svc["lateness"]["max_ms"],
        "state_age_p99_ms": svc["state_age"]["p99_ms"],
        "timeouts": veh["timeouts"],
        "setpoints_accepted": veh["setpoints_accepted"],
        "round_trip_p50_ms": veh["round_trip"]["p50_ms"],
        "round_trip_p99_ms": veh["round_trip"]["p99_ms"],
        "relay": rel,
        "worst_error_m": float(np.max(pos[w])),
        "rms_error_m": float(np.sqrt(np.mean(pos[w] ** 2))),
        "worst_error_per_slice_m": slices,
        "rss": {name: growth(series, warmup) for name, series in samples.items()},
        "rss_samples": samples,
    }


def main() -> None:
    """Run the soak and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="wall-clock minutes (default 30)")
    ap.add_argument("--loss", type=float, default=0.05, help="loss both ways (default 0.05)")
    ap.add_argument("--sample", type=float, default=5.0, help="RSS sampling period [s]")
    ap.add_argument("--warmup", type=float, default=60.0, help="warm-up before growth [s]")
    ap.add_argument("--report", type=float, default=60.0, help="progress line period [s]")
    ap.add_argument("--seed", type=int, default=5, help="relay seed")
    ap.add_argument("--out", type=Path, help="keep the run's files here (default: a temp dir)")
    a = ap.parse_args()
    if not (a.minutes > 0 and 0.0 <= a.loss <= 1.0 and a.sample > 0):
        sys.exit("soak: --minutes and --sample must be > 0 and --loss in [0, 1]")
    print(f"soak: {a.minutes:g} min in real time at {a.loss * 100:g} % loss both ways "
          f"(relay seed {a.seed}); cpus {os.cpu_count()}", flush=True)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp_name:
        out = a.out if a.out is not None else Path(tmp_name)
        out.mkdir(parents=True, exist_ok=True)
        r = soak(a, out)
    rv, rs = r["relay"]["to_vehicle"], r["relay"]["to_service"]
    print(f"\nran {r['wall_s'] / 60.0:.1f} min: {r['ticks']} ticks, overruns {r['overruns']}, "
          f"failsafe events {r['failsafe_events']}, vehicle timeouts {r['timeouts']}, "
          f"rejected {r['rejected']}")  # fmt: skip
    print(f"relay: to vehicle {rv['dropped']}/{rv['received']} dropped, to service "
          f"{rs['dropped']}/{rs['received']} dropped")  # fmt: skip
    print(f"timing: lateness max {r['lateness_max_ms']:.2f} ms; state age p99 "
          f"{r['state_age_p99_ms']:.2f} ms; round trip p50 {r['round_trip_p50_ms']:.2f} / p99 "
          f"{r['round_trip_p99_ms']:.2f} ms")  # fmt: skip
    print(f"position error from {SETTLE:g} s: worst {r['worst_error_m'] * 1e3:.2f} mm, RMS "
          f"{r['rms_error_m'] * 1e3:.2f} mm; worst per tenth of the run [mm]: "
          + " ".join(f"{e * 1e3:.1f}" for e in r["worst_error_per_slice_m"]))  # fmt: skip
    print(
        f"memory (VmRSS, sampled every {a.sample:g} s; growth after {r['warmup_s']:g} s of "
        "warm-up):"
    )
    for name, (base, grew, slope) in r["rss"].items():
        last = r["rss_samples"][name][-1][1]
        print(f"  {name:8s} {base / MB:7.2f} MB after warm-up, {last / MB:7.2f} MB last: "
              f"growth {grew / MB:+.3f} MB ({slope / MB:+.2f} MB/h fitted)")  # fmt: skip


if __name__ == "__main__":
    main()
