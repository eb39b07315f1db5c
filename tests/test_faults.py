"""Under faults: keep control, lose nothing.

The fault relay itself (in process, plain sockets), then the real vehicle and service processes
on the wall clock: 20 % loss both ways, a 2 s link outage, kill -9 and restart of either
process, and SIGINT/SIGTERM at seeded random moments with every output checked afterwards.
Every test picks free ports, bounds every wait and kills what it started.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from plant_sim.__main__ import main as plant_sim_main
from plant_sim.processes import free_udp_port
from plant_sim.relay import (
    DirectionCounts,
    Impairments,
    Outage,
    Relay,
    RelayConfig,
)
from plant_sim.scenario import load_scenario
from plant_sim.sitl import run_sitl
from plant_sim.twin import ideal_twin
from protocol.mavlink import dialect, open_link
from service.record.timeseries import Timeseries, tracking_errors
from tests.sitl_helpers import Events, near_reference, start, start_when_ready

pytestmark = pytest.mark.slow  # real-time SITL under faults and a UDP relay on the wall clock

PERIOD = 0.01  # [s] the paper's control period
TIMEOUT = 0.5  # [s] the vehicle's setpoint timeout (paper.yaml)
START_TIMEOUT = 20.0  # [s] for a process to come up (imports on a loaded 2-core machine)
STOP_TIMEOUT = 10.0  # [s] for a process to exit after a signal
NO_TELEMETRY = ["--no-telemetry"]  # zenoh is not under test here, and costs CPU

# -- The relay, in process ------------------------------------------------------------------

N = 2000  # datagrams per direction
COPIES = 4  # the payload is its 4-byte index repeated: a flipped bit is outvoted


def _payload(i: int) -> bytes:
    return i.to_bytes(4, "big") * COPIES


def _index(data: bytes) -> int:
    """The index of a (possibly one-bit-corrupted) payload, by majority of its copies."""
    words = [data[4 * k : 4 * k + 4] for k in range(COPIES)]
    word = max(set(words), key=words.count)
    return int.from_bytes(word, "big")


@contextlib.contextmanager
def relay_between(config: RelayConfig) -> Iterator[tuple[Relay, socket.socket, socket.socket]]:
    """An in-process relay (in a thread) from a service socket to a vehicle socket."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    service = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    service.bind(("127.0.0.1", 0))
    for s in (vehicle, service):
        s.setblocking(False)
    relay = Relay(("127.0.0.1", 0), vehicle.getsockname(), config, log=lambda line: None)
    stop = threading.Event()
    thread = threading.Thread(target=relay.run, args=(stop,), daemon=True)
    thread.start()
    try:
        yield relay, service, vehicle
    finally:
        stop.set()
        thread.join(5.0)
        vehicle.close()
        service.close()
    assert not thread.is_alive()


def _drain(sock: socket.socket, into: list[tuple[float, bytes]]) -> None:
    while True:
        try:
            data = sock.recv(65535)
        except BlockingIOError:
            return
        into.append((time.monotonic(), data))


def _exchange(
    config: RelayConfig, n: int = N, pace: float = 0.0
) -> tuple[dict[str, DirectionCounts], list[bytes], list[bytes], dict[int, float]]:
    """Send ``n`` datagrams each way through a relay; return its counts, what each end
    received, and when each service-side datagram was sent [s, monotonic]."""
    at_vehicle: list[tuple[float, bytes]] = []
    at_service: list[tuple[float, bytes]] = []
    sent: dict[int, float] = {}
    with relay_between(config) as (relay, service, vehicle):
        deadline = time.monotonic() + 10.0
        k = 0  # vehicle-side datagrams sent: only once the relay knows the service's address
        for i in range(n):
            sent[i] = time.monotonic()
            service.sendto(_payload(i), relay.listen_address)
            while relay.service_address is None and time.monotonic() < deadline:
                time.sleep(1e-4)
                if i == 0:
                    break  # the first may be lost: the next one teaches the relay
            if relay.service_address is not None:
                vehicle.sendto(_payload(k), relay.vehicle_side_address)
                k += 1
            _drain(vehicle, at_vehicle)
            _drain(service, at_service)
            time.sleep(pace if pace else 2e-4)  # below the sockets' buffers, not a flood
        while k < n:
            vehicle.sendto(_payload(k), relay.vehicle_side_address)
            k += 1
            time.sleep(2e-4)
        quiet = time.monotonic() + 0.3  # > REORDER_HOLD and any delay used here
        while time.monotonic() < quiet:
            _drain(vehicle, at_vehicle)
            _drain(service, at_service)
            time.sleep(1e-3)
    return relay.counts, [d for _, d in at_vehicle], [d for _, d in at_service], sent


