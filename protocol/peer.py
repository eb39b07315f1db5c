"""The peer rule: a MAVLink link follows one authenticated peer and ignores everyone else.

Why
---
pymavlink's ``udpin`` link sends every outgoing frame to every address that ever sent it a
datagram, and never forgets one: one datagram of garbage from a stranger is enough to receive
every setpoint from then on, and a thousand forged source addresses turn the service into an
amplifier. Signing does not help (it authenticates, it does not hide). This module decides, for
each datagram or connection, whether it comes from *the* peer; the link code in
`protocol.mavlink` applies the decisions: it drops a stranger's datagram before it reaches the
parser and sends only to the peer.

The rule (`PeerBinding`, sans-IO: no sockets, no clocks; ``now`` is passed in, in seconds)
----------------------------------------------------------------------------------------
* A listening link (``udpin``, ``tcpin``) starts with no peer and sends nothing.
* The peer is the address from which the first *proof* arrived: a HEARTBEAT whose system and
  component match the `PeerRule` (on a signed link only frames that passed the signature checks
  reach this point, so the proof is signed with the key).
* A datagram from any other address is dropped unparsed (reason ``stranger``) while the peer is
  current. It never changes where the link sends.
* The peer is current while its proofs keep coming: it goes *silent* once no proof has come
  from it for longer than `PeerRule.timeout`. Only then may another address prove itself, the
  same way, and take its place. Until an address proves itself, what it sends is parsed only to
  look for the proof; the rest is dropped (reason ``unproven``).
* A link with a fixed destination (``udpout``) has its peer fixed: datagrams from elsewhere are
  dropped as ``stranger``, and the peer never changes.

Behind a router (MAVProxy, mavlink-router) every frame comes from the router's address: the
router is the peer, and the link's users still filter messages by system and component.

Each drop is counted by reason (`PeerBinding.dropped`); the first of each reason, and every
change of peer, is queued as a `PeerEvent` for the link's owner to log (`PeerBinding.events`).
"""

from __future__ import annotations

import enum
import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

__all__ = [
    "DEFAULT_PEER_TIMEOUT",
    "Address",
    "Admission",
    "DropReason",
    "PeerBinding",
    "PeerEvent",
    "PeerRule",
    "format_address",
]

DEFAULT_PEER_TIMEOUT = 3.0  # [s] a peer without a proof for this long is silent (3 heartbeats)
HEARTBEAT_MSG_ID = 0  # [-] MAVLink HEARTBEAT message id
EVENT_QUEUE = 64  # [-] events kept until taken; older ones are dropped (they are also counted)

Address = tuple[str, int]
"""An IPv4 ``(host, port)``."""


def format_address(address: Address | None) -> str:
    """``host:port``, or ``none``."""
    return "none" if address is None else f"{address[0]}:{address[1]}"


class Admission(enum.Enum):
    """What to do with a datagram, decided from its source address alone."""

    PEER = "peer"
    """From the peer: parse and deliver."""
    PROBE = "probe"
    """From an address that may become the peer: parse, deliver only a proof (and what follows
    it in the same datagram), drop the rest."""
    DROP = "drop"
    """From a stranger while the peer is current: drop unparsed."""


class DropReason(enum.Enum):
    """Why a datagram or message was dropped by the peer rule."""

    STRANGER = "stranger"
    """A datagram from another address than the peer's, dropped before the parser."""
    UNPROVEN = "unproven"
    """A message from an address that has not proven itself (no valid HEARTBEAT yet)."""
    NO_PEER = "no peer"
    """An outgoing frame with nobody to send to yet (a listening link before the first proof)."""


@dataclass(frozen=True, slots=True)
class PeerRule:
    """Who may become the peer.

    Attributes
    ----------
    system : int or None
        System id the proving HEARTBEAT must carry; None: any.
    component : int or None
        Component id the proving HEARTBEAT must carry; None: any.
    timeout : float
        Time without a proof after which the peer counts as silent and may be replaced [s].
    """

    system: int | None = None
    component: int | None = None
    timeout: float = DEFAULT_PEER_TIMEOUT

    def __post_init__(self) -> None:
        for name, value in (("system", self.system), ("component", self.component)):
            if value is not None and not (isinstance(value, int) and 0 <= value <= 255):
                raise ValueError(f"PeerRule.{name} must be None or an integer in [0, 255]")
        if not (math.isfinite(self.timeout) and self.timeout > 0.0):
            raise ValueError(f"PeerRule.timeout must be finite and > 0 s, got {self.timeout!r}")

    def proves(self, msg: Any) -> bool:
        """Whether a parsed message is a proof: a HEARTBEAT with the expected ids."""
        if msg.get_msgId() != HEARTBEAT_MSG_ID or msg.get_type() != "HEARTBEAT":
            return False
        if self.system is not None and msg.get_srcSystem() != self.system:
            return False
        return self.component is None or msg.get_srcComponent() == self.component

    def describe(self) -> str:
        """Whose HEARTBEAT proves a peer, in words."""
        system = "any system" if self.system is None else f"system {self.system}"
        component = "any component" if self.component is None else f"component {self.component}"
        return f"a HEARTBEAT from {system}, {component}"


