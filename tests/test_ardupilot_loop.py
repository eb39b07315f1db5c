"""The whole loop through ArduPilot Rover SITL: the paper's ellipse, tracked against the truth.

Runs when an ``ardurover`` binary is found (``ARDUROVER``, else the build script's default
place); otherwise it skips saying how to build one.

- In lockstep (speedup 10, the physics holding ArduPilot's clock for each of the service's
  ticks): the guidance file for ArduPilot (`deploy/ardupilot/paper-ardupilot.yaml`: the paper's
  gains but C2 yaw 40, limits inside the frame), 120 s of the scenario, bounds for the
  converged part after 80 s, no failsafe, and the observer within 2x of the direct run's per
  axis (it is fed the force the frame applies, `service.core.actuation`). The hold makes the run
  independent of how busy the machine is. With the paper's own gains the yaw loop rings through
  ArduPilot's 7-9 ms from tick to thrust, the frame scales the force down (8691 of 9500
  setpoints) and the truth stays 0.2 m off at 80-120 s (docs/ardupilot.md).
- On the wall clock (speedup 1, the service's delay prediction on): 15 s of the scenario, the
  loop closing through ArduPilot's estimate. What a busy 2-core machine cannot promise here:
  that ArduPilot keeps real time (held back, its clock runs slow: 0.68-0.71x measured with two
  higher-priority CPU hogs), and that no process is starved for the 10 ticks that trip the
  service's failsafe, so failsafes are not counted. What it must promise, and the test asserts:
  the loop closes. A slow ArduPilot clock once made it diverge (1.41 m to 2.58 m in a full-suite
  run; 3.69 m reproduced with the hogs): the service's offset-only clock sync aged each state by
  the lag, up to 4.3 s, and predicted that far ahead. The service now measures the clock's rate
  and stops predicting while it is off (`service.timesync`); with the hogs the loop then closed
  to 0.24 m. A failure message gives ArduPilot's speed and what the service saw of its clock.
"""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from plant_sim.ardupilot.cli import SIGNAL, _start_disturbance, build_physics
from plant_sim.ardupilot.sitl import GCS_PORT, extra_parameters, run_ardupilot_sitl
from plant_sim.scenario import Scenario, load_scenario
from service.record.timeseries import Timeseries
from tests.ardupilot_helpers import ardurover_binary, free_instance
from tests.conftest import ROOT
from tests.sitl_helpers import scenario_file

DURATION = 120.0  # [s] of the scenario in lockstep
ARDUPILOT_GUIDANCE = ROOT / "deploy" / "ardupilot" / "paper-ardupilot.yaml"
PASSTHROUGH_GUIDANCE = ROOT / "deploy" / "ardupilot" / "paper-passthrough.yaml"
CONVERGED = 80.0  # [s] after which the bounds hold
REALTIME_DURATION = 15.0  # [s] of the scenario on the wall clock (after 24 s to arm)


def _errors(out: Path, after: float) -> tuple[Timeseries, np.ndarray, np.ndarray]:
    """The truth at the ticks, the tracking error against the truth and the estimate's error,
    both after ``after`` [s]."""
    truth = Timeseries.read_csv(out / "timeseries.csv")  # the truth at the ticks
    est = Timeseries.read_csv(out / "estimate.csv")
    late = truth["t"] >= after
    tracking = np.hypot(truth["x"] - truth["x_d"], truth["y"] - truth["y_d"])[late]
    estimation = np.hypot(est["x"] - truth["x"], est["y"] - truth["y"])[late]
    return truth, tracking, estimation


