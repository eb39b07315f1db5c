"""The real-time SITL through the project's relay with 50 ms each way: time alignment (TIMESYNC)
and prediction keep it tracking (issue 11).

Before prediction, every cell of the fault study at 50 ms each way diverged to tens of metres:
the state is 5 periods old at use and the force acts 5 periods after the tick, far past the
3-period limit of the linearised loop. Here the service syncs to the vehicle's clock, asks for
one state per tick, and predicts the state to the moment its force acts.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from plant_sim.relay import Impairments, RelayConfig
from plant_sim.scenario import load_scenario
from plant_sim.sitl import run_sitl
from service.record.timeseries import Timeseries
from tests.sitl_helpers import near_reference

DELAY = 0.05  # [s] each way
RUN = 10.0  # [s] on the wall clock: 5 s steady after the transient
STEADY_FROM = 5.0  # [s] the transient of a near-converged start is over by then
# [m] position RMS bound: the undelayed loop holds ~6 mm on this scenario; the study's target
# with prediction at 50 ms each way is within 2x of that in process. On the wall clock the
# relay's scheduling and the TIMESYNC estimate's error (half the path asymmetry, ~1 ms here)
# add a little; 2 cm still tells tracking (mm) from divergence (m) by three orders.
RMS_BOUND = 0.02


@pytest.mark.slow
@pytest.mark.exclusive  # it counts failsafes on the wall clock: the machine to itself
def test_realtime_sitl_through_50_ms_each_way_tracks_with_prediction(tmp_path: Path) -> None:
    path = near_reference(tmp_path, RUN)
    scenario = replace(load_scenario(path), path=path)
    out = tmp_path / "out"
    svc, veh = out / "service_stats.json", out / "vehicle_stats.json"
    summary, _ = run_sitl(
        scenario,
        out,
        realtime=True,
        relay=RelayConfig.symmetric(Impairments(delay=DELAY), seed=1),
        extra_service=["--no-telemetry", "--stats", str(svc)],
        extra_vehicle=["--no-telemetry", "--stats", str(veh)],
        timeout=RUN + 60.0,
        figures=False,
    )
    s, v = json.loads(svc.read_text()), json.loads(veh.read_text())
    ts = Timeseries.read_csv(out / "timeseries.csv")
    steady = ts["t"] >= STEADY_FROM
    e = np.hypot(ts["x"] - ts["x_d"], ts["y"] - ts["y_d"])[steady]
    rms = float(np.sqrt(np.mean(e**2)))
    print(
        f"\n50 ms each way: steady RMS {rms * 1e3:.2f} mm, max {e.max() * 1e3:.2f} mm; "
        f"state age p50 {s['state_age']['p50_ms']:.1f} ms, time to act p50 "
        f"{s['time_to_act']['p50_ms']:.1f} ms; timesync {s['timesync']}; "
        f"failsafes {s['failsafe_events']}, vehicle timeouts {v['timeouts']}"
    )
    # The service saw the delay: the state is at least the 50 ms path old at use, and its
    # force acts half the 100 ms round trip after the tick (relay jitter 0, so within 5 ms).
    assert s["timesync"]["synced"]
    assert s["state_age"]["p50_ms"] >= 50.0
    assert s["time_to_act"]["p50_ms"] == pytest.approx(50.0, abs=5.0)
    assert s["failsafe_events"] == 0 and v["timeouts"] == 0
    assert rms < RMS_BOUND, f"steady position RMS {rms:.4f} m through 50 ms each way"
    assert summary["steady_rms"]["position_m"] < RMS_BOUND
