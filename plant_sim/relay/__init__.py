"""A fault-injecting UDP relay in user space (see `plant_sim.relay.loop`)."""

from plant_sim.relay.loop import (
    DIRECTIONS,
    OUTAGE_FROM,
    REORDER_HOLD,
    DirectionCounts,
    Impairments,
    Outage,
    Relay,
    RelayConfig,
    add_arguments,
    config_from_args,
    main_relay,
    parse_address,
)

__all__ = [
    "DIRECTIONS",
    "OUTAGE_FROM",
    "REORDER_HOLD",
    "DirectionCounts",
    "Impairments",
    "Outage",
    "Relay",
    "RelayConfig",
    "add_arguments",
    "config_from_args",
    "main_relay",
    "parse_address",
]
