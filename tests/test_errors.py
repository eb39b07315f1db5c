# ruff: noqa: E501  (the table reads best one row a line)
"""Errors a person makes: every command answers a bad file, field, connection string, key file
or option with exactly one line on stderr naming what is wrong, exit status 2, no traceback.

One table for all the entry points (``python -m plant_sim simulate|serve|sitl|relay``,
``python -m service``, ``python -m service.telemetry watch|record|plot|config``, ``python -m
protocol.signing keygen``). Each row runs in this process, through the entry point's
``main(argv)`` (what ``python -m`` and the installed scripts call), its stdout and stderr
captured. A few rows run again as real subprocesses, through ``python -m`` and through the
installed ``marine-sim`` and ``marine-guidance`` scripts, so the interpreter's own start-up and
exit status stay covered.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import importlib.util
import io
import os
import shutil
import socket
import subprocess
import sys
import sysconfig
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

import plant_sim.__main__
import protocol.signing
import service.__main__
import service.telemetry.__main__
from tests.conftest import CYBERSHIP2, PAPER, ROOT

ROW_TIMEOUT = 30.0  # [s] per subprocess; an error must come at once, not after a run
WORKERS = 3  # subprocesses at a time (each is mostly interpreter start-up)
HAS_SIGNING = importlib.util.find_spec("protocol.signing") is not None

# The module ``python -m`` runs, and the function it calls.
ENTRY_POINTS: dict[str, Callable[[Sequence[str] | None], int]] = {
    "plant_sim": plant_sim.__main__.main,
    "service": service.__main__.main,
    "service.telemetry": service.telemetry.__main__.main,
    "protocol.signing": protocol.signing.main,
}

# (id, command line, text the one line must contain). In the command line, {d} is a directory
# of prepared files (see `_write_files`), {good} a valid short scenario, {busy} a UDP port in use.
SIM = ["plant_sim", "simulate", "--scenario"]
SERVE = ["plant_sim", "serve", "--scenario", "{good}", "--no-telemetry", "--mavlink"]
UDPIN = "udpin:127.0.0.1:0"
SVC = ["service", "--config", "{good}", "--no-telemetry", "--mavlink"]
UDPOUT = "udpout:127.0.0.1:9"
RELAY = ["plant_sim", "relay", "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9"]
TEL = ["service.telemetry"]

ROWS: list[tuple[str, list[str], str]] = [
    # plant_sim simulate: files and fields
    ("simulate: missing file", [*SIM, "{d}/nope.yaml", "--out", "{d}/o"], "nope.yaml: file not found"),
    ("simulate: not YAML", [*SIM, "{d}/broken.yaml", "--out", "{d}/o"], "not valid YAML at line 2"),
    ("simulate: unstable rate", [*SIM, "{d}/unstable.yaml", "--out", "{d}/o"], "guidance.rate: 10 Hz is unstable"),
    ("simulate: unknown field", [*SIM, "{d}/typo.yaml", "--out", "{d}/o"], "guidance.colour: unknown field"),
    ("simulate: bad vessel field", [*SIM, "{d}/badvessel_scen.yaml", "--out", "{d}/o"], "badvessel.yaml: rigid_body.m: must be positive"),
    ("simulate: --out is a file", [*SIM, "{good}", "--out", "{d}/afile"], "--out {d}/afile: not a directory"),
    ("simulate: no --scenario", ["plant_sim", "simulate", "--out", "{d}/o"], "required: --scenario"),
    # plant_sim serve: connection strings and options
    ("serve: bad connection string", [*SERVE, "bogus"], "MAVLink connection 'bogus': unsupported form"),
    ("serve: port out of range", [*SERVE, "udpin:127.0.0.1:99999"], "port must be in [0, 65535], got 99999"),
    ("serve: port in use", [*SERVE, "udpin:127.0.0.1:{busy}"], "Address already in use"),
    ("serve: --sysid 0", [*SERVE, UDPIN, "--sysid", "0"], "--sysid: expected 1..255, got 0"),
    ("serve: --ready-fd not open", [*SERVE, UDPIN, "--ready-fd", "999"], "argument --ready-fd: 999: not an open descriptor"),
    ("serve: --done-fd not open", [*SERVE, UDPIN, "--done-fd", "999"], "argument --done-fd: 999: not an open descriptor"),
    ("serve: --events-fd not open", [*SERVE, UDPIN, "--events-fd", "999"], "argument --events-fd: 999: not an open descriptor"),
    ("serve: --out is a file", [*SERVE, UDPIN, "--out", "{d}/afile"], "--out {d}/afile: not a directory"),
    ("serve: --stats in no directory", [*SERVE, UDPIN, "--stats", "{d}/nodir/s.json"], "directory {d}/nodir does not exist"),
    ("serve: --zenoh-config missing", ["plant_sim", "serve", "--scenario", "{good}", "--mavlink", UDPIN, "--zenoh-config", "{d}/none.json5"], "none.json5: zenoh config file not found"),
    ("serve: --connect not an endpoint", ["plant_sim", "serve", "--scenario", "{good}", "--mavlink", UDPIN, "--connect", "nowhere"], "--connect: Endpoints must be of the form"),
    # plant_sim sitl
    ("sitl: bad field", ["plant_sim", "sitl", "--scenario", "{d}/negdur.yaml", "--out", "{d}/o", "--no-telemetry"], "simulation.duration: must be positive"),
    ("sitl: --out is a file", ["plant_sim", "sitl", "--scenario", "{good}", "--out", "{d}/afile", "--no-telemetry"], "--out {d}/afile: not a directory"),
    ("sitl: --telemetry not an endpoint", ["plant_sim", "sitl", "--scenario", "{good}", "--out", "{d}/o", "--telemetry", "nowhere"], "--telemetry: Endpoints must be of the form"),
    # plant_sim relay
    ("relay: --listen not HOST:PORT", ["plant_sim", "relay", "--listen", "bogus", "--forward", "127.0.0.1:9"], "--listen: expected HOST:PORT"),
    ("relay: --listen in use", ["plant_sim", "relay", "--listen", "127.0.0.1:{busy}", "--forward", "127.0.0.1:9"], "cannot bind: [Errno 98]"),
    ("relay: --loss 2", [*RELAY, "--loss", "2"], "--loss: expected a probability in [0, 1]"),
    ("relay: --stats in no directory", [*RELAY, "--stats", "{d}/nodir/r.json"], "directory {d}/nodir does not exist"),
    # python -m service
    ("service: missing config", ["service", "--config", "{d}/nope.yaml", "--mavlink", UDPOUT], "nope.yaml: file not found"),
    ("service: vessel file as config", ["service", "--config", str(CYBERSHIP2), "--mavlink", UDPOUT], "guidance: missing required field"),
    ("service: bad connection string", [*SVC, "bogus"], "--mavlink: MAVLink connection 'bogus'"),
    ("service: TCP refused", [*SVC, "tcp:127.0.0.1:1"], "'tcp:127.0.0.1:1': [Errno 111] Connection refused"),
    ("service: no such serial device", [*SVC, "/dev/ttyNOPE0"], "could not open port /dev/ttyNOPE0"),
    ("service: --target-system 300", [*SVC, UDPOUT, "--target-system", "300"], "--target-system: expected an integer in [1, 255]"),
    ("service: --stats in no directory", [*SVC, UDPOUT, "--stats", "{d}/nodir/s.json"], "directory {d}/nodir does not exist"),
    ("service: --ready-fd not open", [*SVC, UDPOUT, "--ready-fd", "999"], "argument --ready-fd: 999: not an open descriptor"),
    ("service: --events-fd not a number", [*SVC, UDPOUT, "--events-fd", "x"], "argument --events-fd: expected an integer in [0, 65536], got 'x'"),
    ("service: --listen not an endpoint", ["service", "--config", "{good}", "--mavlink", UDPOUT, "--listen", "nowhere"], "--listen: Endpoints must be of the form"),
    # python -m service.telemetry
    ("telemetry watch: --vessel 300", [*TEL, "watch", "--vessel", "300"], "--vessel: expected a system id in [0, 255]"),
    ("telemetry record: --out in no directory", [*TEL, "record", "--out", "{d}/nodir/x.csv"], "directory {d}/nodir does not exist"),
    ("telemetry record: --out is a directory", [*TEL, "record", "--out", "{d}"], "is a directory, expected a CSV file name"),
    ("telemetry plot: missing file", [*TEL, "plot", "{d}/none.csv", "--out", "{d}/p"], "none.csv: file not found"),
    ("telemetry plot: not a timeseries", [*TEL, "plot", "{d}/other.csv", "--out", "{d}/p"], "header must start with t,x,y,psi"),
    ("telemetry config: --timeout 0", [*TEL, "config", "--timeout", "0"], "--timeout: expected a positive time"),
]  # fmt: skip

KEY_ROWS: list[tuple[str, list[str], str]] = [
    ("serve: key file missing", [*SERVE, UDPIN, "--signing-key", "{d}/nokey"], "signing key file '{d}/nokey': no such file"),
    ("serve: key file readable by others", [*SERVE, UDPIN, "--signing-key", "{d}/key_0644"], "permissions 0644 let group or others"),
    ("sitl: key too short", ["plant_sim", "sitl", "--scenario", "{good}", "--out", "{d}/o", "--no-telemetry", "--signing-key", "{d}/key_short"], "(a 32-byte key), got 32 characters"),
    ("service: all-zero key", [*SVC, UDPOUT, "--signing-key", "{d}/key_zero"], "the all-zero key means 'signing off'"),
    ("keygen: file exists", ["protocol.signing", "keygen", "{d}/afile"], "exists; use --force"),
]  # fmt: skip


def _write_files(d: Path) -> Path:
    """The bad (and one good) files the rows name; returns the good scenario."""
    doc = yaml.safe_load(PAPER.read_text())
    doc["vessel"] = str(CYBERSHIP2)
    doc["simulation"]["duration"] = 1.0
    doc["simulation"]["steady_window"] = [0.0, 1.0]
    good = d / "good.yaml"
    good.write_text(yaml.safe_dump(doc))

    def variant(name: str, section: str, key: str, value: object) -> None:
        v = yaml.safe_load(good.read_text())
        if section == "vessel":
            v["vessel"] = value
        else:
            v[section][key] = value
        (d / name).write_text(yaml.safe_dump(v))

    variant("unstable.yaml", "guidance", "rate", 10.0)
    variant("typo.yaml", "guidance", "colour", "red")
    variant("negdur.yaml", "simulation", "duration", -1.0)
    variant("badvessel_scen.yaml", "vessel", "", str(d / "badvessel.yaml"))
    vessel = yaml.safe_load(CYBERSHIP2.read_text())
    vessel["rigid_body"]["m"] = -5.0
    (d / "badvessel.yaml").write_text(yaml.safe_dump(vessel))
    (d / "broken.yaml").write_text("guidance: [unclosed\n")
    (d / "afile").write_text("not a directory\n")
    (d / "other.csv").write_text("a,b,c\n1,2,3\n")
    for name, text, mode in (
        ("key_0644", "ab" * 32, 0o644),
        ("key_short", "ab" * 16, 0o600),
        ("key_zero", "00" * 32, 0o600),
    ):
        (d / name).write_text(text + "\n")
        os.chmod(d / name, mode)
    return good


@dataclass(frozen=True)
class Outcome:
    """What a command printed, and its exit status."""

    code: int | str | None
    stdout: str
    stderr: str


def _in_process(args: list[str]) -> Outcome:
    """``python -m args[0] args[1:]`` without the interpreter: the entry point's ``main``. An
    exception that escapes it is what the user would see as a traceback."""
    module, argv = args[0], args[1:]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code: int | str | None = ENTRY_POINTS[module](argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code
        except Exception:
            code = None
            err.write(traceback.format_exc())
    return Outcome(code, out.getvalue(), err.getvalue())


def _subprocess(command: list[str]) -> Outcome:
    proc = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=ROW_TIMEOUT,
        cwd=ROOT,
        env={**os.environ, "ZENOH_CONFIG": ""},
    )
    return Outcome(proc.returncode, proc.stdout, proc.stderr)


@pytest.fixture(scope="module")
def fill(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """The placeholders of the rows: prepared files, a valid scenario, a UDP port in use."""
    d = tmp_path_factory.mktemp("errors")
    good = _write_files(d)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:  # a UDP port held in use
        busy.bind(("127.0.0.1", 0))
        yield {"d": str(d), "good": str(good), "busy": str(busy.getsockname()[1])}


ALL_ROWS = {row[0]: row for row in ROWS + (KEY_ROWS if HAS_SIGNING else [])}


def _row(name: str, fill: dict[str, str]) -> tuple[list[str], str]:
    _, args, text = ALL_ROWS[name]
    return [a.format(**fill) for a in args], text.format(**fill)


def _check(outcome: Outcome, expected: str) -> None:
    lines = outcome.stderr.strip().splitlines()
    assert "Traceback" not in outcome.stderr + outcome.stdout, outcome.stderr
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{outcome.stderr}"
    assert expected in lines[0], f"{expected!r} not in {lines[0]!r}"
    assert outcome.code == 2, (outcome.code, lines[0])


@pytest.fixture
def no_zenoh_config(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ZENOH_CONFIG", "")


@pytest.mark.usefixtures("no_zenoh_config")
@pytest.mark.parametrize("name", [row[0] for row in ROWS])
def test_a_mistake_gives_one_line_naming_it_and_exit_status_2(fill, name):
    args, expected = _row(name, fill)
    _check(_in_process(args), expected)


@pytest.mark.usefixtures("no_zenoh_config")
@pytest.mark.skipif(not HAS_SIGNING, reason="no --signing-key yet (protocol.signing)")
@pytest.mark.parametrize("name", [row[0] for row in KEY_ROWS])
def test_a_bad_key_file_gives_one_line_naming_it_and_exit_status_2(fill, name):
    args, expected = _row(name, fill)
    _check(_in_process(args), expected)


def test_output_errors_come_before_the_run(fill):
    """A bad --out fails at once: the scenario is not simulated first (a 400 s run took 3 s of
    CPU before its outputs hit the file in the way)."""
    outcome = _in_process(_row("simulate: --out is a file", fill)[0])
    assert outcome.stdout == ""  # no summary: nothing ran
    outcome = _in_process(_row("sitl: --out is a file", fill)[0])
    assert "vehicle and guidance service" not in outcome.stdout  # no process was started


def _script(name: str) -> str:
    """The installed console script ``name`` (pyproject's [project.scripts]), or skip."""
    path = Path(sysconfig.get_path("scripts")) / name
    found = str(path) if path.is_file() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed (pip install -e .)")
    return found


# Rows run again as real processes: one per ``python -m`` module, and each installed script.
SUBPROCESS_ROWS = [
    ("python -m", "simulate: missing file"),
    ("python -m", "relay: --loss 2"),
    ("python -m", "service: bad connection string"),
    ("python -m", "telemetry plot: missing file"),
    ("python -m", "keygen: file exists"),
    ("marine-sim", "simulate: not YAML"),
    ("marine-sim", "serve: --sysid 0"),
    ("marine-guidance", "service: --target-system 300"),
]


@pytest.mark.slow  # interpreter start-ups
def test_the_installed_commands_give_the_same_one_line(fill):
    commands = []
    for how, name in SUBPROCESS_ROWS:
        if name not in ALL_ROWS:
            continue
        args, expected = _row(name, fill)
        prefix = [sys.executable, "-m", args[0]] if how == "python -m" else [_script(how)]
        commands.append((f"{how}: {name}", [*prefix, *args[1:]], expected))
    with concurrent.futures.ThreadPoolExecutor(WORKERS) as pool:
        outcomes = list(pool.map(lambda c: _subprocess(c[1]), commands))
    for (label, _, expected), outcome in zip(commands, outcomes, strict=True):
        try:
            _check(outcome, expected)
        except AssertionError as exc:
            raise AssertionError(f"{label}: {exc}") from None


EXIT_WITH_A_THREAD_LEFT = """
import sys, threading, time
from service.config.arguments import exit_process
threading.Thread(target=time.sleep, args=(30,), daemon=True).start()
print("written before the exit", end="")  # no newline: only a flush puts it out
sys.stderr.write("and this")
exit_process(3)
"""


def test_an_entry_point_that_leaves_a_thread_behind_exits_with_its_code_and_output():
    """`exit_process` with a daemon thread still running (as a telemetry thread left inside a
    zenoh call): the process ends at once with the code, what it wrote flushed."""
    done = subprocess.run(
        [sys.executable, "-c", EXIT_WITH_A_THREAD_LEFT], capture_output=True, timeout=20,
        cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 3
    assert done.stdout == b"written before the exit" and done.stderr == b"and this"
