"""Helpers for tests that talk MAVLink over real UDP sockets on 127.0.0.1."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from plant_sim import processes
from plant_sim.processes import start_ready
from plant_sim.scenario import load_scenario
from protocol.mavlink import open_link
from service.core.model import rotation
from service.reporting import handler_on
from tests.conftest import CYBERSHIP2, PAPER, ROOT


def scenario_file(tmp_path: Path, name: str = "s.yaml", base: Path = PAPER, **changes: Any) -> Path:
    """The paper's scenario (or ``base``) with the vessel and actuator paths made absolute
    and overrides (``section__field=value``; None removes the field)."""
    doc = yaml.safe_load(base.read_text())
    doc["vessel"] = str(CYBERSHIP2)
    if "actuators" in doc.get("guidance", {}):
        doc["guidance"]["actuators"] = str((base.parent / doc["guidance"]["actuators"]).resolve())
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if value is None:
            doc[section].pop(field, None)
        else:
            doc[section][field] = value
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


def near_reference(
    tmp_path: Path,
    duration: float,
    name: str = "s.yaml",
    base: Path = PAPER,
    *,
    at_rest: bool = False,
    **changes: Any,
) -> Path:
    """The paper's scenario (or ``base``, the paper's with other sensors) started on the
    reference, at its velocity (``at_rest``: still, as a boat whose estimator does not know
    its velocity yet), with the observer at b(0): the steady state within seconds (see
    tests/test_sitl.py)."""
    paper = load_scenario(PAPER)
    ref = paper.guidance.reference(0.0)
    nu = rotation(ref.pos[2]).T @ np.asarray(ref.vel)
    settings: dict[str, Any] = {
        "simulation__duration": duration,
        "simulation__initial_state": {
            "eta": [float(v) for v in ref.pos],
            "nu": [0.0, 0.0, 0.0] if at_rest else [float(v) for v in nu],
        },
        "guidance__initial_b_hat": [float(v) for v in load_scenario(base).disturbance()(0.0)],
        "simulation__steady_window": [min(10.0, duration / 2), duration],
    }
    return scenario_file(tmp_path, name, base, **(settings | changes))


def receive(link: Any, kind: str, timeout: float = 2.0) -> Any:
    """The next message of type ``kind`` on a link from `protocol.mavlink.open_link`."""
    end = time.monotonic() + timeout
    while (remaining := end - time.monotonic()) > 0:
        select.select([link.fd], [], [], remaining)
        while (msg := link.recv_msg()) is not None:
            if msg.get_type() == kind:
                return msg
    raise AssertionError(f"no {kind} within {timeout} s")


class Events:
    """A child's ``--events-fd`` pipe: the milestones it reports (JSON lines), read as they
    come, so a test waits for what happened by name instead of matching its log's words.

    Create it, pass it to `start`, then `wait_for` names; `close` after the child ended.
    """

    def __init__(self) -> None:
        self._r, self._w = os.pipe()
        self.seen: list[dict[str, Any]] = []
        self._partial = b""
        self._eof = False

    @property
    def write_fd(self) -> int:
        """The end the child inherits (``--events-fd``)."""
        return self._w

    def started(self) -> None:
        """The child holds the write end now: ours is closed, so its exit reads as EOF."""
        if self._w >= 0:
            os.close(self._w)
            self._w = -1

    def _read(self, timeout: float) -> None:
        """Take in what the pipe holds (waiting up to ``timeout`` [s] for the first bytes)."""
        while not self._eof:
            readable, _, _ = select.select([self._r], [], [], max(0.0, timeout))
            if not readable:
                return
            timeout = 0.0
            data = os.read(self._r, 65536)
            if not data:
                self._eof = True
                return
            lines = (self._partial + data).split(b"\n")
            self._partial = lines.pop()
            self.seen.extend(json.loads(line) for line in lines if line)

    def names(self) -> list[str]:
        """The milestones so far, in order (reads what is waiting)."""
        self._read(0.0)
        return [e["event"] for e in self.seen]

    def wait_for(self, name: str, timeout: float, after: int = 0) -> dict[str, Any]:
        """The first milestone ``name`` reported at index ``after`` or later (waiting for it up
        to ``timeout`` [s]); AssertionError naming what came instead."""
        deadline = time.monotonic() + timeout
        while True:
            self._read(0.0)
            for event in self.seen[after:]:
                if event["event"] == name:
                    return event
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._eof:
                why = "the process ended" if self._eof else f"within {timeout:g} s"
                raise AssertionError(f"no {name!r} milestone ({why}); got {self.names()}")
            select.select([self._r], [], [], remaining)

    def close(self) -> None:
        self.started()
        if self._r >= 0:
            os.close(self._r)
            self._r = -1


def start(args: list[str], log: Path, events: Events | None = None) -> subprocess.Popen[bytes]:
    """Start ``python -m ...`` with output to ``log`` (and milestones to ``events``)."""
    fh = log.open("wb")
    fds = () if events is None else (events.write_fd,)
    extra = [] if events is None else ["--events-fd", str(events.write_fd)]
    proc = subprocess.Popen(
        [sys.executable, "-m", *args, *extra],
        stdout=fh,
        stderr=subprocess.STDOUT,
        cwd=ROOT,
        pass_fds=fds,
    )
    if events is not None:
        events.started()
    return proc


def start_when_ready(args: list[str], log: Path, what: str) -> subprocess.Popen[bytes]:
    """Start ``python -m ...`` with output to ``log`` and wait for its ``--ready-fd`` word."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log.open("wb") as fh:
        return start_ready([sys.executable, "-m", *args], fh, env, what)


