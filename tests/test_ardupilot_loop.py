"""The whole loop through ArduPilot Rover SITL: the paper's ellipse, tracked against the truth.

Runs when an ``ardurover`` binary is found (``ARDUROVER``, else the build script's default
place); otherwise it skips saying how to build one. It runs on the wall clock (speedup 1, the
service's delay prediction on): in lockstep with a speedup ArduPilot's clock runs on while the
service computes and the paper's yaw gain rings (README, "ArduPilot Rover"). The run is
shortened to 120 s of the scenario (about 2.5 minutes with ArduPilot's 24 s to arm); the bounds
are for the converged part, after 80 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from plant_sim.ardupilot.cli import SIGNAL, _start_disturbance, build_physics
from plant_sim.ardupilot.sitl import extra_parameters, run_ardupilot_sitl
from plant_sim.scenario import Scenario
from service.record.timeseries import Timeseries
from tests.ardupilot_helpers import ardurover_binary

DURATION = 120.0  # [s] of the scenario
CONVERGED = 80.0  # [s] after which the bounds hold


@pytest.mark.slow
def test_the_paper_ellipse_through_ardupilot_tracks_against_the_truth(
    paper: Scenario, tmp_path: Path
) -> None:
    binary = ardurover_binary()
    s, _ = run_ardupilot_sitl(
        paper, tmp_path, binary, speedup=1.0, realtime=True, duration=DURATION
    )
    truth = Timeseries.read_csv(tmp_path / "truth_at_ticks.csv")
    est = Timeseries.read_csv(tmp_path / "estimate.csv")
    late = truth["t"] >= CONVERGED
    assert truth["t"][-1] >= DURATION - 0.5
    # Tracking against the truth: within the EKF's error (a few cm) and the observer's lag.
    truth_error = np.hypot(truth["x"] - truth["x_d"], truth["y"] - truth["y_d"])[late]
    assert np.sqrt(np.mean(truth_error**2)) < 0.10, s
    assert truth_error.max() < 0.25, s
    # The estimate the service tracks with is the EKF's, a few cm from the truth.
    est_error = np.hypot(est["x"] - truth["x"], est["y"] - truth["y"])[late]
    assert np.sqrt(np.mean(est_error**2)) < 0.10, s
    assert s["ardupilot"]["failsafe_events"] == 0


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
