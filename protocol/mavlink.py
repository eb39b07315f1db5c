"""The project's MAVLink 2 dialect and connections that speak it.

This is the one place that imports the generated ``marine_guidance`` dialect
(``common.xml`` plus GUIDANCE_FORCE_SETPOINT and GUIDANCE_STATUS); everything
else imports it from here as `dialect`.

Why not ``mavutil.mavlink_connection(..., dialect="marine_guidance")``
-----------------------------------------------------------------------
pymavlink's ``dialect=`` argument calls ``mavutil.set_dialect``, which imports
``pymavlink.dialects.v10.<name>`` (or ``v20`` if the environment variable
``MAVLINK20`` is set) and rebinds the process-wide ``mavutil.mavlink`` module;
a dialect outside pymavlink's package cannot be named, and the choice would
leak into every other connection of the process. `open_link` instead opens
the connection with pymavlink's default dialect and then replaces the
connection's parser/packer ``link.mav`` by one of `dialect`. `open_link`
changes neither ``os.environ`` nor ``mavutil.mavlink`` (importing ``mavutil``
itself sets ``os.environ["MAVLINK_DIALECT"] = "all"`` when it is unset, and
pymavlink records the last input link in ``mavutil.mavfile_global``).

MAVLink 2
---------
The generated module is wire protocol 2.0: every message, even one with an id
below 256 such as HEARTBEAT, is framed as MAVLink 2 (magic 0xFD) unless a
caller passes ``force_mavlink1=True`` to ``send``. Incoming MAVLink 1 frames are
still parsed. `open_link` sets ``link.WIRE_PROTOCOL_VERSION = "2.0"`` so that
``link.mavlink20()`` is true and pymavlink's ``auto_mavlink_version`` (which on
the first 0xFD byte would set ``os.environ["MAVLINK20"]``, call ``set_dialect``
and replace ``link.mav`` by a stock dialect) never fires.

Errors
------
pymavlink swallows socket errors: ``udpout`` resolves its host lazily and
ignores every failed ``sendto``, and ``udpin`` can send only to peers it has
heard from. `open_link` therefore checks the connection string and resolves
the host up front and raises `LinkError` naming the connection string; errors
while sending on an open UDP link stay silent (MAVLink over UDP is lossy by
design: receivers must time out).

The peer rule
-------------
Every network link from `open_link` follows one peer (`protocol.peer`): a ``udpin`` link sends
only to the address that proved itself with a HEARTBEAT matching its `PeerRule` (nothing before
that), drops every other address's datagrams before they reach the parser, and changes peer only
after the old one has been silent for the rule's timeout; a ``udpout`` link accepts datagrams
only from its destination; a ``tcpin`` link holds back what a new connection sends, and sends
nothing to it, until the connection has proven itself, and closes one that does not prove
itself within the timeout. A dropped datagram comes out of ``recv_msg`` as a `DroppedDatagram`
(so a receive loop counts it as work done and yields at its deadlines), already counted in
``link.peer_binding``.

Signing
-------
Use `protocol.signing.enable_signing` on a link from `open_link`, not
``link.setup_signing``: pymavlink's own check lets one forged frame with a
far-future timestamp lock the real sender out (see `protocol.signing`).
"""

from __future__ import annotations

import contextlib
import errno
import functools
import socket
import time
from typing import Any

from pymavlink import mavutil

from protocol.generated import marine_guidance as dialect
from protocol.peer import Address, Admission, DropReason, PeerBinding, PeerRule

__all__ = [
    "DIALECT_NAME",
    "GUIDANCE_COMPONENT",
    "MAVLINK2_MAGIC",
    "WIRE_PROTOCOL_VERSION",
    "DroppedDatagram",
    "LinkError",
    "bound_address",
    "dialect",
    "new_mav",
    "open_link",
    "peer_binding",
]

DIALECT_NAME = "marine_guidance"
WIRE_PROTOCOL_VERSION = "2.0"
MAVLINK2_MAGIC = 0xFD  # [-] first byte of every MAVLink 2 frame
# [-] the guidance service's component id by default (MAV_COMP_ID_ONBOARD_COMPUTER, 191): the
# vehicle's peer rule expects its HEARTBEAT from this component
GUIDANCE_COMPONENT = dialect.MAV_COMP_ID_ONBOARD_COMPUTER

