"""Through a standard router: MAVProxy (default ardupilotmega dialect, headless) relays between
the vehicle and the guidance service, and the project's messages cross it both ways."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from plant_sim.processes import free_udp_port
from plant_sim.simulate import simulate
from protocol import mapping
from protocol.types import ForceSetpoint, GuidanceMode, GuidanceStatus, GuidanceStatusFlags
from service.record.timeseries import Timeseries
from tests.sitl_helpers import Peer, scenario_file, start, stop

pytestmark = pytest.mark.slow  # MAVProxy and SITL subprocesses

MAVPROXY = shutil.which("mavproxy.py")  # installed by the README's test command


@pytest.fixture
def mavproxy(tmp_path):
    """MAVProxy with master udpout:127.0.0.1:PV and output udpin:127.0.0.1:PS."""
    assert MAVPROXY is not None, "MAVProxy missing: pip install --no-deps mavproxy pyserial"
    pv, ps = free_udp_port(), free_udp_port()
    proc = subprocess.Popen(
        [sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{pv}", f"--out=udpin:127.0.0.1:{ps}",
         "--daemon", "--non-interactive", "--nowait", f"--state-basedir={tmp_path}"],
        stdout=(tmp_path / "mavproxy.log").open("wb"), stderr=subprocess.STDOUT, cwd=tmp_path,
    )  # fmt: skip
    try:
        yield pv, ps
    finally:
        stop(proc)


def _status(seq: int) -> GuidanceStatus:
    return GuidanceStatus(
        float(seq), GuidanceMode.TRACKING, GuidanceStatusFlags.ARMED,
        0.0078125, -0.015625, 0.00390625, 1.25, -0.5, 0.25,  # exact in float32
        0, 0.00390625, seq, 0,
    )  # fmt: skip


def test_project_messages_cross_mavproxy_both_ways(mavproxy):
    pv, ps = mavproxy
    vehicle_side = Peer(f"udpin:127.0.0.1:{pv}", system=1, component=1)
    service_side = Peer(f"udpout:127.0.0.1:{ps}", system=1, component=191)
    try:
        # MAVProxy heartbeats its master; the service side makes itself known by sending.
        vehicle_side.wait_for("HEARTBEAT", timeout=15.0)
        sp = ForceSetpoint(1.5, 1.25, 7, 2.5, -1.25, 0.5, failsafe=False)
        to_vehicle = mapping.encode_force_setpoint(
            service_side.mav, sp, target_system=1, target_component=1
        )
        got = vehicle_side.wait_for(
            "GUIDANCE_FORCE_SETPOINT", timeout=10.0, poke=lambda: service_side.send(to_vehicle)
        )
        assert mapping.decode_force_setpoint(got, own_system=1, own_component=1) == sp
        status = mapping.encode_guidance_status(service_side.mav, _status(3))
        got = vehicle_side.wait_for(
            "GUIDANCE_STATUS", timeout=5.0, poke=lambda: service_side.send(status)
        )
        assert mapping.decode_guidance_status(got) == _status(3)
        # And back: from the vehicle side through MAVProxy to the service side.
        back = mapping.encode_guidance_status(vehicle_side.mav, _status(4))
        got = service_side.wait_for(
            "GUIDANCE_STATUS",
            timeout=10.0,
            where=lambda m: m.ticks == 4,
            poke=lambda: (vehicle_side.send(back), service_side.heartbeat()),
        )
        assert mapping.decode_guidance_status(got) == _status(4)
        sp2 = ForceSetpoint(2.0, 2.0, 9, -3.0, 0.0, 1.0, failsafe=False)
        back_sp = mapping.encode_force_setpoint(
            vehicle_side.mav, sp2, target_system=1, target_component=191
        )
        got = service_side.wait_for(
            "GUIDANCE_FORCE_SETPOINT", timeout=10.0, poke=lambda: vehicle_side.send(back_sp)
        )
        assert mapping.decode_force_setpoint(got) == sp2
    finally:
        vehicle_side.close()
        service_side.close()


def test_lockstep_sitl_through_mavproxy(mavproxy, tmp_path, paper):
    """The vehicle and the service talk only through MAVProxy; the run matches in-process."""
    import dataclasses

    pv, ps = mavproxy
    duration = 20.0
    scen = scenario_file(
        tmp_path, simulation__duration=duration, simulation__steady_window=[10.0, 20.0]
    )
    out = tmp_path / "out"
    vehicle = start(
        ["plant_sim", "serve", "--scenario", str(scen), "--mavlink", f"udpin:127.0.0.1:{pv}",
         "--lockstep", "--out", str(out)],
        tmp_path / "vehicle.log",
    )  # fmt: skip
    service = start(
        ["service", "--config", str(scen), "--mavlink", f"udpout:127.0.0.1:{ps}", "--lockstep"],
        tmp_path / "service.log",
    )
    try:
        deadline = time.monotonic() + 120.0
        while vehicle.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert vehicle.returncode == 0, (tmp_path / "vehicle.log").read_text()
    finally:
        stop(vehicle)
        stop(service)
    ts = Timeseries.read_csv(out / "timeseries.csv")
    ref = simulate(dataclasses.replace(paper, duration=duration))
    assert len(ts) == len(ref)
    assert np.max(np.abs(ts["x"] - ref["x"])) < 1e-6
    assert np.max(np.abs(ts["y"] - ref["y"])) < 1e-6
    assert not math.isnan(ts["bhat_sway"][-1])  # the setpoint's context crossed MAVProxy too
