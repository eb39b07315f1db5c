"""Tests of the guidance service (``python -m service``) over real UDP sockets on 127.0.0.1.

A tiny vehicle (:class:`Vehicle`) listens on a free port, sends HEARTBEAT and ODOMETRY as
system 1, component 1, answers ARM with COMMAND_ACK and records what the service sends. The
service runs in a thread through :class:`service.runtime.GuidanceService`, or as a subprocess
for the signal and command-line tests. Every wait is bounded, and every test stops what it
started.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from protocol.mapping import (
    decode_force_setpoint,
    decode_guidance_status,
    decode_odometry,
    encode_odometry,
    usec_from_seconds,
)
from protocol.mavlink import bound_address, dialect, new_mav, open_link, peer_binding
from protocol.types import ForceSetpoint, GuidanceMode, GuidanceSetpointFlags, VesselState
from service.__main__ import main as cli_main
from service.config.guidance import GuidanceConfig, load_guidance
from service.link import LinkSettings
from service.runtime import (
    EARLY_TICK_WINDOW,
    GuidanceService,
    ServiceOptions,
    TickTiming,
)
from tests import independent as ind
from tests.conftest import CYBERSHIP2, PAPER, ROOT
from tests.sitl_helpers import log_lines

VEHICLE_SYSTEM = 1
VEHICLE_COMPONENT = dialect.MAV_COMP_ID_AUTOPILOT1
SERVICE_COMPONENT = dialect.MAV_COMP_ID_ONBOARD_COMPUTER
STATE_PERIOD = 0.01  # [s] ODOMETRY interval of the real-time vehicle
HEARTBEAT_PERIOD = 0.2  # [s] the test vehicle's HEARTBEAT interval (quicker than 1 Hz)
LOCKSTEP_RESEND = 0.05  # [s] wall time before the lockstep vehicle repeats its state
POSE = (1.0, 1.0, 0.5)  # [m, m, rad] the test vehicle holds this pose
NU = (0.2, 0.0, 0.0)  # [m/s, m/s, rad/s] ... and reports this velocity
STARTUP = 15.0  # [s] bound on a subprocess's start (imports, config)


# The test vehicle -----------------------------------------------------------------------------


@dataclass
class Received:
    """A message from the service and when it arrived [s, monotonic]."""

    t: float
    msg: Any


class Vehicle:
    """A minimal MAVLink vehicle on ``udpin:127.0.0.1:0`` (system 1, component 1).

    Real time: HEARTBEAT every `HEARTBEAT_PERIOD` while ``heartbeats`` is set, ODOMETRY of
    the pose `POSE` and velocity ``nu`` every `STATE_PERIOD` while ``streaming`` is set.
    Lockstep (``lockstep_states=N``): state ``k`` at time ``k T``, sent twice back to back and
    repeated every `LOCKSTEP_RESEND` until a setpoint with that state time arrives; the
    answer to state ``drop_answer`` is ignored once (as if lost); stops after ``N`` states.
    """

    def __init__(
        self,
        *,
        armed: bool = False,
        heartbeats: bool = True,
        streaming: bool = False,
        ack_results: tuple[int, ...] = (dialect.MAV_RESULT_ACCEPTED,),
        lockstep_states: int | None = None,
        period: float = 0.01,
        drop_answer: int | None = None,
    ) -> None:
        self.link = open_link(
            "udpin:127.0.0.1:0", source_system=VEHICLE_SYSTEM, source_component=VEHICLE_COMPONENT
        )
        host, port = bound_address(self.link)
        self.connection = f"udpout:{host}:{port}"
        self.armed = armed
        self.heartbeats = heartbeats
        self.streaming = streaming
        self.nu = NU
        self.ack_results = list(ack_results)  # one per ARM command; the last one repeats
        self.lockstep_states = lockstep_states
        self.period = period
        self.drop_answer = drop_answer
        self.k = 0  # lockstep: index of the current state
        self.answered: list[int] = []  # lockstep: seq that advanced each state
        self.received: list[Received] = []
        self.last_state_sent = -math.inf  # [s] monotonic
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="test-vehicle", daemon=True)
        self._thread.start()

    # Test-side API

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.link.close()
        assert not self._thread.is_alive()

    def send(self, msg: Any) -> None:
        with self._lock:
            self.link.mav.send(msg)

    def send_raw(self, data: bytes) -> None:
        with self._lock:
            peer = peer_binding(self.link).peer
            if peer is not None:
                self.link.port.sendto(data, peer)

    def state(self, time_s: float) -> VesselState:
        return VesselState(time_s, *POSE, *self.nu)

    def messages(self, kind: str) -> list[Received]:
        with self._lock:
            return [r for r in self.received if r.msg.get_type() == kind]

    def setpoints(self) -> list[tuple[float, ForceSetpoint, Any]]:
        return [
            (r.t, decode_force_setpoint(r.msg, own_system=1, own_component=1), r.msg)
            for r in self.messages("GUIDANCE_FORCE_SETPOINT")
        ]

    # The vehicle's loop

    def _loop(self) -> None:
        next_heartbeat = 0.0
        next_state = 0.0
        fd = self.link.fd
        while not self._stop.is_set():
            now = time.monotonic()
            # udpin sends only to the peer, once the service's HEARTBEAT has proven it
            if peer_binding(self.link).peer is not None:
                if self.heartbeats and now >= next_heartbeat:
                    next_heartbeat = now + HEARTBEAT_PERIOD
                    self._heartbeat()
                if self.lockstep_states is None:
                    if self.streaming and now >= next_state:
                        next_state = max(next_state + STATE_PERIOD, now)
                        self._send_state(self.state(now - self._t0))
                elif self.k < self.lockstep_states and now - self.last_state_sent >= (
                    LOCKSTEP_RESEND
                ):
                    self._send_lockstep_state()
            readable, _, _ = select.select([fd], [], [], 0.002)
            if readable:
                while (msg := self.link.recv_msg()) is not None:
                    self._on_message(msg, time.monotonic())

    def _heartbeat(self) -> None:
        base_mode = dialect.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        self.send(
            self.link.mav.heartbeat_encode(
                dialect.MAV_TYPE_SURFACE_BOAT,
                dialect.MAV_AUTOPILOT_GENERIC,
                base_mode,
                0,
                dialect.MAV_STATE_ACTIVE,
            )
        )

    def _send_state(self, state: VesselState) -> None:
        self.send(encode_odometry(self.link.mav, state))
        self.last_state_sent = time.monotonic()

    def _send_lockstep_state(self) -> None:
        state = self.state(self.k * self.period)
        self._send_state(state)
        self._send_state(state)  # an immediate duplicate must not be answered twice

    def _on_message(self, msg: Any, now: float) -> None:
        with self._lock:
            self.received.append(Received(now, msg))
        kind = msg.get_type()
        if kind == "COMMAND_LONG" and msg.command == dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.send(  # the state rate the service asks for: granted, as an autopilot does
                self.link.mav.command_ack_encode(
                    msg.command, dialect.MAV_RESULT_ACCEPTED, 0, 0,
                    msg.get_srcSystem(), msg.get_srcComponent(),
                )
            )  # fmt: skip
        elif kind == "COMMAND_LONG" and msg.command == dialect.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self.ack_results.pop(0) if len(self.ack_results) > 1 else self.ack_results[0]
            if result == dialect.MAV_RESULT_ACCEPTED:
                self.armed = msg.param1 == 1.0
            self.send(
                self.link.mav.command_ack_encode(
                    msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )
        elif kind == "GUIDANCE_FORCE_SETPOINT" and self.lockstep_states is not None:
            current = usec_from_seconds(self.k * self.period)
            if msg.state_time_usec != current or self.k >= self.lockstep_states:
                return
            if self.k == self.drop_answer:
                self.drop_answer = None  # lost once; the repeated state will get it again
                return
            self.answered.append(msg.seq)
            self.k += 1
            if self.k < self.lockstep_states:
                self._send_lockstep_state()


# Helpers ----------------------------------------------------------------------------------------


def wait_until(condition: Callable[[], Any], timeout: float, interval: float = 0.01) -> Any:
    """Poll ``condition`` until it is truthy (returned) or ``timeout`` [s] passes (None)."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


