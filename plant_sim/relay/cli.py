"""``python -m plant_sim relay``: the relay's options, built from the settings' field table.

``--listen HOST:PORT --forward HOST:PORT [--loss P] [--delay MS] [--jitter MS] [--duplicate P]
[--reorder P] [--corrupt P] [--outage START:DURATION ...] [--outage-from {first-packet,start}]
[--impair-after S] [--seed N] [--duration S] [--stats FILE]``. Each impairment takes one value
for both directions or two separated by a comma, ``TO_VEHICLE,TO_SERVICE``. It stops after
``--duration`` or on SIGINT/SIGTERM, prints the counts per direction and writes them to
``--stats`` as JSON. Bad options: one line, exit status 2.

The impairment and clock flags come from the `Flag` rows of `Impairments` and `RelayConfig`
(`plant_sim.relay.config`); only the addresses and ``--stats``, which are not settings, are
written here.
"""

from __future__ import annotations

import argparse
import json
import threading
from collections.abc import Callable
from dataclasses import Field
from pathlib import Path
from typing import Any

from plant_sim.relay.config import Flag, Impairments, RelayConfig, flags
from plant_sim.relay.loop import Relay, parse_address, stderr_line
from service.config.arguments import UsageError, add_ready_fd, output_file, ready_signal

__all__ = ["add_arguments", "config_from_args", "main_relay"]

BOTH_WAYS = "; V or TO_VEHICLE,TO_SERVICE"  # appended to a per-direction flag's help


def _pair(parse: Callable[[str], float]) -> Callable[[str], tuple[float, float]]:
    """A ``type=`` for ``V`` or ``V_TO_VEHICLE,V_TO_SERVICE``, each value read by ``parse``."""

    def parse_pair(text: str) -> tuple[float, float]:
        parts = text.split(",")
        if len(parts) not in (1, 2):
            raise argparse.ArgumentTypeError(f"expected V or TO_VEHICLE,TO_SERVICE, got {text!r}")
        values = [parse(p) for p in parts]
        return (values[0], values[-1])

    return parse_pair


def _add(
    p: argparse.ArgumentParser,
    f: Field[Any],
    flag: Flag,
    default: Any,
    parse: Callable[[str], Any] | None = None,
    suffix: str = "",
) -> None:
    """Add field ``f``'s option from its `Flag`; ``parse`` instead of ``flag.parse`` if given."""
    kw: dict[str, Any] = {}
    if flag.many:
        kw.update(nargs="+", action="extend")
    if flag.choices is not None:
        kw.update(choices=flag.choices)
    else:
        kw.update(type=parse or flag.parse)
    p.add_argument(
        flag.name(f), default=default, metavar=flag.metavar, help=flag.help + suffix, **kw
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the relay's options to ``p`` (the ``relay`` subcommand)."""
    p.add_argument("--listen", required=True, metavar="HOST:PORT",
                   help="where the service sends (port 0: a free one)")  # fmt: skip
    p.add_argument("--forward", required=True, metavar="HOST:PORT",
                   help="where the vehicle listens")  # fmt: skip
    add_ready_fd(p)
    imp, config = Impairments(), RelayConfig()  # the defaults
    for f, flag in flags(Impairments):
        default = getattr(imp, f.name) * flag.scale
        _add(p, f, flag, (default, default), _pair(flag.parse), BOTH_WAYS)
    for f, flag in flags(RelayConfig):
        default = list(getattr(config, f.name)) if flag.many else getattr(config, f.name)
        _add(p, f, flag, default)  # a list for "extend", which copies it before adding
    p.add_argument("--stats", type=Path, metavar="FILE", help="on stop, write the counts (JSON)")


def config_from_args(a: argparse.Namespace) -> RelayConfig:
    """The `RelayConfig` of parsed ``relay`` options (delays converted from ms to s)."""

    def side(i: int) -> Impairments:
        return Impairments(
            **{f.name: getattr(a, f.name)[i] / flag.scale for f, flag in flags(Impairments)}
        )

    settings: dict[str, Any] = {}
    for f, flag in flags(RelayConfig):
        value = getattr(a, flag.dest(f))
        settings[f.name] = tuple(value) if flag.many else value
    return RelayConfig(to_vehicle=side(0), to_service=side(1), **settings)


def main_relay(a: argparse.Namespace, stop: threading.Event) -> int:
    """Run the relay of parsed ``relay`` options until ``--duration`` or ``stop``.

    Raises
    ------
    UsageError
        For an address that does not parse or cannot be bound (one line, exit status 2).
    """
    if a.stats is not None:
        output_file(a.stats, "--stats")  # written on stop: fail now, not after the run
    try:
        listen = parse_address(a.listen, allow_port_zero=True)
    except ValueError as exc:
        raise UsageError(f"--listen: {exc}") from None
    try:
        forward = parse_address(a.forward)
    except ValueError as exc:
        raise UsageError(f"--forward: {exc}") from None
    config = config_from_args(a)
    try:
        relay = Relay(listen, forward, config)
    except OSError as exc:
        raise UsageError(f"--listen {a.listen}: cannot bind: {exc}") from None
    host, port = relay.listen_address
    stderr_line(
        f"plant_sim relay: listening on {host}:{port}, forwarding to {forward[0]}:{forward[1]}; "
        f"to vehicle: {config.to_vehicle.describe()}; to service: "
        f"{config.to_service.describe()}; outages {len(config.outages)}; seed {config.seed}"
    )
    if a.ready_fd is not None:
        ready_signal(a.ready_fd)()
    try:
        relay.run(stop)
    finally:
        if a.stats is not None:
            a.stats.write_text(json.dumps(relay.figures(), indent=2) + "\n", encoding="utf-8")
        stderr_line(f"plant_sim relay: stopped; {relay.summary()}")
    return 0
