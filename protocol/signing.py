"""MAVLink 2 message signing that a forger cannot use to lock the controller out.

With a key, a link signs every frame it sends and accepts a received frame only if it is signed
with the same key, carries a timestamp within a window of the local clock and newer than the
last one accepted from the same stream. Everything else is turned into a ``BAD_DATA`` message
whose reason starts with `REJECTION_PREFIX` (see `rejection_of`) and counted per kind in
`SignatureVerifier.counts`.

Why not pymavlink's own check
-----------------------------
pymavlink 2.4.50's ``MAVLink.check_signature`` looks up the stream ``(link_id, sysid, compid)``
taken from the frame, compares the frame's timestamp with the stream's last one, **stores the
frame's timestamp as the stream's last and only then compares the signature**. A forger without
the key who sends one frame with the controller's ids and a far-future timestamp (any
signature) therefore moves the controller's stream into the future: every genuine frame after
it is "old" and rejected, until the real clock reaches the forged time (the test
``test_stock_pymavlink_is_locked_out_by_one_forged_frame`` shows it). pymavlink also raises the
link's outgoing timestamp ``signing.timestamp`` to any validly signed incoming one, has no bound
on how far ahead of the local clock a timestamp may be, and returns frames of unknown message ids
without checking them at all.

The rules here (`SignatureVerifier.verify`), in this order, change no state until a frame has
passed all of them:

1. the frame is MAVLink 2 with the signed flag (else ``unsigned``);
2. its signature is ``sha256(key + header + payload + crc + link_id + timestamp)[:6]``, the
   MAVLink 2 signature, compared in constant time (else ``bad signature``);
3. its timestamp is at most `DEFAULT_WINDOW` ahead of the local clock (else ``too new``) and at
   most `DEFAULT_WINDOW` behind it (else ``too old``);
4. its timestamp is greater than the last one accepted on its stream (else ``replayed``);

and only then the stream's last timestamp is set to the frame's. Outgoing timestamps come from
the local clock alone (`SigningClock`, strictly increasing per link) and never from what
others send.

Timestamps are MAVLink signing time: units of 10 us since 2015-01-01 00:00:00 UTC, 48 bits. The
window means the UTC clocks of the two ends must agree within `DEFAULT_WINDOW` (60 s).

Key files
---------
One line of 64 hexadecimal digits (a 32-byte secret, upper or lower case), optionally ended by a
newline, in a regular file that neither group nor others may access (mode 0600 or stricter, as
ssh requires of private keys: a key others can read is no secret, and refusing is easier to
notice than a warning in a log). The all-zero key is refused (MAVLink uses it to mean "signing
off"). ``python -m protocol.signing keygen FILE`` writes a new random key with mode 0600.
"""

from __future__ import annotations

import argparse
import enum
import hashlib
import hmac
import os
import secrets
import stat
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

from protocol.generated import marine_guidance as dialect

__all__ = [
    "DEFAULT_LINK_ID",
    "DEFAULT_WINDOW",
    "KEY_BYTES",
    "REJECTION_PREFIX",
    "SIGNING_EPOCH",
    "TICKS_PER_SECOND",
    "ClockedSigning",
    "RejectedFrame",
    "Rejection",
    "SignatureCounts",
    "SignatureVerifier",
    "SignedMAVLink",
    "SigningClock",
    "SigningKeyError",
    "enable_signing",
    "load_key",
    "main",
    "new_signed_mav",
    "rejection_of",
    "signature_counts",
    "signing_ticks",
    "write_new_key",
]

SIGNING_EPOCH = 1420070400  # [s] UNIX time of 2015-01-01T00:00:00Z, origin of signing time
TICKS_PER_SECOND = 100_000  # [1/s] signing timestamps count 10 us ticks
TIMESTAMP_LIMIT = 2**48  # [ticks] timestamps are 48-bit
DEFAULT_WINDOW = 60.0  # [s] accepted distance of a timestamp from the local clock
DEFAULT_LINK_ID = 0  # [-] link id written into our signatures
KEY_BYTES = 32  # [bytes] MAVLink 2 secret key size
KEY_HEX_DIGITS = 2 * KEY_BYTES  # [chars] in a key file
KEY_FILE_MODE = 0o600  # owner read/write only
KEY_FILE_MAX_BYTES = 4096  # [bytes] read at most this much of a key file
REJECTION_PREFIX = "signing: "  # BAD_DATA reasons of our rejections start with this