@pytest.fixture(scope="module")
def config() -> GuidanceConfig:
    return load_guidance(PAPER)


@pytest.fixture
def vehicles() -> Iterator[Callable[..., Vehicle]]:
    """Factory of test vehicles, all closed at the end of the test."""
    made: list[Vehicle] = []

    def make(**kwargs: Any) -> Vehicle:
        v = Vehicle(**kwargs)
        made.append(v)
        return v

    yield make
    for v in made:
        v.close()


@contextlib.contextmanager
def serving(
    config: GuidanceConfig, vehicle: Vehicle, **options: Any
) -> Iterator[tuple[GuidanceService, list[str]]]:
    """The service in a thread against ``vehicle``; its log lines are collected."""
    service = GuidanceService(config, LinkSettings(vehicle.connection), ServiceOptions(**options))
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), name="service", daemon=True)
    thread.start()
    try:
        with log_lines() as lines:
            yield service, lines
    finally:
        stop.set()
        thread.join(5.0)
        service.close()
        assert not thread.is_alive()


def arm_commands(vehicle: Vehicle) -> list[Received]:
    """The ARM/DISARM COMMAND_LONGs the vehicle received (not the state rate request)."""
    return [
        r
        for r in vehicle.messages("COMMAND_LONG")
        if r.msg.command == dialect.MAV_CMD_COMPONENT_ARM_DISARM
    ]


