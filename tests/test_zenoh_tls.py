"""Zenoh across hosts: mutual TLS and access control, with the configs shipped in deploy/zenoh/.

Real zenoh sessions over TLS on loopback. The vessel's session is opened from
``deploy/zenoh/vessel-tls.json5`` and the shore's from ``deploy/zenoh/shore-tls.json5``, their
placeholders filled by :func:`service.telemetry.session.build_config` from an environment
mapping and their endpoints replaced by free loopback ports, as ``--listen``/``--connect`` do.
Certificates are made here by trustme:

- ``fleet``: the fleet's CA; ``vessel-1`` (issued for 127.0.0.1), ``shore`` and ``mallory``
  (signed by the fleet's CA, a common name the vessel's access control does not know);
- ``stranger``: another CA, with its own ``vessel-1`` and ``shore`` pairs (someone who ran the
  same commands);
- ``mixed``: the fleet's ``ca.pem`` with the stranger's ``shore`` pair;
- ``impostor``: the fleet's CA, and a ``vessel-1`` certificate issued for another host.
"""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import trustme
import zenoh

from plant_sim.processes import free_tcp_port
from service.telemetry import schema
from service.telemetry.__main__ import main
from service.telemetry.client import Event, Watcher, query_config
from service.telemetry.publisher import TelemetryPublisher
from service.telemetry.session import (
    SessionSettings,
    TelemetryError,
    build_config,
    open_session,
)
from tests.conftest import ZENOH_CONFIGS

VESSEL_TLS = ZENOH_CONFIGS / "vessel-tls.json5"
SHORE_TLS = ZENOH_CONFIGS / "shore-tls.json5"
MAKE_CERTS = ZENOH_CONFIGS / "make-certs.sh"
SYSID = 1
WAIT = 5.0  # [s] longest wait for what should happen
REAL_AFTER = 20  # real samples the watcher must see after an attack before it is judged


@dataclass(frozen=True)
class Pki:
    fleet: Path
    stranger: Path
    mixed: Path
    impostor: Path


def _write(cert: trustme.LeafCert, directory: Path, name: str) -> None:
    cert.private_key_pem.write_to_path(str(directory / f"{name}.key"))
    cert.cert_chain_pems[0].write_to_path(str(directory / f"{name}.pem"))


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    base = tmp_path_factory.mktemp("pki")
    dirs = Pki(*(base / name for name in ("fleet", "stranger", "mixed", "impostor")))
    for d in (dirs.fleet, dirs.stranger, dirs.mixed, dirs.impostor):
        d.mkdir()
    fleet, stranger = trustme.CA(), trustme.CA()
    for d in (dirs.fleet, dirs.mixed, dirs.impostor):
        fleet.cert_pem.write_to_path(str(d / "ca.pem"))
    stranger.cert_pem.write_to_path(str(dirs.stranger / "ca.pem"))
    _write(
        fleet.issue_cert("127.0.0.1", "localhost", common_name="vessel-1"), dirs.fleet, "vessel-1"
    )
    _write(fleet.issue_cert("shore", common_name="shore"), dirs.fleet, "shore")
    _write(fleet.issue_cert("mallory", common_name="mallory"), dirs.fleet, "mallory")
    _write(stranger.issue_cert("127.0.0.1", common_name="vessel-1"), dirs.stranger, "vessel-1")
    _write(stranger.issue_cert("shore", common_name="shore"), dirs.stranger, "shore")
    for name in ("shore.pem", "shore.key"):
        shutil.copy(dirs.stranger / name, dirs.mixed / name)
    other_host = fleet.issue_cert("vessel2.example", common_name="vessel-1")
    _write(other_host, dirs.impostor, "vessel-1")
    return dirs


def free_port() -> int:
    return free_tcp_port()


@pytest.fixture
def port() -> int:
    return free_port()


def vessel_env(tls_dir: Path) -> dict[str, str]:
    return {"MARINE_TLS_DIR": str(tls_dir), "MARINE_SYSID": str(SYSID)}


def shore_env(tls_dir: Path, name: str = "shore") -> dict[str, str]:
    return {
        "MARINE_TLS_DIR": str(tls_dir),
        "MARINE_TLS_NAME": name,
        "MARINE_VESSEL_HOST": "127.0.0.1",
    }


def vessel_settings(port: int) -> SessionSettings:
    return SessionSettings(config_file=VESSEL_TLS, listen=(f"tls/127.0.0.1:{port}",))


def shore_settings(port: int, mode: str | None = None) -> SessionSettings:
    return SessionSettings(config_file=SHORE_TLS, connect=(f"tls/127.0.0.1:{port}",), mode=mode)


