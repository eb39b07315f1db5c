"""The whole SITL: vehicle and guidance service as two processes over MAVLink/UDP."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys

import numpy as np
import pytest

from plant_sim.processes import free_udp_port
from service.record.timeseries import Timeseries, summary
from tests.conftest import PAPER, ROOT
from tests.sitl_helpers import near_reference, scenario_file

pytestmark = pytest.mark.slow  # SITL subprocesses, lockstep 120 s and real-time runs

# Lockstep against in-process: the only differences are the wire's float32 fields. The controller
# sees positions rounded by at most 2.4e-7 m (float32 at 4 m) and the vehicle applies forces
# rounded by 6e-8 relative; the closed loop is exponentially stable, so these perturbations do
# not accumulate: over 400 s the trajectories agree to nanometres (measured 4e-9 m). The bound
# below leaves a factor of over 200.
LOCKSTEP_POSITION_BOUND = 1e-6  # [m]
LOCKSTEP_HEADING_BOUND = 1e-6  # [rad]


def _sitl(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "plant_sim", "sitl", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


# The paper's scenario through its transient and past settling (58.6 s) in lockstep: 12000 ticks
# of the 40000 the README's run takes; the in-process run over the same 120 s is its twin.
LOCKSTEP_RUN = 120.0  # [s]
LOCKSTEP_STEADY = (90.0, 120.0)  # [s] in-process: position RMS 6.4 mm (6.5 mm over 200-400 s)


def test_lockstep_sitl_matches_in_process_simulation(tmp_path, paper_run):
    out = tmp_path / "sitl"
    scen = scenario_file(
        tmp_path,
        simulation__duration=LOCKSTEP_RUN,
        simulation__steady_window=list(LOCKSTEP_STEADY),
    )
    proc = _sitl("--scenario", str(scen), "--out", str(out), timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "steady RMS" in proc.stdout
    sitl = Timeseries.read_csv(out / "timeseries.csv")
    rows = round(LOCKSTEP_RUN * 100) + 1
    assert len(paper_run) == 40001 and len(sitl) == rows
    ref = Timeseries(paper_run.data[:rows], paper_run.columns)
    np.testing.assert_allclose(sitl["t"], ref["t"], atol=1e-9)
    for col in ("x", "y"):
        assert np.max(np.abs(sitl[col] - ref[col])) < LOCKSTEP_POSITION_BOUND
    assert np.max(np.abs(sitl["psi"] - ref["psi"])) < LOCKSTEP_HEADING_BOUND
    # Forces, reference and estimate travel as float32: equal to float32 precision.
    for col in ("tau_surge", "tau_sway", "tau_yaw", "x_d", "psi_d", "bhat_surge", "bhat_yaw"):
        np.testing.assert_allclose(sitl[col], ref[col], rtol=1e-5, atol=1e-5)
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "sitl-lockstep"
    assert s["settling_time_5cm_s"] < 65.0
    assert s["steady_rms"]["position_m"] < 0.01
    for name in ("fig1_track", "fig2_states", "fig3_inputs", "fig4_disturbance"):
        assert (out / f"{name}.png").stat().st_size > 1000
    assert (out / "vehicle.tlog").stat().st_size > 100_000


REALTIME_RUN = 15.0  # [s] on the wall clock: what only the wall clock shows, no more


def test_realtime_sitl_tracks_within_the_core_bounds(tmp_path):
    """On the wall clock (the state up to one ODOMETRY period old, UDP delays, a loop not
    synchronised with the vehicle) the loop keeps the core's steady bound: started on the
    reference with the observer at b(0), the steady state the core reaches after 200 s, RMS
    position error below 1 cm over 7.5-15 s. The paper's transient (below 5 cm by 65 s) is the
    lockstep test's, above: the wall clock adds nothing to it but a minute.
    """
    scen = near_reference(tmp_path, REALTIME_RUN, "steady.yaml")
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_sim", "sitl", "--scenario", str(scen), "--out",
         str(tmp_path / "steady"), "--realtime", "--no-telemetry", "--no-figures"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        output, _ = proc.communicate(timeout=REALTIME_RUN + 90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    out = tmp_path / "steady"
    assert json.loads((out / "summary.json").read_text())["mode"] == "sitl-realtime"
    ts = Timeseries.read_csv(out / "timeseries.csv")
    assert ts["t"][-1] == pytest.approx(REALTIME_RUN, abs=0.02)
    s = summary(ts, (REALTIME_RUN / 2, REALTIME_RUN), 5.0)
    assert s["steady_rms"]["position_m"] < 0.01
    assert s["steady_max_position_error_m"] < 0.02


def test_sitl_rejects_a_bad_scenario_in_one_line(tmp_path):
    bad = scenario_file(tmp_path, simulation__duration=-1.0)
    proc = _sitl("--scenario", str(bad), "--out", str(tmp_path / "o"), timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "simulation.duration" in proc.stderr


@pytest.mark.slow  # a process on the wall clock
def test_the_vehicle_says_done_on_its_end_of_run_pipe(tmp_path):
    """The supervisor learns that the run has ended from ``--done-fd``, not from a log line."""
    r, w = os.pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "plant_sim", "serve", "--scenario", str(PAPER), "--mavlink",
             f"udpin:127.0.0.1:{free_udp_port()}", "--duration", "0.3", "--no-telemetry",
             "--out", str(tmp_path), "--done-fd", str(w)],
            cwd=ROOT, pass_fds=(w,), stderr=subprocess.DEVNULL,
        )  # fmt: skip
        os.close(w)
        w = -1
        readable, _, _ = select.select([r], [], [], 60.0)
        assert readable, "no word on the end-of-run pipe within 60 s"
        assert os.read(r, 16) == b"done\n"
        assert proc.wait(30) == 0
        assert (tmp_path / "timeseries.csv").is_file()  # the outputs are written before it
    finally:
        os.close(r)
        if w >= 0:
            os.close(w)