def tracking_setpoints(vehicle: Vehicle) -> list[tuple[float, ForceSetpoint, Any]]:
    return [s for s in vehicle.setpoints() if not s[1].failsafe]


def statustexts(vehicle: Vehicle, severity: int) -> list[str]:
    return [r.msg.text for r in vehicle.messages("STATUSTEXT") if r.msg.severity == severity]


# Real time ------------------------------------------------------------------------------------


@pytest.mark.slow  # on the wall clock
def test_waits_for_vehicle_heartbeat_then_arms(config, vehicles):
    vehicle = vehicles(
        heartbeats=False,
        streaming=True,
        ack_results=(dialect.MAV_RESULT_DENIED, dialect.MAV_RESULT_ACCEPTED),
    )
    with serving(config, vehicle) as (service, lines):
        hb = wait_until(lambda: vehicle.messages("HEARTBEAT"), 2.0)
        assert hb, "no HEARTBEAT from the service"
        msg = hb[0].msg
        assert (msg.type, msg.autopilot) == (
            dialect.MAV_TYPE_ONBOARD_CONTROLLER,
            dialect.MAV_AUTOPILOT_INVALID,
        )
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, SERVICE_COMPONENT)
        time.sleep(0.4)  # states flow, but no vehicle heartbeat: nothing may happen
        assert vehicle.messages("COMMAND_LONG") == []  # no arming, no state rate request
        assert vehicle.setpoints() == []
        assert service.session.phase.mode == GuidanceMode.WAITING_FOR_VEHICLE

        vehicle.heartbeats = True
        commands = wait_until(lambda: len(arm_commands(vehicle)) >= 2, 2.0)
        assert commands, "the ARM command was not retried after DENIED"
        first, second = arm_commands(vehicle)[:2]
        for r in (first, second):
            assert r.msg.command == dialect.MAV_CMD_COMPONENT_ARM_DISARM
            assert r.msg.param1 == 1.0
            assert (r.msg.target_system, r.msg.target_component) == (1, 1)
        assert (first.msg.confirmation, second.msg.confirmation) == (0, 1)
        assert 0.35 <= second.t - first.t <= 0.8  # retried every 0.5 s
        assert wait_until(lambda: service.session.vehicle.armed, 2.0)
        assert wait_until(lambda: len(tracking_setpoints(vehicle)) > 5, 2.0)
        n_commands = len(vehicle.messages("COMMAND_LONG"))
        time.sleep(0.6)
        # Arming and the state rate request are both acknowledged: no more commands.
        assert len(vehicle.messages("COMMAND_LONG")) == n_commands
    assert sum("DENIED" in line for line in lines) == 1, lines
    assert any("accepted" in line for line in lines)


