"""The whole SITL in one command: the vehicle and the guidance service as separate processes
talking MAVLink over UDP on 127.0.0.1.

The vehicle listens (``udpin``) on a free port, the service sends to it (``udpout``). Lockstep
is the default; ``realtime=True`` runs both on the wall clock. When the vehicle reaches the end
of the scenario it writes its record and exits; the service is then stopped with SIGINT (SIGTERM
and SIGKILL after grace periods), and the run's summary and figures are written as ``simulate``
writes them.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from plant_sim.closed_loop import tick_count
from plant_sim.outputs import write_outputs
from plant_sim.processes import (
    POLL,
    STOP_GRACE,
    SitlError,
    ended,
    free_udp_port,
    start_ready,
    stop,
)
from plant_sim.progress import ProgressBar
from plant_sim.relay import RelayConfig
from plant_sim.scenario import Scenario
from service.record.timeseries import Timeseries

LOCKSTEP_DECIMATION = 25  # telemetry of every 25th tick in a lockstep SITL (4 Hz of sim time)


def telemetry_args(endpoint: str | None, realtime: bool) -> tuple[list[str], list[str]]:
    """Telemetry options of the service and the vehicle: the service listens on ``endpoint``,
    the vehicle connects to it (``None``: no telemetry). Lockstep runs some 30x faster than
    real time, so every 25th tick (about 100 Hz of wall time) is plenty to watch and keeps
    serialisation off the loop."""
    if endpoint is None:
        return ["--no-telemetry"], ["--no-telemetry"]
    dec = ["--telemetry-decimation", "1" if realtime else str(LOCKSTEP_DECIMATION)]
    return ["--listen", endpoint, *dec], ["--connect", endpoint, *dec]


def share_one_cpu(pids: list[int]) -> None:
    """Pin lockstep processes to one CPU (Linux only; a no-op elsewhere).

    In lockstep only one of the two processes works at any moment: each waits for the other's
    message. Waking a process on another core costs an inter-processor wake-up (about 80 us a
    UDP round trip on this project's 2-core machines, against 10 us on one core), which is a
    third of a lockstep tick.
    """
    if not hasattr(os, "sched_setaffinity"):
        return
    try:
        cpu = min(os.sched_getaffinity(0))
        for pid in pids:
            os.sched_setaffinity(pid, {cpu})
    except OSError:
        pass  # not permitted here: run unpinned


PROCESS_NAMES = {"vehicle": "vehicle", "service": "guidance service", "relay": "relay"}


@dataclass
class SitlRun:
    """Commands and processes of one SITL run."""

    vehicle_cmd: list[str]
    service_cmd: list[str]
    processes: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    relay_cmd: list[str] | None = None

    def names(self) -> tuple[str, ...]:
        """Its processes, as their logs are named."""
        return ("vehicle", "service") if self.relay_cmd is None else ("vehicle", "service", "relay")


def commands(
    scenario_path: Path,
    out_dir: Path,
    port: int,
    realtime: bool,
    extra_service: list[str],
    extra_vehicle: list[str] | None = None,
    service_port: int | None = None,
) -> SitlRun:
    """The two processes' command lines; the service sends to ``service_port`` (a relay's)
    if given, else to the vehicle's ``port``."""
    py = sys.executable
    mode = [] if realtime else ["--lockstep"]
    vehicle = [
        py, "-m", "plant_sim", "serve", "--scenario", str(scenario_path),
        "--mavlink", f"udpin:127.0.0.1:{port}", "--out", str(out_dir), *mode,
        *(extra_vehicle or []),
    ]  # fmt: skip
    service = [
        py, "-m", "service", "--config", str(scenario_path),
        "--mavlink", f"udpout:127.0.0.1:{port if service_port is None else service_port}",
        *mode, *extra_service,
    ]  # fmt: skip
    return SitlRun(vehicle, service)


def relay_command(
    config: RelayConfig, listen_port: int, vehicle_port: int, stats: Path
) -> list[str]:
    """The command line of a fault-injecting relay from ``listen_port`` (where the service
    sends) to ``vehicle_port``, writing its counts to ``stats``."""
    return [
        sys.executable, "-m", "plant_sim", "relay", "--listen", f"127.0.0.1:{listen_port}",
        "--forward", f"127.0.0.1:{vehicle_port}", *config.cli_args(), "--stats", str(stats),
    ]  # fmt: skip


def _count_rows(path: Path, state: dict[str, Any]) -> int:
    try:
        with path.open("rb") as fh:
            fh.seek(state.get("offset", 0))
            chunk = fh.read()
    except OSError:
        return state.get("rows", 0)
    state["offset"] = state.get("offset", 0) + len(chunk)
    state["rows"] = state.get("rows", 0) + chunk.count(b"\n")
    return max(0, state["rows"] - 1)