@contextmanager
def running_vessel(tls_dir: Path, port: int) -> Iterator[tuple[zenoh.Session, TelemetryPublisher]]:
    """The vessel's session, its listener on ``port``, with the guidance service's publisher."""
    problems: list[str] = []
    with (
        open_session(vessel_settings(port), vessel_env(tls_dir)) as session,
        TelemetryPublisher(
            SYSID, session=session, config={"rate": 100.0}, on_problem=problems.append
        ) as tel,
    ):
        assert tel.wait_ready(WAIT), problems
        yield session, tel


_count = itertools.count()


def real_tick(tel: TelemetryPublisher) -> None:
    tel.publish_tick({"t": next(_count) * 0.01, "x": 1.0, "origin": "vessel"})


def collect(
    watcher: Watcher,
    done: Callable[[list[Event]], bool],
    each: Callable[[], object] = lambda: None,
    timeout: float = WAIT,
) -> list[Event]:
    """The watcher's events until ``done(events)``, calling ``each`` between polls."""
    events: list[Event] = []
    deadline = time.monotonic() + timeout
    while not done(events):
        assert time.monotonic() < deadline, f"timed out; got {events[-5:]}"
        each()
        events += watcher.poll(0.01)
    return events


def samples(events: list[Event], origin: str) -> list[dict[str, Any]]:
    return [
        e.data
        for e in events
        if e.data is not None and e.data.get("origin") == origin and e.sysid == SYSID
    ]


def alive(events: list[Event], channel: str) -> bool:
    return any(e.alive for e in events if e.channel == channel)