@pytest.mark.slow  # on the wall clock
def test_no_arm_option_sends_no_command(config, vehicles):
    vehicle = vehicles(streaming=True)
    with serving(config, vehicle, arm=False) as (service, _):
        assert wait_until(lambda: len(vehicle.setpoints()) > 20, 3.0)
        assert arm_commands(vehicle) == []
        assert not service.session.vehicle.armed
        # A disarmed vehicle applies no force, so the service commands none.
        assert all(sp.surge == sp.sway == sp.yaw == 0.0 for _, sp, _ in vehicle.setpoints())


@pytest.mark.slow  # on the wall clock
def test_setpoints_at_the_configured_rate_with_context(config, vehicles):
    vehicle = vehicles(armed=True, streaming=True)
    timings: list[TickTiming] = []
    with serving(config, vehicle) as (service, _):
        service.on_tick.append(lambda out, now, timing: timings.append(timing))
        assert wait_until(lambda: tracking_setpoints(vehicle), 3.0)
        t_start = time.monotonic()
        time.sleep(1.0)
        t_end = time.monotonic()
        window = [s for s in vehicle.setpoints() if t_start <= s[0] < t_end]
        statuses = [decode_guidance_status(r.msg) for r in vehicle.messages("GUIDANCE_STATUS")]
    assert 70 <= len(window) <= 115, f"{len(window)} setpoints in 1 s at {config.rate:g} Hz"
    seqs = [sp.seq for _, sp, _ in vehicle.setpoints()]
    assert all(b > a for a, b in itertools.pairwise(seqs))
    sent_times = {usec_from_seconds(sp.state_time_s) for _, sp, _ in window}
    assert len(sent_times) > 0.5 * len(window)  # fresh states are used
    for _, sp, msg in window:
        assert not sp.failsafe
        assert (msg.target_system, msg.target_component) == (1, 1)
        assert msg.flags & GuidanceSetpointFlags.CONTEXT
        ctx = sp.context
        assert ctx is not None
        # The reference position is the configured ellipse at some time t >= 0 (psi_d = w t).
        t_ref = ctx.ref_psi / 0.02
        ref = config.reference(t_ref)
        assert ref.pos[0] == pytest.approx(ctx.ref_x, abs=1e-5)
        assert ref.pos[1] == pytest.approx(ctx.ref_y, abs=1e-5)
        # ... and the force is eq. 26 (independent matrix form, paper gains typed in) at the
        # state the vehicle sent, that reference and the estimate the context carries.
        b_hat = np.array([ctx.bhat_surge, ctx.bhat_sway, ctx.bhat_yaw])
        sent = decode_odometry(encode_odometry(new_mav(1, 1), vehicle.state(sp.state_time_s)))
        iref = ind.Reference(np.array(ref.pos), np.array(ref.vel), np.array(ref.acc))
        expected = ind.law(
            ind.PAPER_C1, ind.PAPER_C2, np.array([sent.x, sent.y, sent.psi]),
            np.array([sent.u, sent.v, sent.r]), iref, b_hat,
        )  # fmt: skip
        got = (sp.surge, sp.sway, sp.yaw)
        assert got == pytest.approx(tuple(expected), rel=1e-4, abs=1e-3), "tau is not eq. 26"
    assert any(s.mode == GuidanceMode.TRACKING for s in statuses)
    # Hooks see every tick; lateness is measured against the deadline: a tick runs at most
    # EARLY_TICK_WINDOW before it, when a fresh state is already in.
    assert len(timings) >= len(window)
    assert all(t.lateness >= -EARLY_TICK_WINDOW and t.state_age >= 0.0 for t in timings)
    assert service.timing.count == len(timings)
    assert float(service.timing.lateness().max()) < 0.5


