"""The lab's motion capture as ArduPilot's ExternalNav (`plant_sim.ardupilot.extnav`): what the
bridge sends, and the lab setup's parameters."""

from __future__ import annotations

import math

import pytest

from plant_sim.ardupilot.extnav import ExternalNavBridge, extnav_port
from plant_sim.ardupilot.sitl import _write_run_parameters, lab_setup
from plant_sim.scenario import load_scenario
from protocol.mavlink import dialect
from protocol.types import GeodeticOrigin
from service.config.fields import ConfigError
from tests.conftest import ROOT
from tests.sitl_helpers import scenario_file

LAB = ROOT / "deploy" / "ardupilot" / "paper-mocap.yaml"


def _parse(msg):
    parsed = dialect.MAVLink(None).parse_char(msg.pack(dialect.MAVLink(None, 1, 197)))
    assert parsed is not None
    return parsed


def test_the_bridge_sends_each_pose_as_arduPilot_s_extnav_takes_it():
    sc = load_scenario(LAB)
    assert sc.sensors is not None and lab_setup(sc)
    bridge = ExternalNavBridge(sc.sensors.suite(), GeodeticOrigin(*sc.origin))
    x = (1.0, 2.0, 0.5, 0.1, 0.0, 0.0)
    msgs = []
    for k in range(21):  # 0.1 s at 200 Hz: poses at 100 Hz, 5 ms late
        msgs += bridge.pose_messages(bridge.step(k * 0.005, x))
    assert len(msgs) in (9, 10)  # 0.1 s at 100 Hz (an occlusion may take one)
    odo = _parse(msgs[0])
    # ArduPilot drops an ODOMETRY for ExternalNav unless LOCAL_FRD / BODY_FRD (values NED)
    assert odo.frame_id == dialect.MAV_FRAME_LOCAL_FRD
    assert odo.child_frame_id == dialect.MAV_FRAME_BODY_FRD
    assert odo.estimator_type == dialect.MAV_ESTIMATOR_TYPE_MOCAP
    assert abs(odo.x - 1.0) < 0.01 and abs(odo.y - 2.0) < 0.01  # 1 mm noise
    assert math.isnan(odo.vx)  # a mocap measures no velocity
    assert odo.pose_covariance[0] == pytest.approx(1e-6, rel=1e-3)  # (1 mm)^2
    # Stamped when taken (the physics' clock is ArduPilot's), sent 5 ms later
    assert odo.time_usec == 0
    origin = _parse(bridge.origin_message(1.0))
    assert origin.latitude == round(sc.origin[0] * 1e7) and origin.target_system == 1
    assert extnav_port(3) == 5793


def test_the_lab_s_parameters_follow_the_mocap_profile(tmp_path):
    text = _write_run_parameters(tmp_path, load_scenario(LAB), 10.0).read_text()
    for line in ("GPS1_TYPE 0", "EK3_SRC1_POSXY 6", "EK3_SRC1_YAW 6", "VISO_TYPE 1",
                 "VISO_DELAY_MS 5", "VISO_POS_M_NSE 0.001"):  # fmt: skip
        assert line in text, line
    # Without mocap sensors the boat keeps ArduPilot's simulated GPS
    plain = scenario_file(tmp_path, base=ROOT / "deploy" / "ardupilot" / "paper-ardupilot.yaml")
    assert (
        "GPS1_TYPE" not in _write_run_parameters(tmp_path, load_scenario(plain), 10.0).read_text()
    )


def test_a_sensor_profile_arduPilot_cannot_be_given_is_one_line(tmp_path):
    from plant_sim.scenario import check_runs_through_ardupilot

    path = scenario_file(tmp_path, base=ROOT / "deploy" / "scenarios" / "paper-gnss.yaml")
    with pytest.raises(ConfigError, match=r"sensors\.profile: gnss_imu: through ArduPilot"):
        check_runs_through_ardupilot(load_scenario(path))


def test_a_scheduled_outage_takes_nothing_and_a_bad_one_is_one_line():
    from plant_sim.sensors import sensors_from_mapping

    config = sensors_from_mapping(
        {"profile": "mocap", "streams": {"pose": {"occlusion_rate": 0.0,
                                                  "outages": [[0.05, 0.1]]}}},
        "sensors", 1000.0,
    )  # fmt: skip
    suite = config.suite()
    taken = [m.taken_at for k in range(40) for m in suite.step(k * 0.005, (0.0,) * 6)]
    assert taken and not any(0.05 <= t < 0.1 for t in taken)
    assert any(t >= 0.1 for t in taken) and any(t < 0.05 for t in taken)
    with pytest.raises(ConfigError, match=r"sensors\.streams\.pose\.outages\[0\]: ends"):
        sensors_from_mapping(
            {"profile": "mocap", "streams": {"pose": {"outages": [[5.0, 2.0]]}}}, "sensors", 1e3
        )


def _state(t: float):
    from protocol.types import VesselState

    return VesselState(time_s=t, x=0.0, y=0.0, psi=0.0, u=0.0, v=0.0, r=0.0)


def test_an_unhealthy_position_source_is_timed_on_the_vehicle_s_clock():
    from service.vehicle_view import VehicleView

    view = VehicleView(origin=None, needs_origin=False)
    view.accept(_state(10.0), 0.0, realtime=False)
    assert view.position_health("vision position")
    view.accept(_state(11.9), 0.0, realtime=False)
    assert not view.unpositioned(2.0)
    view.accept(_state(12.0), 0.0, realtime=False)
    assert view.unpositioned(2.0)
    assert view.position_health("") and not view.unpositioned(2.0)  # healthy again


def test_a_source_unhealthy_before_the_first_state_is_timed_from_that_state():
    from service.vehicle_view import VehicleView

    view = VehicleView(origin=None, needs_origin=False)
    view.position_health("GPS")  # before any state
    view.accept(_state(5.0), 0.0, realtime=False)
    view.accept(_state(6.9), 0.0, realtime=False)
    assert not view.unpositioned(2.0)
    view.accept(_state(7.0), 0.0, realtime=False)
    assert view.unpositioned(2.0)  # counted from the first state after it said so
