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
from protocol.signing import SigningKeyError, load_key
from service import app, reporting, runtime
from service.config.arguments import (
    ArgumentParser,
    UsageError,
    add_events_fd,
    add_ready_fd,
    integer,
    number,
    output_file,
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
from service.telemetry.session import SessionSettings, add_session_arguments, build_config
from service.vehicles import PROFILES

ARDUPILOT_GCS_SYSTEM = 255  # [-] ArduPilot's default SYSID_MYGCS
MAX_STATE_TIMEOUT_TICKS = 10**6  # [ticks] a sanity bound for --state-timeout-ticks


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m service", description=__doc__)
    p.add_argument("--config", required=True, type=Path, help="scenario or guidance YAML file")
    p.add_argument(
        "--vehicle",
        choices=sorted(PROFILES),
        default="sitl",
        help="vehicle profile: sitl (our SITL vehicle: ODOMETRY, GUIDANCE_FORCE_SETPOINT) or "
        "ardupilot (Rover omni boat: LOCAL_POSITION_NED + ATTITUDE, RC overrides in MANUAL); "
        "default %(default)s",
    )
    p.add_argument(
        "--mavlink",
        required=True,
        metavar="CONN",
        help="pymavlink connection: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT or a serial device",
    )
    p.add_argument(
        "--target-system",
        type=integer(1, 255),
        default=DEFAULT_TARGET_SYSTEM,
        metavar="N",
        help="vehicle system id (default %(default)s)",
    )
    p.add_argument(
        "--target-component",
        type=integer(0, 255),
        default=DEFAULT_TARGET_COMPONENT,
        metavar="N",
        help="vehicle component id (default %(default)s, the autopilot)",
    )
    p.add_argument(
        "--system-id",
        type=integer(1, 255),
        default=None,
        metavar="N",
        help="our system id (default: the target system's)",
    )
    p.add_argument(
        "--component-id",
        type=integer(0, 255),
        default=DEFAULT_COMPONENT_ID,
        metavar="N",
        help="our component id (default %(default)s, MAV_COMP_ID_ONBOARD_COMPUTER)",
    )
    p.add_argument(
        "--signing-key",
        type=Path,
        metavar="FILE",
        help="MAVLink 2 signing key file (64 hex digits, mode 0600; make one with "
        "python -m protocol.signing keygen FILE): sign everything, accept only signed frames",
    )
    p.add_argument("--no-arm", action="store_true", help="do not arm the vehicle")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="tick once per new ODOMETRY on the vehicle's clock (SITL), not on a timer",
    )
    p.add_argument(
        "--state-timeout-ticks",
        type=integer(1, MAX_STATE_TIMEOUT_TICKS),
        default=DEFAULT_STATE_TIMEOUT_TICKS,
        metavar="N",
        help="ticks without a new state before failsafe (default %(default)s)",
    )
    p.add_argument(
        "--status-rate",
        type=number(),
        default=runtime.DEFAULT_STATUS_RATE,
        metavar="HZ",
        help="GUIDANCE_STATUS rate [Hz], 0 for none (default %(default)s)",
    )
    p.add_argument(
        "--heartbeat-timeout",
        type=number(strict=True),
        default=runtime.DEFAULT_HEARTBEAT_TIMEOUT,
        metavar="S",
        help="vehicle lost after this long without its HEARTBEAT [s] (default %(default)s)",
    )
    t = p.add_argument_group("telemetry")
    t.add_argument("--no-telemetry", action="store_true", help="do not publish on zenoh")
    t.add_argument(
        "--telemetry-decimation",
        type=integer(1, 10**6),
        default=1,
        metavar="N",
        help="publish every N-th tick's telemetry sample (default 1: every tick)",
    )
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


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    config = load_guidance(args.config)
    if args.stats is not None:
        output_file(args.stats, "--stats")  # written on stop: fail now, not after the run
    warning = config.rate_warning()
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    try:
        signing_key = None if args.signing_key is None else load_key(args.signing_key)
    except SigningKeyError as exc:
        raise UsageError(f"--signing-key: {exc}") from None
    link = LinkSettings(
        connection=args.mavlink,
        target_system=args.target_system,
        target_component=args.target_component,
        # ArduPilot takes RC overrides only from its SYSID_MYGCS (255 by default).
        system_id=args.system_id
        if args.system_id is not None or args.vehicle != "ardupilot"
        else ARDUPILOT_GCS_SYSTEM,
        component_id=args.component_id,
        signing_key=signing_key,
    )
    options = runtime.ServiceOptions(
        arm=not args.no_arm,
        lockstep=args.lockstep,
        state_timeout_ticks=args.state_timeout_ticks,
        status_rate=args.status_rate,
        heartbeat_timeout=args.heartbeat_timeout,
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


if __name__ == "__main__":
    sys.exit(main())
