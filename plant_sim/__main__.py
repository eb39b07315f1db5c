"""``python -m plant_sim``: the vessel simulator.

simulate  run a scenario in one process
serve     be a MAVLink vehicle (autopilot-like) on a link
sitl      run the vehicle and the guidance service as two processes over MAVLink/UDP
relay     relay UDP between service and vehicle, injecting faults (loss, delay, outages)
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from plant_sim.ardupilot.cli import add_parser as add_ardupilot_physics
from plant_sim.ardupilot.cli import run as run_ardupilot_physics
from plant_sim.ardupilot.sitl import add_autopilot_arguments, main_ardupilot_sitl
from plant_sim.closed_loop import tick_count
from plant_sim.outputs import write_outputs
from plant_sim.progress import ProgressBar
from plant_sim.relay import add_arguments as add_relay_arguments
from plant_sim.relay import main_relay
from plant_sim.scenario import load_scenario
from plant_sim.simulate import simulate
from plant_sim.sitl import telemetry_args
from protocol.mavlink import GUIDANCE_COMPONENT, LinkError
from service import reporting
from service.config.arguments import (
    ArgumentParser,
    UsageError,
    add_done_fd,
    add_events_fd,
    add_ready_fd,
    add_signing_key,
    add_telemetry_options,
    command_parser,
    done_signal,
    exit_process,
    output_dir,
    output_file,
    read_signing_key,
    ready_signal,
    run,
    stop_on_signals,
)
from service.record.timeseries import format_summary
from service.telemetry.session import (
    SessionSettings,
    TelemetryError,
    add_session_arguments,
    build_config,
)

SITL_TELEMETRY = "tcp/127.0.0.1:7447"  # zenoh endpoint of the SITL's guidance service


def _parser() -> ArgumentParser:
    p, sub = command_parser(
        "python -m plant_sim",
        "CyberShip II simulator: in process, as a MAVLink vehicle, or the whole SITL.",
    )
    s = sub.add_parser("simulate", help="run a scenario in one process")
    s.add_argument("--scenario", required=True, type=Path, help="scenario YAML file")
    s.add_argument("--out", required=True, type=Path, help="output directory")
    _add_no_figures(s)
    _add_serve_parser(sub.add_parser("serve", help="be a MAVLink vehicle on a link"))
    _add_sitl_parser(
        sub.add_parser("sitl", help="vehicle + guidance service over MAVLink on 127.0.0.1")
    )
    add_ardupilot_physics(sub)
    r = sub.add_parser("relay", help="fault-injecting UDP relay between service and vehicle")
    add_relay_arguments(r)
    return p


def _add_serve_parser(v: ArgumentParser) -> None:
    v.add_argument("--scenario", required=True, type=Path, help="scenario YAML file")
    v.add_argument(
        "--mavlink", required=True, metavar="CONN",
        help="pymavlink connection string, e.g. udpin:0.0.0.0:14550, udpout:HOST:PORT, "
        "tcpin:0.0.0.0:5760, /dev/ttyUSB0,57600",
    )  # fmt: skip
    v.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    v.add_argument(
        "--guidance-component", type=int, default=GUIDANCE_COMPONENT, metavar="N",
        help="component id of the guidance service, whose HEARTBEAT (from this vehicle's "
        "system) makes its address the link's peer (default %(default)s)",
    )  # fmt: skip
    v.add_argument("--lockstep", action="store_true", help="advance one period per setpoint")
    v.add_argument("--out", type=Path, help="write timeseries.csv and vehicle.tlog here")
    v.add_argument(
        "--duration", type=float, help="simulated seconds to run (default: the scenario's; inf)"
    )
    v.add_argument("--stats", type=Path, metavar="FILE", help="on stop, write figures (JSON)")
    add_ready_fd(v)
    add_done_fd(v)
    add_events_fd(v)
    add_signing_key(v, "sign everything, accept only frames signed with it")
    add_telemetry_options(v, "the truth")
    add_session_arguments(v)


def _add_no_figures(p: ArgumentParser) -> None:
    p.add_argument(
        "--no-figures", action="store_true", help="no PNG figures (about 2 s saved a run)"
    )


def _add_sitl_parser(t: ArgumentParser) -> None:
    t.add_argument("--scenario", required=True, type=Path, help="scenario YAML file")
    t.add_argument("--out", required=True, type=Path, help="output directory")
    t.add_argument("--realtime", action="store_true", help="run on the wall clock")
    t.add_argument(
        "--telemetry",
        default=SITL_TELEMETRY,
        metavar="ENDPOINT",
        help="zenoh endpoint the guidance service listens on (default %(default)s); "
        "watch with: python -m service.telemetry watch --connect ENDPOINT",
    )
    t.add_argument("--no-telemetry", action="store_true", help="no zenoh telemetry")
    _add_no_figures(t)
    add_signing_key(t, "both processes sign with it")
    add_autopilot_arguments(t)


def main_simulate(scenario_path: Path, out_dir: Path, figures: bool = True) -> int:
    """Run a scenario in process and write its outputs (``figures``: the PNG figures too)."""
    scenario = load_scenario(scenario_path)
    output_dir(out_dir, "--out")  # before the run, not after it
    warning = scenario.guidance.rate_warning()
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    ticks = tick_count(scenario.duration, scenario.guidance.period)
    bar = ProgressBar(ticks, f"simulate {scenario.name}")
    start = time.perf_counter()
    try:
        ts = simulate(scenario, progress=bar.update)
    finally:
        bar.close()
    wall = time.perf_counter() - start
    extra = {"mode": "in-process", "wall_time_s": wall}
    s, notes = write_outputs(ts, out_dir, scenario, extra, figures=figures)
    print(
        f"{scenario.name}: {scenario.duration:g} s at {scenario.guidance.rate:g} Hz in {wall:.2f} s"
    )
    print(format_summary(s))
    for line in notes:
        print(line)
    print(scenario.delay_report())
    if (report := scenario.estimator_report()) is not None:
        print(report)
    return 0


def main_serve(a: argparse.Namespace) -> int:
    """Be a MAVLink vehicle until the scenario ends or a signal arrives."""
    from plant_sim.serve import ServeSettings, VehicleServer

    scenario = load_scenario(a.scenario)
    sysid = a.sysid
    if not 1 <= sysid <= 255:
        raise UsageError(f"--sysid: expected 1..255, got {sysid}")
    if not 0 <= a.guidance_component <= 255:
        raise UsageError(f"--guidance-component: expected 0..255, got {a.guidance_component}")
    duration = a.duration
    if duration is not None and not (duration > 0 or math.isinf(duration)):
        raise UsageError(f"--duration: expected a positive number of seconds, got {duration:g}")
    settings = ServeSettings(
        connection=a.mavlink,
        sysid=sysid,
        lockstep=a.lockstep,
        out_dir=a.out,
        duration=duration,
        stats_path=a.stats,
        telemetry=None if a.no_telemetry else SessionSettings.from_args(a),
        telemetry_decimation=a.telemetry_decimation,
        signing_key=read_signing_key(a.signing_key),
        guidance_component=a.guidance_component,
    )
    if settings.telemetry is not None:
        build_config(settings.telemetry)  # a bad --zenoh-config fails here, in one line
    if a.out is not None:
        output_dir(a.out, "--out")
    if a.stats is not None:
        output_file(a.stats, "--stats")  # written on stop: fail now, not after the run
    try:
        server = VehicleServer(scenario, settings)
    except LinkError as exc:
        raise UsageError(str(exc)) from None
    mode = "lockstep" if settings.lockstep else "real time"
    print(f"plant_sim: vehicle {sysid} on {settings.connection} ({mode})", file=sys.stderr)
    if a.ready_fd is not None:
        ready_signal(a.ready_fd)()
    with reporting.events_to(a.events_fd), stop_on_signals() as stop:
        server.run(stop)
    if a.done_fd is not None:
        done_signal(a.done_fd)()
    c = server.vessel.counters
    print(
        f"plant_sim: stopped at t={server.vessel.t:.2f} s; setpoints accepted "
        f"{c.setpoints_accepted}, stale {c.setpoints_stale_seq}, rejected "
        f"{c.setpoints_rejected}, timeouts {c.timeouts}",
        file=sys.stderr,
    )
    return 0


def main_sitl(
    scenario_path: Path,
    out_dir: Path,
    realtime: bool,
    telemetry: str | None = SITL_TELEMETRY,
    signing_key: Path | None = None,
    figures: bool = True,
) -> int:
    """Run the two-process SITL and print its summary; ``telemetry`` is the zenoh endpoint the
    service listens on and the vehicle connects to (None: no telemetry); with ``signing_key``
    (a key file) both sign their MAVLink; ``figures``: the PNG figures too."""
    from plant_sim.processes import SitlError
    from plant_sim.sitl import run_sitl

    read_signing_key(signing_key)  # a bad key file fails here, in one line, not in a child
    scenario = load_scenario(scenario_path)
    if telemetry is not None:
        try:  # a bad endpoint fails here, in one line, not in a child
            build_config(SessionSettings(listen=(telemetry,)))
        except TelemetryError as exc:
            raise UsageError(f"--telemetry: {str(exc).removeprefix('--listen: ')}") from None
    output_dir(out_dir, "--out")
    warning = scenario.guidance.rate_warning()
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    mode = "real time" if realtime else "lockstep"
    print(
        f"{scenario.name}: vehicle and guidance service over MAVLink/UDP on 127.0.0.1 ({mode})",
        flush=True,
    )
    extra_service, extra_vehicle = telemetry_args(telemetry, realtime)
    if telemetry is not None:
        print(f"telemetry: python -m service.telemetry watch --connect {telemetry}", flush=True)
    if signing_key is not None:
        signing = ["--signing-key", str(signing_key.resolve())]
        extra_service, extra_vehicle = [*extra_service, *signing], [*extra_vehicle, *signing]
    try:
        s, notes = run_sitl(
            scenario,
            out_dir,
            realtime=realtime,
            extra_service=extra_service,
            extra_vehicle=extra_vehicle,
            figures=figures,
        )
    except SitlError as exc:
        print(f"error: sitl: {exc}", file=sys.stderr)
        return 1
    print(f"{scenario.duration:g} s at {scenario.guidance.rate:g} Hz in {s['wall_time_s']:.2f} s")
    print(format_summary(s))
    for line in notes:
        print(line)
    print(scenario.delay_report())  # after the run: a second of linear algebra
    if (report := scenario.estimator_report()) is not None:
        print(report)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``python -m plant_sim`` and ``marine-sim``): one line and exit status 2 for
    bad input."""
    reporting.configure()
    return run(_main, argv)


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "simulate":
        return main_simulate(args.scenario, args.out, not args.no_figures)
    if args.command == "serve":
        return main_serve(args)
    if args.command == "sitl" and args.autopilot == "ardupilot":
        return main_ardupilot_sitl(args)
    if args.command == "ardupilot-physics":
        return run_ardupilot_physics(args)
    if args.command == "sitl":
        return main_sitl(
            args.scenario,
            args.out,
            args.realtime,
            None if args.no_telemetry else args.telemetry,
            signing_key=args.signing_key,
            figures=not args.no_figures,
        )
    if args.command == "relay":
        with stop_on_signals() as stop:
            return main_relay(args, stop)
    return 2


def cli() -> None:
    """The installed script: `main`, then `exit_process`."""
    exit_process(main())


if __name__ == "__main__":
    cli()