NETWORK_SCHEMES = ("udpin", "udpout", "tcp", "tcpin")
LISTENING_SCHEMES = ("udpin", "tcpin")
UDP_MAX_DATAGRAM = 65535  # [bytes] largest UDP payload read at once
CONNECTION_FORMS = (
    "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
    "or a serial device path such as /dev/ttyUSB0"
)


class LinkError(Exception):
    """A MAVLink connection could not be opened.

    The message always names the connection string.
    """


def _check_id(name: str, value: int, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= 255:
        raise ValueError(f"{name} must be an integer in [{low}, 255], got {value!r}")


def new_mav(source_system: int, source_component: int, file: Any = None) -> Any:
    """Return a MAVLink 2 packer/parser of `dialect` that is not bound to a link.

    Useful to pack messages to bytes (``msg.pack(mav)``) and to parse bytes
    (``mav.parse_char(data)`` / ``mav.parse_buffer(data)``) without a socket.

    Parameters
    ----------
    source_system : int
        System id written into packed headers, in [1, 255].
    source_component : int
        Component id written into packed headers, in [0, 255].
    file : object, optional
        Object with a ``write(bytes)`` method used by ``mav.send``.

    Returns
    -------
    dialect.MAVLink
        With ``robust_parsing`` on: garbage yields BAD_DATA messages instead
        of raising.
    """
    _check_id("source_system", source_system, 1)
    _check_id("source_component", source_component, 0)
    mav = dialect.MAVLink(file, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    return mav


def _check_network(connection: str) -> None:
    """Raise `LinkError` unless *connection* is SCHEME:HOST:PORT with a valid port and host."""
    parts = connection.split(":")
    if len(parts) != 3 or not parts[1]:
        raise LinkError(
            f"MAVLink connection {connection!r}: expected SCHEME:HOST:PORT "
            f"(one of {CONNECTION_FORMS})"
        )
    scheme, host, port_text = parts
    try:
        port = int(port_text)
    except ValueError:
        raise LinkError(
            f"MAVLink connection {connection!r}: port {port_text!r} is not an integer"
        ) from None
    low = 0 if scheme in LISTENING_SCHEMES else 1
    if not low <= port <= 65535:
        raise LinkError(
            f"MAVLink connection {connection!r}: port must be in [{low}, 65535], got {port}"
        )
    try:
        socket.getaddrinfo(host, port, socket.AF_INET)
    except socket.gaierror as exc:
        raise LinkError(
            f"MAVLink connection {connection!r}: cannot resolve host {host!r} as IPv4: {exc}"
        ) from exc


def open_link(
    connection: str,
    *,
    source_system: int,
    source_component: int,
    baud: int = 115200,
    peer: PeerRule | None = None,
    clock: Any = time.monotonic,
) -> Any:
    """Open a pymavlink connection that speaks `dialect` in MAVLink 2, following one peer.

    Parameters
    ----------
    connection : str
        ``udpin:HOST:PORT`` (listen; port 0 picks a free port, see
        `bound_address`; it can send only after a peer has sent to it),
        ``udpout:HOST:PORT`` (send to a listener), ``tcp:HOST:PORT`` (connect,
        one attempt), ``tcpin:HOST:PORT`` (accept) or a serial device path
        (``/dev/ttyUSB0``, ``/dev/ttyUSB0,57600`` or ``COM3``).
        HOST must resolve to IPv4: pymavlink's sockets are ``AF_INET``.
    source_system : int
        Our MAVLink system id, in [1, 255].
    source_component : int
        Our MAVLink component id, in [0, 255].
    baud : int, optional
        Serial baud rate [bit/s]; ignored for network links.
    peer : PeerRule, optional
        Who may become the peer of a ``udpin`` or ``tcpin`` link (see `protocol.peer`);
        default: a HEARTBEAT from anyone. A ``udpout`` link's peer is its destination.
    clock : callable, optional
        Monotonic time [s] for the peer rule's timeout.

    Returns
    -------
    pymavlink.mavutil.mavfile
        The link; ``link.mav`` is a `dialect` ``MAVLink`` object, so
        ``link.recv_match(type="GUIDANCE_FORCE_SETPOINT")`` and
        ``link.mav.send(msg)`` work on our messages. ``peer_binding(link)`` is its
        `PeerBinding` (None on a serial or ``tcp`` link, whose peer the transport fixes).

    Raises
    ------
    LinkError
        If the string has an unsupported form, the port is invalid, the host
        does not resolve (checked here because pymavlink resolves ``udpout``
        hosts lazily and swallows the error on every send), or the socket or
        serial port cannot be opened. The message names *connection*.
    ValueError
        If *source_system* or *source_component* is out of range.
    """
    _check_id("source_system", source_system, 1)
    _check_id("source_component", source_component, 0)
    scheme = connection.split(":", 1)[0]
    if scheme in NETWORK_SCHEMES:
        _check_network(connection)
    elif not (connection.startswith("/") or connection.upper().startswith("COM")):
        raise LinkError(
            f"MAVLink connection {connection!r}: unsupported form; expected {CONNECTION_FORMS}"
        )
    try:
        link = mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            retries=0,
            autoreconnect=False,
        )
    except (OSError, ValueError, ImportError) as exc:
        raise LinkError(f"cannot open MAVLink connection {connection!r}: {exc}") from exc
    link.mav = new_mav(source_system, source_component, file=link)
    link.WIRE_PROTOCOL_VERSION = WIRE_PROTOCOL_VERSION
    link.first_byte = False
    rule = peer if peer is not None else PeerRule()
    link.peer_binding = None
    if isinstance(link, mavutil.mavudp):
        fixed = None
        if not link.udp_server:
            host, port = link.destination_addr
            fixed = (socket.gethostbyname(host), int(port))
        link.peer_binding = PeerBinding(rule, fixed=fixed)
        link.peer_clock = clock
        link.datagram = None  # (source, admission) of the datagram in the parser
        link.recv_msg = functools.partial(_recv_datagram_msg, link)
        link.write = functools.partial(_write_datagram, link)
    elif isinstance(link, mavutil.mavtcpin):
        link.peer_binding = PeerBinding(rule)
        link.peer_clock = clock
        link.connection_since = None  # (socket, accepted at) of the current connection
        link.recv_msg = functools.partial(_recv_tcpin_msg, link, link.recv_msg)
        link.write = functools.partial(_write_tcpin, link, link.write)
    return link


def peer_binding(link: Any) -> PeerBinding | None:
    """The `PeerBinding` of a link from `open_link` (None where the transport fixes the peer)."""
    return getattr(link, "peer_binding", None)


class DroppedDatagram:
    """What ``recv_msg`` returns for input the peer rule dropped (already counted).

    It is not a MAVLink message: ``get_type()`` is ``"PEER_DROPPED"`` and ``get_msgId()`` is -1,
    so a receive loop that writes only ids >= 0 to a log and dispatches on the type passes over
    it, and one that counts what it handled counts it, and yields at its deadline.
    """

    __slots__ = ("reason", "source")

    def __init__(self, source: Address | None, reason: DropReason) -> None:
        self.source = source
        self.reason = reason

    def get_type(self) -> str:
        return "PEER_DROPPED"

    def get_msgId(self) -> int:
        return -1

    def get_srcSystem(self) -> int:
        return 0

    def get_srcComponent(self) -> int:
        return 0


def _recv_datagram_msg(link: Any) -> Any:
    """``recv_msg`` of a UDP link: the next message, a `DroppedDatagram`, or None when nothing
    is pending.

    pymavlink's ``mavudp.recv_msg`` reads a datagram on every call but parses one message, so
    a flood of multi-frame (or garbage) datagrams grows the parser's buffer without bound and
    buries the real messages behind it; and it keeps a truncated frame waiting for bytes that
    then come from the next datagram, which is lost with it. A datagram holds whole frames, so
    here a new one is read only once the parser has used up the previous one, and what is left
    of a datagram that ends inside a frame is returned as one BAD_DATA ("truncated frame"), as
    is an empty datagram.

    The peer rule (`protocol.peer`) decides on each datagram from its source address before
    the parser sees it; a datagram from an address that may become the peer is parsed only for
    its proof. pymavlink's own ``recv`` (which adds every source to the addresses it sends to)
    is never called.
    """
    link.pre_message()
    mav = link.mav
    binding: PeerBinding = link.peer_binding
    while True:  # at most one datagram: each pass parses a message or returns
        if mav.buf_len() == 0:
            try:
                data, source = link.port.recvfrom(UDP_MAX_DATAGRAM)
            except BlockingIOError:
                return None
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    return None
                raise
            source = (source[0], int(source[1]))
            admission = binding.admit(source, link.peer_clock())
            if admission is Admission.DROP:
                link.datagram = None
                return DroppedDatagram(source, DropReason.STRANGER)
            link.datagram = (source, admission)
            if not data:
                msg = dialect.MAVLink_bad_data(bytearray(), "empty datagram")
            else:
                msg = mav.parse_char(data)
        else:
            msg = mav.parse_char(b"")
        if msg is None and mav.buf_len() > 0:
            rest = mav.buf[mav.buf_index :]
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = dialect.HEADER_LEN_V1 + 2
            mav.total_receive_errors += 1
            msg = dialect.MAVLink_bad_data(rest, "truncated frame")
        if msg is None:  # the datagram was used up without a message: look again later
            return None
        delivered = _deliver(link, msg)
        if delivered is not None:
            return delivered
        if mav.buf_len() == 0:  # the whole datagram was unproven
            return DroppedDatagram(link.datagram[0], DropReason.UNPROVEN)


def _deliver(link: Any, msg: Any) -> Any:
    """``msg`` if the peer rule lets it through (then handed to pymavlink's bookkeeping)."""
    source, admission = link.datagram
    if not link.peer_binding.on_message(msg, source, admission, link.peer_clock()):
        return None
    if admission is not Admission.PEER:
        link.datagram = (source, Admission.PEER)  # the rest of a proving datagram is the peer's
    link.post_message(msg)
    return msg


def _write_datagram(link: Any, buf: bytes) -> None:
    """``write`` of a UDP link: to the peer only (nothing before a listening link has one).

    Socket errors are raised (pymavlink swallows them); the caller counts them.
    """
    destination = link.peer_binding.destination()
    if destination is not None:
        link.port.sendto(buf, destination)


def _recv_tcpin_msg(link: Any, recv_msg: Any) -> Any:
    """``recv_msg`` of a ``tcpin`` link under the peer rule.

    pymavlink accepts one connection at a time and the next one once it closes. A new
    connection is unproven: what it sends is dropped until it sends the proof, and one that has
    not proven itself within the rule's timeout is closed so that the real peer can connect.
    """
    binding: PeerBinding = link.peer_binding
    msg = recv_msg()  # accepts a waiting connection when there is none
    now = link.peer_clock()
    port = link.port
    if port is None:
        link.connection_since = None
        return msg
    if link.connection_since is None or link.connection_since[0] is not port:
        binding.reset()  # a new connection: unproven
        link.connection_since = (port, now)
    elif binding.peer is None and now - link.connection_since[1] > binding.rule.timeout:
        _close_tcpin_connection(link)
        return DroppedDatagram(None, DropReason.UNPROVEN)
    if msg is None:
        return None
    try:
        host, tcp_port = port.getpeername()[:2]
    except OSError:
        return DroppedDatagram(None, DropReason.UNPROVEN)
    source = (str(host), int(tcp_port))
    admission = Admission.PEER if binding.peer == source else Admission.PROBE
    if binding.on_message(msg, source, admission, now):
        return msg
    return DroppedDatagram(source, DropReason.UNPROVEN)


def _close_tcpin_connection(link: Any) -> None:
    with contextlib.suppress(OSError):
        link.port.close()
    link.port = None
    link.fd = link.listen.fileno()
    link.connection_since = None


def _write_tcpin(link: Any, write: Any, buf: bytes) -> None:
    """``write`` of a ``tcpin`` link: only to a connection that has proven itself."""
    if link.peer_binding.destination() is not None:
        write(buf)


def bound_address(link: Any) -> tuple[str, int]:
    """Return the local ``(host, port)`` a ``udpin``/``tcpin`` link listens on.

    Use it after opening ``udpin:127.0.0.1:0`` to learn the port the operating
    system picked.

    Raises
    ------
    LinkError
        If *link* is not a listening network link.
    """
    if isinstance(link, mavutil.mavtcpin):
        sock = link.listen
    elif isinstance(link, mavutil.mavudp) and link.udp_server:
        sock = link.port
    else:
        raise LinkError(
            f"MAVLink connection {getattr(link, 'address', link)!r} is not a udpin or "
            "tcpin link, so it has no listening address"
        )
    host, port = sock.getsockname()[:2]
    return str(host), int(port)
