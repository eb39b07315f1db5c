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

Signing
-------
Use `protocol.signing.enable_signing` on a link from `open_link`, not
``link.setup_signing``: pymavlink's own check lets one forged frame with a
far-future timestamp lock the real sender out (see `protocol.signing`).
"""

from __future__ import annotations

import functools
import socket
from typing import Any

from pymavlink import mavutil

from protocol.generated import marine_guidance as dialect

__all__ = [
    "DIALECT_NAME",
    "MAVLINK2_MAGIC",
    "WIRE_PROTOCOL_VERSION",
    "LinkError",
    "bound_address",
    "dialect",
    "new_mav",
    "open_link",
]

DIALECT_NAME = "marine_guidance"
WIRE_PROTOCOL_VERSION = "2.0"
MAVLINK2_MAGIC = 0xFD  # [-] first byte of every MAVLink 2 frame

NETWORK_SCHEMES = ("udpin", "udpout", "tcp", "tcpin")
LISTENING_SCHEMES = ("udpin", "tcpin")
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
) -> Any:
    """Open a pymavlink connection that speaks `dialect` in MAVLink 2.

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

    Returns
    -------
    pymavlink.mavutil.mavfile
        The link; ``link.mav`` is a `dialect` ``MAVLink`` object, so
        ``link.recv_match(type="GUIDANCE_FORCE_SETPOINT")`` and
        ``link.mav.send(msg)`` work on our messages.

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
    if isinstance(link, mavutil.mavudp):
        link.recv_msg = functools.partial(_recv_datagram_msg, link)
    return link


def _recv_datagram_msg(link: Any) -> Any:
    """``recv_msg`` of a UDP link: the next message, or None when nothing is pending.

    pymavlink's ``mavudp.recv_msg`` reads a datagram on every call but parses one message, so
    a flood of multi-frame (or garbage) datagrams grows the parser's buffer without bound and
    buries the real messages behind it; and it keeps a truncated frame waiting for bytes that
    then come from the next datagram, which is lost with it. A datagram holds whole frames, so
    here a new one is read only once the parser has used up the previous one, and what is left
    of a datagram that ends inside a frame is returned as one BAD_DATA ("truncated frame"), as
    is an empty datagram (``mavudp.recv`` returns the str ``""`` when nothing is pending).
    """
    link.pre_message()
    mav = link.mav
    data = link.recv() if mav.buf_len() == 0 else b""
    if isinstance(data, bytes | bytearray) and not data and mav.buf_len() == 0:
        msg = dialect.MAVLink_bad_data(bytearray(), "empty datagram")
        link.post_message(msg)
        return msg
    msg = mav.parse_char(data)
    if msg is None and mav.buf_len() > 0:
        rest = mav.buf[mav.buf_index :]
        mav.buf, mav.buf_index = bytearray(), 0
        mav.expected_length = dialect.HEADER_LEN_V1 + 2
        mav.total_receive_errors += 1
        msg = dialect.MAVLink_bad_data(rest, "truncated frame")
    if msg is not None:
        link.post_message(msg)
    return msg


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
