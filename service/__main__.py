"""``python -m service``: serve guidance to a vehicle over MAVLink.

Sends GUIDANCE_FORCE_SETPOINT at the config's rate (or, with --lockstep, once per new
ODOMETRY), GUIDANCE_STATUS and HEARTBEAT; arms the vehicle unless --no-arm; stops on SIGINT or
SIGTERM after one failsafe setpoint. Bad options, config, signing key file or connection string:
one line on stderr and exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from protocol.mavlink import LinkError
from service import app, reporting, runtime
from service.config.arguments import (
    ArgumentContainer,
    ArgumentParser,
    UsageError,
    add_events_fd,
    add_ready_fd,
    add_signing_key,
    add_telemetry_options,
    exit_process,
    integer,
    number,
    output_file,
    read_signing_key,
    ready_signal,
    run,
)
from service.config.guidance import load_guidance
from service.link import (
    DEFAULT_COMPONENT_ID,
    DEFAULT_TARGET_COMPONENT,
    DEFAULT_TARGET_SYSTEM,
    LinkSettings,
)
from service.node import DEFAULT_STATE_TIMEOUT_TICKS
from service.options import DEFAULT_POSITION_TIMEOUT
from service.telemetry.session import SessionSettings, add_session_arguments, build_config
from service.vehicles import PROFILES

ARDUPILOT_GCS_SYSTEM = 255  # [-] ArduPilot's default SYSID_MYGCS
MAX_STATE_TIMEOUT_TICKS = 10**6  # [ticks] a sanity bound for --state-timeout-ticks


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m service", description=__doc__)
    p.add_argument("--config", required=True, type=Path, help="scenario or guidance YAML file")
    _add_link_arguments(p.add_argument_group("link"))
    _add_loop_arguments(p.add_argument_group("loop"))
    t = p.add_argument_group("telemetry")
    add_telemetry_options(t, "telemetry")
    add_session_arguments(p)
    p.add_argument(
        "--stats",
        type=Path,
        metavar="FILE",
        help="on stop, write the loop's timing figures and counters here (JSON)",
    )
    add_ready_fd(p)
    add_events_fd(p)
    return p


def _add_link_arguments(g: ArgumentContainer) -> None:
    """The vehicle, how to reach it, and who we are on the link."""
    g.add_argument(
        "--vehicle",
        choices=sorted(PROFILES),
        default="sitl",
        help="vehicle profile: sitl (our SITL vehicle: ODOMETRY, GUIDANCE_FORCE_SETPOINT) or "
        "ardupilot (Rover omni boat: LOCAL_POSITION_NED + ATTITUDE, RC overrides in MANUAL); "
        "default %(default)s",
    )
    g.add_argument(
        "--mavlink",
        required=True,
        metavar="CONN",
        help="pymavlink connection: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT or a serial device",
    )
    ids = (  # flag, lowest, default, help
        ("--target-system", 1, DEFAULT_TARGET_SYSTEM, "vehicle system id (default %(default)s)"),
        ("--target-component", 0, DEFAULT_TARGET_COMPONENT,
         "vehicle component id (default %(default)s, the autopilot)"),
        ("--system-id", 1, None, "our system id (default: the target system's)"),
        ("--component-id", 0, DEFAULT_COMPONENT_ID,
         "our component id (default %(default)s, MAV_COMP_ID_ONBOARD_COMPUTER)"),
    )  # fmt: skip
    for flag, low, default, text in ids:
        g.add_argument(flag, type=integer(low, 255), default=default, metavar="N", help=text)
    add_signing_key(g, "sign everything, accept only signed frames")


def _add_loop_arguments(g: ArgumentContainer) -> None:
    """Arming, the tick's clock, and when the vehicle counts as silent."""
    g.add_argument("--no-arm", action="store_true", help="do not arm the vehicle")
    g.add_argument(
        "--lockstep",
        action="store_true",
        help="tick once per new ODOMETRY on the vehicle's clock (SITL), not on a timer",
    )
    g.add_argument(
        "--state-timeout-ticks",
        type=integer(1, MAX_STATE_TIMEOUT_TICKS),
        default=DEFAULT_STATE_TIMEOUT_TICKS,
        metavar="N",
        help="ticks without a new state before failsafe (default %(default)s)",
    )
    g.add_argument(
        "--status-rate",
        type=number(),
        default=runtime.DEFAULT_STATUS_RATE,
        metavar="HZ",
        help="GUIDANCE_STATUS rate [Hz], 0 for none (default %(default)s)",
    )
    g.add_argument(
        "--heartbeat-timeout",
        type=number(strict=True),
        default=runtime.DEFAULT_HEARTBEAT_TIMEOUT,
        metavar="S",
        help="vehicle lost after this long without its HEARTBEAT [s] (default %(default)s)",
    )
    g.add_argument(
        "--position-timeout",
        type=number(strict=True),
        default=DEFAULT_POSITION_TIMEOUT,
        metavar="S",
        help="failsafe once the autopilot says its position source is unhealthy this long [s, "
        "its clock] (ArduPilot's SYS_STATUS; default %(default)s)",
    )


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    config = load_guidance(args.config)
    if args.stats is not None:
        output_file(args.stats, "--stats")  # written on stop: fail now, not after the run
    warning = config.rate_warning()
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    key = read_signing_key(args.signing_key)
    link = LinkSettings(
        connection=args.mavlink,
        target_system=args.target_system,
        target_component=args.target_component,
        # ArduPilot takes RC overrides only from its SYSID_MYGCS (255 by default).
        system_id=args.system_id
        if args.system_id is not None or args.vehicle != "ardupilot"
        else ARDUPILOT_GCS_SYSTEM,
        component_id=args.component_id,
        signing_key=key,
    )
    options = runtime.ServiceOptions(
        arm=not args.no_arm,
        lockstep=args.lockstep,
        state_timeout_ticks=args.state_timeout_ticks,
        status_rate=args.status_rate,
        heartbeat_timeout=args.heartbeat_timeout,
        position_timeout=args.position_timeout,
    )
    telemetry = None
    if not args.no_telemetry:
        telemetry = SessionSettings.from_args(args)
        build_config(telemetry)  # a bad --zenoh-config fails here, in one line
    try:
        with reporting.events_to(args.events_fd):
            return app.main(
                config,
                link,
                options,
                stats_path=args.stats,
                telemetry=telemetry,
                telemetry_decimation=args.telemetry_decimation,
                config_path=args.config,
                vehicle=args.vehicle,
                ready=None if args.ready_fd is None else ready_signal(args.ready_fd),
            )
    except LinkError as exc:
        raise UsageError(f"--mavlink: {exc}") from None
    except ValueError as exc:  # a profile that cannot work with this config (no frame)
        raise UsageError(f"--vehicle {args.vehicle}: {exc}") from None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: one line and exit status 2 for bad input."""
    reporting.configure()
    return run(_main, argv)


def cli() -> None:
    """The installed script: `main`, then `exit_process`."""
    exit_process(main())


if __name__ == "__main__":
    cli()
