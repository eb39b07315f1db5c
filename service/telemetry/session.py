"""Opening a zenoh session from a config file, the environment and command-line flags.

Layers, lowest first
--------------------
1. A standard zenoh JSON5 config file: ``--zenoh-config FILE``, else the file named by the
   ``ZENOH_CONFIG`` environment variable, else none.
2. This project's defaults, for every key the file leaves unset (so a file is free to override
   any of them, and an absent file gives exactly these):

   ================================ ===================== ======================================
   key                              default               why
   ================================ ===================== ======================================
   ``mode``                         ``"peer"``            an embedded peer: no router needed on
                                                          one host
   ``scouting/multicast/enabled``   ``false``             no discovery traffic on the vessel's
                                                          networks: explicit endpoints only
   ``scouting/delay``               ``0`` [ms]            zenoh 1.10 may wait the whole delay
                                                          (500 ms by default) before ``open``
                                                          returns, even when an explicit
                                                          endpoint connected at once
   ``listen/endpoints``             ``tcp/127.0.0.1:0``   peer mode only: a loopback listener on
                                                          a free port, so that the peers of one
                                                          host, which gossip each other's
                                                          locators, connect directly (zenoh >=
                                                          1.9 peers do not relay for others)
   ================================ ===================== ======================================

3. Flags: ``--mode``, ``--connect ENDPOINT`` and ``--listen ENDPOINT`` (each may be repeated)
   *replace* the file's mode and endpoint lists, as zenohd's flags do. A connect endpoint that
   is also a listen endpoint is dropped (a peer does not dial itself).

Placeholders
------------
A JSON5 config file may refer to environment variables as ``${NAME}`` inside its strings (the
TLS files of ``deploy/zenoh/*-tls.json5``: certificate paths, the vessel's system id); they are
filled in before zenoh reads the file, and one that is unset or empty is an error naming it.
``envsubst`` fills them the same way for other zenoh programs (zenohd).

Failures
--------
Everything that stops a session from opening raises :class:`TelemetryError`, one line naming
the config file or the endpoint: a missing or malformed file, an unset placeholder, a TLS
certificate or key file (``transport/link/tls/...``) that is missing or not PEM, a bad endpoint,
a listener that cannot bind, a client that reaches no router (or, over TLS, whose certificates
were refused). A *peer* whose connect endpoint does not answer opens anyway and keeps retrying
in the background (zenoh's peer default); use :func:`wait_for_peers` to find out whether anyone
is there.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from service.config.arguments import UsageError

__all__ = [
    "CONFIG_ENV",
    "DEFAULT_LISTEN",
    "MODES",
    "SessionSettings",
    "TelemetryError",
    "add_session_arguments",
    "build_config",
    "endpoints",
    "open_session",
    "peer_count",
    "wait_for_peers",
    "zenoh_message",
]

CONFIG_ENV = "ZENOH_CONFIG"  # environment variable naming a zenoh JSON5 config file
MODES = ("peer", "client")  # session modes this project uses (a router is zenohd's job)
DEFAULT_MODE = "peer"
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)  # peer mode: loopback, any free port
DEFAULT_SCOUTING_DELAY_MS = 0  # [ms]
_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")  # zenoh's " at /path/file.rs:123." suffixes
_PLACEHOLDER = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")  # ${NAME} in a config file
_TLS_FILES = {  # transport/link/tls/<key>: the PEM block it must hold
    "root_ca_certificate": "certificate",
    "listen_certificate": "certificate",
    "listen_private_key": "private key",
    "connect_certificate": "certificate",
    "connect_private_key": "private key",
}
_PEM = {
    "certificate": re.compile(rb"-----BEGIN CERTIFICATE-----"),
    "private key": re.compile(rb"-----BEGIN (?:RSA |EC )?PRIVATE KEY-----"),
}
_SERDE = re.compile(  # serde's Message { msg: "...", location: Some(Location { line: 1, ...
    r'msg: "(?P<msg>.*?)", location: (?:Some\(Location \{ line: (?P<line>\d+), '
    r"column: (?P<col>\d+) \}\)|None)"
)


class TelemetryError(UsageError):
    """A zenoh session cannot be configured or opened (one line naming the file or endpoint).

    It is a :class:`service.config.arguments.UsageError`, so
    :func:`service.config.arguments.run` turns it into one line on stderr and exit status 2.
    """


@dataclass(frozen=True, slots=True)
class SessionSettings:
    """Where a session's configuration comes from.

    Parameters
    ----------
    config_file : Path, optional
        A zenoh JSON5 config file; None reads ``ZENOH_CONFIG`` from the environment.
    connect : sequence of str
        Endpoints to connect to (``tcp/HOST:PORT``); replace the file's if non-empty.
    listen : sequence of str
        Endpoints to listen on; replace the file's (and the default) if non-empty.
    mode : {"peer", "client"}, optional
        Replaces the file's mode (default ``"peer"``).
    """

    config_file: Path | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SessionSettings:
        """Settings from the options :func:`add_session_arguments` defined."""
        return cls(
            config_file=args.zenoh_config,
            connect=tuple(args.connect or ()),
            listen=tuple(args.listen or ()),
            mode=args.mode,
        )

    def config_path(self, environ: Mapping[str, str] | None = None) -> Path | None:
        """The config file in effect: ``config_file``, else ``$ZENOH_CONFIG``, else None."""
        if self.config_file is not None:
            return self.config_file
        env = os.environ if environ is None else environ
        value = env.get(CONFIG_ENV, "")
        return Path(value) if value else None

    def describe(self, environ: Mapping[str, str] | None = None) -> str:
        """A short phrase naming the configuration, for messages."""
        parts = []
        path = self.config_path(environ)
        if path is not None:
            parts.append(f"config {path}")
        if self.connect:
            parts.append("connect " + ",".join(self.connect))
        if self.listen:
            parts.append("listen " + ",".join(self.listen))
        return "; ".join(parts) if parts else "default config"


def add_session_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-config``, ``--connect``, ``--listen`` and ``--mode`` to ``parser``."""
    g = parser.add_argument_group("zenoh session")
    g.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help=f"zenoh JSON5 config file (default: ${CONFIG_ENV}, else peer on loopback)",
    )
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable; replaces the file's)",
    )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; replaces the file's)",
    )
    g.add_argument("--mode", choices=MODES, help="session mode (default: the file's, else peer)")


