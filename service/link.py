"""Where and as whom the guidance service talks MAVLink: the connection string, the MAVLink
ids on both ends and the signing key, and how the link is opened from them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from protocol.mavlink import GUIDANCE_COMPONENT, dialect, open_link
from protocol.peer import DEFAULT_PEER_TIMEOUT, PeerRule
from protocol.signing import enable_signing

__all__ = [
    "DEFAULT_COMPONENT_ID",
    "DEFAULT_TARGET_COMPONENT",
    "DEFAULT_TARGET_SYSTEM",
    "LinkSettings",
]

DEFAULT_TARGET_SYSTEM = 1  # [-] the vehicle's MAVLink system id
DEFAULT_TARGET_COMPONENT = dialect.MAV_COMP_ID_AUTOPILOT1  # [-] the vehicle's autopilot
DEFAULT_COMPONENT_ID = GUIDANCE_COMPONENT  # [-] our component id (191)


@dataclass(frozen=True, slots=True)
class LinkSettings:
    """Where and as whom the service talks MAVLink.

    Attributes
    ----------
    connection : str
        A pymavlink connection string (see `protocol.mavlink.open_link`).
    target_system, target_component : int
        The vehicle's system and component ids.
    system_id : int or None
        Our system id; None: the target's (a companion computer shares its vehicle's id).
    component_id : int
        Our component id.
    baud : int
        Serial baud rate [bit/s]; ignored for network links.
    signing_key : bytes or None
        MAVLink 2 signing key (32 bytes, see `protocol.signing.load_key`): sign everything
        sent and accept only frames signed with it. None: no signing.
    """

    connection: str
    target_system: int = DEFAULT_TARGET_SYSTEM
    target_component: int = DEFAULT_TARGET_COMPONENT
    system_id: int | None = None
    component_id: int = DEFAULT_COMPONENT_ID
    baud: int = 115200
    signing_key: bytes | None = field(default=None, repr=False)

    @property
    def own_system(self) -> int:
        """Our system id."""
        return self.target_system if self.system_id is None else self.system_id

    def open(self, peer_timeout: float = DEFAULT_PEER_TIMEOUT) -> Any:
        """Open the link (raises `protocol.mavlink.LinkError` naming the connection).

        A listening link follows the address that proves itself the target vehicle with its
        HEARTBEAT, and another only after ``peer_timeout`` [s] of silence (`protocol.peer`).
        """
        link = open_link(
            self.connection,
            source_system=self.own_system,
            source_component=self.component_id,
            baud=self.baud,
            peer=PeerRule(self.target_system, self.target_component, peer_timeout),
        )
        if self.signing_key is not None:
            enable_signing(link, self.signing_key)
        return link
