"""`python -m plant_sim sitl` starts telemetry: a zenoh client on another process sees the
guidance service's samples, status, config and liveliness, and the simulator's truth."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import zenoh

from plant_sim.processes import free_tcp_port
from service.telemetry.client import query_config
from tests import independent as ind
from tests.conftest import ROOT
from tests.sitl_helpers import scenario_file

RUN = 10.0  # [s] on the wall clock
# Samples of each stream the client must see: 2 s at 100 Hz. The client joins once the
# service answers its config query: 1-4 s into the run on a busy machine, 7 s seen once under
# CI's two workers (it then got 298 of 300 before the run ended).
WANTED = 200
LATE = 1.5  # [s] of tracking: the observer's transient, 5 N exp(-K0 t), below its band after


@pytest.mark.slow  # real-time SITL with zenoh
def test_realtime_sitl_publishes_telemetry_a_client_can_watch(tmp_path):
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    scen = scenario_file(tmp_path, simulation__duration=RUN, simulation__steady_window=[4.0, RUN])
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_sim", "sitl", "--scenario", str(scen), "--out",
         str(tmp_path / "out"), "--realtime", "--telemetry", endpoint, "--no-figures"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    got: dict[str, list[dict]] = {"telemetry": [], "status": [], "state": [], "disturbance": []}
    alive: list[str] = []
    late_samples = [0]  # telemetry samples past LATE
    arrived = threading.Condition()

    def on(kind: str):
        def cb(sample: zenoh.Sample) -> None:
            with arrived:
                got[kind].append(json.loads(sample.payload.to_bytes()))
                if kind == "telemetry" and got[kind][-1]["t_ref"] > LATE:
                    late_samples[0] += 1
                arrived.notify_all()

        return cb

    def enough() -> bool:  # WANTED samples of each stream, the last status tracking
        # and, for the observer's band below, half of them past the transient (a client that
        # joined at once had its WANTED samples by 2 s: 84 of them after 1.5 s, seen in CI)
        return (
            all(len(got[k]) > WANTED for k in ("telemetry", "state", "disturbance"))
            and late_samples[0] > WANTED // 2
            and bool(got["status"] and got["status"][-1]["mode"] == "TRACKING")
        )

    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        with zenoh.open(conf) as session:
            subs = [
                session.declare_subscriber("vessel/1/guidance/telemetry", on("telemetry")),
                session.declare_subscriber("vessel/1/guidance/status", on("status")),
                session.declare_subscriber("vessel/1/sim/state", on("state")),
                session.declare_subscriber("vessel/1/sim/disturbance", on("disturbance")),
                session.liveliness().declare_subscriber(
                    "vessel/*/**", lambda s: alive.append(f"{s.kind}:{s.key_expr}"), history=True
                ),
            ]
            config = query_config(session, 1, timeout=15.0)
            with arrived:  # all of it comes within the run
                arrived.wait_for(enough, timeout=RUN + 30.0)
                snapshot = {k: list(v) for k, v in got.items()}
            del subs
        assert proc.wait(60) == 0, proc.stdout.read().decode() if proc.stdout else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert config is not None and config["config"]["rate_hz"] == 100.0
    assert config["version"]
    tel = snapshot["telemetry"]
    assert len(tel) > WANTED, f"{len(tel)} telemetry samples"
    seqs = [s["seq"] for s in tel]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost on loopback
    last = tel[-1]
    # The law's error: of the state predicted to the moment the force acts, once the clocks
    # are synced (real time, prediction on by default); of the measured state before.
    x, y = (last["x"], last["y"]) if last["x_p"] is None else (last["x_p"], last["y_p"])
    assert last["x_p"] is not None, "no prediction in a real-time SITL after 4 s"
    assert last["x_e"] == pytest.approx(x - last["x_d"], abs=1e-9), "x_e != x_p - x_d"
    assert last["y_e"] == pytest.approx(y - last["y_d"], abs=1e-9), "y_e != y_p - y_d"
    # Predicted over the ~1 ms from sampling to action on loopback: within 1 cm of measured.
    # The horizon of one tick may be longer when a busy machine holds a process back (31 ms
    # seen in CI), so its median over the ticks that predicted is what is bounded.
    assert abs(last["x_p"] - last["x"]) < 0.01 and abs(last["y_p"] - last["y"]) < 0.01
    horizons = [s["horizon"] for s in tel if s["x_p"] is not None]
    assert min(horizons) >= 0.0
    assert float(np.median(horizons)) < 0.02, f"median horizon {np.median(horizons)} s on loopback"
    assert 0.0 <= last["state_age"] < 0.1, f"state_age {last['state_age']} s"
    # The simulator publishes the paper's b(t) on its clock (tests/independent.py, typed in).
    dist = snapshot["disturbance"]
    b_true = ind.paper_disturbance(np.array([d["t"] for d in dist]))
    b_sent = np.array([[d["b_surge"], d["b_sway"], d["b_yaw"]] for d in dist])
    np.testing.assert_allclose(b_sent, b_true, atol=1e-9, err_msg="sim/disturbance is not b(t)")
    # The estimate tracks it: b~ starts below 5 N (|b| < 5 N on every axis, b_hat(0) = 0) and
    # decays as exp(-K0 t_ref); what is left is the filter error of the paper's sinusoids, at
    # most sum A w / sqrt(K0^2 + w^2) per axis (0.095 N, 0.243 N, 0.065 N m); a state up to a
    # period old adds little. Band: the transient plus 1.5 times the filter error.
    late = [s for s in tel if s["t_ref"] > LATE]
    assert len(late) > WANTED // 2, f"too few telemetry samples after {LATE} s: {len(late)}"
    b_at = ind.paper_disturbance(np.array([s["t"] for s in late]))
    transient = 5.0 * np.exp(-2.0 * np.array([s["t_ref"] for s in late]))
    for i, (axis, bound) in enumerate((("surge", 0.095), ("sway", 0.243), ("yaw", 0.065))):
        err = np.abs(np.array([s[f"bhat_{axis}"] for s in late]) - b_at[:, i])
        worst = float(np.max(err - transient))
        assert worst < 1.5 * bound, f"telemetry bhat_{axis} is {worst:.3f} beyond its band"
    assert snapshot["status"] and snapshot["status"][-1]["mode"] == "TRACKING"
    assert len(snapshot["state"]) > WANTED and len(snapshot["disturbance"]) > WANTED
    assert any("vessel/1/guidance/alive" in a for a in alive)
    assert any("vessel/1/sim/alive" in a for a in alive)
