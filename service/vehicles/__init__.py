"""Vehicle profiles: how each kind of vehicle's messages become the session's events, and the
session's outputs become its messages.

:mod:`~service.vehicles.codec`
    What every MAVLink vehicle shares (HEARTBEAT, COMMAND_ACK, TIMESYNC, STATUSTEXT, signing and
    corrupt-frame rejections) and the `VehicleCodec` a profile extends.
:mod:`~service.vehicles.sitl`
    Our own SITL vehicle (``plant_sim serve``): ODOMETRY in, GUIDANCE_FORCE_SETPOINT out.
:mod:`~service.vehicles.ardupilot`
    ArduPilot Rover on an omni boat: LOCAL_POSITION_NED and ATTITUDE in, RC_CHANNELS_OVERRIDE
    out, in MANUAL.

A profile is a codec plus the `~service.session.VehicleTraits` it declares; `profile` picks one
by name.
"""

from __future__ import annotations

from service.vehicles.ardupilot import ArduPilotRoverCodec
from service.vehicles.codec import VehicleCodec
from service.vehicles.sitl import SitlVehicleCodec

PROFILES: dict[str, type[VehicleCodec]] = {
    "sitl": SitlVehicleCodec,
    "ardupilot": ArduPilotRoverCodec,
}


def profile(name: str) -> type[VehicleCodec]:
    """The codec class of vehicle profile ``name`` (a key of `PROFILES`).

    Raises
    ------
    ValueError
        Naming the profile and the known ones.
    """
    try:
        return PROFILES[name]
    except KeyError:
        known = ", ".join(sorted(PROFILES))
        raise ValueError(f"vehicle profile {name!r}: unknown (known: {known})") from None