@pytest.mark.slow  # on the wall clock
@pytest.mark.slow  # on the wall clock
def test_malformed_odometry_is_counted_and_ignored(config, vehicles):
    vehicle = vehicles(armed=True, streaming=True)
    with serving(config, vehicle) as (service, lines):
        assert wait_until(lambda: len(tracking_setpoints(vehicle)) >= 10, 3.0)
        mav = vehicle.link.mav
        wrong_frame = encode_odometry(mav, vehicle.state(1.0e3))
        wrong_frame.frame_id = dialect.MAV_FRAME_BODY_FRD
        nan_x = encode_odometry(mav, vehicle.state(1.0e3))
        nan_x.x = math.nan
        vehicle.send(wrong_frame)
        vehicle.send(nan_x)
        vehicle.send_raw(b"\x55" * 24)  # not MAVLink at all
        n_before = len(vehicle.setpoints())

        def rejected() -> list[int]:
            return [
                decode_guidance_status(r.msg).rejected for r in vehicle.messages("GUIDANCE_STATUS")
            ]

        assert wait_until(lambda: 3 in rejected(), 2.0), rejected()
        assert max(rejected()) == 3
        assert wait_until(lambda: len(vehicle.setpoints()) >= n_before + 30, 2.0)
        assert service.session.phase.mode == GuidanceMode.TRACKING
        assert service.counters.rejected == 3
        assert not any(s.failsafe for _, s, _ in vehicle.setpoints())
    assert any("ODOMETRY.frame_id" in line for line in lines)
    assert any("ODOMETRY.x" in line for line in lines)


@pytest.mark.slow  # on the wall clock
def test_hook_exceptions_are_reported_once_and_do_not_stop_control(config, vehicles):
    vehicle = vehicles(armed=True, streaming=True)

    def broken_tick_hook(out: Any, now: float, timing: TickTiming) -> None:
        raise RuntimeError("telemetry down")

    def broken_status_hook(status: Any) -> None:
        raise RuntimeError("telemetry down")

    with serving(config, vehicle, status_rate=10.0) as (service, lines):
        service.on_tick.append(broken_tick_hook)
        service.on_status.append(broken_status_hook)
        assert wait_until(lambda: len(tracking_setpoints(vehicle)) >= 50, 3.0)

        def status_hook_failures() -> int:
            return sum(n for kind, n in service.errors.items() if "status hook" in kind)

        assert wait_until(lambda: status_hook_failures() >= 2, 2.0)
    assert sum("broken_tick_hook" in line for line in lines) == 1
    assert sum("broken_status_hook" in line for line in lines) == 1


@pytest.mark.slow  # on the wall clock
def test_overrun_skips_missed_deadlines_without_burst_or_drift(config, vehicles, monkeypatch):
    vehicle = vehicles(armed=True, streaming=True)
    period = config.period
    timings: list[TickTiming] = []
    locked: list[float] = []  # the phase lock's total shift of the grid at each tick [s]
    shift = [0.0]

    def slow_once(out: Any, now: float, timing: TickTiming) -> None:
        timings.append(timing)
        locked.append(shift[0])
        if len(timings) == 20:
            time.sleep(5.5 * period)  # the loop is stuck past several deadlines

    with serving(config, vehicle) as (service, _):
        lock = service.phase_lock
        arrival = lock.on_arrival

        def counted(*args: float) -> float:  # the lock's shifts, passed on unchanged
            step = arrival(*args)
            shift[0] += step
            return step

        monkeypatch.setattr(lock, "on_arrival", counted)
        service.on_tick.append(slow_once)
        assert wait_until(lambda: len(timings) >= 60, 3.0)
        overruns = service.counters.overruns
    late = timings[20]
    assert late.lateness > 3.0 * period
    assert late.missed >= 3
    assert late.missed == math.floor(late.lateness / period)
    assert overruns >= late.missed
    assert late.overruns >= late.missed
    # No burst: every tick after the late one is due at a deadline after the previous tick ran,
    # never at one skipped while the loop was stuck. (Not the spacing of wake-ups: on a loaded
    # machine a tick woken late can rightly be followed at once by the next, due just after.)
    for a, b in itertools.pairwise(timings[20:]):
        assert b.deadline > a.wake, (a, b)
    # No drift: the deadlines stay on the grid start + k T, moved only by the phase lock; a
    # late tick does not push it back (the sleep of 5.5 periods would show as half a period off).
    start = timings[0].deadline - locked[0]
    for t, moved in zip(timings, locked, strict=True):
        k = (t.deadline - moved - start) / period
        assert abs(k - round(k)) * period <= 1e-9, t


