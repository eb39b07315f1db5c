"""A thruster lost at sea, over the SITL: the vehicle's azimuth stops making thrust, the operator
tells the service over zenoh (`service.operator`), and the allocation goes on without it from
the next tick, said in one line; the operator's bad requests are one line each."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import pytest
import zenoh

from plant_sim.processes import free_tcp_port
from service.telemetry.client import query_actuators
from tests.conftest import FOUR_AZIMUTH, ROOT
from tests.sitl_helpers import near_reference

FAIL_AT = 20.0  # [s] simulated: fore_stbd trips
RUN = 60.0  # [s] simulated
LOST = "fore_stbd"


@pytest.mark.slow  # a lockstep SITL with zenoh, 60 s simulated
def test_a_thruster_lost_over_the_sitl_is_allocated_around_once_the_operator_says_so(tmp_path):
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    scen = near_reference(
        tmp_path, RUN, base=FOUR_AZIMUTH, simulation__steady_window=[40.0, RUN],
        simulation__actuator_faults=[{"actuator": LOST, "start": FAIL_AT}],
    )  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_sim", "sitl", "--scenario", str(scen), "--out",
         str(tmp_path / "out"), "--telemetry", endpoint, "--no-figures"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    samples: list[dict] = []
    arrived = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        with arrived:
            samples.append(json.loads(sample.payload.to_bytes()))
            arrived.notify_all()

    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        with zenoh.open(conf) as session:
            sub = session.declare_subscriber("vessel/1/guidance/telemetry", on_sample)
            state = query_actuators(session, 1, timeout=30.0)
            assert state is not None and state["lost"] == [], state
            names = state["actuators"]
            bad = query_actuators(session, 1, "lose=bow_thruster")
            assert bad is not None and "is not one of" in bad["error"], bad
            with arrived:  # the operator hears of it once the vessel is past the fault
                assert arrived.wait_for(lambda: samples and samples[-1]["t"] > FAIL_AT, 60.0)
            reply = query_actuators(session, 1, f"lose={LOST}")
            with arrived:
                assert arrived.wait_for(lambda: samples[-1]["t"] > RUN - 1.0, 120.0)
            sub.undeclare()
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    text = out.decode()
    assert proc.returncode == 0, text
    assert reply is not None and reply["lost"] == [LOST], reply
    assert reply["not_alone"] == []  # three azimuths still give every axis
    assert reply["text"].startswith(f"actuator {LOST} lost: allocating without it from tick ")
    service_log = (tmp_path / "out" / "service.log").read_text()
    assert reply["text"] in service_log  # said once, in the log (and to the vehicle)
    i = names.index(LOST)
    told_at = reply["from_tick"] / 100.0  # [s] 100 Hz ticks from 0
    after = [s for s in samples if s["t"] > told_at]
    before = [s for s in samples if s["t"] < told_at]  # the client's first to the report
    assert after and all(s["thrust"][i] == 0.0 for s in after)  # from that tick on
    assert any(s["thrust"][i] > 0.0 for s in before)  # allocated to until the service knew
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    # The three left hold the track as before the loss: in process over 40-60 s, 2.78 mm with
    # all four, 2.74 mm told at 20.3 s, 4.08 mm never told (the observer takes the missing
    # force for a disturbance)
    assert summary["steady_rms"]["position_m"] < 0.0035, summary["steady_rms"]
