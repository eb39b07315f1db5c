"""Zenoh telemetry: sessions, publishers, watch, record and plot, over real loopback sessions.

Every session listens or connects on a free 127.0.0.1 port; nothing leaves the host.
"""

from __future__ import annotations

import gc
import io
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from plant_sim.processes import free_tcp_port
from plant_sim.scenario import Scenario
from plant_sim.truth import SimTruthPublisher
from protocol.types import VesselState
from service.events import VehicleHeartbeat
from service.node import GuidanceNode, TickOutput
from service.record.figures import FIGURE_FILES
from service.record.timeseries import COLUMNS, Timeseries
from service.session import GuidanceSession
from service.telemetry import schema
from service.telemetry.__main__ import main
from service.telemetry.client import (
    RECORD_COLUMNS,
    Event,
    RecordWriter,
    TruthTrack,
    VesselTable,
    Watcher,
    query_config,
    watch,
)
from service.telemetry.publisher import TelemetryPublisher, encode
from service.telemetry.session import (
    SessionSettings,
    TelemetryError,
    build_config,
    open_session,
    wait_for_peers,
)
from tests.conftest import ROOT, ZENOH_CONFIGS

PEER_LOCALHOST = ZENOH_CONFIGS / "peer-localhost.json5"
CLIENT_ROUTER = ZENOH_CONFIGS / "client-router.json5"
RATE = 100.0  # [Hz]


def free_port() -> int:
    return free_tcp_port()


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def listen(ep: str) -> SessionSettings:
    return SessionSettings(listen=(ep,))


def connect(ep: str) -> SessionSettings:
    return SessionSettings(connect=(ep,))