class GroundStation(threading.Thread):
    """A ground station on ArduPilot's SERIAL1 during a run: the boat's positions it sees."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.positions: list[tuple[float, float]] = []  # [deg] GLOBAL_POSITION_INT lat, lon
        self.armed = False
        self.done = threading.Event()

    def run(self) -> None:
        deadline = time.monotonic() + 120.0
        link = None
        while link is None and not self.done.is_set() and time.monotonic() < deadline:
            try:
                link = mavutil.mavlink_connection(
                    f"tcp:127.0.0.1:{self.port}", source_system=250, autoreconnect=False
                )
            except OSError:
                time.sleep(0.5)
        if link is None:
            return
        asked = 0.0
        while not self.done.is_set():
            now = time.monotonic()
            if now - asked > 1.0:  # until streaming; a ground station asks for what it shows
                asked = now
                link.mav.command_long_send(
                    1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2e5, 0, 0, 0, 0, 0,
                )  # fmt: skip
            # blocking: without it recv_match returns at once and this loop would spin, holding
            # the GIL the in-process service needs for each tick (5 ms a tick, the switch
            # interval: the run took four times as long).
            msg = link.recv_match(
                type=["GLOBAL_POSITION_INT", "HEARTBEAT"], blocking=True, timeout=0.2
            )
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
                self.armed |= bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            elif msg.get_type() == "GLOBAL_POSITION_INT":
                self.positions.append((msg.lat * 1e-7, msg.lon * 1e-7))
        link.close()


@pytest.mark.slow
def test_the_paper_ellipse_through_ardupilot_in_lockstep_tracks_against_the_truth(
    paper_run: Timeseries, tmp_path: Path
) -> None:
    binary = ardurover_binary()
    instance = free_instance()
    gcs = GroundStation(GCS_PORT + 10 * instance)
    gcs.start()
    scenario = load_scenario(ARDUPILOT_GUIDANCE)
    try:
        s, _ = run_ardupilot_sitl(
            scenario, tmp_path, binary, speedup=10.0, duration=DURATION, instance=instance,
        )  # fmt: skip
    finally:
        gcs.done.set()
        gcs.join(5.0)
    # A ground station on ArduPilot's own port sees the boat armed and moving (metres).
    assert gcs.armed
    assert len(gcs.positions) > 10
    lat = np.array([p[0] for p in gcs.positions])
    lon = np.array([p[1] for p in gcs.positions])
    assert np.ptp(lat) * 111e3 > 2.0 and np.ptp(lon) * 111e3 * np.cos(np.radians(lat[0])) > 2.0
    truth, tracking, estimation = _errors(tmp_path, CONVERGED)
    assert truth["t"][-1] >= DURATION - 0.5
    # Within the EKF's error (a few cm) and the observer's lag; without the hold the paper's
    # yaw gain rang here at 0.2-1.5 m (docs/ardupilot.md, "The clock in the SITL").
    assert np.sqrt(np.mean(tracking**2)) < 0.06, s
    assert tracking.max() < 0.10, s
    # The estimate the service tracks with is the EKF's, a few cm from the truth.
    assert np.sqrt(np.mean(estimation**2)) < 0.05, s
    assert s["ardupilot"]["failsafe_events"] == 0
    assert s["mode"] == "ardupilot-lockstep"
    for name in ("fig1_track", "fig3_inputs", "fig5_ardupilot_tracks"):  # the paper's and ours
        assert (tmp_path / f"{name}.png").stat().st_size > 1000
    # The observer, fed the force the frame applies, tracks the disturbance as on the direct
    # run (ideal actuators, the same window); fed the force asked for it was 5.7 N m off in yaw.
    late = (paper_run["t"] >= scenario.observer_after) & (paper_run["t"] <= DURATION)
    for axis, error in s["observer_rms_error"].items():
        direct = np.sqrt(np.mean((paper_run[f"bhat_{axis}"] - paper_run[f"b_{axis}"])[late] ** 2))
        assert error <= 2.0 * direct, (axis, error, direct)


@pytest.mark.slow
def test_the_loop_through_ardupilot_closes_on_the_wall_clock(
    paper: Scenario, tmp_path: Path
) -> None:
    s, _ = run_ardupilot_sitl(
        paper, tmp_path, ardurover_binary(), speedup=1.0, realtime=True,
        duration=REALTIME_DURATION, figures=False,
    )  # fmt: skip
    truth, tracking, estimation = _errors(tmp_path, 0.0)
    ardupilot = s["ardupilot"]
    seen = (
        f"ArduPilot at {ardupilot['physics_speed_x_realtime']:.2f}x the wall clock; its clock as "
        f"the service saw it: {ardupilot['vehicle_clock']}; service timing "
        f"{s['service_timing']}"
    )
    assert truth["t"][-1] >= REALTIME_DURATION - 0.5
    # From 1.41 m at the start; 0.61 m at 15 s in lockstep.
    assert tracking[0] > 1.3
    assert tracking[-100:].max() < 0.8, seen
    assert np.sqrt(np.mean(estimation**2)) < 0.10, seen
    assert s["mode"] == "ardupilot-realtime"


def test_the_gcs_failsafe_timeout_scales_with_the_speedup() -> None:
    assert extra_parameters(1.0) == "FS_GCS_TIMEOUT 5\n"  # ArduPilot's default kept
    assert extra_parameters(10.0) == "FS_GCS_TIMEOUT 30\n"  # 1 Hz wall heartbeat = 10 s apart


def test_the_disturbance_starts_at_the_signal(paper: Scenario) -> None:
    physics = build_physics(paper, disturbance_start=SIGNAL)
    assert physics.disturbance(5.0) == (0.0, 0.0, 0.0)
    physics.t = 30.0
    _start_disturbance(physics)
    _start_disturbance(physics)  # a second signal changes nothing
    physics.t = 40.0
    assert physics.disturbance(30.0) == pytest.approx(paper.disturbance()(0.0))


@pytest.mark.slow
def test_through_ardupilot_s_rc_passthrough_the_service_s_allocation_tracks(
    tmp_path: Path,
) -> None:
    """`deploy/ardupilot/paper-passthrough.yaml`: the same four thrusters, allocated by the
    service and driven on RC9-RC12 through ArduPilot's passthrough (no mixer), converges as the
    omni mixer's run does; the physics' force is the allocation's (the observer's error is the
    disturbance's)."""
    binary = ardurover_binary()
    scenario = load_scenario(PASSTHROUGH_GUIDANCE)
    s, _ = run_ardupilot_sitl(
        scenario, tmp_path, binary, speedup=10.0, duration=DURATION, instance=free_instance(),
        figures=False,
    )  # fmt: skip
    truth, tracking, estimation = _errors(tmp_path, CONVERGED)
    assert truth["t"][-1] >= DURATION - 0.5
    assert np.sqrt(np.mean(tracking**2)) < 0.06, s
    assert np.sqrt(np.mean(estimation**2)) < 0.05, s
    assert s["ardupilot"]["failsafe_events"] == 0
    # The force the physics applied (its record) is what the service said its commands make
    physics = Timeseries.read_csv(tmp_path / "physics.csv")
    est = Timeseries.read_csv(tmp_path / "estimate.csv")
    late = est["t"] >= CONVERGED
    for axis in ("surge", "sway", "yaw"):
        applied = np.interp(est["t_vehicle"][late], physics["t"], physics[f"tau_{axis}"])
        sent = est[f"tau_{axis}"][late]
        assert np.sqrt(np.mean((applied - sent) ** 2)) < 0.1 * np.sqrt(np.mean(sent**2)), axis