def zenoh_message(exc: BaseException, located: bool = True) -> str:
    """A zenoh error's text on one line, without its Rust source locations.

    ``located``: keep the line and column of a JSON5 parse error (they refer to a file).
    """
    text = _LOCATION.sub("", str(exc))
    m = _SERDE.search(text)
    if m:
        where = f"line {m['line']}, column {m['col']}: " if located and m["line"] else ""
        return where + m["msg"].replace('\\"', '"')
    lines = [ln.strip() for ln in text.splitlines()]
    # json5 parse errors draw the offending line with a caret: keep the position and the reason.
    carets = [ln[3:].strip() for ln in lines if ln.startswith("-->")]
    why = [ln[1:].strip() for ln in lines if ln.startswith("=")]
    if carets or why:
        return ", ".join([*(f"at {w}" for w in carets), *why]) or text.strip()
    return " ".join(ln for ln in lines if ln).rstrip(".")


def _get(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


def _insert(config: zenoh.Config, key: str, value: Any, what: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise TelemetryError(f"{what}: {zenoh_message(exc, located=False)}") from None


def _load_file(path: Path, environ: Mapping[str, str]) -> zenoh.Config:
    """The config file ``path``, its ``${NAME}`` placeholders filled from ``environ``."""
    if not path.is_file():
        raise TelemetryError(f"{path}: zenoh config file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise TelemetryError(f"{path}: cannot read zenoh config file: {why}") from None
    names = list(dict.fromkeys(m[1] for m in _PLACEHOLDER.finditer(text)))
    unset = [name for name in names if not environ.get(name)]
    if len(unset) == 1:
        raise TelemetryError(
            f"{path}: environment variable {unset[0]} is not set (the file uses it)"
        )
    if unset:
        listed = ", ".join(unset)
        raise TelemetryError(
            f"{path}: environment variables {listed} are not set (the file uses them)"
        )
    try:
        if not names:
            return zenoh.Config.from_file(str(path))
        # JSON-escaped, so that a value is one valid string however it is spelt
        filled = _PLACEHOLDER.sub(lambda m: json.dumps(environ[m[1]])[1:-1], text)
        return zenoh.Config.from_json5(filled)
    except zenoh.ZError as exc:
        raise TelemetryError(f"{path}: bad zenoh config: {zenoh_message(exc)}") from None


def _check_tls_files(config: zenoh.Config, source: str) -> None:
    """Each TLS certificate or key file the config names exists and holds a PEM block of its
    kind (zenoh would only say, for a connecting side, that it could not connect)."""
    for name, kind in _TLS_FILES.items():
        key = f"transport/link/tls/{name}"
        value = _get(config, key)
        if value is None:
            continue
        where = f"{source}: {key} {value}"
        try:
            data = Path(str(value)).read_bytes()
        except OSError as exc:
            raise TelemetryError(f"{where}: {exc.strerror or exc}") from None
        if not _PEM[kind].search(data):
            unencrypted = " (unencrypted)" if kind == "private key" else ""
            raise TelemetryError(f"{where}: not a PEM {kind}{unencrypted}")


def build_config(
    settings: SessionSettings, environ: Mapping[str, str] | None = None
) -> zenoh.Config:
    """The zenoh configuration of ``settings`` (see the module docstring for the layers).

    Raises
    ------
    TelemetryError
        The file is missing or malformed, a placeholder is unset, a TLS file is missing or not
        PEM, or a flag's value is not a valid endpoint.
    """
    path = settings.config_path(environ)
    if path is None:
        config = zenoh.Config()
        source = "zenoh default config"
    else:
        source = str(path)
        config = _load_file(path, os.environ if environ is None else environ)
    _check_tls_files(config, source)
    pristine = zenoh.Config()
    if _get(config, "mode") is None:
        _insert(config, "mode", DEFAULT_MODE, source)
    if _get(config, "scouting/multicast/enabled") is None:
        _insert(config, "scouting/multicast/enabled", False, source)
    if _get(config, "scouting/delay") is None:
        _insert(config, "scouting/delay", DEFAULT_SCOUTING_DELAY_MS, source)
    if settings.mode is not None:
        if settings.mode not in MODES:
            raise TelemetryError(f"--mode: expected one of {', '.join(MODES)}, got {settings.mode}")
        _insert(config, "mode", settings.mode, "--mode")
    mode = _get(config, "mode")
    if settings.listen:
        _insert(config, "listen/endpoints", list(settings.listen), "--listen")
    elif mode == "peer" and _get(config, "listen/endpoints") == _get(pristine, "listen/endpoints"):
        _insert(config, "listen/endpoints", list(DEFAULT_LISTEN), source)
    if settings.connect:
        _insert(config, "connect/endpoints", list(settings.connect), "--connect")
    listen = _get(config, "listen/endpoints")
    connect = _get(config, "connect/endpoints")
    if isinstance(listen, list) and isinstance(connect, list):
        kept = [ep for ep in connect if ep not in listen]
        if kept != connect:
            _insert(config, "connect/endpoints", kept, source)
    return config


def open_session(
    settings: SessionSettings | None = None, environ: Mapping[str, str] | None = None
) -> zenoh.Session:
    """Open a zenoh session (use it as a context manager, ``with open_session(...) as s:``).

    Returns at once for a peer (no scouting delay): it connects to its endpoints in the
    background. A client returns once it has reached a router.

    Raises
    ------
    TelemetryError
        The configuration is bad or the session cannot open; the message names the config
        file and endpoints.
    """
    settings = settings or SessionSettings()
    config = build_config(settings, environ)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        why = zenoh_message(exc)
        dialled = _get(config, "connect/endpoints")
        if why.startswith("Unable to connect") and any(
            str(ep).startswith("tls/") for ep in (dialled if isinstance(dialled, list) else [])
        ):
            why += (
                " (over TLS also: the peer's certificate is not signed by root_ca_certificate or"
                " does not name the host dialled, or it refused ours)"
            )
        where = settings.describe(environ)
        raise TelemetryError(f"cannot open zenoh session ({where}): {why}") from None


def peer_count(session: zenoh.Session) -> int:
    """Peers and routers this session is connected to right now."""
    info = session.info
    return len(list(info.peers_zid())) + len(list(info.routers_zid()))


def wait_for_peers(session: zenoh.Session, timeout: float, count: int = 1) -> bool:
    """Wait up to ``timeout`` [s] for at least ``count`` connected peers or routers."""
    deadline = time.monotonic() + timeout
    while True:
        if peer_count(session) >= count:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)


def endpoints(settings: SessionSettings, environ: Mapping[str, str] | None = None) -> Sequence[str]:
    """The connect endpoints ``settings`` resolve to (for messages)."""
    try:
        value = _get(build_config(settings, environ), "connect/endpoints")
    except TelemetryError:
        return settings.connect
    return [str(v) for v in value] if isinstance(value, list) else []