def run_sitl(
    scenario: Scenario,
    out_dir: Path,
    *,
    realtime: bool = False,
    extra_service: list[str] | None = None,
    extra_vehicle: list[str] | None = None,
    timeout: float | None = None,
    relay: RelayConfig | None = None,
    figures: bool = True,
) -> tuple[dict[str, Any], list[str]]:
    """Run the SITL and write its outputs (``figures``: the PNG figures too); returns the
    summary and notes to print.

    With ``relay``, a fault-injecting relay process (:mod:`plant_sim.relay`) sits between the
    service and the vehicle; its counts go to ``relay_stats.json`` and the summary's
    ``relay``.

    Raises
    ------
    SitlError
        If a process fails or the run does not finish within ``timeout`` [s].
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    service_port = port
    while relay is not None and service_port == port:
        service_port = free_udp_port()
    run = commands(
        scenario.path, out_dir, port, realtime, extra_service or [], extra_vehicle, service_port
    )
    relay_stats = out_dir / "relay_stats.json"
    if relay is not None:
        run.relay_cmd = relay_command(relay, service_port, port, relay_stats)
    ticks = tick_count(scenario.duration, scenario.guidance.period)
    if timeout is None:
        timeout = scenario.duration + 60.0 if realtime else 60.0 + ticks * 2e-3
    bar = ProgressBar(ticks, f"sitl {scenario.name}" + (" (real time)" if realtime else ""))
    start = time.perf_counter()
    logs = {name: open(out_dir / f"{name}.log", "wb") for name in run.names()}  # noqa: SIM115
    try:
        with _started(run, logs, realtime) as done:
            _supervise(run, done, out_dir, (start, timeout), bar)
    finally:
        bar.close()
        for fh in logs.values():
            fh.close()
    extra = {
        "mode": "sitl-realtime" if realtime else "sitl-lockstep",
        "wall_time_s": time.perf_counter() - start,
        "mavlink": f"udp 127.0.0.1:{port}",
    }
    if relay is not None:
        extra["mavlink"] = f"udp 127.0.0.1:{service_port} -> relay -> 127.0.0.1:{port}"
        with contextlib.suppress(OSError, ValueError):
            extra["relay"] = json.loads(relay_stats.read_text())
    ts = Timeseries.read_csv(out_dir / "timeseries.csv")
    s, notes = write_outputs(ts, out_dir, scenario, extra, write_csv=False, figures=figures)
    notes.insert(0, f"logs: {out_dir / 'vehicle.log'}, {out_dir / 'service.log'}, "
                    f"tlog: {out_dir / 'vehicle.tlog'}")  # fmt: skip
    return s, notes


@contextlib.contextmanager
def _started(run: SitlRun, logs: dict[str, Any], realtime: bool) -> Iterator[int]:
    """The run's processes, started in order (the relay first: the vehicle's clock starts
    when it does; the vehicle once it listens), and the read end of the vehicle's end-of-run
    pipe; all stopped and reaped on the way out."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    done_r = -1
    try:
        if run.relay_cmd is not None:
            run.processes["relay"] = start_ready(run.relay_cmd, logs["relay"], env, "relay")
        done_r, done_w = os.pipe()
        try:
            run.processes["vehicle"] = start_ready(
                [*run.vehicle_cmd, "--done-fd", str(done_w)], logs["vehicle"], env, "vehicle",
                pass_fds=(done_w,),
            )  # fmt: skip
        finally:
            os.close(done_w)
        run.processes["service"] = subprocess.Popen(
            run.service_cmd, stdout=logs["service"], stderr=subprocess.STDOUT, env=env
        )
        if not realtime:
            share_one_cpu([p.pid for p in run.processes.values()])
        yield done_r
    finally:
        for proc in run.processes.values():
            stop(proc)
        if done_r >= 0:
            os.close(done_r)


def _supervise(
    run: SitlRun, done: int, out_dir: Path, limit: tuple[float, float], bar: ProgressBar
) -> None:
    """Watch the run until the vehicle says it is done; then stop the service at once (not
    after the vehicle's interpreter has torn down, which leaves the service without state long
    enough to fail safe) and check the vehicle's exit. ``limit``: the run's start [s,
    perf_counter] and how long it may take [s]."""
    vehicle, service = run.processes["vehicle"], run.processes["service"]
    rows: dict[str, Any] = {}
    last_count = 0.0
    while vehicle.poll() is None and not ended(done):
        if time.perf_counter() - limit[0] > limit[1]:
            raise SitlError(f"the run did not finish within {limit[1]:.0f} s")
        for name, proc in run.processes.items():
            if name != "vehicle" and proc.poll() is not None:
                raise SitlError(f"the {PROCESS_NAMES[name]} exited early with status "
                                f"{proc.returncode} (see {out_dir / f'{name}.log'})")  # fmt: skip
        if time.perf_counter() - last_count > 0.1:
            bar.update(_count_rows(out_dir / "timeseries.csv", rows))
            last_count = time.perf_counter()
        time.sleep(POLL)  # short: the service is stopped soon after the vehicle ends
    stop(service)
    try:
        vehicle.wait(STOP_GRACE)
    except subprocess.TimeoutExpired:
        stop(vehicle)
    if vehicle.returncode != 0:
        raise SitlError(f"the vehicle exited with status {vehicle.returncode} (see "
                        f"{out_dir / 'vehicle.log'})")  # fmt: skip