def _late_first_arrivals(indices: list[int]) -> int:
    """Indices whose first arrival came after a higher index had arrived."""
    seen: set[int] = set()
    top, late = -1, 0
    for i in indices:
        if i not in seen:
            seen.add(i)
            late += i < top
        top = max(top, i)
    return late


IMPAIRED = Impairments(loss=0.2, duplicate=0.1, reorder=0.05, corrupt=0.05)


def test_relay_impairs_each_direction_independently_and_counts_everything():
    counts, at_vehicle, at_service, _ = _exchange(RelayConfig.symmetric(IMPAIRED, seed=7))
    for name, got in (("to_vehicle", at_vehicle), ("to_service", at_service)):
        c = counts[name]
        assert c.received == N
        # Binomial counts within 4.5 standard deviations of their expectation.
        for value, p in ((c.dropped, 0.2), (c.duplicated, 0.8 * 0.1), (c.corrupted, 0.8 * 0.05)):
            assert abs(value - p * N) < 4.5 * np.sqrt(p * (1 - p) * N), (name, value, p)
        assert c.dropped_outage == 0
        # Nothing unaccounted for, and the far end received exactly what was forwarded.
        assert c.received - c.dropped + c.duplicated == (
            c.forwarded + c.send_errors + c.unroutable + c.discarded_at_stop
        )
        assert c.send_errors == c.unroutable == 0
        assert len(got) == c.forwarded
        # A corrupted datagram differs from its original in exactly one bit.
        indices = [_index(d) for d in got]
        flips = [
            bin(int.from_bytes(d, "big") ^ int.from_bytes(_payload(i), "big")).count("1")
            for d, i in zip(got, indices, strict=True)
        ]
        assert set(flips) <= {0, 1}
        corrupted_delivered = sum(flips)
        assert c.corrupted <= corrupted_delivered <= 2 * c.corrupted  # a duplicate is a copy
        # Every reordered datagram arrived after the one that overtook it, and only those.
        assert c.reordered > 0.6 * 0.05 * 0.8 * N
        assert _late_first_arrivals(indices) == c.reordered
        assert len(indices) - len(set(indices)) == c.duplicated
    # The two directions draw from their own streams.
    assert counts["to_vehicle"].dropped != counts["to_service"].dropped


def test_relay_is_deterministic_for_a_seed():
    config = RelayConfig.symmetric(IMPAIRED, seed=3)
    _, v1, s1, _ = _exchange(config, n=400)
    _, v2, s2, _ = _exchange(config, n=400)
    _, v3, _, _ = _exchange(RelayConfig.symmetric(IMPAIRED, seed=4), n=400)
    assert v1 == v2 and s1 == s2
    assert v1 != v3


