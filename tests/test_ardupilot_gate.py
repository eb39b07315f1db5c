"""The physics' hold of ArduPilot's clock for the service's ticks (plant_sim.ardupilot.gate)."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest

from plant_sim.__main__ import main as plant_sim_main
from plant_sim.ardupilot.cli import build_physics
from plant_sim.ardupilot.gate import TickGate, pack_tick
from plant_sim.ardupilot.json_backend import build_servo_packet
from plant_sim.ardupilot.server import PhysicsServer
from plant_sim.ardupilot.sitl import ESTIMATE_COLUMNS, Recorder
from plant_sim.scenario import Scenario
from protocol.types import ForceSetpoint, VesselState
from service.core.reference import ReferencePoint
from service.node import TickOutput
from service.record.timeseries import Timeseries, TimeseriesWriter

HORIZON = 0.0125  # [s] a 10 ms control period and 2.5 ms


@pytest.fixture
def pipe() -> Iterator[tuple[TickGate, int]]:
    r, w = os.pipe()
    gate = TickGate(r, HORIZON, timeout=0.05)
    try:
        yield gate, w
    finally:
        gate.close()
        os.close(w)


def test_nothing_is_held_before_the_first_tick(pipe: tuple[TickGate, int]) -> None:
    gate, _ = pipe
    gate.hold(100.0)
    assert gate.counters.holds == 0


def test_a_frame_within_the_horizon_of_the_latest_tick_goes_on(
    pipe: tuple[TickGate, int],
) -> None:
    gate, w = pipe
    os.write(w, pack_tick(1.00) + pack_tick(1.01))
    gate.hold(1.01 + HORIZON)
    assert gate.latest == 1.01
    assert gate.counters.ticks == 2
    assert gate.counters.holds == 0


def test_a_frame_past_the_horizon_waits_for_the_next_tick(pipe: tuple[TickGate, int]) -> None:
    gate, w = pipe
    os.write(w, pack_tick(1.00))
    gate.timeout = 5.0
    later = threading.Timer(0.02, lambda: os.write(w, pack_tick(1.01)))
    later.start()
    start = time.monotonic()
    gate.hold(1.0 + HORIZON + 0.001)
    later.join()
    assert time.monotonic() - start >= 0.015
    assert gate.counters.holds == 1
    assert gate.counters.timeouts == 0
    assert gate.latest == 1.01


def test_a_silent_service_slows_the_run_but_never_hangs_it(pipe: tuple[TickGate, int]) -> None:
    gate, w = pipe
    os.write(w, pack_tick(1.00))
    gate.hold(2.0)
    gate.hold(2.0)
    assert gate.counters.holds == 2
    assert gate.counters.timeouts == 2


def test_nothing_is_held_once_the_writer_closed_its_end() -> None:
    r, w = os.pipe()
    gate = TickGate(r, HORIZON, timeout=5.0)
    os.write(w, pack_tick(1.00))
    os.close(w)
    start = time.monotonic()
    gate.hold(2.0)
    assert time.monotonic() - start < 1.0
    assert not gate.open
    gate.close()


def test_a_record_split_across_reads_is_put_back_together(pipe: tuple[TickGate, int]) -> None:
    gate, w = pipe
    record = pack_tick(3.25)
    os.write(w, record[:3])
    gate.hold(0.0)
    assert gate.counters.ticks == 0
    os.write(w, record[3:])
    gate.hold(0.0)
    assert gate.latest == 3.25


def test_the_horizon_must_be_a_positive_time() -> None:
    with pytest.raises(ValueError, match="tick horizon: expected a positive time"):
        TickGate(0, 0.0)


def test_the_physics_server_steps_to_the_horizon_then_holds(paper: Scenario) -> None:
    r, w = os.pipe()
    gate = TickGate(r, HORIZON, timeout=0.05)
    server = PhysicsServer(build_physics(paper), port=0, gate=gate)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ardupilot:
        ardupilot.bind(("127.0.0.1", 0))
        sender = ardupilot.getsockname()
        try:
            os.write(w, pack_tick(0.0))
            for count in range(10):  # 10 frames at 800 Hz: 12.5 ms, the horizon
                server.handle(build_servo_packet(800, count, (1500,) * 16), sender)
            assert gate.counters.holds == 0
            assert server.physics.t == pytest.approx(HORIZON)
            server.handle(build_servo_packet(800, 10, (1500,) * 16), sender)
            assert gate.counters.holds == 1  # no tick came: let through after the time-out
            assert gate.counters.timeouts == 1
            os.write(w, pack_tick(0.01))
            server.handle(build_servo_packet(800, 11, (1500,) * 16), sender)
            assert gate.counters.holds == 1
        finally:
            server.sock.close()
            gate.close()
            os.close(w)


def test_tick_flags_are_checked_in_one_line(
    paper: Scenario, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["ardupilot-physics", "--scenario", str(paper.path), "--port", "0"]
    assert plant_sim_main([*base, "--tick-horizon", "0.01"]) == 2
    assert "error: --tick-horizon: needs --tick-fd" in capsys.readouterr().err
    assert plant_sim_main([*base, "--tick-fd", "999"]) == 2
    assert "error: --tick-fd 999: not an open descriptor" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plant_sim_main([*base, "--tick-horizon", "-1", "--tick-fd", "0"])
    assert "expected a positive time in seconds, got '-1'" in capsys.readouterr().err


def test_the_delay_from_a_tick_to_the_thrust_it_changed_is_measured(paper: Scenario) -> None:
    r, w = os.pipe()
    gate = TickGate(r, HORIZON, timeout=0.05)
    server = PhysicsServer(build_physics(paper), port=0, gate=gate)
    still, ahead, turn = (1500,) * 16, (1600,) + (1500,) * 15, (1500, 1600) + (1500,) * 14
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ardupilot:
        ardupilot.bind(("127.0.0.1", 0))
        sender = ardupilot.getsockname()
        try:
            server.handle(build_servo_packet(800, 0, still), sender)  # before any tick
            os.write(w, pack_tick(0.0))
            for count, pwm in enumerate([still] * 3 + [ahead, turn], start=1):
                server.handle(build_servo_packet(800, count, pwm), sender)
            # The first change after the tick, 4 frames of 1.25 ms on; the second is not its.
            assert server.delays == pytest.approx([0.005])
            os.write(w, pack_tick(0.0075))
            for count, pwm in enumerate([turn] * 3 + [ahead], start=6):
                server.handle(build_servo_packet(800, count, pwm), sender)
            assert server.delays == pytest.approx([0.005, 0.01125 - 0.0075])  # frame 9 at 11.25 ms
            figures = server.report().figures()["tick_to_thrust"]
            assert figures["count"] == 2 and figures["max_ms"] == pytest.approx(5.0)
        finally:
            server.sock.close()
            gate.close()
            os.close(w)


def test_a_tick_report_that_cannot_be_written_is_counted_and_the_tick_still_recorded(
    tmp_path: Path,
) -> None:
    r, w = os.pipe()
    os.close(r)  # the physics has gone: writes fail with EPIPE
    writer = TimeseriesWriter(tmp_path / "estimate.csv", columns=ESTIMATE_COLUMNS)
    stop = threading.Event()
    rec = Recorder(writer, 10.0, lambda: None, stop, tick_fd=w)
    state = VesselState(1.0, 0.5, 0.2, 0.1, 0.0, 0.0, 0.0)
    out = TickOutput(
        setpoint=ForceSetpoint(1.0, 1.0, 1, 1.0, 0.0, 0.0, False),
        step=SimpleNamespace(b_hat=(0.1, 0.2, 0.3)),  # type: ignore[arg-type]
        reference=ReferencePoint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        reference_time=0.0,
        state=state,
    )
    try:
        previous = signal.signal(signal.SIGPIPE, signal.SIG_IGN)  # as Python starts
        rec(out, 1.0, None)  # type: ignore[arg-type]
    finally:
        signal.signal(signal.SIGPIPE, previous)
        writer.close()
        os.close(w)
    assert rec.tick_reports_lost == 1
    assert rec.rows == 1
    assert len(Timeseries.read_csv(tmp_path / "estimate.csv")) == 1