LAB = ROOT / "deploy" / "ardupilot" / "paper-mocap.yaml"


@pytest.mark.slow
def test_the_lab_setup_coasts_a_1_s_mocap_outage_and_fails_safe_on_a_5_s_one(
    tmp_path: Path,
) -> None:
    """`deploy/ardupilot/paper-mocap.yaml`: GPS off, the mocap poses as ExternalNav. The EKF's
    estimate is the mocap's (a few mm from the truth; with ArduPilot's GPS it is 13 mm). A 1 s
    outage of the poses is coasted through (ArduPilot dead-reckons; no failsafe, the estimate
    within 2 cm); in a 5 s one ArduPilot says its vision position is unhealthy (SYS_STATUS)
    and after the service's position timeout (2 s) it fails safe, then tracks again once the
    poses are back."""
    scen = scenario_file(
        tmp_path, base=LAB, simulation__duration=40.0, simulation__steady_window=[10.0, 40.0],
        sensors__streams={"pose": {"occlusion_rate": 0.0,
                                   "outages": [[20.0, 21.0], [27.0, 32.0]]}},
    )  # fmt: skip
    s, _ = run_ardupilot_sitl(
        load_scenario(scen), tmp_path, ardurover_binary(), speedup=10.0, duration=40.0,
        instance=free_instance(), figures=False,
    )  # fmt: skip
    truth = Timeseries.read_csv(tmp_path / "timeseries.csv")
    est = Timeseries.read_csv(tmp_path / "estimate.csv")
    error = np.hypot(est["x"] - truth["x"], est["y"] - truth["y"])
    t = truth["t"]  # the tracking ticks (failsafe ticks are not in it)
    assert t[-1] >= 39.5
    assert np.sqrt(np.mean(error[(t > 5.0) & (t < 20.0)] ** 2)) < 0.01, s  # GPS: 13 mm
    assert error[(t >= 20.0) & (t < 22.0)].max() < 0.02, s  # the 1 s outage, and its end
    gaps = [(a, b) for a, b in itertools.pairwise(t) if b - a > 0.5]
    assert s["ardupilot"]["failsafe_events"] == 1, (s["ardupilot"], gaps)
    ((start, end),) = gaps  # the failsafe: none in the 1 s outage
    assert 29.0 <= start <= 30.0 and 32.0 <= end <= 34.0, gaps  # 27 s + 0.3 s + 2 s; back