@pytest.mark.exclusive  # it times the relay's delays to the millisecond on the wall clock
def test_relay_delays_with_jitter_in_one_direction_only():
    config = RelayConfig(to_vehicle=Impairments(delay=0.030, jitter=0.010), seed=1)
    at_vehicle: list[tuple[float, bytes]] = []
    at_service: list[tuple[float, bytes]] = []
    sent: dict[int, float] = {}
    sent_back: dict[int, float] = {}
    with relay_between(config) as (relay, service, vehicle):
        for i in range(600):  # a datagram each way every 3 ms, the ends polled every 0.5 ms
            if i % 6 == 0:
                sent[i // 6] = time.monotonic()
                service.sendto(_payload(i // 6), relay.listen_address)
            if i % 6 == 3 and relay.service_address is not None:
                sent_back[i // 6] = time.monotonic()
                vehicle.sendto(_payload(i // 6), relay.vehicle_side_address)
            time.sleep(5e-4)
            _drain(vehicle, at_vehicle)
            _drain(service, at_service)
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            _drain(vehicle, at_vehicle)
            _drain(service, at_service)
            time.sleep(5e-4)
    late = np.array([t - sent[_index(d)] for t, d in at_vehicle]) * 1e3  # [ms]
    assert late.size == 100
    # Delay 30 +- 10 ms, seen by a receiver polled every 0.5 ms, of a relay woken by select.
    assert late.min() > 19.5 and late.max() < 42.0
    assert abs(np.mean(late) - 30.0) < 3.5
    back = np.array([t - sent_back[_index(d)] for t, d in at_service]) * 1e3
    assert back.size == len(sent_back) and np.median(back) < 1.5
    order = [_index(d) for _, d in at_vehicle]
    assert order != sorted(order)  # a jitter wider than the interval reorders
    assert relay.counts["to_vehicle"].reordered == 0  # ... but that is not --reorder


def test_relay_outage_drops_everything_in_its_window():
    config = RelayConfig(outages=(Outage(0.2, 0.3),), outage_from="start")
    t0 = time.monotonic()  # the relay's run starts just after this
    counts, at_vehicle, _, sent = _exchange(config, n=300, pace=2e-3)
    got = {_index(d) for d in at_vehicle}
    lost = [sent[i] - t0 for i in range(300) if i not in got]
    kept = [sent[i] - t0 for i in got]
    margin = 0.02  # [s] thread start and send-to-receive latency
    assert lost and min(lost) > 0.2 - margin and max(lost) < 0.5 + margin
    assert not [t for t in kept if 0.2 + margin < t < 0.5 - margin]
    c = counts["to_vehicle"]
    assert c.dropped == c.dropped_outage == len(lost)
    assert counts["to_service"].dropped == counts["to_service"].dropped_outage > 0


def test_relay_impairs_only_after_its_clean_start():
    config = RelayConfig.symmetric(Impairments(loss=1.0), impair_after=0.2, outage_from="start")
    t0 = time.monotonic()
    counts, at_vehicle, _, sent = _exchange(config, n=200, pace=2e-3)
    got = {_index(d) for d in at_vehicle}
    assert got and max(sent[i] - t0 for i in got) < 0.2 + 0.02
    assert min(sent[i] - t0 for i in range(200) if i not in got) > 0.2 - 0.02
    assert counts["to_vehicle"].dropped == 200 - len(got)


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["--loss", "1.5"], "--loss: expected a probability in [0, 1]"),
        (["--delay", "-3"], "--delay: expected milliseconds >= 0"),
        (["--outage", "4"], "--outage: expected START:DURATION"),
        (["--outage", "4:0"], "outage duration: expected a finite time > 0 s"),
        (["--reorder", "0.1,0.2,0.3"], "--reorder: expected V or TO_VEHICLE,TO_SERVICE"),
        (["--seed", "-1"], "--seed: expected an integer >= 0"),
        (["--impair-after", "nan"], "--impair-after: expected seconds >= 0"),
    ],
)
def test_relay_rejects_bad_options_in_one_line(capsys, args, text):
    argv = ["relay", "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", *args]
    with pytest.raises(SystemExit) as exc:
        plant_sim_main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and text in err


def test_relay_rejects_a_bad_address_in_one_line(capsys):
    argv = ["relay", "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:port"]
    assert plant_sim_main(argv) == 2
    err = capsys.readouterr().err
    assert err == "error: --forward: port 'port' is not an integer\n"


# -- Real processes ---------------------------------------------------------------------------


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[bytes] | Events]]:
    """Processes a test starts (and their milestone pipes); whatever still runs at the end is
    killed, and the pipes are closed."""
    started: list[subprocess.Popen[bytes] | Events] = []
    yield started
    for p in started:
        if isinstance(p, Events):
            p.close()
        elif p.poll() is None:
            p.kill()
            p.wait(STOP_TIMEOUT)


def vehicle(
    procs: list, scen: Path, port: int, out: Path, log: Path
) -> tuple[subprocess.Popen[bytes], Events]:
    """A real-time vehicle listening on ``port``, recording into ``out``; and its milestones."""
    events = Events()
    p = start(["plant_sim", "serve", "--scenario", str(scen), "--mavlink",
               f"udpin:127.0.0.1:{port}", "--out", str(out), "--stats", str(out / "stats.json"),
               *NO_TELEMETRY], log, events)  # fmt: skip
    procs.extend((p, events))
    return p, events


def service(
    procs: list, scen: Path, port: int, stats: Path, log: Path, extra: Sequence[str] = ()
) -> tuple[subprocess.Popen[bytes], Events]:
    """A real-time guidance service sending to ``port``; and its milestones."""
    events = Events()
    p = start(["service", "--config", str(scen), "--mavlink", f"udpout:127.0.0.1:{port}",
               "--stats", str(stats), *NO_TELEMETRY, *extra], log, events)  # fmt: skip
    procs.extend((p, events))
    return p, events


def _tail(log: Path) -> str:
    with contextlib.suppress(OSError):
        return log.read_text(errors="replace")[-2000:]
    return "(no log)"


def stop_with(proc: subprocess.Popen[bytes], sig: int, log: Path) -> None:
    """Send ``sig`` and require a clean exit (status 0) within `STOP_TIMEOUT`."""
    proc.send_signal(sig)
    try:
        code = proc.wait(STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"{log.name}: running {STOP_TIMEOUT:g} s after {sig!r}") from None
    assert code == 0, f"{log.name}: exit status {code} after {sig!r}:\n{_tail(log)}"


def position_error(ts: Timeseries) -> np.ndarray:
    """Position error [m] per row (NaN before the first setpoint)."""
    ex, ey, _ = tracking_errors(ts)
    return np.hypot(ex, ey)


def zero_force(ts: Timeseries) -> np.ndarray:
    return (ts["tau_surge"] == 0.0) & (ts["tau_sway"] == 0.0) & (ts["tau_yaw"] == 0.0)


def setpoint_gap(ts: Timeseries, after: float = 0.0) -> tuple[int, int]:
    """Rows ``[first, end)`` of the longest stretch (after time ``after``) over which the
    applied setpoint's context did not change: no setpoint arrived from row ``first - 1`` to
    row ``end`` (row ``first`` shows the last setpoint before the gap)."""
    psi_d = ts["psi_d"]
    changed = np.concatenate(([True], psi_d[1:] != psi_d[:-1]))
    changed &= np.isfinite(psi_d)
    idx = np.nonzero(changed & (ts["t"] >= after))[0]
    gaps = np.diff(idx)
    k = int(np.argmax(gaps))
    return int(idx[k]), int(idx[k + 1])


def check_zero_force_within_timeout(ts: Timeseries, first: int, end: int) -> int:
    """The vehicle held the last setpoint for its timeout, then applied zero force until the
    next setpoint; return the first zero-force row."""
    zero = zero_force(ts)
    t = ts["t"]
    assert not zero[first]
    k = first + int(np.argmax(zero[first:end]))
    assert zero[k], "no zero force in the gap"
    # The last setpoint arrived within (t[first] - T, t[first]]: the timeout fires 0.5 s later.
    assert TIMEOUT - PERIOD - 1e-9 <= t[k] - t[first] <= TIMEOUT + PERIOD + 1e-9
    assert zero[k:end].all(), "force applied again without a new setpoint"
    return k


def read_tlog(path: Path) -> dict[str, int]:
    """Walk the .tlog's records (8-byte stamp + one MAVLink frame) to its exact end, then read
    it with pymavlink; both must find the same messages. Returns counts per type."""
    data = path.read_bytes()
    i = records = 0
    while i < len(data):
        assert i + 10 < len(data), f"record {records} at byte {i}: cut"
        magic, length, flags = data[i + 8], data[i + 9], data[i + 10]
        assert magic in (0xFD, 0xFE), f"record {records} at byte {i}: no frame"
        # MAVLink 2: 10 header + payload + 2 CRC (+ 13 signature); MAVLink 1: 6 + payload + 2
        size = 12 + length + (13 if flags & 0x01 else 0) if magic == 0xFD else 8 + length
        i += 8 + size
        records += 1
    assert i == len(data), "the last record is cut"
    log = mavutil.mavlink_connection(str(path))
    counts: dict[str, int] = {}
    try:
        while (msg := log.recv_match()) is not None:
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    finally:
        log.close()
    assert "BAD_DATA" not in counts
    assert sum(counts.values()) == records
    return counts


def read_record(out: Path) -> Timeseries:
    """The vehicle's timeseries.csv, checked row by row: one per period, none missing."""
    ts = Timeseries.read_csv(out / "timeseries.csv")
    assert len(ts) > 10
    np.testing.assert_allclose(np.diff(ts["t"]), PERIOD, atol=1e-9)
    return ts


# 20 % loss -----------------------------------------------------------------------------------

LOSSY_SECONDS = 15.0  # [s] of vehicle time
LOSSY_STEADY = (5.0, 15.0)  # [s]
LOSSY_CLEAN = 3.0  # [s] on the relay clock (from the service's first datagram) without loss
# Bounds at 20 % loss both ways. Measured (30-35 s runs from this start): RMS 5.1-7.2 mm, worst
# 8.6-10.9 mm, against 6-7 mm RMS without loss (the paper's steady 6.5 mm: the observer's lag on
# the sinusoidal disturbances); the distance to the ideal twin, the link's own effect, at most
# 0.46-0.70 mm against 0.24-0.59 mm without loss. Mechanism: a lost setpoint is held one more
# period by the vehicle's zero-order hold, and a tick that lost both of its two ODOMETRYs (4 %
# of ticks) uses a state 10-20 ms old; the linearised loop stays stable with the state up to 2
# periods old (bench/study_faults.py), so loss costs a fraction of a millimetre. Bounds: RMS
# 2 cm and worst 3 cm (about 3x the measured, and far below a diverging loop's metres); twin
# distance 2 mm (about 3x the worst measured link effect). No failsafe is expected (10 ticks in
# a row without a fresh state: 0.04**10) nor a setpoint timeout (50 setpoints lost in a row).
LOSSY_RMS_BOUND = 0.02  # [m]
LOSSY_MAX_BOUND = 0.03  # [m]
LOSSY_TWIN_BOUND = 0.002  # [m]


def test_tracks_within_2_cm_at_20_percent_loss_both_ways(tmp_path):
    scen = load_scenario(near_reference(tmp_path, LOSSY_SECONDS))
    out = tmp_path / "lossy"
    # A clean link while the processes start and arm (an arming exchange lost at the start
    # lets the released vessel run free until the next HEARTBEAT, up to 1 s: a start offset of
    # up to 8 cm that is not what this test is about), then 20 % loss from 4 s on, which covers
    # the whole steady window.
    relay = RelayConfig.symmetric(Impairments(loss=0.2), impair_after=LOSSY_CLEAN, seed=20)
    s, _ = run_sitl(
        scen,
        out,
        realtime=True,
        relay=relay,
        extra_service=[*NO_TELEMETRY, "--stats", str(out / "service_stats.json")],
        extra_vehicle=[*NO_TELEMETRY, "--stats", str(out / "vehicle_stats.json")],
        timeout=LOSSY_SECONDS + 60.0,
        figures=False,
    )
    counts = s["relay"]["counts"]
    for name in ("to_vehicle", "to_service"):
        share = counts[name]["dropped"] / counts[name]["received"]
        assert 0.13 < share < 0.21, (name, share)  # 20 % of the 21-22 s after the clean start
    ts = read_record(out)
    t = ts["t"]
    w = (t >= LOSSY_STEADY[0]) & (t <= LOSSY_STEADY[1])
    err = position_error(ts)[w]
    assert np.sqrt(np.mean(err**2)) < LOSSY_RMS_BOUND
    assert err.max() < LOSSY_MAX_BOUND
    twin = ideal_twin(ts, scen)
    deviation = twin.deviation[twin.window(*LOSSY_STEADY)]
    print(
        f"20 % loss: RMS {np.sqrt(np.mean(err**2)) * 1e3:.2f} mm, worst {err.max() * 1e3:.2f} mm,"
        f" twin RMS {np.sqrt(np.mean(twin.twin_error[twin.window(*LOSSY_STEADY)] ** 2)) * 1e3:.2f}"
        f" mm, deviation max {deviation.max() * 1e3:.3f} mm"
    )
    assert deviation.max() < LOSSY_TWIN_BOUND
    # Loss alone never starves either side for long: no failsafe, no setpoint timeout.
    svc = json.loads((out / "service_stats.json").read_text())
    veh = json.loads((out / "vehicle_stats.json").read_text())
    assert svc["failsafe_events"] == 0
    assert veh["timeouts"] == 0


# A 2 s outage --------------------------------------------------------------------------------

OUTAGE = Outage(4.0, 2.0)  # [s] after the relay's first datagram
TAKEN_OVER = 0.5  # [s] after force returns: the fast velocity loop has the vessel again
RECOVERY_AFTER = 3.0  # [s] after force returns
# During the 1.5 s without force (the outage less the vehicle's timeout) the disturbance
# (about 2 N on 24-34 kg, 0.9 N m on 2.8 kg m^2 in yaw) drifts the vessel some 25 cm and 0.4
# rad off. When force returns the velocity loop halves the position error within 0.25 s; the
# rest closes at the position loop's rate, C1 = 0.05 1/s (about 5 % a second). Measured: 26 cm
# at the return, 14 cm 0.5 s later, 12 cm after 3 s. Required: below 20 cm after 3 s,
# shrinking, and growing no more than 5 mm while the velocity loop settles.
RECOVERED_BOUND = 0.20  # [m]
SHRINK_AFTER_OUTAGE = 0.95  # [-] error at RECOVERY_AFTER / error at TAKEN_OVER, at most


def test_a_2_s_outage_gives_zero_force_a_failsafe_and_both_recover(tmp_path, procs):
    scen = near_reference(tmp_path, 60.0)
    vport, rport = free_udp_port(), free_udp_port()
    out = tmp_path / "v"
    vlog, slog, rlog = (tmp_path / f"{n}.log" for n in ("vehicle", "service", "relay"))
    relay = start_when_ready(
        ["plant_sim", "relay", "--listen", f"127.0.0.1:{rport}", "--forward",
         f"127.0.0.1:{vport}", "--outage", f"{OUTAGE.start}:{OUTAGE.duration}",
         "--stats", str(tmp_path / "relay.json")], rlog, "relay",
    )  # fmt: skip
    procs.append(relay)
    v, v_events = vehicle(procs, scen, vport, out, vlog)
    # The vehicle's HEARTBEAT comes once a second, so two of them can be 3 s apart across a 2 s
    # outage: beyond the default 3 s timeout, the vehicle would (rightly) be lost. This test
    # is about the states' outage; losing the vehicle is tests/test_phases.py's.
    heartbeat = ("--heartbeat-timeout", str(OUTAGE.duration + 3.0))
    s, s_events = service(procs, scen, rport, tmp_path / "service.json", slog, heartbeat)
    timeout = START_TIMEOUT + OUTAGE.start + OUTAGE.duration + 5.0
    v_events.wait_for("setpoints_resumed", timeout)
    time.sleep(RECOVERY_AFTER + 0.5)
    stopped_at = time.time()  # [s, wall] the vehicle's events carry the same clock
    stop_with(s, signal.SIGINT, slog)  # first: without the vehicle's states it would fail safe
    stop_with(v, signal.SIGINT, vlog)
    stop_with(relay, signal.SIGINT, rlog)

    ts = read_record(out)
    first, end = setpoint_gap(ts)
    k = check_zero_force_within_timeout(ts, first, end)
    t = ts["t"]
    zero_span = t[end] - t[k]  # [s] the outage less the timeout, give or take a tick or two
    assert OUTAGE.duration - TIMEOUT - 0.1 < zero_span < OUTAGE.duration - TIMEOUT + 0.1
    err = position_error(ts)
    taken, back = (np.searchsorted(t, t[end] + dt) for dt in (TAKEN_OVER, RECOVERY_AFTER))
    assert back < len(ts)
    assert not zero_force(ts)[end : back + 1].any(), "force must return with the setpoints"
    assert err[back] < RECOVERED_BOUND
    assert err[back] < SHRINK_AFTER_OUTAGE * err[taken]
    assert err[taken : back + 1].max() < err[taken] + 5e-3  # the velocity loop settling
    failsafe = s_events.wait_for("failsafe", 0.0)
    assert failsafe["text"] == "failsafe, no new state for 10 ticks"  # the words on the log
    s_events.wait_for("tracking_resumed", 0.0, after=s_events.seen.index(failsafe))
    assert json.loads((tmp_path / "service.json").read_text())["failsafe_events"] == 1
    timeout_event = v_events.wait_for("setpoint_timeout", 0.0)
    assert "no setpoint for 0.5 s, applying zero force" in timeout_event["text"]
    # One in the outage; a busy machine may take the vehicle's stop past its timeout after the
    # service's last setpoint, which is a second one, after the stop.
    timeouts = [e["time"] for e in v_events.seen if e["event"] == "setpoint_timeout"]
    assert sum(t < stopped_at for t in timeouts) == 1
    assert json.loads((out / "stats.json").read_text())["timeouts"] == len(timeouts)
    counts = json.loads((tmp_path / "relay.json").read_text())["counts"]
    assert counts["to_vehicle"]["dropped_outage"] > 150  # 2 s of 100 Hz setpoints
    # 2 s of states at 100 Hz, the control rate the service asks the vehicle for
    assert counts["to_service"]["dropped_outage"] > 150


# Process faults ------------------------------------------------------------------------------

TRACK_BEFORE_FAULT = 1.5  # [s] of tracking before a process is killed
RESUME_WINDOW = (1.0, 5.0)  # [s] after force returns: the error must shrink over this window
# The restarted peer starts the reference again (a new service) or the vessel from its initial
# state (a new vehicle), some 0.3-0.8 m from the reference: the position loop closes that at
# about C1 = 0.05 1/s, so 4 s take off about 18 %. Required: at least 10 %.
SHRINK = 0.9


def _check_resumed(ts: Timeseries, from_row: int) -> None:
    """Force is applied again from ``from_row`` on and the tracking error shrinks."""
    t = ts["t"]
    err = position_error(ts)
    a, b = (np.searchsorted(t, t[from_row] + dt) for dt in RESUME_WINDOW)
    assert b < len(ts), "the run ended too soon after the restart"
    assert not zero_force(ts)[from_row + 1 : b + 1].any()
    assert err[b] < SHRINK * err[a], (err[a], err[b])


def test_killed_service_gives_zero_force_and_a_restarted_service_resumes(tmp_path, procs):
    scen = near_reference(tmp_path, 60.0)
    port = free_udp_port()
    out = tmp_path / "v"
    vlog, slog1, slog2 = (tmp_path / f"{n}.log" for n in ("vehicle", "service1", "service2"))
    v, v_events = vehicle(procs, scen, port, out, vlog)
    s1, s1_events = service(procs, scen, port, tmp_path / "s1.json", slog1)
    s1_events.wait_for("vehicle_armed", START_TIMEOUT)
    time.sleep(TRACK_BEFORE_FAULT)
    s1.kill()
    s1.wait(STOP_TIMEOUT)
    v_events.wait_for("setpoint_timeout", 5.0)
    s2, s2_events = service(procs, scen, port, tmp_path / "s2.json", slog2)  # same vehicle port
    v_events.wait_for("setpoints_resumed", START_TIMEOUT)
    time.sleep(RESUME_WINDOW[1] + 0.5)
    stop_with(s2, signal.SIGTERM, slog2)
    stop_with(v, signal.SIGTERM, vlog)

    ts = read_record(out)
    first, end = setpoint_gap(ts)
    check_zero_force_within_timeout(ts, first, end)
    _check_resumed(ts, end)
    # The new service finds the vehicle armed already (it kept its state through the gap).
    assert s2_events.wait_for("vehicle_connected", 0.0)["armed"] is True
    stats = json.loads((out / "stats.json").read_text())
    assert stats["setpoints_stale"] == 0  # the new service's seq restarts: obeyed at once


def test_killed_vehicle_fails_the_service_safe_and_it_follows_a_new_vehicle(tmp_path, procs):
    scen = near_reference(tmp_path, 60.0)
    port = free_udp_port()
    vlog1, vlog2, slog = (tmp_path / f"{n}.log" for n in ("vehicle1", "vehicle2", "service"))
    v1, _ = vehicle(procs, scen, port, tmp_path / "v1", vlog1)
    s, s_events = service(procs, scen, port, tmp_path / "service.json", slog)
    s_events.wait_for("vehicle_armed", START_TIMEOUT)
    time.sleep(TRACK_BEFORE_FAULT)
    v1.kill()
    v1.wait(STOP_TIMEOUT)
    # Listen on the vehicle's port meanwhile: after its 10 ticks (0.1 s) without a new state
    # the service commands zero force and reports FAILSAFE.
    time.sleep(0.2)
    seen = _listen_as_vehicle(port, seconds=1.0)
    assert seen["failsafe_setpoints"] > 50 and seen["tracking_setpoints"] == 0
    assert seen["status_modes"] and set(seen["status_modes"]) == {dialect.GUIDANCE_MODE_FAILSAFE}
    assert "failsafe" in s_events.names()
    v2, v2_events = vehicle(procs, scen, port, tmp_path / "v2", vlog2)  # a new process, same port
    restarted = s_events.wait_for("vehicle_restarted", START_TIMEOUT)
    v2_events.wait_for("armed", 5.0)
    time.sleep(RESUME_WINDOW[1] + 0.5)
    stop_with(s, signal.SIGINT, slog)
    stop_with(v2, signal.SIGINT, vlog2)

    ts = read_record(tmp_path / "v2")
    guided = np.nonzero(~zero_force(ts))[0]
    assert guided.size > 0, "the new vehicle never got force"
    _check_resumed(ts, int(guided[0]))
    s_events.wait_for("tracking_resumed", 0.0, after=s_events.seen.index(restarted))
    assert json.loads((tmp_path / "service.json").read_text())["failsafe_events"] == 1


def _listen_as_vehicle(port: int, seconds: float) -> dict[str, Any]:
    """What the service sends to a silent listener on the vehicle's port for ``seconds``."""
    link = open_link(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    seen: dict[str, Any] = {"failsafe_setpoints": 0, "tracking_setpoints": 0, "status_modes": []}
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            msg = link.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            if msg.get_type() == "GUIDANCE_FORCE_SETPOINT":
                failsafe = bool(msg.flags & dialect.GUIDANCE_SETPOINT_FLAGS_FAILSAFE)
                seen["failsafe_setpoints" if failsafe else "tracking_setpoints"] += 1
            elif msg.get_type() == "GUIDANCE_STATUS":
                seen["status_modes"].append(msg.mode)
    finally:
        link.close()
    return seen


# Signals at random moments -------------------------------------------------------------------

# Each process meets each signal once: (first process, its signal, the other's signal).
STOP_ORDERS = [
    ("service", signal.SIGTERM, signal.SIGINT),  # SIGTERM: what systemd sends
    ("vehicle", signal.SIGTERM, signal.SIGINT),
]


@pytest.mark.parametrize(
    ("first", "first_sig", "second_sig"),
    STOP_ORDERS,
    ids=[f"{f}-{a.name}-then-{b.name}" for f, a, b in STOP_ORDERS],
)
def test_sigint_and_sigterm_stop_either_process_with_its_outputs_whole(
    tmp_path, procs, first, first_sig, second_sig
):
    seed = STOP_ORDERS.index((first, first_sig, second_sig))
    rng = np.random.default_rng(seed)
    scen = near_reference(tmp_path, 60.0)
    port = free_udp_port()
    out = tmp_path / "v"
    vlog, slog = tmp_path / "vehicle.log", tmp_path / "service.log"
    (v, _), (s, s_events) = (
        vehicle(procs, scen, port, out, vlog),
        service(procs, scen, port, tmp_path / "service.json", slog),
    )
    p = {"vehicle": v, "service": s}
    logs = {"vehicle": vlog, "service": slog}
    s_events.wait_for("vehicle_armed", START_TIMEOUT)
    second = "vehicle" if first == "service" else "service"
    for name, sig in ((first, first_sig), (second, second_sig)):
        time.sleep(float(rng.uniform(0.2, 1.5)))  # a random moment in the loop's life
        stop_with(p[name], sig, logs[name])
    assert s_events.wait_for("stopped", 1.0)["text"].startswith("stopped (failsafe setpoint sent)")
    svc = json.loads((tmp_path / "service.json").read_text())
    assert svc["setpoints"] > 0
    veh = json.loads((out / "stats.json").read_text())
    t_stop = veh["sim_time_s"]
    ts = read_record(out)
    assert abs(ts["t"][-1] - t_stop) <= PERIOD + 1e-9  # rows up to the stop, none lost
    counts = read_tlog(out / "vehicle.tlog")
    # 200 Hz until the service asks for its control rate, 100 Hz from then on
    assert counts["ODOMETRY"] >= 75 * t_stop
    assert counts["UNKNOWN_52100"] > 0  # the setpoints received (not in pymavlink's dialect)
    if first == "service":
        # The service's last word was a failsafe setpoint: zero force at once, no timeout.
        assert zero_force(ts)[-1]


def test_a_free_port_comes_from_below_the_ephemeral_range():
    """Ports for the children are drawn where no unbound sender's socket gets one (a
    ``udpout:`` link's is in the ephemeral range): the vehicle once found its port taken."""
    with open("/proc/sys/net/ipv4/ip_local_port_range", encoding="ascii") as fh:
        low = int(fh.read().split()[0])
    ports = {free_udp_port() for _ in range(20)}
    assert all(1024 <= p < low for p in ports) and len(ports) > 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # and it is free
        s.bind(("127.0.0.1", ports.pop()))
