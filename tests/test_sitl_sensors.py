"""The SITL with sensors through real sockets: the vehicle sends what its mocap measures, the
service estimates the state from it (issue 18)."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from plant_sim.scenario import load_scenario
from plant_sim.simulate import simulate
from service.record.timeseries import ESTIMATION_COLUMNS, Timeseries, summary
from tests.conftest import ROOT
from tests.sitl_helpers import near_reference

pytestmark = pytest.mark.slow  # SITL subprocesses

MOCAP = ROOT / "deploy" / "scenarios" / "paper-mocap.yaml"
RUN = 20.0  # [s] simulated, started on the reference: the steady state within seconds


def _sitl(scenario: Path, out: Path, *extra: str, timeout: float) -> str:
    proc = subprocess.run(
        [sys.executable, "-m", "plant_sim", "sitl", "--scenario", str(scenario), "--out",
         str(out), "--no-telemetry", "--no-figures", *extra],
        capture_output=True, text=True, cwd=ROOT, timeout=timeout,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def _odometry(tlog: Path) -> list[object]:
    """The ODOMETRY the vehicle sent, from its tlog."""
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    sent = []
    while (msg := log.recv_match(type="ODOMETRY")) is not None:
        if msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
            sent.append(msg)
    return sent


def test_lockstep_mocap_through_the_service_is_its_in_process_twin(tmp_path):
    """Over MAVLink the vehicle sends readings only, never its true velocity; the service's
    estimate tracks as the in-process run does (which starts its estimate from the true
    initial state; the service from the first pose and zero velocity, a tick later: the boat
    starts at rest)."""
    scenario = near_reference(tmp_path, RUN, "mocap.yaml", MOCAP, at_rest=True)
    _sitl(scenario, tmp_path / "sitl", timeout=120)
    sitl = Timeseries.read_csv(tmp_path / "sitl" / "timeseries.csv")
    twin = simulate(load_scenario(scenario))
    assert len(sitl) == len(twin) == round(RUN / 0.01) + 1
    gap = np.hypot(sitl["x"] - twin["x"], sitl["y"] - twin["y"])
    assert gap.max() < 2e-3, gap.max()  # [m]
    window = (RUN / 2, RUN)
    rms_sitl = summary(sitl, window)["steady_rms"]["position_m"]
    rms_twin = summary(twin, window)["steady_rms"]["position_m"]
    assert rms_sitl == pytest.approx(rms_twin, rel=0.1) and rms_sitl < 0.01
    chatter = summary(sitl, window)["steady_tau_change_rms"]
    assert all(v < 0.1 for v in chatter.values()), chatter
    # The record beside the truth: the pose the vehicle measured (mocap, 1 mm) and the state the
    # service computed each setpoint from (its estimate, from the setpoint's context), as the
    # in-process twin records them.
    assert sitl.columns == twin.columns and sitl.columns[-9:] == ESTIMATION_COLUMNS
    late = sitl["t"] >= window[0]
    measured = np.isfinite(sitl["x_m"])
    assert measured[late].mean() > 0.9
    assert np.abs(sitl["x_m"] - sitl["x"])[measured].max() < 0.006  # 5 sigma and a tick's motion
    for name in ("x", "y"):
        off = np.abs(sitl[f"{name}_hat"] - sitl[name])[late]
        assert 0.0 < off.max() < 0.005, (name, off.max())  # an estimate, near the truth
        assert np.abs(sitl[f"{name}_hat"] - twin[f"{name}_hat"])[late].max() < 2e-3
    # The wire: mocap poses (x, y, psi, 1 mm, 1 mm, 0.1 deg) and the clock; no velocity.
    sent = _odometry(tmp_path / "sitl" / "vehicle.tlog")
    poses = [m for m in sent if not math.isnan(m.x)]
    clocks = [m for m in sent if math.isnan(m.x)]
    assert len(poses) > 0.9 * RUN * 100 and len(clocks) >= RUN * 100
    assert all(math.isnan(m.vx) and math.isnan(m.vy) and math.isnan(m.yawspeed) for m in sent)
    assert all(m.pose_covariance[0] == pytest.approx(1e-6) for m in poses)
    assert all(math.isnan(m.q[0]) for m in clocks)


def test_a_gap_beyond_the_limit_fails_safe_in_one_line_and_tracking_resumes(tmp_path):
    """Occlusions of 1.5 s (two in this seeded run) against a gap limit of 0.5 s (lockstep,
    so the same every run)."""
    scenario = near_reference(
        tmp_path, RUN, "gaps.yaml", MOCAP, at_rest=True,
        sensors__streams={"pose": {"occlusion_rate": 0.4, "occlusion_duration": 1.5}},
    )  # fmt: skip
    text = scenario.read_text().replace("    accel_noise:", "    gap_limit: 0.5\n    accel_noise:")
    scenario.write_text(text)
    _sitl(scenario, tmp_path / "sitl", timeout=120)
    log = (tmp_path / "sitl" / "service.log").read_text()
    failsafes = [line for line in log.splitlines() if "failsafe, " in line]
    assert failsafes and all("no sensor reading for 0.5 s" in line for line in failsafes), log
    assert "phase: tracking -> failsafe (no sensor reading accepted" in log
    assert log.count("tracking resumed") == len(failsafes)


def test_realtime_mocap_through_the_service_tracks_within_the_core_bounds(tmp_path):
    """On the wall clock: readings 5 ms late plus the link, put in at the time they were taken
    (TIMESYNC); the steady bound of the exact state's real-time test holds."""
    run = 15.0  # [s] from rest on the reference: steady from 7.5 s (10 s: 24 mm at 5-10 s in CI)
    scenario = near_reference(tmp_path, run, "rt.yaml", MOCAP, at_rest=True)
    _sitl(scenario, tmp_path / "rt", "--realtime", timeout=run + 90)
    ts = Timeseries.read_csv(tmp_path / "rt" / "timeseries.csv")
    s = summary(ts, (run / 2, run), 5.0)
    assert s["steady_rms"]["position_m"] < 0.01, s["steady_rms"]
    assert all(v < 0.1 for v in s["steady_tau_change_rms"].values()), s
    log = (tmp_path / "rt" / "service.log").read_text()
    assert "failsafe, " not in log, log  # none announced
    # The state's age is the newest reading's: taken 5 ms before it came, and a tick or so.
    age = re.search(r"state age p50 ([0-9.]+) /", log)
    assert age is not None and 5.0 <= float(age.group(1)) < 30.0, log