# Lockstep -------------------------------------------------------------------------------------


def test_lockstep_one_setpoint_per_new_state(config, vehicles):
    n_states = 60
    vehicle = vehicles(armed=True, lockstep_states=n_states, period=config.period, drop_answer=20)
    with serving(config, vehicle, lockstep=True) as (service, _):
        assert wait_until(lambda: vehicle.k >= n_states, 5.0), f"stuck at state {vehicle.k}"
        time.sleep(0.15)  # anything late would show up now
        ticks = service.counters.ticks
        resends = service.resends
        setpoints = vehicle.setpoints()
    assert ticks == n_states  # the controller ran once per state, the lost answer included
    assert resends == 1
    by_state: dict[int, list[ForceSetpoint]] = {}
    for _, sp, _ in setpoints:
        by_state.setdefault(usec_from_seconds(sp.state_time_s), []).append(sp)
    expected_times = [usec_from_seconds(k * config.period) for k in range(n_states)]
    assert sorted(by_state) == expected_times
    for k, usec in enumerate(expected_times):
        answers = by_state[usec]
        assert len(answers) == (2 if k == 20 else 1), (k, answers)
        assert all(a == answers[0] for a in answers)  # a resend is the same setpoint
        assert answers[0].time_s == pytest.approx(k * config.period)  # on the vehicle's clock
    seqs = [by_state[u][0].seq for u in expected_times]
    assert all(b == a + 1 for a, b in itertools.pairwise(seqs))
    assert vehicle.answered == seqs


# The command ----------------------------------------------------------------------------------


def _start_service(connection: str, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "service", "--config", str(PAPER), "--mavlink", connection, *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.slow  # on the wall clock
def test_signal_stops_cleanly_with_a_failsafe_setpoint(vehicles, sig):
    vehicle = vehicles(armed=True, streaming=True)
    proc = _start_service(vehicle.connection)
    try:
        assert wait_until(lambda: len(tracking_setpoints(vehicle)) >= 20, STARTUP)
        sent = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=5.0)
        elapsed = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err.decode()
    assert elapsed < 1.5
    last = wait_until(lambda: vehicle.setpoints()[-1][1].failsafe, 1.0)
    assert last, "the last setpoint was not a failsafe"
    _, final, _ = vehicle.setpoints()[-1]
    assert (final.surge, final.sway, final.yaw) == (0.0, 0.0, 0.0)
    assert final.seq > max(sp.seq for _, sp, _ in vehicle.setpoints()[:-1])
    text = err.decode()
    assert "Traceback" not in text
    assert "stopped" in text


@pytest.mark.slow  # on the wall clock
def test_bad_connection_string_subprocess():
    proc = _start_service("bogus:connection")
    try:
        out, err = proc.communicate(timeout=STARTUP)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 2
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "bogus:connection" in lines[0], lines
    assert out == b""


