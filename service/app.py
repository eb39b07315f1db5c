"""The guidance service as a program: the link, the loop, zenoh telemetry, signals and the
figures written on stop, put together (the composition root; ``python -m service`` parses its
flags into this)."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from protocol.constants import MS_PER_S
from protocol.signing import signature_counts
from service.config.arguments import stop_on_signals
from service.config.guidance import GuidanceConfig
from service.link import LinkSettings
from service.reporting import milestone
from service.runtime import GuidanceService
from service.session import ServiceOptions
from service.telemetry.session import SessionSettings

log = logging.getLogger("guidance")


def _finite_or_none(value: Any) -> Any:
    """``value``, or None for a NaN or infinite float (JSON has no NaN)."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def main(
    config: GuidanceConfig,
    link: LinkSettings,
    options: ServiceOptions | None = None,
    *,
    stop: threading.Event | None = None,
    duration: float | None = None,
    stats_path: Path | None = None,
    telemetry: SessionSettings | None = None,
    telemetry_decimation: int = 1,
    config_path: Path | None = None,
    vehicle: str = "sitl",
    ready: Callable[[], None] | None = None,
) -> int:
    """Serve ``config`` on ``link`` until SIGINT/SIGTERM, ``stop`` or ``duration`` [s].

    ``ready`` is called once the link is open (a supervisor's readiness channel). With
    ``stats_path``, the loop's timing figures and counters are written there as JSON when the
    service stops. With ``telemetry``, ticks and status are published on zenoh under
    ``vessel/<target system>/guidance/`` from a background thread (see
    :mod:`service.telemetry.publisher`); zenoh problems are reported once and never stop control.

    Returns
    -------
    int
        0 (a clean stop, after one failsafe setpoint).

    Raises
    ------
    protocol.mavlink.LinkError
        If the link cannot be opened.
    """
    options = options if options is not None else ServiceOptions()
    stop = stop if stop is not None else threading.Event()
    service = GuidanceService(config, link, options, vehicle=vehicle)
    mode = "lockstep" if options.lockstep else f"{config.rate:g} Hz"
    log.info(
        "%s on %s as %d/%d; waiting for vehicle %d/%d (%s)",
        mode, link.connection, link.own_system, link.component_id,
        link.target_system, link.target_component, service.codec.traits.name,
    )  # fmt: skip
    if ready is not None:
        ready()
    with contextlib.ExitStack() as stack:
        stack.enter_context(service)
        stack.enter_context(stop_on_signals(stop))
        if telemetry is not None:
            _publish(stack, service, telemetry, telemetry_decimation, config_path)
        service.run(stop, duration)
    log.info(
        "stopped (failsafe setpoint sent); %s; overruns %d; rejected %d",
        service.timing.summary(), service.counters.overruns, service.counters.rejected,
        extra=milestone("stopped"),
    )  # fmt: skip
    if stats_path is not None:
        stats_path.write_text(json.dumps(_figures(service), indent=2) + "\n", encoding="utf-8")
    return 0


def _publish(
    stack: contextlib.ExitStack,
    service: GuidanceService,
    telemetry: SessionSettings,
    decimation: int,
    config_path: Path | None,
) -> None:
    """Publish ``service``'s ticks and status on zenoh for as long as ``stack`` is open."""
    from service.telemetry.publisher import TelemetryPublisher

    link = service.settings
    publisher = TelemetryPublisher(
        link.target_system,
        settings=telemetry,
        config=_reported_config(service.config, link, service.options, config_path),
        decimation=decimation,
        on_problem=log.warning,
        actuators=service.requests.submit if service.config.actuators is not None else None,
    )
    stack.enter_context(publisher)
    service.on_tick.append(publisher.tick_hook)
    service.on_status.append(publisher.status_hook)
    log.info("telemetry on zenoh (%s)", telemetry.describe())


def _figures(service: GuidanceService) -> dict[str, Any]:
    """The ``--stats`` file: the loop's timing figures and counters as it stops."""
    counters = service.counters
    return {
        **service.timing.figures(),
        "overruns": counters.overruns,
        "rejected": counters.rejected,
        "rejected_signature": counters.rejected_signature,
        "signing": signature_counts(service.link),
        "peer": None if service.peer is None else service.peer.figures(),
        "timesync": service.clock.figures().as_json(),
        "phase_error_ms": _finite_or_none(service.phase_lock.error * MS_PER_S),
        "failsafe_events": counters.failsafe_events,
        "setpoints": service.node.seq,
        "resends": counters.resends,
        "errors": dict(service.errors),
    }


def _reported_config(
    config: GuidanceConfig, link: LinkSettings, options: ServiceOptions, path: Path | None
) -> dict[str, Any]:
    """What the ``config`` queryable answers: the guidance settings as running."""
    return {
        "config_file": None if path is None else str(path),
        "guidance": config.raw,
        "nominal_model": config.nominal.name,
        "rate_hz": config.rate,
        "rate_limits_hz": {
            "zoh": config.rate_limits.zoh,
            "one_sample_delay": config.rate_limits.one_sample_delay,
        },
        "mavlink": {
            "connection": link.connection,
            "target_system": link.target_system,
            "target_component": link.target_component,
            "system_id": link.own_system,
            "component_id": link.component_id,
            "signed": link.signing_key is not None,
        },
        "options": {
            "arm": options.arm,
            "lockstep": options.lockstep,
            "state_timeout_ticks": options.state_timeout_ticks,
            "status_rate_hz": options.status_rate,
        },
    }
