"""The ArduPilot Rover profile without a link: state pairing, the EKF origin, RC overrides.

The codec only translates (pairing LOCAL_POSITION_NED with ATTITUDE, GPS_GLOBAL_ORIGIN to an
event, the applied force's RC command to RC_CHANNELS_OVERRIDE); what the boat will apply is the
profile's actuation, and asking for the origin and mapping the frame are the session's.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from pymavlink import mavutil

from protocol.constants import MavCmd, MsgId
from protocol.mavlink import dialect
from protocol.types import ForceSetpoint, SensorReading, VesselState
from service.config.frame import load_frame
from service.config.guidance import load_guidance
from service.core.actuation import OmniFrameActuation
from service.core.estimator import EstimatorSettings
from service.core.geodesy import LOCATION_SCALING_FACTOR, ne_offset
from service.core.thrusters import force_from_rc, rc_override_for_force
from service.events import (
    Actuate,
    Command,
    OriginReceived,
    ReadingReceived,
    StateReceived,
    VehicleHeartbeat,
)
from service.options import ServiceOptions
from service.session import SCALED, GuidanceSession
from service.vehicles import profile
from service.vehicles.ardupilot import (
    ARDUPILOT_TRAITS,
    PAIR_HOLD,
    PAIR_WINDOW,
    RC_IGNORE,
    RC_RELEASE,
    ArduPilotRoverCodec,
)
from tests.conftest import PAPER, ROOT

FRAME = load_frame(ROOT / "deploy" / "vessels" / "cybership2.yaml")
TARGET, OWN = (1, 1), (255, 191)
ORIGIN = (63.4389, 10.3990)  # [deg] the paper scenario's simulation.origin


class Link:
    """A pymavlink encoder with our ids, and a decoder of what the vehicle sends."""

    def __init__(self) -> None:
        self.ours = dialect.MAVLink(None, srcSystem=OWN[0], srcComponent=OWN[1])
        self.vehicle = dialect.MAVLink(None, srcSystem=TARGET[0], srcComponent=TARGET[1])

    def from_vehicle(self, msg: object) -> object:
        """``msg`` as the codec receives it: packed by the vehicle, parsed."""
        return self.vehicle.parse_char(msg.pack(self.vehicle))  # type: ignore[attr-defined]


def codec() -> tuple[ArduPilotRoverCodec, Link]:
    link = Link()
    return ArduPilotRoverCodec(link.ours, TARGET, OWN), link


def position(link: Link, ms: int, x: float, y: float, vx: float, vy: float) -> object:
    return link.from_vehicle(link.vehicle.local_position_ned_encode(ms, x, y, 0.0, vx, vy, 0.0))


def attitude(link: Link, ms: int, yaw: float, yawspeed: float) -> object:
    return link.from_vehicle(link.vehicle.attitude_encode(ms, 0.0, 0.0, yaw, 0.0, 0.0, yawspeed))


def global_origin(link: Link, lat: float, lon: float) -> object:
    msg = link.vehicle.gps_global_origin_encode(round(lat * 1e7), round(lon * 1e7), 0, 0)
    return link.from_vehicle(msg)


def states(events: object) -> list[StateReceived]:
    return [e for e in events if isinstance(e, StateReceived)]  # type: ignore[attr-defined]


def test_the_profile_is_registered() -> None:
    assert profile("ardupilot") is ArduPilotRoverCodec


def test_without_a_frame_the_profile_refuses_naming_the_section() -> None:
    no_frame = dataclasses.replace(load_guidance(PAPER), frame=None)
    with pytest.raises(ValueError, match="frame: section"):
        ArduPilotRoverCodec.actuation(no_frame)


def test_the_paper_scenario_gives_its_geodetic_origin_to_the_guidance_config() -> None:
    assert load_guidance(PAPER).origin == ORIGIN


def test_position_and_attitude_of_one_cycle_make_one_state_in_the_ekf_frame() -> None:
    c, link = codec()
    assert c.decode(position(link, 1000, 1.0, 2.0, 0.3, 0.4)) == ()
    (event,) = states(c.decode(attitude(link, 1000, math.pi / 2, 0.1)))
    st = event.state
    assert st.time_s == pytest.approx(1.0)
    assert (st.x, st.y) == pytest.approx((1.0, 2.0))
    # Heading east: north velocity is to port (-v), east velocity is forward (u).
    assert (st.u, st.v, st.r) == pytest.approx((0.4, -0.3, 0.1), abs=1e-6)
    # Each position is used once: a second ATTITUDE alone makes nothing.
    assert c.decode(attitude(link, 1000, 0.0, 0.0)) == ()


def test_a_position_waits_for_the_next_attitude_and_takes_its_heading_back_to_its_time() -> None:
    c, link = codec()
    c.decode(attitude(link, 1000, 0.5, 0.0))
    assert c.decode(position(link, 1000 + PAIR_WINDOW + 1, 1.0, 2.0, 0.0, 0.0)) == ()
    (event,) = states(c.decode(attitude(link, 1016, 0.6, 2.0)))
    assert event.state.time_s == pytest.approx(1.006)
    assert event.state.psi == pytest.approx(0.6 - 2.0 * 0.010, abs=1e-6)


def test_messages_further_apart_than_the_hold_are_not_paired() -> None:
    c, link = codec()
    c.decode(position(link, 1000, 1.0, 2.0, 0.0, 0.0))
    assert states(c.decode(attitude(link, 1000 + PAIR_HOLD + 1, 0.0, 0.0))) == []
    # The newer position pairs with the latest attitude.
    assert len(states(c.decode(position(link, 1021, 1.0, 2.0, 0.0, 0.0)))) == 1


def test_gps_global_origin_becomes_an_event() -> None:
    c, link = codec()
    (event,) = c.decode(global_origin(link, *ORIGIN))
    assert isinstance(event, OriginReceived)
    assert (event.latitude, event.longitude) == pytest.approx(ORIGIN, abs=1e-7)


def _session(origin: bool = True) -> GuidanceSession:
    config = load_guidance(PAPER)
    if not origin:
        config = dataclasses.replace(config, origin=None)
    options = ServiceOptions(arm=False, status_rate=0.0)
    session = GuidanceSession(config, options, ARDUPILOT_TRAITS, target=TARGET,
                              actuation=OmniFrameActuation(FRAME))  # fmt: skip
    session.start(0.0)
    return session


def _state(t: float, x: float, y: float) -> StateReceived:
    return StateReceived(VesselState(t, x, y, 0.0, 0.0, 0.0, 0.0))


def test_the_session_asks_for_the_origin_until_it_comes_and_passes_no_state_before() -> None:
    session = _session()
    session.receive(VehicleHeartbeat(armed=True), 0.0)
    requests = [o for o in session.poll(0.0) if isinstance(o, Command)]
    origin = [o for o in requests if o.command == MavCmd.REQUEST_MESSAGE]
    assert origin and origin[0].params[0] == MsgId.GPS_GLOBAL_ORIGIN
    session.receive(_state(0.005, -1.0, -1.0), 0.005)
    assert not [o for o in session.poll(0.01) if isinstance(o, Actuate)], "a state without a frame"
    # The EKF origin 1 m north and 1 m east of the reference's (the paper's start (1, 1)).
    dlat = 1.0 / (LOCATION_SCALING_FACTOR * 1e7)
    dlon = 1.0 / (LOCATION_SCALING_FACTOR * 1e7 * math.cos(math.radians(ORIGIN[0])))
    session.receive(OriginReceived(ORIGIN[0] + dlat, ORIGIN[1] + dlon), 0.012)
    assert session.vehicle.offset == pytest.approx((1.0, 1.0), abs=1e-6)
    session.receive(_state(0.015, -1.0, -1.0), 0.015)
    ticks = [o for o in session.poll(0.02) if isinstance(o, Actuate)]
    assert ticks, "no tick once the frame is known"
    later = session.poll(1.5)
    assert not [o for o in later if isinstance(o, Command) and o.command == MavCmd.REQUEST_MESSAGE]
    assert session.node.reference_start is not None
    # The state the law ran on is in the reference's frame.
    assert session.vehicle.state is not None
    assert (session.vehicle.state.x, session.vehicle.state.y) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_without_a_geodetic_origin_the_ekf_frame_is_the_references(caplog) -> None:
    with caplog.at_level("WARNING", logger="guidance"):
        session = _session(origin=False)
    assert any("no simulation.origin" in r.getMessage() for r in caplog.records)
    session.receive(VehicleHeartbeat(armed=True), 0.0)
    assert not [o for o in session.poll(0.0)
                if isinstance(o, Command) and o.command == MavCmd.REQUEST_MESSAGE]  # fmt: skip
    session.receive(_state(0.005, 2.0, 3.0), 0.005)
    session.poll(0.01)
    assert session.vehicle.state is not None and (
        session.vehicle.state.x,
        session.vehicle.state.y,
    ) == (2.0, 3.0)


def test_the_offset_is_ardupilots_flat_earth() -> None:
    north, east = ne_offset((0.0, 0.0), (1e-7, 1e-7))
    assert (north, east) == pytest.approx((LOCATION_SCALING_FACTOR, LOCATION_SCALING_FACTOR))
    assert ne_offset((60.0, 179.9999999), (60.0, -179.9999999))[1] == pytest.approx(
        2 * LOCATION_SCALING_FACTOR * 0.5, rel=1e-6
    )  # across the antimeridian


def test_the_applied_force_goes_out_as_its_rc_overrides_on_ch1_ch3_ch4() -> None:
    c, _ = codec()
    applied = OmniFrameActuation(FRAME).apply((2.0, -1.0, 0.5))
    rc = rc_override_for_force(FRAME, (2.0, -1.0, 0.5))
    assert applied.command == rc and applied.force == rc.force and not applied.scaled
    sp = ForceSetpoint(1.0, 1.0, 7, *applied.force, False)
    (msg,) = c.encode(Actuate(sp, command=applied.command))
    assert msg.get_type() == "RC_CHANNELS_OVERRIDE"
    assert (msg.target_system, msg.target_component) == TARGET
    assert (msg.chan1_raw, msg.chan3_raw, msg.chan4_raw) == (
        rc.steering_us, rc.throttle_us, rc.lateral_us,
    )  # fmt: skip
    others = (msg.chan2_raw, msg.chan5_raw, msg.chan6_raw, msg.chan7_raw, msg.chan8_raw)
    assert others == (RC_IGNORE,) * 5
    # What the boat gets for them is the applied force, and the force asked for to the PWM's
    # resolution.
    got = force_from_rc(FRAME, msg.chan1_raw, msg.chan3_raw, msg.chan4_raw)
    assert got == pytest.approx(applied.force, abs=1e-9)
    assert got == pytest.approx((2.0, -1.0, 0.5), abs=0.1)


def test_a_failsafe_setpoint_releases_the_three_channels() -> None:
    c, _ = codec()
    (msg,) = c.encode(Actuate(ForceSetpoint.zero_failsafe(1.0, 1.0, 8)))
    assert (msg.chan1_raw, msg.chan3_raw, msg.chan4_raw) == (RC_RELEASE,) * 3
    assert msg.chan2_raw == RC_IGNORE


def test_a_force_beyond_the_frame_is_scaled_down_applied_and_counted() -> None:
    applied = OmniFrameActuation(FRAME).apply((1e3, 0.0, 0.0))
    assert applied.scaled and 0.0 < applied.force[0] < 25.0  # the frame's 19.8 N
    session = _session(origin=False)
    session.receive(VehicleHeartbeat(armed=True), 0.0)
    session.poll(0.0)
    far = StateReceived(VesselState(0.005, -50.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # 51 m behind
    session.receive(far, 0.005)
    (sp,) = [o for o in session.poll(0.01) if isinstance(o, Actuate)]
    assert session.errors[SCALED] == 1
    assert sp.command is not None
    assert (sp.setpoint.surge, sp.setpoint.sway, sp.setpoint.yaw) == sp.command.force


def test_heartbeat_from_the_autopilot_component_is_the_vehicles() -> None:
    c, link = codec()
    hb = link.vehicle.heartbeat_encode(
        mavutil.mavlink.MAV_TYPE_SURFACE_BOAT, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4,
    )  # fmt: skip
    (event,) = c.decode(link.from_vehicle(hb))
    assert event.armed and event.custom_mode == 0  # type: ignore[union-attr]


def test_for_an_estimating_service_the_ekf_state_is_a_reading_of_everything() -> None:
    link = Link()
    c = ArduPilotRoverCodec(link.ours, TARGET, OWN, readings=True)
    c.decode(position(link, 1000, 1.0, 2.0, 0.3, 0.4))
    (event,) = c.decode(attitude(link, 1000, math.pi / 2, 0.1))
    assert isinstance(event, ReadingReceived)
    reading = event.reading
    assert reading.full and all(math.isnan(s) for s in reading.sigma)  # the EKF says no noise
    assert reading.values == pytest.approx((1.0, 2.0, math.pi / 2, 0.4, -0.3, 0.1), abs=1e-6)


def test_the_smoother_takes_the_ekf_state_in_the_references_frame_with_its_set_noise() -> None:
    """The estimator smoothing ArduPilot's state: each reading shifted by the EKF origin's
    offset as a state is, its noise the settings' reading_sigma."""
    sigma = (0.01, 0.01, 0.005, 0.02, 0.02, 0.02)
    config = dataclasses.replace(
        load_guidance(PAPER), estimator=EstimatorSettings(reading_sigma=sigma)
    )
    session = GuidanceSession(config, ServiceOptions(arm=False, status_rate=0.0),
                              ARDUPILOT_TRAITS, target=TARGET,
                              actuation=OmniFrameActuation(FRAME))  # fmt: skip
    session.start(0.0)
    session.receive(VehicleHeartbeat(armed=True), 0.0)
    dlat = 1.0 / (LOCATION_SCALING_FACTOR * 1e7)
    dlon = 1.0 / (LOCATION_SCALING_FACTOR * 1e7 * math.cos(math.radians(ORIGIN[0])))
    session.receive(OriginReceived(ORIGIN[0] + dlat, ORIGIN[1] + dlon), 0.001)
    values = (-1.0, -1.0, 0.0, 0.0, 0.0, 0.0)
    session.receive(ReadingReceived(SensorReading(0.005, values, (math.nan,) * 6)), 0.005)
    assert [o for o in session.poll(0.01) if isinstance(o, Actuate)], "no tick on the estimate"
    estimation = session.estimation
    assert estimation is not None and estimation.filter is not None
    first = estimation.filter._history[0]  # started from the first reading, framed
    assert first.x[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    session.receive(ReadingReceived(SensorReading(0.015, values, (math.nan,) * 6)), 0.015)
    session.poll(0.02)
    (obs,) = [o for node in estimation.filter._history for o in node.observations]
    assert obs.values[:2] == pytest.approx((0.0, 0.0), abs=1e-6) and obs.sigma == sigma