@dataclass(frozen=True, slots=True)
class PeerEvent:
    """Something the link's owner should log.

    Attributes
    ----------
    kind : str
        ``"peer"`` (the peer changed; ``previous`` and ``address`` say from and to) or
        ``"drop"`` (the first drop of ``reason``; further ones are only counted).
    address : Address or None
        The new peer, or the source of the dropped datagram.
    previous : Address or None
        The peer before a change.
    reason : DropReason or None
        For a drop.
    """

    kind: str
    address: Address | None
    previous: Address | None = None
    reason: DropReason | None = None

    def describe(self, rule: PeerRule) -> str:
        """One line for a log."""
        if self.kind == "peer":
            if self.previous is None:
                return f"MAVLink peer is {format_address(self.address)} ({rule.describe()})"
            return (
                f"MAVLink peer changed from {format_address(self.previous)} to "
                f"{format_address(self.address)} (the old one was silent for more than "
                f"{rule.timeout:g} s)"
            )
        assert self.reason is not None
        what = {
            DropReason.STRANGER: "datagrams from an address that is not the peer are dropped",
            DropReason.UNPROVEN: f"messages before {rule.describe()} are dropped",
        }[self.reason]
        return f"MAVLink {what} (first from {format_address(self.address)}; further ones counted)"


class PeerBinding:
    """The peer rule's state for one link (see the module docstring).

    Parameters
    ----------
    rule : PeerRule
        Who may become the peer.
    fixed : Address or None
        A destination fixed by configuration (``udpout``): the peer, for good.

    Attributes
    ----------
    peer : Address or None
        Where the link sends; None until a proof (listening links).
    changes : int
        Times the peer was set or replaced (the first proof counts).
    dropped : collections.Counter
        Drops per `DropReason`.
    events : collections.deque of PeerEvent
        Changes and first drops not yet taken (`take_events`).
    """

    def __init__(self, rule: PeerRule, fixed: Address | None = None) -> None:
        self.rule = rule
        self.fixed = fixed is not None
        self.peer: Address | None = fixed
        self.changes = 0
        self.dropped: Counter[DropReason] = Counter()
        self.events: deque[PeerEvent] = deque(maxlen=EVENT_QUEUE)
        self._last_proof = -math.inf  # [s] when the peer last proved itself

    # Decisions ------------------------------------------------------------------------------

    def silent(self, now: float) -> bool:
        """Whether the peer may be replaced: none yet, or no proof for longer than the timeout."""
        if self.fixed:
            return False
        return self.peer is None or now - self._last_proof > self.rule.timeout

    def admit(self, source: Address, now: float) -> Admission:
        """Decide on a datagram from ``source`` before parsing it (counts a drop)."""
        if source == self.peer:
            return Admission.PEER
        if self.silent(now):
            return Admission.PROBE
        self.drop(DropReason.STRANGER, source)
        return Admission.DROP

    def on_message(self, msg: Any, source: Address, admission: Admission, now: float) -> bool:
        """A message parsed from a datagram of ``source`` admitted as ``admission``: whether to
        deliver it. A proof from a silent peer's successor makes ``source`` the peer."""
        proof = self.rule.proves(msg)
        if admission is Admission.PEER:
            if proof:
                self._last_proof = now
            return True
        if not proof:
            self.drop(DropReason.UNPROVEN, source)
            return False
        previous, self.peer = self.peer, source
        self._last_proof = now
        self.changes += 1
        self.events.append(PeerEvent("peer", source, previous=previous))
        return True

    def destination(self) -> Address | None:
        """Where to send, or None (counted) if no peer has proven itself yet."""
        if self.peer is None:
            self.drop(DropReason.NO_PEER, None)
        return self.peer

    def reset(self) -> None:
        """Forget the peer (a listening TCP link whose connection was replaced)."""
        if not self.fixed:
            self.peer = None
            self._last_proof = -math.inf

    # Reports --------------------------------------------------------------------------------

    def drop(self, reason: DropReason, source: Address | None) -> None:
        """Count one drop; queue an event for the first of its reason (not for ``NO_PEER``:
        a listening link waiting for its peer is normal, and only counted)."""
        if self.dropped[reason] == 0 and reason is not DropReason.NO_PEER:
            self.events.append(PeerEvent("drop", source, reason=reason))
        self.dropped[reason] += 1

    def take_events(self) -> list[PeerEvent]:
        """The events queued since the last call, oldest first."""
        events = list(self.events)
        self.events.clear()
        return events

    def figures(self) -> dict[str, Any]:
        """Peer, changes and drops per reason, for status and ``--stats``."""
        return {
            "peer": None if self.peer is None else format_address(self.peer),
            "changes": self.changes,
            "dropped": {reason.value: self.dropped[reason] for reason in DropReason},
        }
