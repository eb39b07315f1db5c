"""A fault-injecting UDP relay in user space, for links where the kernel has no ``netem``.

The relay sits between the guidance service and the vehicle::

    service (udpout) --> LISTEN [relay] FORWARD --> vehicle (udpin)
    service          <-- LISTEN [relay]         <-- vehicle

One module per concern:

`plant_sim.relay.config`
    The settings (`Impairments`, `Outage`, `RelayConfig`) and the field table their flags come
    from.
`plant_sim.relay.impair`
    The decisions, sans-IO: given a datagram and the time, what to send and when (`Impairer`).
`plant_sim.relay.loop`
    The socket loop around them (`Relay`).
`plant_sim.relay.cli`
    ``python -m plant_sim relay`` (`add_arguments`, `config_from_args`, `main_relay`).

Impairments
-----------
Each direction (``to_vehicle``: service to vehicle, ``to_service``: vehicle to service) has its
own `Impairments` and its own random stream (a `numpy.random.Generator` spawned from the seed),
and every received datagram takes the same number of draws whatever happens to it, so a
direction's decisions depend only on the seed and the datagram's index in that direction. In the
order they are applied:

``outage``
    Every datagram received (either direction) while an outage window is open is dropped.
    Windows are ``(start, duration)`` [s] on the relay clock, which starts with the relay or,
    by default, with the first datagram. Datagrams already scheduled when a window opens are
    still sent. Before ``impair_after`` on the same clock, datagrams that no outage drops pass
    unimpaired (a clean start, e.g. for arming, then a lossy link).
``loss``
    Probability that a datagram is dropped.
``corrupt``
    Probability that one random bit of the datagram is flipped.
``delay``, ``jitter``
    The datagram is sent ``delay + U(-jitter, +jitter)`` seconds after it arrived (never
    earlier than on arrival); a jitter larger than the interval between datagrams reorders them
    (not counted as ``reordered``).
``duplicate``
    Probability that a second copy is sent right after the first.
``reorder``
    Probability that a datagram is held back and sent right after the next datagram of its
    direction (an adjacent swap, counted in ``reordered``); if none follows within
    `REORDER_HOLD`, it goes out alone.
"""

from plant_sim.relay.cli import add_arguments, config_from_args, main_relay
from plant_sim.relay.config import DIRECTIONS, OUTAGE_FROM, Impairments, Outage, RelayConfig
from plant_sim.relay.impair import REORDER_HOLD, DirectionCounts, Impairer
from plant_sim.relay.loop import Relay, parse_address

__all__ = [
    "DIRECTIONS",
    "OUTAGE_FROM",
    "REORDER_HOLD",
    "DirectionCounts",
    "Impairer",
    "Impairments",
    "Outage",
    "Relay",
    "RelayConfig",
    "add_arguments",
    "config_from_args",
    "main_relay",
    "parse_address",
]
