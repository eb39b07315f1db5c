"""`python -m plant_sim sitl` starts telemetry: a zenoh client on another process sees the
guidance service's samples, status, config and liveliness, and the simulator's truth."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from service.telemetry.client import query_config
from tests.conftest import ROOT
from tests.sitl_helpers import scenario_file


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow  # real-time SITL with zenoh
def test_realtime_sitl_publishes_telemetry_a_client_can_watch(tmp_path):
    port = _free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    scen = scenario_file(tmp_path, simulation__duration=8.0, simulation__steady_window=[4.0, 8.0])
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_sim", "sitl", "--scenario", str(scen), "--out",
         str(tmp_path / "out"), "--realtime", "--telemetry", endpoint],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    got: dict[str, list[dict]] = {"telemetry": [], "status": [], "state": [], "disturbance": []}
    alive: list[str] = []
    lock = threading.Lock()

    def on(kind: str):
        def cb(sample: zenoh.Sample) -> None:
            with lock:
                got[kind].append(json.loads(sample.payload.to_bytes()))

        return cb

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
            time.sleep(4.0)
            with lock:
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
    assert len(tel) > 250  # 100 Hz for about 4 s
    seqs = [s["seq"] for s in tel]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost on loopback
    last = tel[-1]
    for field in ("t", "x", "y", "psi", "u", "v", "r", "x_d", "x_e", "bhat_surge", "state_age"):
        assert isinstance(last[field], float), field
    assert snapshot["status"] and snapshot["status"][-1]["mode"] == "TRACKING"
    assert len(snapshot["state"]) > 250 and len(snapshot["disturbance"]) > 250
    assert any("vessel/1/guidance/alive" in a for a in alive)
    assert any("vessel/1/sim/alive" in a for a in alive)