_SIGNATURE_BYTES = 6  # [bytes] signature at the end of a signed frame
_SIGNED_TAIL = dialect.MAVLINK_SIGNATURE_BLOCK_LEN  # [bytes] link id + timestamp + signature
_V2_HEADER = 10  # [bytes] MAVLink 2 header, magic included
_V1_HEADER = 6  # [bytes] MAVLink 1 header, magic included
_CRC = 2  # [bytes]


class SigningKeyError(ValueError):
    """A signing key file is missing, unreadable, too open or malformed (the message names it)."""


# Time ---------------------------------------------------------------------------------------


def signing_ticks(unix_seconds: float) -> int:
    """MAVLink signing time [10 us ticks since 2015-01-01 UTC] of a UNIX time [s]."""
    return max(0, round((unix_seconds - SIGNING_EPOCH) * TICKS_PER_SECOND))


class SigningClock:
    """The local signing clock: the wall clock read once, advanced by the monotonic clock.

    The wall clock gives the origin (UTC, as the peer's clock is); after that only the monotonic
    clock moves it, so a wall-clock step (NTP) can neither push timestamps into the future nor
    make them go backwards.

    Parameters
    ----------
    wall : callable, optional
        UNIX time [s]; default `time.time`.
    monotonic : callable, optional
        A monotonic clock [s]; default `time.monotonic`.
    """

    def __init__(
        self,
        wall: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self._monotonic = monotonic
        self._mono0 = monotonic()  # [s]
        self._origin = signing_ticks(wall())  # [ticks]

    def __call__(self) -> int:
        """Now [10 us ticks since 2015-01-01 UTC]."""
        return self._origin + int((self._monotonic() - self._mono0) * TICKS_PER_SECOND)


Clock = Callable[[], int]  # signing time now [ticks]


# Verification -------------------------------------------------------------------------------


class Rejection(enum.Enum):
    """Why a received frame was rejected."""

    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"
    TOO_NEW = "too new"
    TOO_OLD = "too old"
    REPLAYED = "replayed"


@dataclass
class SignatureCounts:
    """Frames accepted and rejected (per `Rejection`) by one verifier since start."""

    accepted: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    too_new: int = 0
    too_old: int = 0
    replayed: int = 0

    @property
    def rejected(self) -> int:
        """All rejections."""
        return self.unsigned + self.bad_signature + self.too_new + self.too_old + self.replayed

    def add(self, rejection: Rejection) -> None:
        """Count one rejection."""
        name = rejection.name.lower()
        setattr(self, name, getattr(self, name) + 1)

    def as_dict(self) -> dict[str, int]:
        """The counts and their sum ``rejected``, for JSON."""
        return {**asdict(self), "rejected": self.rejected}


def _is_v2(frame: bytes | bytearray) -> bool:
    return len(frame) >= _V2_HEADER and frame[0] == dialect.PROTOCOL_MARKER_V2


def _is_signed(frame: bytes | bytearray) -> bool:
    return (
        _is_v2(frame)
        and bool(frame[2] & dialect.MAVLINK_IFLAG_SIGNED)
        and len(frame) >= _V2_HEADER + _CRC + _SIGNED_TAIL
    )


def _source(frame: bytes | bytearray) -> tuple[int, int, int]:
    """``(msgid, sysid, compid)`` of a frame's header (-1 where the frame is too short)."""
    if _is_v2(frame):
        return frame[7] | frame[8] << 8 | frame[9] << 16, frame[5], frame[6]
    if len(frame) >= _V1_HEADER:
        return frame[5], frame[3], frame[4]
    return -1, -1, -1


def _describe(frame: bytes | bytearray) -> str:
    msgid, sysid, compid = _source(frame)
    kind = dialect.mavlink_map.get(msgid)
    name = kind.msgname if kind is not None else f"message id {msgid}"
    return f"{name} from {sysid}/{compid}"


class SignatureVerifier:
    """Checks received MAVLink 2 frames against one key, per stream, with no lockout.

    A stream is ``(link_id, sysid, compid)`` of a validly signed frame; it remembers the last
    timestamp accepted. Rejected frames change nothing but the counts.

    Parameters
    ----------
    key : bytes
        The 32-byte secret.
    clock : callable, optional
        Local signing time [ticks]; default a new `SigningClock`.
    window : float, optional
        How far a timestamp may be ahead of or behind the local clock [s].

    Attributes
    ----------
    counts : SignatureCounts
        Accepted and rejected frames since start.
    """

    def __init__(
        self, key: bytes, clock: Clock | None = None, window: float = DEFAULT_WINDOW
    ) -> None:
        _check_key(key)
        if not window > 0.0:
            raise ValueError(f"window must be > 0 s, got {window}")
        self._key = bytes(key)
        self._clock: Clock = clock if clock is not None else SigningClock()
        self._window = int(window * TICKS_PER_SECOND)  # [ticks]
        self._streams: dict[tuple[int, int, int], int] = {}  # stream -> last timestamp [ticks]
        self.counts = SignatureCounts()

    def last_timestamp(self, link_id: int, sysid: int, compid: int) -> int | None:
        """The last timestamp accepted on a stream [ticks], None if none was."""
        return self._streams.get((link_id, sysid, compid))

    def verify(self, frame: bytes | bytearray) -> tuple[Rejection, str] | None:
        """Check one whole frame; None if accepted, else the rejection and a detail line."""
        rejection, detail = self._check(frame)
        if rejection is None:
            self.counts.accepted += 1
            return None
        self.counts.add(rejection)
        return rejection, detail

    def _check(self, frame: bytes | bytearray) -> tuple[Rejection | None, str]:
        if not _is_signed(frame):
            return Rejection.UNSIGNED, ""
        signed_part = bytes(frame[:-_SIGNATURE_BYTES])
        expected = hashlib.sha256(self._key + signed_part).digest()[:_SIGNATURE_BYTES]
        if not hmac.compare_digest(expected, bytes(frame[-_SIGNATURE_BYTES:])):
            return Rejection.BAD_SIGNATURE, ""
        link_id = frame[-_SIGNED_TAIL]
        timestamp = int.from_bytes(frame[-_SIGNED_TAIL + 1 : -_SIGNATURE_BYTES], "little")
        now = self._clock()
        offset = (timestamp - now) / TICKS_PER_SECOND  # [s]
        if timestamp > now + self._window:
            return Rejection.TOO_NEW, f"{offset:.1f} s ahead of the local clock"
        if timestamp < now - self._window:
            return Rejection.TOO_OLD, f"{-offset:.1f} s behind the local clock"
        _, sysid, compid = _source(frame)
        stream = (link_id, sysid, compid)
        last = self._streams.get(stream)
        if last is not None and timestamp <= last:
            return Rejection.REPLAYED, f"timestamp not newer than the last on link {link_id}"
        self._streams[stream] = timestamp
        return None, ""


# pymavlink integration ----------------------------------------------------------------------


class ClockedSigning(dialect.MAVLinkSigning):
    """pymavlink signing state whose outgoing timestamp is the local clock's.

    ``timestamp`` reads as the later of the local clock and one past the last timestamp sent,
    so it is strictly increasing and never ahead of the local clock by more than the frames sent
    within one tick. Writes (pymavlink's ``sign_packet`` adds 1 after each frame) are capped at
    ``max_ahead`` past the local clock: nothing can move it into the future.
    """

    def __init__(self, key: bytes, link_id: int, clock: Clock, max_ahead: int) -> None:
        self._clock = clock
        self._max_ahead = max_ahead  # [ticks]
        self._next = 0  # [ticks] smallest timestamp the next frame may carry
        super().__init__()
        self.secret_key = bytes(key)
        self.link_id = link_id
        self.sign_outgoing = True

    @property
    def timestamp(self) -> int:
        """The timestamp the next frame is signed with [ticks]."""
        return min(max(self._next, self._clock()), TIMESTAMP_LIMIT - 1)

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._next = min(int(value), self._clock() + self._max_ahead)


class SignedMAVLink(dialect.MAVLink):
    """A `dialect` parser/packer that signs what it sends and verifies with `SignatureVerifier`.

    It plugs into pymavlink's decode path: ``check_signature`` (called by ``decode`` after the
    CRC check, for signed frames) and ``signing.allow_unsigned_callback`` (for unsigned ones)
    raise ``MAVError`` with a reason starting with `REJECTION_PREFIX`, which a robust parser
    turns into a ``BAD_DATA`` message. Frames of unknown message ids, which pymavlink returns
    before any check, are verified too (their CRC cannot be checked without the dialect, so a
    corrupt one counts as a signing rejection).

    Parameters
    ----------
    file : object
        Where ``send`` writes (the pymavlink link), or None.
    source_system, source_component : int
        Our ids.
    key : bytes
        The 32-byte secret.
    link_id : int, optional
        Link id written into our signatures.
    clock : callable, optional
        Local signing time [ticks]; default a new `SigningClock`.
    window : float, optional
        See `SignatureVerifier` [s].

    Attributes
    ----------
    verifier : SignatureVerifier
        The receive-side checks and their counts.
    """

    def __init__(
        self,
        file: Any,
        source_system: int,
        source_component: int,
        key: bytes,
        *,
        link_id: int = DEFAULT_LINK_ID,
        clock: Clock | None = None,
        window: float = DEFAULT_WINDOW,
    ) -> None:
        super().__init__(file, srcSystem=source_system, srcComponent=source_component)
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be in [0, 255], got {link_id}")
        clock = clock if clock is not None else SigningClock()
        self.verifier = SignatureVerifier(key, clock, window)
        self.signing = ClockedSigning(key, link_id, clock, int(window * TICKS_PER_SECOND))
        self.signing.allow_unsigned_callback = self._unsigned
        self.robust_parsing = True
        self._frame: bytes | bytearray = b""

    def decode(self, msgbuf: bytearray) -> Any:
        """pymavlink's decode, with unknown message ids verified as well."""
        self._frame = msgbuf
        msgid, _, _ = _source(msgbuf)
        if self.signing.secret_key is not None and msgid >= 0 and msgid not in dialect.mavlink_map:
            self._verify(msgbuf)
        return super().decode(msgbuf)

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """Verify a signed frame (pymavlink's hook); raise ``MAVError`` on rejection."""
        self._verify(msgbuf)
        return True

    def _unsigned(self, mav: Any, msg_id: int) -> bool:
        self._verify(self._frame)  # counts it and raises: an unsigned frame never passes
        return False

    def _verify(self, frame: bytes | bytearray) -> None:
        verdict = self.verifier.verify(frame)
        if verdict is not None:
            rejection, detail = verdict
            more = f" ({detail})" if detail else ""
            raise dialect.MAVError(f"{REJECTION_PREFIX}{rejection.value}: {_describe(frame)}{more}")


def new_signed_mav(
    source_system: int,
    source_component: int,
    key: bytes,
    file: Any = None,
    **options: Any,
) -> SignedMAVLink:
    """A `SignedMAVLink` not bound to a link (``options``: ``link_id``, ``clock``, ``window``)."""
    return SignedMAVLink(file, source_system, source_component, key, **options)


def enable_signing(link: Any, key: bytes, **options: Any) -> SignedMAVLink:
    """Make an open link (from `protocol.mavlink.open_link`) sign and verify with ``key``.

    Replaces ``link.mav`` by a `SignedMAVLink` with the same ids; call it right after opening,
    before anything is received. ``options``: ``link_id``, ``clock``, ``window``. Do not use
    ``link.setup_signing`` on the result: it would bring back pymavlink's timestamp handling
    for outgoing frames.

    Returns
    -------
    SignedMAVLink
        The new ``link.mav``.
    """
    mav = SignedMAVLink(link, link.mav.srcSystem, link.mav.srcComponent, key, **options)
    link.mav = mav
    return mav


class RejectedFrame(NamedTuple):
    """What a ``BAD_DATA`` message from `SignedMAVLink` says."""

    kind: Rejection
    detail: str  # the message type, its sender and, for a timestamp, why
    source: tuple[int, int]  # (sysid, compid) its header claims


def rejection_of(msg: Any) -> RejectedFrame | None:
    """What a received message says about a signing rejection; None if it is not one."""
    if msg.get_type() != "BAD_DATA":
        return None
    reason = str(getattr(msg, "reason", ""))
    if not reason.startswith(REJECTION_PREFIX):
        return None
    kind, _, detail = reason[len(REJECTION_PREFIX) :].partition(": ")
    try:
        rejection = Rejection(kind)
    except ValueError:
        return None
    _, sysid, compid = _source(bytes(getattr(msg, "data", b"")))
    return RejectedFrame(rejection, detail, (sysid, compid))


def signature_counts(link: Any) -> dict[str, int] | None:
    """A signed link's `SignatureCounts` as a dict; None for an unsigned link."""
    mav = getattr(link, "mav", link)
    return mav.verifier.counts.as_dict() if isinstance(mav, SignedMAVLink) else None


# Key files ----------------------------------------------------------------------------------


def _check_key(key: bytes) -> None:
    if len(key) != KEY_BYTES:
        raise ValueError(f"a signing key has {KEY_BYTES} bytes, got {len(key)}")
    if not any(key):
        raise ValueError("the all-zero signing key means 'signing off' in MAVLink")


def load_key(path: Path) -> bytes:
    """Read a key file (see the module docstring for the format).

    Raises
    ------
    SigningKeyError
        With one line naming the file: missing or unreadable, not a regular file, accessible
        by group or others, not one line of 64 hexadecimal digits, or all zero.
    """
    where = f"signing key file {str(path)!r}"
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        raise SigningKeyError(f"{where}: no such file") from None
    except OSError as exc:
        raise SigningKeyError(f"{where}: cannot open: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"{where}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if os.name == "posix" and mode & 0o077:
            raise SigningKeyError(
                f"{where}: permissions {mode:04o} let group or others access the key; "
                f"run: chmod 600 {path}"
            )
        data = os.read(fd, KEY_FILE_MAX_BYTES)
    except OSError as exc:
        raise SigningKeyError(f"{where}: cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)
    for ending in (b"\r\n", b"\n"):
        if data.endswith(ending):
            data = data[: -len(ending)]
            break
    hexdigits = b"0123456789abcdefABCDEF"
    if len(data) != KEY_HEX_DIGITS:
        raise SigningKeyError(
            f"{where}: expected one line of {KEY_HEX_DIGITS} hexadecimal digits "
            f"(a {KEY_BYTES}-byte key), got {len(data)} characters"
        )
    if any(c not in hexdigits for c in data):
        raise SigningKeyError(f"{where}: contains a character that is not a hexadecimal digit")
    key = bytes.fromhex(data.decode("ascii"))
    if not any(key):
        raise SigningKeyError(f"{where}: the all-zero key means 'signing off' in MAVLink")
    return key


def write_new_key(path: Path, *, overwrite: bool = False) -> None:
    """Write a new random key to ``path`` with mode 0600.

    Raises
    ------
    SigningKeyError
        If the file exists (unless ``overwrite``) or cannot be written.
    """
    key = secrets.token_bytes(KEY_BYTES)
    while not any(key):  # probability 2**-256; the all-zero key is refused
        key = secrets.token_bytes(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    where = f"signing key file {str(path)!r}"
    try:
        fd = os.open(path, flags, KEY_FILE_MODE)
    except FileExistsError:
        raise SigningKeyError(f"{where}: exists; use --force to replace it") from None
    except OSError as exc:
        raise SigningKeyError(f"{where}: cannot create: {exc.strerror}") from None
    try:
        if os.name == "posix":
            os.fchmod(fd, KEY_FILE_MODE)  # exactly 0600, whatever the umask or the old mode
        os.write(fd, (key.hex() + "\n").encode("ascii"))
        os.fsync(fd)
    except OSError as exc:
        raise SigningKeyError(f"{where}: cannot write: {exc.strerror}") from None
    finally:
        os.close(fd)


# Command line -------------------------------------------------------------------------------

EXIT_USAGE = 2


# The same one-line errors as service.config.arguments.ArgumentParser, written again because the
# wire contract imports nothing above it; three lines do not justify CLI plumbing in protocol.
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m protocol.signing keygen FILE [--force]``: write a new key (mode 0600).

    Errors: one line on stderr and exit status 2.
    """
    p = _Parser(prog="python -m protocol.signing", description="MAVLink 2 signing keys")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    k = sub.add_parser("keygen", help="write a new random key file (mode 0600)")
    k.add_argument("file", type=Path, help="where to write the key")
    k.add_argument("--force", action="store_true", help="replace an existing file")
    args = p.parse_args(argv)
    try:
        write_new_key(args.file, overwrite=args.force)
    except SigningKeyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"wrote a new signing key to {args.file} (mode 0600)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