def wait_until(cond: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


class Collector:
    """Samples of one key expression, decoded, in arrival order."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.samples: list[tuple[str, dict[str, Any]]] = []
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.samples.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    def data(self, key_expr: str | None = None) -> list[dict[str, Any]]:
        return [d for k, d in list(self.samples) if key_expr is None or k == key_expr]

    def close(self) -> None:
        self._sub.undeclare()


def guidance_ticks(paper: Scenario, n: int, period: float = 1.0 / RATE) -> Iterator[TickOutput]:
    """``n`` real ticks of the guidance node on a vessel that drifts off the reference."""
    node = GuidanceNode(paper.guidance)
    node.start(0.0)
    for k in range(n):
        t = k * period
        ref = paper.guidance.reference(t)
        x, y, psi = ref.pos
        state = VesselState(t, x + 0.1, y - 0.05, psi + 0.02 + 2 * math.pi, 0.2, 0.01, 0.001)
        yield node.track(state, t, fresh=True, armed=True)


def wait_matched(publisher: Any, key_expr: str, timeout: float) -> bool:
    """Wait until a subscriber's interest in ``key_expr`` has reached ``publisher``'s session
    (zenoh's matching status of a probe publisher there), instead of sleeping."""
    deadline = time.monotonic() + timeout
    while publisher._session is None:  # the background thread opens it
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    probe = publisher._session.declare_publisher(key_expr)
    try:
        return wait_until(lambda: probe.matching_status.matching, timeout)
    finally:
        probe.undeclare()


def expected(sample: dict[str, Any]) -> dict[str, Any]:
    """What a subscriber decodes from a published sample (NaN -> null)."""
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in sample.items()
    }


# Sessions -----------------------------------------------------------------------------------


def test_session_opens_without_scouting_delay(endpoint: str) -> None:
    t0 = time.perf_counter()
    with open_session(listen(endpoint)) as a:
        t_listen = time.perf_counter() - t0
        t1 = time.perf_counter()
        with open_session(connect(endpoint)) as b:
            t_connect = time.perf_counter() - t1
            assert wait_for_peers(b, 2.0) and wait_for_peers(a, 2.0)
    print(f"\nsession open: listener {t_listen * 1e3:.1f} ms, connector {t_connect * 1e3:.1f} ms")
    # zenoh's default scouting delay alone is 500 ms
    assert t_listen < 0.2
    assert t_connect < 0.2


def test_config_layers(tmp_path: Path) -> None:
    def get(config: zenoh.Config, key: str) -> Any:
        return json.loads(config.get_json(key))

    c = build_config(SessionSettings(), environ={})
    assert get(c, "mode") == "peer"
    assert get(c, "scouting/multicast/enabled") is False
    assert get(c, "scouting/delay") == 0
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(c, "connect/endpoints") == []

    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] } }\n')
    c = build_config(SessionSettings(), environ={"ZENOH_CONFIG": str(f)})  # from the environment
    assert get(c, "mode") == "client"
    assert get(c, "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    assert get(c, "scouting/multicast/enabled") is False  # left unset by the file: our default
    # flags replace the file's values; the flag's file wins over the environment's
    other = tmp_path / "other.json5"
    other.write_text("{ scouting: { multicast: { enabled: true } } }\n")
    s = SessionSettings(config_file=other, connect=("tcp/10.0.0.2:7447",), mode="peer")
    c = build_config(s, environ={"ZENOH_CONFIG": str(f)})
    assert get(c, "mode") == "peer"
    assert get(c, "scouting/multicast/enabled") is True  # the file's own value is kept
    assert get(c, "connect/endpoints") == ["tcp/10.0.0.2:7447"]
    # a peer does not dial its own listener
    c = build_config(SessionSettings(config_file=PEER_LOCALHOST, listen=("tcp/127.0.0.1:7447",)))
    assert get(c, "connect/endpoints") == []
    c = build_config(SessionSettings(config_file=CLIENT_ROUTER))
    assert get(c, "mode") == "client" and get(c, "scouting/multicast/enabled") is False


def test_bad_config_and_endpoints_give_one_line(tmp_path: Path, endpoint: str) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peerx" }\n')
    cases = [
        (SessionSettings(config_file=tmp_path / "missing.json5"), "missing.json5"),
        (SessionSettings(config_file=bad), "bad.json5"),
        (SessionSettings(connect=("nonsense",)), "--connect"),
    ]
    for settings, named in cases:
        with pytest.raises(TelemetryError) as err:
            open_session(settings)
        assert named in str(err.value) and "\n" not in str(err.value), str(err.value)
    # a client that reaches no router, a listener on a busy port: the endpoint is named
    closed = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(TelemetryError, match=closed.split("/")[1]):
        open_session(SessionSettings(connect=(closed,), mode="client"))
    with open_session(listen(endpoint)), pytest.raises(TelemetryError, match=endpoint):
        open_session(listen(endpoint))


def test_cli_bad_options_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    argvs = [
        ["watch", "--zenoh-config", str(bad), "--duration", "1"],
        ["watch", "--vessel", "300"],
        ["record", "--out", str(tmp_path / "nodir" / "x.csv"), "--duration", "1"],
        ["plot", str(tmp_path / "missing.csv"), "--out", str(tmp_path)],
        ["watch", "--connect", f"tcp/127.0.0.1:{free_port()}", "--mode", "client"],
    ]
    for argv in argvs:
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own errors
            code = int(exc.code or 0)
        assert code == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, (argv, err)


# Publishers -------------------------------------------------------------------------------


def test_every_field_arrives_with_its_key(paper: Scenario, endpoint: str) -> None:
    config = {"rate": RATE, "gains": {"C1": [1.0, 1.0, 1.0]}}
    with open_session(listen(endpoint)) as sub:
        tel_c = Collector(sub, "vessel/7/**")
        tel = TelemetryPublisher(7, settings=connect(endpoint), config=config)
        sim = SimTruthPublisher(7, settings=connect(endpoint))
        with tel, sim:
            assert tel.wait_ready(2.0) and sim.wait_ready(2.0)
            assert wait_for_peers(sub, 2.0, count=2)
            # the subscriber's declaration has reached both
            assert wait_matched(tel, "vessel/7/guidance/telemetry", 2.0)
            assert wait_matched(sim, "vessel/7/sim/state", 2.0)
            published = []
            node_status = []
            for k, out in enumerate(guidance_ticks(paper, 20)):
                s = schema.tick_sample(
                    out, out.setpoint.time_s, lateness=1e-4, state_age=2e-3, overruns=k // 10
                )
                tel.publish_tick(s)
                published.append(s)
            session = GuidanceSession(paper.guidance)
            session.receive(VehicleHeartbeat(armed=True), 0.0)
            # The publisher counts its peers once a poll period (it saw none at open).
            assert wait_until(lambda: tel.stats().peers >= 1, 3.0), "no zenoh peer counted"
            st = schema.status_sample(session.status(1.0))
            tel.publish_status(st)
            node_status.append(st)
            sim.publish(0.5, (1.0, 2.0, 0.3, 0.4, 0.05, 0.01), (1.5, -2.0, 0.25), (3.0, 4.0, 5.0))
            reply = query_config(sub, 7, timeout=2.0)
            assert wait_until(lambda: len(tel_c.data("vessel/7/guidance/telemetry")) == 20, 2.0)
            assert wait_until(lambda: len(tel_c.data("vessel/7/sim/disturbance")) == 1, 2.0)
            assert wait_until(
                lambda: any(d.get("mode") for d in tel_c.data("vessel/7/guidance/status")), 2.0
            )

    names = [n for n, _ in schema.TELEMETRY_FIELDS]
    got = tel_c.data("vessel/7/guidance/telemetry")
    for seq, (pub, rec) in enumerate(zip(published, got, strict=True)):
        assert list(rec) == ["seq", *names[1:]]  # every field, in the documented order
        assert rec == {"seq": seq, **expected(pub)}
    first = got[0]
    assert first["failsafe"] is False and first["x_d"] is not None
    assert -math.pi < first["psi_e"] <= math.pi  # wrapped, although psi is not
    assert first["psi"] > math.pi
    assert first["tau_surge"] is None  # applied force unknown to the guidance

    status = next(d for d in tel_c.data("vessel/7/guidance/status") if d.get("mode"))
    assert set(status) == {n for n, _ in schema.STATUS_FIELDS}
    assert {k: status[k] for k in node_status[0]} == expected(node_status[0])
    assert status["mode"] == "WAITING_FOR_STATE" and status["armed"] is True
    assert status["telemetry_dropped"] == 0 and status["zenoh_peers"] >= 1

    (state,) = tel_c.data("vessel/7/sim/state")
    assert list(state) == [n for n, _ in schema.SIM_STATE_FIELDS]
    assert state["t"] == 0.5 and state["psi"] == 0.3 and state["tau_yaw"] == 5.0
    (dist,) = tel_c.data("vessel/7/sim/disturbance")
    assert dist == {"seq": 0, "t": 0.5, "b_surge": 1.5, "b_sway": -2.0, "b_yaw": 0.25}

    assert reply is not None
    assert reply["config"] == config and reply["sysid"] == 7
    assert isinstance(reply["version"], str) and reply["version"]
    # the units of every field, as documented in the schema
    assert reply["units"] == {ch: dict(u) for ch, u in schema.UNITS.items()}
    assert reply["units"]["guidance/telemetry"]["tau_cmd_yaw"] == "N m"
    assert reply["units"]["guidance/telemetry"]["r"] == "rad/s"


def run_loop(rate: float, duration: float, tick: Callable[[int], None]) -> None:
    """Call ``tick(k)`` at ``rate`` [Hz] for ``duration`` [s] on deadlines (no drift)."""
    period = 1.0 / rate
    start = time.monotonic()
    for k in range(round(duration * rate)):
        delay = start + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        tick(k)


@pytest.mark.slow
def test_100hz_for_3s_loses_nothing(paper: Scenario, endpoint: str) -> None:
    n = 300
    samples = [schema.tick_sample(out, out.setpoint.time_s) for out in guidance_ticks(paper, n)]
    with open_session(listen(endpoint)) as sub:
        c = Collector(sub, "vessel/1/guidance/telemetry")
        with TelemetryPublisher(1, settings=connect(endpoint)) as tel:
            assert tel.wait_ready(2.0) and wait_for_peers(sub, 2.0)
            time.sleep(0.1)
            costs: list[float] = []

            def tick(k: int) -> None:
                t0 = time.perf_counter()
                tel.publish_tick(samples[k])
                costs.append(time.perf_counter() - t0)

            run_loop(RATE, n / RATE, tick)
            assert wait_until(lambda: len(c.data()) >= n, 2.0)
            stats = tel.stats()
    seqs = [d["seq"] for d in c.data()]
    assert seqs == list(range(n))
    assert [d["t"] for d in c.data()] == [s["t"] for s in samples]
    assert stats.dropped == 0 and stats.unsent == 0 and stats.errors == 0
    cost = np.array(costs)
    print(
        f"\npublish_tick at 100 Hz: mean {cost.mean() * 1e6:.2f} us, "
        f"p99 {np.percentile(cost, 99) * 1e6:.2f} us, max {cost.max() * 1e6:.1f} us"
    )
    assert np.median(cost) < 50e-6


@pytest.mark.slow
def test_decimation_sets_the_rate(paper: Scenario, endpoint: str) -> None:
    n, decimation = 100, 4
    samples = [schema.tick_sample(out, out.setpoint.time_s) for out in guidance_ticks(paper, n)]
    with open_session(listen(endpoint)) as sub:
        c = Collector(sub, "vessel/2/guidance/telemetry")
        arrivals: list[float] = []
        sub_t = sub.declare_subscriber(
            "vessel/2/guidance/telemetry", lambda s: arrivals.append(time.monotonic())
        )
        with TelemetryPublisher(2, settings=connect(endpoint), decimation=decimation) as tel:
            assert tel.wait_ready(2.0) and wait_for_peers(sub, 2.0)
            time.sleep(0.1)
            kept = []
            run_loop(RATE, n / RATE, lambda k: kept.append(tel.publish_tick(samples[k])))
            assert wait_until(lambda: len(c.data()) >= n // decimation, 2.0)
            time.sleep(0.05)
        sub_t.undeclare()
    got = c.data()
    assert kept == [k % decimation == 0 for k in range(n)]
    assert [d["t"] for d in got] == [samples[k]["t"] for k in range(0, n, decimation)]
    assert [d["seq"] for d in got] == list(range(n // decimation))
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    assert rate == pytest.approx(RATE / decimation, rel=0.2)


@pytest.mark.slow
def test_full_queue_drops_oldest_and_counts(endpoint: str) -> None:
    with open_session(listen(endpoint)) as sub:
        c = Collector(sub, "vessel/4/guidance/**")
        tel = TelemetryPublisher(4, settings=connect(endpoint), queue_size=10, flush_period=0.5)
        with tel:
            assert tel.wait_ready(2.0) and wait_for_peers(sub, 2.0)
            time.sleep(0.6)  # the first flush has passed: the queue is empty
            for k in range(25):
                tel.publish_tick({"t": float(k)})
            tel.publish_status({"t": 0.0, "mode": "TRACKING"})
            assert wait_until(lambda: len(c.data("vessel/4/guidance/telemetry")) >= 10, 2.0)
            assert wait_until(
                lambda: any(d["mode"] for d in c.data("vessel/4/guidance/status")), 2.0
            )
            assert tel.stats().dropped == 15
    got = c.data("vessel/4/guidance/telemetry")
    assert [d["seq"] for d in got] == list(range(15, 25))  # the oldest went, the gap shows it
    status = [d for d in c.data("vessel/4/guidance/status") if d["mode"]][-1]
    assert status["telemetry_dropped"] == 15


@pytest.mark.slow
def test_status_on_change_and_at_1hz(endpoint: str) -> None:
    with open_session(listen(endpoint)) as sub:
        c = Collector(sub, "vessel/6/guidance/status")
        tel = TelemetryPublisher(6, settings=connect(endpoint), status_period=0.5)
        with tel:
            assert tel.wait_ready(2.0) and wait_for_peers(sub, 2.0)
            time.sleep(0.1)
            t0 = time.monotonic()
            for k in range(100):  # every tick; the mode changes twice
                mode = "TRACKING" if 30 <= k < 60 else "FAILSAFE"
                tel.publish_status({"t": k * 0.01, "mode": mode})
                time.sleep(0.01)
            time.sleep(0.6)
            elapsed = time.monotonic() - t0
    modes = [d["mode"] for d in c.data()]
    changes = [m for i, m in enumerate(modes) if m and (i == 0 or modes[i - 1] != m)]
    assert changes[-3:] == ["FAILSAFE", "TRACKING", "FAILSAFE"]
    # changes at once, the rest every status_period: far fewer than the 100 offers
    assert len(modes) <= 3 + elapsed / 0.5 + 2


# Failures never block control ---------------------------------------------------------------


def hammer(tel: TelemetryPublisher, n: int = 5000) -> float:
    """Call publish_tick ``n`` times; return the longest call [s]. The garbage collector is
    off meanwhile: late in a suite, one of its full passes over the test process's objects
    took up to 172 ms (measured with gc.callbacks over the fast lane), which says nothing of
    the publisher."""
    worst = 0.0
    sample = {"t": 0.0, "x": 1.0}
    gc.disable()
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            tel.publish_tick(sample)
            tel.publish_status({"mode": "TRACKING"})
            worst = max(worst, time.perf_counter() - t0)
    finally:
        gc.enable()
    return worst


@pytest.mark.slow
@pytest.mark.exclusive  # it times single calls: the machine to itself
def test_unreachable_peer_never_blocks_and_is_reported_once() -> None:
    closed = f"tcp/127.0.0.1:{free_port()}"
    problems: list[str] = []
    tel = TelemetryPublisher(
        9, settings=connect(closed), on_problem=problems.append, peer_grace=0.3
    )
    with tel:
        t0 = time.perf_counter()
        worst = hammer(tel)
        total = time.perf_counter() - t0
        assert wait_until(lambda: bool(problems), 2.0)
        hammer(tel)
        time.sleep(0.6)  # more peer checks
    assert total < 0.5 and worst < 0.05
    assert len(problems) == 1, problems
    assert closed in problems[0] and "control continues" in problems[0]


@pytest.mark.exclusive  # it times single calls: the machine to itself
@pytest.mark.parametrize("case", ["bad file", "no router"])
def test_session_that_cannot_open_never_blocks_and_is_reported_once(
    tmp_path: Path, case: str
) -> None:
    if case == "bad file":
        bad = tmp_path / "broken.json5"
        bad.write_text("{ mode: 'peer', connect: ")
        settings = SessionSettings(config_file=bad)
        named = "broken.json5"
    else:
        named = f"127.0.0.1:{free_port()}"
        settings = SessionSettings(connect=(f"tcp/{named}",), mode="client")
    problems: list[str] = []
    tel = TelemetryPublisher(9, settings=settings, on_problem=problems.append, retry_period=0.1)
    with tel:
        t0 = time.perf_counter()
        worst = hammer(tel)
        total = time.perf_counter() - t0
        time.sleep(0.5)  # several failed retries
        hammer(tel, 100)
        stats = tel.stats()
    assert total < 0.5 and worst < 0.05
    assert len(problems) == 1, problems
    assert named in problems[0] and "\n" not in problems[0]
    assert not stats.session_open and stats.unsent > 0 and stats.sent == 0


@pytest.mark.slow
def test_vanished_peer_is_reported_once(endpoint: str) -> None:
    problems: list[str] = []
    sub = open_session(listen(endpoint))
    tel = TelemetryPublisher(3, settings=connect(endpoint), on_problem=problems.append)
    with tel:
        assert tel.wait_ready(2.0) and wait_for_peers(sub, 2.0)
        assert wait_until(lambda: tel.stats().peers == 1, 2.0)
        sub.close()
        assert wait_until(lambda: bool(problems), 3.0)
        hammer(tel, 1000)
        time.sleep(0.6)
    assert len(problems) == 1 and "gone" in problems[0], problems


# Watch ------------------------------------------------------------------------------------


def test_vessel_table_logic() -> None:
    table = VesselTable()

    def ev(sysid: int, channel: str, alive: bool | None = None, **data: Any) -> Event:
        return Event(sysid, channel, alive, data or None, at=10.0)

    assert table.render(10.0)[-1] == "(no vessels)"
    assert table.apply(ev(1, schema.GUIDANCE_ALIVE, True)) == "vessel 1: guidance up"
    assert table.apply(ev(1, schema.GUIDANCE_ALIVE, True)) is None  # repeated history
    assert table.apply(ev(2, schema.TELEMETRY, seq=0, t=1.0)) is None  # not alive: not shown
    assert [v.sysid for v in table.present()] == [1]
    table.apply(ev(1, schema.TELEMETRY, seq=0, t=1.0, x=2.5, x_e=0.01, failsafe=False))
    table.apply(ev(1, schema.TELEMETRY, seq=3, t=1.03, x=2.6, x_e=0.02, bhat_surge=1.25))
    table.apply(ev(1, schema.SIM_DISTURBANCE, t=1.03, b_surge=1.5, b_sway=0.0, b_yaw=0.1))
    assert table.apply(ev(1, schema.SIM_ALIVE, True)) == "vessel 1: sim up"
    view = table.present()[0]
    assert view.lost == 2 and view.samples == 2 and view.mode == "TRACKING"
    table.apply(ev(1, schema.STATUS, mode="FAILSAFE"))
    lines = table.render(10.5)
    assert len(lines) == 2
    assert all(s in lines[1] for s in ("FAILSAFE", "2.600", "1.25", "1.50", "guid+sim", "0.50"))
    assert table.apply(ev(1, schema.GUIDANCE_ALIVE, False)) == "vessel 1: guidance gone"
    assert [v.sysid for v in table.present()] == [1]  # the simulator is still there
    assert table.apply(ev(1, schema.SIM_ALIVE, False)) == "vessel 1: sim gone (vessel gone)"
    assert table.present() == [] and table.apply(ev(1, schema.SIM_ALIVE, False)) is None


def test_watcher_finds_a_vessel_and_sees_it_go(endpoint: str) -> None:
    with open_session(listen(endpoint)) as s, Watcher(s) as w:
        table = VesselTable()
        notices: list[str] = []

        def pump(cond: Callable[[], bool]) -> bool:
            def step() -> bool:
                for e in w.poll(0.01):
                    n = table.apply(e)
                    if n:
                        notices.append(n)
                return cond()

            return wait_until(step, 3.0)

        with TelemetryPublisher(12, settings=connect(endpoint)) as tel:
            assert pump(lambda: "vessel 12: guidance up" in notices)
            tel.publish_tick({"t": 1.0, "x": 3.0})
            assert pump(lambda: bool(table.present()) and table.present()[0].telemetry is not None)
        assert pump(lambda: "vessel 12: guidance gone (vessel gone)" in notices)
        assert table.present() == []


def test_watch_once_in_a_table(endpoint: str) -> None:
    with (
        open_session(listen(endpoint)) as s,
        Watcher(s) as w,
        TelemetryPublisher(5, settings=connect(endpoint)) as tel,
    ):
        assert tel.wait_ready(2.0) and wait_for_peers(s, 2.0)
        assert wait_matched(tel, "vessel/5/guidance/telemetry", 2.0)  # the watcher subscribed
        tel.publish_tick({"t": 2.0, "x": 1.5, "y": -0.25})
        out = io.StringIO()
        table = watch(w, out, once=True, tty=False)
    lines = out.getvalue().splitlines()
    assert lines[0].split()[0] == "vessel" and lines[1].split()[0] == "5"
    assert "1.500" in lines[1] and "\x1b" not in out.getvalue()
    assert table.present()[0].telemetry == {"seq": 0, "t": 2.0, "x": 1.5, "y": -0.25}


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.telemetry", *args]


CLI_ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.mark.slow
def test_watch_cli_smoke(endpoint: str) -> None:
    with TelemetryPublisher(8, settings=listen(endpoint)) as tel:
        stop = threading.Event()

        def feed() -> None:
            k = 0
            while not stop.wait(0.02):
                tel.publish_tick({"t": k * 0.02, "x": 1.0 + k, "y": 2.0})
                k += 1

        feeder = threading.Thread(target=feed)
        feeder.start()
        try:
            proc = subprocess.run(
                cli("watch", "--connect", endpoint, "--duration", "2.5", "--refresh", "0.5"),
                capture_output=True,
                text=True,
                timeout=20,
                cwd=ROOT,
                env=CLI_ENV,
            )
        finally:
            stop.set()
            feeder.join()
    assert proc.returncode == 0, proc.stderr
    assert "vessel 8: guidance up" in proc.stdout
    rows = [ln for ln in proc.stdout.splitlines() if ln.split()[:1] == ["8"]]
    assert rows and "TRACKING" in rows[-1]
    assert "\x1b" not in proc.stdout  # not a terminal: plain lines


# Record and plot ----------------------------------------------------------------------------


def test_truth_track_interpolates() -> None:
    tr = TruthTrack()
    assert tr.at(0.0) is None
    tr.add({"t": 0.0, "b_surge": 0.0, "b_sway": 1.0, "b_yaw": -1.0})
    tr.add({"t": 1.0, "b_surge": 2.0, "b_sway": 1.0, "b_yaw": 1.0})
    tr.add({"t": 0.5, "b_surge": 9.0, "b_sway": 9.0, "b_yaw": 9.0})  # out of order: ignored
    assert tr.at(0.0) == (0.0, 1.0, -1.0)
    assert tr.at(0.25) == pytest.approx((0.5, 1.0, -0.5))
    assert tr.at(1.5) is None and tr.at(-0.1) is None


def test_record_writer_rows() -> None:
    buf = io.BytesIO()
    w = RecordWriter(buf, hold=0.2)
    assert buf.getvalue().decode() == ",".join(RECORD_COLUMNS) + "\n"
    assert RECORD_COLUMNS[: len(COLUMNS)] == COLUMNS
    tel = {
        "seq": 0, "t": 0.5, "x": 1.0, "y": 2.0, "psi": 7.0, "u": 0.1, "v": 0.2, "r": 0.3,
        "x_d": 1.1, "y_d": 2.1, "psi_d": 7.1, "x_e": -0.1, "y_e": -0.1, "psi_e": -0.1,
        "tau_cmd_surge": 10.0, "tau_cmd_sway": 20.0, "tau_cmd_yaw": 30.0,
        "tau_surge": None, "tau_sway": 21.0, "tau_yaw": None,
        "bhat_surge": 1.0, "bhat_sway": 2.0, "bhat_yaw": 3.0,
        "failsafe": False, "saturated": True, "overruns": 2, "state_age": 0.004, "lateness": None,
    }  # fmt: skip
    w.add_telemetry(tel, now=0.0)  # no simulator known: written at once, b NaN
    w.flush(0.0)
    w.add_disturbance({"t": 0.0, "b_surge": 0.0, "b_sway": 0.0, "b_yaw": 0.0})
    w.add_telemetry({**tel, "seq": 1, "t": 0.75}, now=1.0)  # waits for b at t >= 0.75
    w.flush(1.0)
    assert w.rows == 1
    w.add_disturbance({"t": 1.0, "b_surge": 4.0, "b_sway": -4.0, "b_yaw": 8.0})
    w.add_telemetry({**tel, "seq": 2, "t": 2.0}, now=1.1)  # no b at 2.0 within the hold
    w.flush(1.1)
    assert w.rows == 2
    w.flush(1.4)
    assert w.rows == 3
    lines = buf.getvalue().decode().splitlines()
    rows = [dict(zip(RECORD_COLUMNS, map(float, ln.split(",")), strict=True)) for ln in lines[1:]]
    assert rows[0]["t"] == 0.5 and math.isnan(rows[0]["b_surge"])
    assert rows[0]["tau_surge"] == 10.0 and rows[0]["tau_sway"] == 21.0  # applied, else commanded
    assert rows[0]["psi"] == 7.0 and rows[0]["saturated"] == 1.0 and rows[0]["failsafe"] == 0.0
    assert math.isnan(rows[0]["lateness"]) and rows[0]["overruns"] == 2.0
    assert (rows[1]["b_surge"], rows[1]["b_sway"], rows[1]["b_yaw"]) == (3.0, -3.0, 6.0)
    assert math.isnan(rows[2]["b_yaw"])


@pytest.mark.slow
def test_record_cli_until_sigterm(paper: Scenario, endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "rec.csv"
    samples = [schema.tick_sample(o, o.setpoint.time_s) for o in guidance_ticks(paper, 400)]
    hub = listen(endpoint)
    with open_session(hub) as session:  # one session, shared by both publishers
        tel = TelemetryPublisher(1, session=session)
        sim = SimTruthPublisher(1, session=session)
        with tel, sim:
            proc = subprocess.Popen(
                cli("record", "--out", str(out), "--connect", endpoint),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                cwd=ROOT,
                env=CLI_ENV,
            )
            try:
                assert wait_until(lambda: len(list(session.info.peers_zid())) >= 1, 10.0)
                time.sleep(0.3)

                def tick(k: int) -> None:
                    s = samples[k]
                    b = (10.0 * s["t"], -1.0, 0.5)
                    sim.publish(s["t"], [s[n] for n in ("x", "y", "psi", "u", "v", "r")], b)
                    tel.publish_tick(s)

                run_loop(RATE, 1.5, tick)
                time.sleep(0.4)
                proc.send_signal(signal.SIGTERM)
                stdout, stderr = proc.communicate(timeout=10)
            finally:
                if proc.poll() is None:
                    proc.kill()
    assert proc.returncode == 0, stderr
    assert "recording vessel 1" in stderr and "wrote 150 rows" in stdout
    text = out.read_text()
    assert text.endswith("\n")
    assert text.splitlines()[0] == ",".join(RECORD_COLUMNS)
    ts = Timeseries.read_csv(out)
    assert len(ts) == 150
    assert ts.columns[: len(COLUMNS)] == COLUMNS
    assert list(ts["seq"]) == list(range(150))
    np.testing.assert_allclose(ts["t"], [s["t"] for s in samples[:150]])
    np.testing.assert_allclose(ts["x_d"], [s["x_d"] for s in samples[:150]])
    np.testing.assert_allclose(ts["bhat_yaw"], [s["bhat_yaw"] for s in samples[:150]])
    np.testing.assert_allclose(ts["tau_surge"], [s["tau_cmd_surge"] for s in samples[:150]])
    # the true disturbance comes from the simulator's samples, matched by time
    np.testing.assert_allclose(ts["b_surge"], 10.0 * ts["t"], atol=1e-12)
    assert np.all(ts["b_sway"] == -1.0)


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
def test_plot_writes_the_four_figures(tmp_path: Path) -> None:
    t = np.arange(200) * 0.01
    data = np.zeros((t.size, len(RECORD_COLUMNS)))
    data[:, 0] = t
    cols = {name: i for i, name in enumerate(RECORD_COLUMNS)}
    data[:, cols["x"]] = np.cos(t)
    data[:, cols["x_d"]] = np.cos(t) + 0.01
    data[:, cols["b_surge"]] = np.nan  # no simulator in this recording
    rec = tmp_path / "rec.csv"
    Timeseries(data, RECORD_COLUMNS).write_csv(rec)
    out = tmp_path / "figs"
    assert main(["plot", str(rec), "--out", str(out)]) == 0
    for name in FIGURE_FILES:
        assert (out / name).stat().st_size > 1000


def test_peer_localhost_config_meshes(tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "peer.json5"
    cfg.write_text(PEER_LOCALHOST.read_text().replace("7447", str(port)))
    hub = SessionSettings(config_file=cfg, listen=(f"tcp/127.0.0.1:{port}",))
    other = SessionSettings(config_file=cfg)
    with (
        TelemetryPublisher(1, settings=hub) as tel,
        SimTruthPublisher(1, settings=other) as sim,
        open_session(other) as s,
        Watcher(s, 1) as w,
    ):
        table = VesselTable()

        def both() -> bool:
            tel.publish_tick({"t": 0.0})
            sim.publish_disturbance({"t": 0.0, "b_surge": 1.0, "b_sway": 0.0, "b_yaw": 0.0})
            for e in w.poll(0.05):
                table.apply(e)
            v = table.present()
            return bool(v) and v[0].telemetry is not None and v[0].disturbance is not None

        # the watcher dialled the guidance service only; it learns the simulator by gossip
        assert wait_until(both, 5.0)
        assert table.present()[0].guidance_alive and table.present()[0].sim_alive
        assert len(list(s.info.peers_zid())) == 2  # a direct link to each


def test_encode_has_no_nan() -> None:
    payload = encode({"a": math.nan, "b": np.float32(np.inf), "c": np.int64(3), "d": True})
    assert json.loads(payload) == {"a": None, "b": None, "c": 3, "d": True}