def config_replies(session: zenoh.Session) -> list[dict[str, Any]]:
    """Every reply to a config query, from every queryable, none merged."""
    replies = session.get(
        schema.key(SYSID, schema.CONFIG),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=WAIT,
    )
    return [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def identities(session: zenoh.Session) -> list[str]:
    """The certificate common names of the session's links (what its access control sees)."""
    return sorted(link.auth_identifier or "" for link in session.info.links())


def wait_for(cond: Callable[[], bool], timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def one_line(exc: pytest.ExceptionInfo[TelemetryError]) -> str:
    text = str(exc.value)
    assert "\n" not in text and "Traceback" not in text, text
    return text


# Reading ----------------------------------------------------------------------------------


def test_watcher_with_the_fleet_ca_receives_telemetry(pki: Pki, port: int) -> None:
    with (
        running_vessel(pki.fleet, port) as (vessel, tel),
        open_session(shore_settings(port), shore_env(pki.fleet)) as shore,
        Watcher(shore) as watcher,
    ):
        assert identities(shore) == ["vessel-1"]
        assert wait_for(lambda: identities(vessel) == ["shore"]), identities(vessel)
        tel.publish_status({"mode": "TRACKING", "armed": True})
        events = collect(
            watcher,
            lambda evs: (
                len(samples(evs, "vessel")) >= 3
                and alive(evs, schema.GUIDANCE_ALIVE)
                and any(e.channel == schema.STATUS for e in evs)
            ),
            each=lambda: real_tick(tel),
        )
        status = [e.data for e in events if e.channel == schema.STATUS and e.data]
        assert status[0]["mode"] == "TRACKING"
        config = query_config(shore, SYSID, timeout=WAIT)
        assert config is not None and config["sysid"] == SYSID
        assert config["config"] == {"rate": 100.0}


def _no_certificate(port: int, pki: Pki) -> zenoh.Config:
    config = build_config(shore_settings(port), shore_env(pki.fleet))
    for key in ("connect_certificate", "connect_private_key"):
        config.insert_json5(f"transport/link/tls/{key}", "null")
    config.insert_json5("transport/link/tls/enable_mtls", "false")
    return config


REFUSED = {
    # someone who made a CA and certificates of their own: neither side trusts the other
    "stranger-ca-and-cert": lambda port, pki: build_config(
        shore_settings(port), shore_env(pki.stranger)
    ),
    # the fleet's CA (so the vessel is verified) but a certificate it did not sign
    "fleet-ca-stranger-cert": lambda port, pki: build_config(
        shore_settings(port), shore_env(pki.mixed)
    ),
    # the fleet's CA and no certificate at all: mutual TLS refuses it
    "no-cert": _no_certificate,
    # not TLS at all
    "plain-tcp": lambda port, pki: build_config(
        SessionSettings(connect=(f"tcp/127.0.0.1:{port}",), mode="client")
    ),
}


@pytest.mark.parametrize("who", sorted(REFUSED))
def test_watcher_without_a_fleet_certificate_is_refused(pki: Pki, port: int, who: str) -> None:
    with running_vessel(pki.fleet, port) as (vessel, _):
        config = REFUSED[who](port, pki)
        with pytest.raises(zenoh.ZError, match="Unable to connect"), zenoh.open(config):
            pass
        if who == "stranger-ca-and-cert":  # through the tools: one line naming the endpoint
            with pytest.raises(TelemetryError) as err:
                open_session(shore_settings(port), shore_env(pki.stranger))
            assert f"tls/127.0.0.1:{port}" in one_line(err)
        assert identities(vessel) == []


@pytest.mark.parametrize("impostor", ["impostor", "stranger"])
def test_watcher_refuses_a_vessel_it_cannot_verify(pki: Pki, port: int, impostor: str) -> None:
    """A listener whose certificate is the fleet's but for another host, or another CA's."""
    tls_dir = getattr(pki, impostor)
    with running_vessel(tls_dir, port) as (vessel, _), pytest.raises(TelemetryError) as err:
        open_session(shore_settings(port), shore_env(pki.fleet))
    assert "certificate" in one_line(err)
    assert identities(vessel) == []


def test_only_fleet_shore_certificates_may_read(pki: Pki, port: int) -> None:
    """shore reads; mallory (the fleet's CA, a common name the vessel does not know) gets
    nothing: no samples, no liveliness, no reply."""
    with (
        running_vessel(pki.fleet, port) as (vessel, tel),
        open_session(shore_settings(port), shore_env(pki.fleet)) as shore,
        open_session(shore_settings(port), shore_env(pki.fleet, "mallory")) as mallory,
        Watcher(shore) as watcher,
        Watcher(mallory) as snoop,
    ):
        # connected: TLS let it in (a fleet certificate), access control decides the rest
        assert wait_for(lambda: identities(vessel) == ["mallory", "shore"]), identities(vessel)
        collect(
            watcher,
            lambda evs: len(samples(evs, "vessel")) >= REAL_AFTER,
            each=lambda: real_tick(tel),
        )
        assert snoop.poll(0.0) == []
        assert query_config(mallory, SYSID, timeout=0.3) is None
        assert query_config(shore, SYSID, timeout=WAIT) is not None


# Spoofing ---------------------------------------------------------------------------------


def _attacker(pki: Pki, port: int, name: str, mode: str) -> zenoh.Config:
    config = build_config(shore_settings(port, mode=mode), shore_env(pki.fleet, name))
    if mode == "peer":  # a peer that also listens, and so gossips a plain TCP locator
        config.insert_json5("transport/link/protocols", '["tls", "tcp"]')
        config.insert_json5("scouting/gossip/enabled", "true")
    return config


def _declare_fakes(attacker: zenoh.Session, origin: str) -> list[Any]:
    """A liveliness token and a config queryable under vessel 1's keys (kept while returned)."""
    key = schema.key(SYSID, schema.CONFIG)
    fake = json.dumps({"sysid": SYSID, "origin": origin})
    return [
        attacker.liveliness().declare_token(schema.key(SYSID, schema.SIM_ALIVE)),
        attacker.declare_queryable(key, lambda q: q.reply(key, fake)),
    ]


def _spoof(attacker: zenoh.Session, origin: str) -> None:
    """A delete, fake telemetry, status and truth under vessel 1's keys, and a sample under
    another vessel's; all on one link, in this order."""
    fake = json.dumps({"t": 0.0, "x": 1e6, "origin": origin, "mode": "FAKE"})
    attacker.delete(schema.key(SYSID, schema.TELEMETRY))
    for channel in (schema.TELEMETRY, schema.STATUS, schema.SIM_STATE):
        attacker.put(schema.key(SYSID, channel), fake)
    attacker.put(schema.key(2, schema.TELEMETRY), fake)


@pytest.mark.parametrize(
    ("name", "mode", "allowed"),
    [
        pytest.param("vessel-1", "client", True, id="vessel-cert-allowed"),
        pytest.param("vessel-1", "peer", True, id="vessel-cert-peer-allowed"),
        pytest.param("shore", "client", False, id="shore-cert-denied"),
        pytest.param("mallory", "client", False, id="unknown-cn-denied"),
        pytest.param("mallory", "peer", False, id="unknown-cn-peer-denied"),
    ],
)
def test_only_the_vessel_may_publish_under_its_keys(
    pki: Pki, port: int, name: str, mode: str, allowed: bool
) -> None:
    """A spoofer keeps publishing fakes while the watcher gets the vessel's real samples."""
    with (
        running_vessel(pki.fleet, port) as (_, tel),
        open_session(shore_settings(port), shore_env(pki.fleet)) as shore,
        Watcher(shore) as watcher,
        zenoh.open(_attacker(pki, port, name, mode)) as attacker,
    ):
        events = collect(watcher, lambda evs: alive(evs, schema.GUIDANCE_ALIVE))
        declared = _declare_fakes(attacker, name)
        if allowed:  # the vessel's own certificate: its samples, token and queryable get through
            events += collect(
                watcher,
                lambda evs: (
                    {e.channel for e in evs if e.data and e.data.get("origin") == name}
                    == {schema.TELEMETRY, schema.STATUS, schema.SIM_STATE}
                    and alive(evs, schema.SIM_ALIVE)
                ),
                each=lambda: _spoof(attacker, name),
            )
            assert wait_for(lambda: len(config_replies(shore)) == 2), config_replies(shore)
        else:  # the fakes are dropped where they enter the vessel's session
            _spoof(attacker, name)
            if name == "shore":  # the vessel's reply: it has handled all the attacker sent
                assert any("software" in r for r in config_replies(attacker))

            def both() -> None:
                _spoof(attacker, name)
                real_tick(tel)

            events += collect(
                watcher, lambda evs: len(samples(evs, "vessel")) >= REAL_AFTER, each=both
            )
            assert not [e for e in events if e.data and e.data.get("origin") == name]
            assert not alive(events, schema.SIM_ALIVE)
            assert watcher.bad_samples == 0  # no delete got through either
            replies = config_replies(shore)
            assert [r.get("software") for r in replies] == ["marine-guidance"], replies
        # never another vessel's key, and no one reached the watcher directly
        assert not [e for e in events if e.sysid != SYSID]
        assert identities(shore) == ["vessel-1"]
        del declared


# Configuration errors ---------------------------------------------------------------------


def test_tls_config_errors_give_one_line(
    pki: Pki, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "ca.pem").write_text("not a certificate\n")
    shutil.copy(pki.fleet / "shore.pem", tmp_path / "shore.pem")
    shutil.copy(pki.fleet / "shore.pem", tmp_path / "shore.key")  # a certificate, not a key
    cases: list[tuple[SessionSettings, Mapping[str, str], tuple[str, ...]]] = [
        (
            SessionSettings(config_file=SHORE_TLS),
            {},
            ("shore-tls.json5", "MARINE_TLS_DIR", "MARINE_TLS_NAME", "MARINE_VESSEL_HOST"),
        ),
        (
            SessionSettings(config_file=VESSEL_TLS),
            {"MARINE_TLS_DIR": str(pki.fleet), "MARINE_SYSID": ""},
            ("vessel-tls.json5", "MARINE_SYSID"),
        ),
        (
            SessionSettings(config_file=SHORE_TLS),
            shore_env(pki.fleet, "nobody"),
            ("connect_certificate", str(pki.fleet / "nobody.pem"), "No such file"),
        ),
        (
            SessionSettings(config_file=SHORE_TLS),
            shore_env(tmp_path),
            ("root_ca_certificate", str(tmp_path / "ca.pem"), "not a PEM certificate"),
        ),
        (
            SessionSettings(config_file=VESSEL_TLS),
            {"MARINE_TLS_DIR": str(pki.fleet), "MARINE_SYSID": "7"},
            ("listen_certificate", "vessel-7.pem", "No such file"),
        ),
    ]
    for settings, environ, named in cases:
        with pytest.raises(TelemetryError) as err:
            build_config(settings, environ)
        text = one_line(err)
        assert all(n in text for n in named), (named, text)
    (tmp_path / "ca.pem").write_bytes((pki.fleet / "ca.pem").read_bytes())
    with pytest.raises(TelemetryError) as err:
        build_config(SessionSettings(config_file=SHORE_TLS), shore_env(tmp_path))
    assert "connect_private_key" in one_line(err) and "not a PEM private key" in str(err.value)
    # and through the command line: exit status 2, one line
    for name in ("MARINE_TLS_DIR", "MARINE_TLS_NAME", "MARINE_VESSEL_HOST"):
        monkeypatch.delenv(name, raising=False)
    assert main(["watch", "--zenoh-config", str(SHORE_TLS), "--duration", "1"]) == 2
    err_text = capsys.readouterr().err
    assert err_text.count("\n") == 1 and "MARINE_TLS_DIR" in err_text, err_text


# The shipped certificate script -----------------------------------------------------------


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_make_certs_script_makes_certificates_zenoh_accepts(tmp_path: Path, port: int) -> None:
    tls = tmp_path / "tls"

    def make(*args: str) -> subprocess.CompletedProcess[str]:
        cmd = ["sh", str(MAKE_CERTS), str(tls), *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False)

    for args in (("ca",), ("vessel", str(SYSID), "vessel1.example", "192.0.2.10"), ("client",)):
        done = make(*args)
        assert done.returncode == 0, done.stderr
    assert make("ca").returncode != 0  # the CA is never overwritten
    assert (tls / "ca.key").stat().st_mode & 0o077 == 0
    with (
        running_vessel(tls, port) as (_, tel),
        open_session(shore_settings(port), shore_env(tls)) as shore,
        Watcher(shore) as watcher,
    ):
        collect(watcher, lambda evs: len(samples(evs, "vessel")) >= 3, each=lambda: real_tick(tel))
