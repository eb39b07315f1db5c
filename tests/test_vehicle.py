"""The SITL vehicle over real UDP: heartbeat, ground-station messages, arming, setpoints,
timeout, lockstep."""

from __future__ import annotations

import math

import pytest

from plant_sim.processes import free_udp_port
from protocol import mapping
from protocol.mavlink import dialect
from protocol.types import ForceSetpoint, GuidanceContext
from service.record.timeseries import Timeseries
from tests.sitl_helpers import Peer, scenario_file, start, stop

pytestmark = pytest.mark.slow  # the SITL vehicle as a subprocess, on the wall clock

NO_DISTURBANCE = [{"type": "none"}]


@pytest.fixture
def vehicle(tmp_path, request):
    """A vehicle process; parametrise with (lockstep: bool, duration: float)."""
    lockstep, duration = getattr(request, "param", (False, 30.0))
    scen = scenario_file(
        tmp_path,
        simulation__disturbance=NO_DISTURBANCE,
        simulation__duration=duration,
        simulation__steady_window=[0.0, duration],
        simulation__initial_state={"eta": [0.0, 0.0, 0.0], "nu": [0.0, 0.0, 0.0]},
    )
    port = free_udp_port()
    args = ["plant_sim", "serve", "--scenario", str(scen), "--mavlink", f"udpin:127.0.0.1:{port}",
            "--out", str(tmp_path / "out")]  # fmt: skip
    if lockstep:
        args.append("--lockstep")
    proc = start(args, tmp_path / "vehicle.log")
    peer = Peer(f"udpout:127.0.0.1:{port}")
    try:
        peer.wait_for("HEARTBEAT", timeout=10.0, poke=peer.heartbeat)
        yield proc, peer, tmp_path
    finally:
        peer.close()
        stop(proc)


def _arm(peer: Peer, arm: bool) -> None:
    peer.send(
        peer.mav.command_long_encode(
            1, 1, dialect.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0
        )
    )
    ack = peer.wait_for("COMMAND_ACK", timeout=3.0)
    assert ack.command == dialect.MAV_CMD_COMPONENT_ARM_DISARM
    assert ack.result == dialect.MAV_RESULT_ACCEPTED


def _setpoint(peer: Peer, seq: int, state_time: float, surge: float, target: int = 1, **kw):
    sp = ForceSetpoint(state_time, state_time, seq, surge, 0.0, 0.0, failsafe=False, **kw)
    peer.send(mapping.encode_force_setpoint(peer.mav, sp, target_system=target, target_component=1))


def test_looks_like_a_boat_to_a_ground_station(vehicle):
    _proc, peer, _ = vehicle
    msgs = peer.collect(1.5)
    kinds = {m.get_type() for m in msgs}
    assert {"HEARTBEAT", "ODOMETRY", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
            "SYS_STATUS"} <= kinds  # fmt: skip
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert hb.type == dialect.MAV_TYPE_SURFACE_BOAT
    assert not hb.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED
    gpi = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert gpi.lat == pytest.approx(63.4389e7, abs=100) and gpi.lon == pytest.approx(
        10.399e7, abs=100
    )
    odo = [m for m in msgs if m.get_type() == "ODOMETRY"]
    assert odo[0].frame_id == dialect.MAV_FRAME_LOCAL_NED
    assert odo[0].child_frame_id == dialect.MAV_FRAME_BODY_FRD
    assert 150 <= len(odo) / 1.5 <= 250  # scenario state rate 200 Hz, loose on a shared machine


def test_arming_and_disarmed_applies_no_force(vehicle):
    _proc, peer, _tmp = vehicle
    for seq in range(1, 30):  # disarmed: setpoints are accepted but no force is applied
        _setpoint(peer, seq, 0.0, 5.0)
        peer.collect(0.01)
    st = mapping.decode_odometry(peer.wait_for("ODOMETRY"))
    assert abs(st.u) < 1e-6
    _arm(peer, True)
    hb = peer.wait_for(
        "HEARTBEAT", where=lambda m: m.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED
    )
    assert hb.system_status == dialect.MAV_STATE_ACTIVE
    for seq in range(30, 80):
        _setpoint(peer, seq, 0.0, 5.0)
        peer.collect(0.01)
    st = mapping.decode_odometry(peer.wait_for("ODOMETRY"))
    assert st.u > 0.05  # 5 N on 25.8 kg for about half a second
    _arm(peer, False)
    peer.wait_for("HEARTBEAT", where=lambda m: not m.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)


def test_stale_setpoint_gives_zero_force_and_a_statustext(vehicle):
    proc, peer, tmp = vehicle
    _arm(peer, True)
    _setpoint(peer, 1, 0.0, 3.0)
    text = peer.wait_for("STATUSTEXT", timeout=3.0, where=lambda m: "timeout" in m.text)
    assert text.severity == dialect.MAV_SEVERITY_WARNING
    peer.collect(0.2)
    assert stop(proc) == 0
    ts = Timeseries.read_csv(tmp / "out" / "timeseries.csv")
    tau = ts["tau_surge"]
    on = abs(tau - 3.0) < 1e-6
    assert on.any()
    t_on = ts["t"][on]
    assert t_on[-1] - t_on[0] == pytest.approx(0.5, abs=0.03)  # the default 0.5 s timeout
    assert tau[-1] == 0.0


def test_setpoints_for_another_system_or_out_of_order_are_ignored(vehicle):
    proc, peer, tmp = vehicle
    _arm(peer, True)
    for _ in range(20):
        _setpoint(peer, 100, 0.0, 0.0)  # seq 100 accepted once, then duplicates
        _setpoint(peer, 50, 0.0, 9.0)  # older seq: rejected
        _setpoint(peer, 200, 0.0, 9.0, target=7)  # not for us
        peer.collect(0.02)
    assert stop(proc) == 0
    ts = Timeseries.read_csv(tmp / "out" / "timeseries.csv")
    assert float(abs(ts["tau_surge"]).max()) == 0.0


@pytest.mark.parametrize("vehicle", [(True, 0.5)], indirect=True)
def test_lockstep_advances_one_period_per_setpoint_on_the_current_state(vehicle):
    proc, peer, tmp = vehicle
    _arm(peer, True)
    odo = peer.wait_for("ODOMETRY")
    assert odo.time_usec == 0
    ctx = GuidanceContext(0.5, 0.25, 0.125, 1.0, -1.0, 0.5)
    _setpoint(peer, 1, 0.3, 1.0)  # not the current state: ignored
    peer.collect(0.1)
    seq, t_usec = 2, 0
    times = []
    while t_usec <= 500_000:
        _setpoint(peer, seq, t_usec / 1e6, 2.0, context=ctx)
        seq += 1
        try:
            odo = peer.wait_for("ODOMETRY", timeout=2.0, where=lambda m, t=t_usec: m.time_usec > t)
        except AssertionError:
            break  # the last setpoint ends the run
        times.append(odo.time_usec)
        t_usec = odo.time_usec
    assert times[:3] == [10_000, 20_000, 30_000]
    assert proc.wait(10) == 0
    ts = Timeseries.read_csv(tmp / "out" / "timeseries.csv")
    assert len(ts) == 51  # 0 .. 0.5 s at 100 Hz, both ends
    assert all(ts["tau_surge"] == 2.0)
    assert ts["x_d"][3] == 0.5 and ts["bhat_yaw"][3] == 0.5
    assert (tmp / "out" / "vehicle.tlog").stat().st_size > 1000
    assert not math.isnan(ts["u"][-1]) and ts["u"][-1] > 0.0
