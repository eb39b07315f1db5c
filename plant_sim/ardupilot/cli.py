"""``ardupilot-physics``: CyberShip II as ArduPilot's JSON physics, from a scenario file.

::

    python -m plant_sim ardupilot-physics --scenario deploy/scenarios/paper.yaml --out out/ap
    ardurover --model JSON:127.0.0.1 -I0 ...    # sends servo packets to 127.0.0.1:9002

The vessel file the scenario names must have a ``frame:`` section (:mod:`service.config.frame`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Any

from plant_sim.actuators import ActuatorPlant
from plant_sim.ardupilot.extnav import ExternalNav, ExternalNavBridge
from plant_sim.ardupilot.gate import TickGate
from plant_sim.ardupilot.json_backend import json_port
from plant_sim.ardupilot.physics import DelayedDisturbance, OmniBoatPhysics
from plant_sim.ardupilot.server import PhysicsServer
from plant_sim.ardupilot.sitl import add_dependent_argument
from plant_sim.scenario import Scenario, check_runs_through_ardupilot, load_scenario
from protocol.types import GeodeticOrigin
from service.config import fields as val
from service.config.arguments import (
    ArgumentParser,
    UsageError,
    add_ready_fd,
    fd_problem,
    integer,
    output_dir,
    output_file,
    ready_signal,
    seconds,
)
from service.config.arguments import run as run_main
from service.config.fields import ConfigError
from service.config.frame import load_frame
from service.core.thrusters import ThrusterFrame
from service.record.timeseries import TimeseriesWriter

log = logging.getLogger("plant_sim.ardupilot")
SIGNAL = "signal"  # --disturbance-start: when SIGUSR1 arrives
# [s] how late after a control period the next state may come and still be waited for: one
# ArduPilot loop (2.5 ms at SCHED_LOOP_RATE 400) and a physics frame (1.25 ms), rounded up.
# Measured over the paper's 400 s: no hold ran out.
STREAM_SLACK = 0.004


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``ardupilot-physics`` subcommand to ``subparsers`` and return its parser."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "ardupilot-physics",
        help="be ArduPilot SITL's physics (JSON backend) for the scenario's vessel",
        description="Answer ArduPilot's JSON SITL backend with the scenario's vessel, its "
        "thruster frame and its disturbance; write the truth to OUT/physics.csv.",
    )
    p.add_argument("--scenario", required=True, type=Path, help="scenario YAML file")
    p.add_argument("--out", type=Path, help="write physics.csv (the truth) here")
    p.add_argument(
        "--extnav-port", type=int, metavar="PORT",
        help="send the scenario's mocap poses to ArduPilot's ExternalNav on this TCP port "
        "(its SERIAL2: 5763 + 10 x instance); the scenario must have sensors: {profile: mocap}",
    )  # fmt: skip
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default %(default)s)")
    p.add_argument(
        "--port", type=int, default=json_port(0),
        help="UDP port to bind (default %(default)s; ArduPilot -I N sends to 9002 + 10 N)",
    )  # fmt: skip
    p.add_argument(
        "--rate", type=float, metavar="HZ",
        help="rows per second of physics time in physics.csv (default: the guidance rate)",
    )  # fmt: skip
    p.add_argument(
        "--disturbance-start", type=_start, default=0.0, metavar="S|signal",
        help="physics time [s] at which the scenario's disturbance begins, or 'signal': when "
        "SIGUSR1 arrives (a supervisor sends it when the service starts its reference; "
        "default 0)",
    )  # fmt: skip
    p.add_argument(
        "--duration", type=float, default=math.inf, metavar="S",
        help="stop after this much physics time [s] (default: until interrupted)",
    )  # fmt: skip
    p.add_argument("--quaternion", action="store_true", help="send the attitude as a quaternion")
    p.add_argument(
        "--stats", type=Path, metavar="FILE",
        help="write the run's figures (frames, speed, the hold, tick-to-thrust delay) as JSON "
        "on exit",
    )  # fmt: skip
    p.add_argument(
        "--tick-fd", type=integer(0, 2**16), metavar="FD",
        help="hold ArduPilot's clock for the guidance ticks reported on this inherited pipe "
        "(8-byte doubles: each tick's state time; plant_sim.ardupilot.gate)",
    )  # fmt: skip
    add_dependent_argument(
        p, "--tick-horizon", "--tick-fd", type=seconds, metavar="S",
        text="how far past the latest tick's state ArduPilot may run [s] (default: a control "
        f"period and {1e3 * STREAM_SLACK:g} ms)",
    )  # fmt: skip
    add_ready_fd(p)
    return p


def _start(text: str) -> float | str:
    """``--disturbance-start``: a time [s] or ``signal``."""
    if text == SIGNAL:
        return SIGNAL
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a time in seconds or {SIGNAL!r}, got {text!r}"
        ) from None
    if math.isnan(value):
        raise argparse.ArgumentTypeError("expected a time in seconds, got nan")
    return value


def scenario_frame(scenario: Scenario) -> ThrusterFrame | None:
    """The thruster frame of the scenario's vessel file (None: the scenario's
    ``guidance.actuators`` are driven through RC passthrough, and the file has none).

    Raises
    ------
    ConfigError
        The vessel file has no ``frame`` section, or an invalid one.
    """
    doc = val.load_yaml(scenario.path)
    vessel_path = val.relative_path(doc["vessel"], "vessel", scenario.path.parent)
    frame = load_frame(vessel_path)
    if frame is None and scenario.guidance.actuators is None:
        raise ConfigError(
            "frame", "missing: ArduPilot's physics needs the thrusters", str(vessel_path)
        )
    return frame


def build_physics(
    scenario: Scenario,
    *,
    disturbance_start: float | str = 0.0,
    writer: TimeseriesWriter | None = None,
    log_period: float | None = None,
) -> OmniBoatPhysics:
    """The scenario's vessel, frame, disturbance and initial state as physics
    (``disturbance_start`` [s]; ``"signal"``: not before `DelayedDisturbance` is told)."""
    start = math.inf if isinstance(disturbance_start, str) else disturbance_start
    acts = scenario.guidance.actuators
    return OmniBoatPhysics(
        scenario.truth,
        scenario_frame(scenario),
        DelayedDisturbance(scenario.disturbance(), start),
        (*scenario.eta0, *scenario.nu0),
        substeps=scenario.substeps,
        row_sink=writer.write_row if writer is not None else None,
        log_period=scenario.guidance.period if log_period is None else log_period,
        actuators=None if acts is None else ActuatorPlant(acts, scenario.actuator_faults),
    )


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="ardupilot-physics: %(message)s")
    scenario = load_scenario(args.scenario)
    check_runs_through_ardupilot(scenario)
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
        raise UsageError(f"--rate {args.rate}: must be a positive number of rows per second")
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: not a UDP port")
    if args.stats is not None:
        output_file(args.stats, "--stats")
    writer = None
    if args.out is not None:
        writer = TimeseriesWriter(output_dir(args.out, "--out") / "physics.csv")
    try:
        physics = build_physics(
            scenario,
            disturbance_start=args.disturbance_start,
            writer=writer,
            log_period=None if args.rate is None else 1.0 / args.rate,
        )
        extnav = _extnav(args, scenario)
        try:
            server = PhysicsServer(
                physics,
                args.host,
                args.port,
                duration=None if math.isinf(args.duration) else args.duration,
                quaternion=args.quaternion,
                gate=_gate(args, scenario),
                extnav=extnav,
            )
        except OSError as exc:
            raise UsageError(f"cannot bind {args.host}:{args.port}: {exc.strerror}") from None
        log.info("listening on %s:%d for ArduPilot's servo packets", *server.address)
        if args.ready_fd is not None:
            ready_signal(args.ready_fd)()
        previous = signal.signal(signal.SIGTERM, lambda *_: server.stop())
        if args.disturbance_start == SIGNAL:
            signal.signal(signal.SIGUSR1, lambda *_: _start_disturbance(physics, extnav))
        try:
            report = server.serve()
        except KeyboardInterrupt:
            report = server.report()
        finally:
            signal.signal(signal.SIGTERM, previous)
        log.info("%s", report.line())
        if physics.thrust_started is not None:
            log.info("first thrust at %.3f s of physics time", physics.thrust_started)
        for reason, count in report.bad_datagrams.items():
            log.info("bad datagrams: %d x %s", count, reason)
        if args.stats is not None:
            args.stats.write_text(json.dumps(report.figures(), indent=2) + "\n", encoding="utf-8")
    finally:
        if writer is not None:
            writer.close()
    return 0


def _extnav(args: argparse.Namespace, scenario: Scenario) -> ExternalNav | None:
    if args.extnav_port is None:
        return None
    if not 0 < args.extnav_port <= 65535:
        raise UsageError(f"--extnav-port {args.extnav_port}: not a TCP port")
    sensors = scenario.sensors
    if sensors is None or sensors.profile != "mocap":
        raise UsageError("--extnav-port: the scenario has no sensors: {profile: mocap}")
    lat, lon = scenario.origin
    suite = sensors.suite()
    start = args.disturbance_start  # the scenario's time 0: a physics time, or the signal
    suite.outage_origin = math.inf if start == SIGNAL else float(start)
    bridge = ExternalNavBridge(suite, GeodeticOrigin(lat, lon))
    return ExternalNav(bridge, args.extnav_port)


def default_tick_horizon(scenario: Scenario) -> float:
    """[s] a control period and `STREAM_SLACK`: the state streams come at the control rate."""
    return scenario.guidance.period + STREAM_SLACK


def _gate(args: argparse.Namespace, scenario: Scenario) -> TickGate | None:
    if args.tick_fd is None:
        if args.tick_horizon is not None:
            raise UsageError("--tick-horizon: needs --tick-fd")
        return None
    horizon = default_tick_horizon(scenario) if args.tick_horizon is None else args.tick_horizon
    problem = fd_problem(args.tick_fd)
    if problem is not None:
        raise UsageError(f"--tick-fd {args.tick_fd}: not an open descriptor ({problem})")
    return TickGate(args.tick_fd, horizon)


def _start_disturbance(physics: OmniBoatPhysics, extnav: ExternalNav | None = None) -> None:
    """SIGUSR1: the scenario's disturbance begins now (the first signal only), and its time
    (the mocap's scheduled outages are in it)."""
    d = physics.disturbance
    if isinstance(d, DelayedDisturbance) and math.isinf(d.start):
        d.start = physics.t
        log.info("disturbance from %.3f s of physics time", d.start)
        if extnav is not None:
            extnav.bridge.suite.outage_origin = physics.t


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m plant_sim.ardupilot``)."""

    def _main(a: Any) -> int:
        parser = ArgumentParser(prog="python -m plant_sim.ardupilot")
        sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
        add_parser(sub)
        return run(parser.parse_args(a))

    return run_main(_main, argv if argv is not None else sys.argv[1:])