def stop(proc: subprocess.Popen[bytes], timeout: float = 5.0) -> int:
    """SIGTERM then SIGKILL; return the exit status."""
    return processes.stop(proc, signal.SIGTERM, timeout)


class Peer:
    """The test's end of a MAVLink link (sends to the process under test)."""

    def __init__(self, connection: str, system: int = 1, component: int = 191) -> None:
        self.link = open_link(connection, source_system=system, source_component=component)
        self.mav = self.link.mav

    def send(self, msg: Any) -> None:
        self.mav.send(msg)

    def heartbeat(self) -> None:
        from protocol.mavlink import dialect

        self.send(
            self.mav.heartbeat_encode(
                dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
        )

    def wait_for(
        self,
        kind: str,
        timeout: float = 5.0,
        where: Callable[[Any], bool] | None = None,
        poke: Callable[[], None] | None = None,
    ) -> Any:
        """The next message of ``kind`` (matching ``where``) within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        next_poke = 0.0
        while time.monotonic() < deadline:
            if poke is not None and time.monotonic() >= next_poke:
                poke()
                next_poke = time.monotonic() + 0.2
            msg = self.link.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() == kind and (where is None or where(msg)):
                return msg
        raise AssertionError(f"no {kind} within {timeout} s")

    def collect(self, seconds: float) -> list[Any]:
        """Everything received during ``seconds``."""
        out = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            msg = self.link.recv_match(blocking=True, timeout=0.02)
            if msg is not None:
                out.append(msg)
        return out

    def close(self) -> None:
        self.link.close()


class _Lines(logging.Handler):
    def __init__(self, lines: list[str]) -> None:
        super().__init__(logging.DEBUG)
        self.lines = lines
        self.setFormatter(logging.Formatter("%(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


@contextlib.contextmanager
def log_lines(name: str = "guidance") -> Iterator[list[str]]:
    """The lines logger ``name`` writes meanwhile, as ``name: message`` (an in-thread service's
    log, read while it runs; pytest's caplog covers only the test's own thread's records at
    the end)."""
    lines: list[str] = []
    with handler_on(logging.getLogger(name), _Lines(lines), logging.DEBUG):
        yield lines