def _bad_config(tmp_path: Path) -> Path:
    doc = yaml.safe_load(PAPER.read_text())
    doc["vessel"] = str(CYBERSHIP2)
    doc["guidance"]["rate"] = 5.0  # unstable with the paper's gains
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--mavlink", "bogus"], "bogus"),
        (["--mavlink", "udpout:127.0.0.1:notaport"], "notaport"),
        (["--mavlink", "udpout:127.0.0.1:14550", "--status-rate", "-1"], "--status-rate"),
        (["--mavlink", "udpout:127.0.0.1:14550", "--target-system", "0"], "--target-system"),
        (["--mavlink", "udpout:127.0.0.1:14550", "--heartbeat-timeout", "0"], "--heartbeat"),
        (["--mavlink", "udpout:127.0.0.1:14550", "--state-timeout-ticks", "0"], "--state-timeout"),
        (["--mavlink", "udpout:127.0.0.1:14550", "--frobnicate"], "--frobnicate"),
    ],
)
def test_bad_options_give_one_line_and_exit_2(capsys, args, names):
    assert _cli(["--config", str(PAPER), *args]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and names in err, err


@pytest.mark.parametrize("which", ["unstable rate", "missing file"])
def test_bad_config_gives_one_line_and_exit_2(capsys, tmp_path, which):
    path = _bad_config(tmp_path) if which == "unstable rate" else tmp_path / "none.yaml"
    assert _cli(["--config", str(path), "--mavlink", "udpout:127.0.0.1:14550"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert path.name in err
    if which == "unstable rate":
        assert "guidance.rate" in err


def _cli(argv: list[str]) -> int | str | None:
    try:
        return cli_main(argv)
    except SystemExit as exc:  # argparse's own errors exit from inside parse_args
        return exc.code


def test_entry_point_logging_writes_to_the_stderr_of_the_moment(monkeypatch):
    """`reporting.configure` (what ``main`` runs) follows `sys.stderr`: an entry point run
    in-process whose thread logs after the stream it started with was closed (pytest closes
    each test's capture) neither fails the record nor loses it."""
    import io
    import logging

    from service import reporting

    root = logging.getLogger()
    # As on a fresh start: an earlier test's in-process main may have configured it already.
    monkeypatch.setattr(root, "handlers", [])
    level = root.level
    first, second = io.StringIO(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", first)
    try:
        reporting.configure()
        reporting.configure()  # once only
        assert len(root.handlers) == 1
        first.close()
        monkeypatch.setattr(sys, "stderr", second)
        logging.getLogger("guidance").warning("after the first stream closed")
        assert second.getvalue() == "guidance: after the first stream closed\n"
    finally:
        root.setLevel(level)


def test_milestones_reach_the_events_pipe_as_json_lines_and_never_block():
    """``--events-fd``: each milestone a JSON line (name, detail, the log's words); records
    without one stay off it; a pipe nobody reads fills and the rest is counted, not waited
    for; the descriptor is closed after."""
    import json
    import logging
    import os

    from service import reporting

    log = logging.getLogger("guidance")
    r, w = os.pipe()
    try:
        with reporting.events_to(w) as channel:
            assert channel is not None
            log.info("vehicle %s", "armed", extra=reporting.milestone("vehicle_armed"))
            log.warning("not a milestone")
            log.info("connected", extra=reporting.milestone("vehicle_connected", armed=True))
            lines = os.read(r, 65536).decode().splitlines()
            assert [json.loads(line)["event"] for line in lines] == [
                "vehicle_armed",
                "vehicle_connected",
            ]
            first, second = (json.loads(line) for line in lines)
            assert first["text"] == "vehicle armed" and first["logger"] == "guidance"
            assert second["armed"] is True
            log.warning("x" * 10_000, extra=reporting.milestone("problem", kind="long"))
            long = json.loads(os.read(r, 65536))
            assert long["text"] == "x" * reporting.EVENT_TEXT_LIMIT  # a line the pipe takes whole
            for _ in range(2000):  # about 200 kB: more than a pipe holds
                log.info("failsafe", extra=reporting.milestone("failsafe"))
            assert channel.lost > 0
        with pytest.raises(OSError):
            os.fstat(w)  # closed with the channel
    finally:
        os.close(r)
