"""The vehicle's clock (TIMESYNC) and the tick's phase lock (`service.timesync`).

Sans-IO on a fake clock first: the offset and the one-way delay from round trips with known
delays, replays ignored, the schedule pulled just after the state's arrival. Then real sockets:
the SITL vehicle answers TIMESYNC with the clock it stamps ODOMETRY with, and honours
MAV_CMD_SET_MESSAGE_INTERVAL; the service answers a vehicle's TIMESYNC request.
"""

from __future__ import annotations

import itertools
import math
import os
import random
import select
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from plant_sim import processes
from plant_sim.processes import free_udp_port, start_ready
from plant_sim.scenario import load_scenario
from plant_sim.serve import ServeSettings, VehicleServer
from plant_sim.twin import ideal_twin
from protocol.constants import NS_PER_S
from protocol.mavlink import GUIDANCE_COMPONENT, bound_address, dialect, open_link
from service.config.guidance import load_guidance
from service.link import LinkSettings
from service.record.timeseries import Timeseries
from service.runtime import GuidanceService
from service.timesync import FOLLOW_ARRIVALS, ClockSync, PhaseLock
from tests.conftest import PAPER
from tests.sitl_helpers import receive, scenario_file

OFFSET = 1234.5678  # [s] the vehicle's clock minus ours in the fake-clock tests


def _round_trip(sync: ClockSync, now: float, up: float, down: float) -> float:
    """One request at ``now`` (or when the next is due) answered over ``up`` and ``down`` [s];
    returns the answer time."""
    now = max(now, sync.next_wakeup())
    ts1 = sync.poll(now)
    assert ts1 is not None
    tc1 = round((now + up + OFFSET) * NS_PER_S)  # the vehicle reads its clock on receipt
    assert sync.receive(tc1, ts1, now + up + down)
    return now + up + down


def test_symmetric_delays_give_the_offset_and_half_the_round_trip() -> None:
    sync = ClockSync()
    assert not sync.synced and math.isnan(sync.offset) and math.isnan(sync.one_way)
    now = 10.0
    for _ in range(12):
        now = _round_trip(sync, now, 0.05, 0.05) + 0.2
    assert sync.synced
    assert sync.offset == pytest.approx(OFFSET, abs=1e-9)  # ns rounding of tc1 and ts1
    assert sync.one_way == pytest.approx(0.05, abs=1e-9)
    assert sync.to_local(OFFSET + 42.0) == pytest.approx(42.0, abs=1e-9)


def test_queueing_jitter_is_filtered_by_the_least_delayed_sample() -> None:
    """Jitter adds to the delay, never subtracts: the least-delayed round trip of the window
    carries the smallest asymmetry, so the offset is within half the jitter of the truth even
    when the median round trip is far from the minimum."""
    rng = random.Random(3)
    sync = ClockSync()
    now = 0.0
    for _ in range(40):
        up, down = 0.01 + rng.uniform(0, 0.01), 0.01 + rng.uniform(0, 0.01)
        now = _round_trip(sync, now, up, down) + 0.1
    assert abs(sync.offset - OFFSET) < 0.005  # at most half the 10 ms jitter, by construction
    assert 0.01 < sync.one_way < 0.02


def test_an_answer_to_no_request_of_ours_is_ignored() -> None:
    sync = ClockSync()
    ts1 = sync.poll(1.0)
    assert ts1 is not None
    assert not sync.receive(round(OFFSET * NS_PER_S), ts1 + 1, 1.1), "an unknown ts1 was used"
    assert not sync.receive(round(OFFSET * NS_PER_S), ts1, 3.5), "an answer 2.5 s late was used"
    assert not sync.receive(0, ts1, 1.1), "tc1 = 0 is a request, not an answer"
    assert sync.ignored == 3 and not sync.synced
    assert sync.receive(round((1.05 + OFFSET) * NS_PER_S), ts1, 1.1)
    assert not sync.receive(round((1.05 + OFFSET) * NS_PER_S), ts1, 1.2), "a replay was used"


def test_requests_come_fast_at_first_then_once_a_second_and_again_after_a_reset() -> None:
    sync = ClockSync()
    grid = [t / 100 + 0.005 for t in range(300)]  # polled every 10 ms, between due times
    times = [t for t in grid if sync.poll(t) is not None]
    assert len(times) == 12
    fast = [b - a for a, b in itertools.pairwise(times[:11])]  # each of the first 10 ...
    slow = [b - a for a, b in itertools.pairwise(times[10:])]  # ... is followed after 0.1 s
    assert all(0.099 < d < 0.111 for d in fast), fast  # 0.1 s, to the next 10 ms poll
    assert all(0.999 < d < 1.011 for d in slow), slow
    sync.reset()
    assert sync.poll(3.001) is not None and sync.next_wakeup() == pytest.approx(3.101)


def test_the_phase_lock_puts_the_tick_just_after_the_arrival_at_a_fixed_rate() -> None:
    period = 0.01  # [s] ticks
    lock = PhaseLock(lead=4e-4, gain=0.2, max_step=2e-4)
    origin = 0.0037  # ticks at 3.7 ms + k 10 ms; states arrive at 0.0 + k 10 ms (+ jitter)
    rng = random.Random(1)
    for k in range(300):
        origin += lock.on_arrival(k * period + rng.uniform(0, 1e-4), origin, period)
    phase = origin % period
    assert phase == pytest.approx(4e-4 + 5e-5, abs=1e-4), "not 0.4 ms after the mean arrival"
    # A stream twice as fast: the tick locks just after one of the states.
    lock2 = PhaseLock()
    origin = 0.0037
    for k in range(600):
        origin += lock2.on_arrival(k * 0.005, origin, period)
    assert origin % 0.005 == pytest.approx(4e-4, abs=5e-5)


def test_the_phase_lock_leaves_an_irregular_stream_alone() -> None:
    lock = PhaseLock()
    shifts = [lock.on_arrival(k * 0.007, 0.0, 0.01) for k in range(50)]  # 7 ms: no fraction
    assert shifts == [0.0] * 50


# Real sockets ------------------------------------------------------------------------------


def test_the_sitl_vehicle_answers_timesync_and_honours_the_state_interval(paper) -> None:
    server = VehicleServer(paper, ServeSettings("udpin:127.0.0.1:0", duration=30.0))
    host, port = bound_address(server.link)
    stop = threading.Event()
    thread = threading.Thread(target=server.run, args=(stop,), daemon=True)
    guidance = open_link(f"udpout:{host}:{port}", source_system=1, source_component=191)
    try:
        thread.start()
        guidance.mav.heartbeat_send(
            dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0
        )
        first = receive(guidance, "ODOMETRY")
        t1 = time.monotonic()
        guidance.mav.timesync_send(0, 777)
        answer = receive(guidance, "TIMESYNC")
        t3 = time.monotonic()
        assert answer.ts1 == 777
        # tc1 is the clock ODOMETRY is stamped with: between the first state and the next.
        later = receive(guidance, "ODOMETRY")
        assert first.time_usec * 1000 <= answer.tc1 <= later.time_usec * 1000 + (t3 - t1) * 1e9
        guidance.mav.command_long_send(
            1, 1, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            float(dialect.MAVLINK_MSG_ID_ODOMETRY), 20_000.0, 0, 0, 0, 0, 0,
        )  # fmt: skip
        ack = receive(guidance, "COMMAND_ACK")
        assert (ack.command, ack.result) == (
            dialect.MAV_CMD_SET_MESSAGE_INTERVAL,
            dialect.MAV_RESULT_ACCEPTED,
        )
        stamps = []
        while len(stamps) < 20:
            stamps.append(receive(guidance, "ODOMETRY").time_usec)
        intervals = sorted(b - a for a, b in itertools.pairwise(stamps[5:]))
        assert intervals[len(intervals) // 2] == pytest.approx(20_000, abs=1_000)
        guidance.mav.command_long_send(
            1, 1, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            float(dialect.MAVLINK_MSG_ID_ODOMETRY), -1.0, 0, 0, 0, 0, 0,
        )  # fmt: skip
        assert receive(guidance, "COMMAND_ACK").result == dialect.MAV_RESULT_DENIED
    finally:
        stop.set()
        thread.join(5.0)
        guidance.close()
    assert not thread.is_alive()


def test_the_service_answers_a_vehicles_timesync_request() -> None:
    vehicle = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
    host, port = bound_address(vehicle)
    service = GuidanceService(load_guidance(PAPER), LinkSettings(f"udpout:{host}:{port}"))
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    try:
        thread.start()
        hb = receive(vehicle, "HEARTBEAT")  # makes the service the vehicle link's peer
        assert hb.get_srcComponent() == GUIDANCE_COMPONENT
        vehicle.mav.heartbeat_send(
            dialect.MAV_TYPE_SURFACE_BOAT, dialect.MAV_AUTOPILOT_GENERIC, 0, 0, 0
        )
        before = time.monotonic()
        vehicle.mav.timesync_send(0, 4242)
        while True:
            msg = receive(vehicle, "TIMESYNC")
            if msg.tc1 != 0:
                break
            # The service's own request, once it saw the vehicle: left unanswered here, since an
            # answer on our clock would be the least-delayed sample the check below meets.
        after = time.monotonic()
        assert msg.ts1 == 4242
        assert before * 1e9 <= msg.tc1 <= after * 1e9  # the service's monotonic clock [ns]
        end = time.monotonic() + 3.0
        while not service.clock.synced:  # answer its requests with a clock 100 s ahead
            assert time.monotonic() < end, "the service never synced to the vehicle's answers"
            select.select([vehicle.fd], [], [], 0.05)
            while (m := vehicle.recv_msg()) is not None:
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    vehicle.mav.timesync_send(round((time.monotonic() + 100.0) * 1e9), m.ts1)
        assert service.clock.offset == pytest.approx(100.0, abs=0.005)
    finally:
        stop.set()
        thread.join(5.0)
        service.close()
        vehicle.close()


# A clock that does not keep ours ------------------------------------------------------------


def _answer_at_rate(sync: ClockSync, until: float, rate: float, delay: float = 0.001) -> float:
    """Answer every request up to ``until`` from a vehicle whose clock runs at ``rate`` times
    ours (``OFFSET`` at our 0); returns the time of the last answer."""
    now = answered = 0.0
    while (now := max(now, sync.next_wakeup())) < until:
        ts1 = sync.poll(now)
        assert ts1 is not None
        tc1 = round((OFFSET + rate * (now + delay)) * NS_PER_S)
        answered = now + 2 * delay
        assert sync.receive(tc1, ts1, answered)
        now = answered
    return answered


def test_a_crystals_drift_is_followed_along_its_skew() -> None:
    """50 ppm (a cheap crystal) keeps time; the offset is carried along the fitted skew, so
    it stays right between samples rather than lagging by skew x the window."""
    sync = ClockSync()
    last = _answer_at_rate(sync, 60.0, 1.0 + 5e-5)
    assert sync.keeps_time
    assert sync.skew == pytest.approx(5e-5, abs=2e-6)
    truth = OFFSET + 5e-5 * (last - 0.001)  # vehicle minus ours at the last sample
    assert sync.offset == pytest.approx(truth, abs=2e-6)
    assert sync.to_local(OFFSET + (1 + 5e-5) * 70.0) == pytest.approx(70.0, abs=1e-4)


def test_a_clock_at_70_percent_of_ours_does_not_keep_time_until_it_does_again() -> None:
    sync = ClockSync()
    _answer_at_rate(sync, 3.0, 0.7)
    assert sync.keeps_time and math.isnan(sync.skew), "judged before MIN_SPAN of samples"
    _answer_at_rate(sync, 8.0, 0.7)
    assert not sync.keeps_time
    assert sync.skew == pytest.approx(-0.3, abs=1e-3)
    assert not sync.figures().keeps_time
    sync.reset()  # the estimate rebuilt (a restart); the new clock keeps ours
    _answer_at_rate(sync, 20.0, 1.0)
    assert sync.keeps_time and abs(sync.skew) < 1e-6


def test_a_state_from_our_future_means_the_clock_jumped_and_the_sync_restarts() -> None:
    sync = ClockSync()
    for k in range(12):
        _round_trip(sync, 0.1 * k, 0.001, 0.001)
    now = 2.0
    assert sync.check_state(OFFSET + now - 0.004, now), "a state 4 ms old fits"
    assert sync.check_state(OFFSET + now + 0.004, now), "within the tolerance of our now"
    assert not sync.check_state(OFFSET + now + 10.0, now), "10 s ahead: a jump"
    assert sync.jumps == 1 and not sync.synced
    assert sync.next_wakeup() <= now, "the resync asks at once, fast"


def test_a_stream_that_answers_our_ticks_is_not_chased() -> None:
    """A simulator stepping once per setpoint sends its state a fixed delay after each tick:
    every nudge moves its next arrival by as much, so chasing it would stretch our period by
    the largest nudge (2 % at 100 Hz). The lock notices within `FOLLOW_ARRIVALS` arrivals and
    lets the phase be; an independent stream is still pulled in (the tests above)."""
    lock, period, origin = PhaseLock(), 0.01, 0.0
    tick, shifts = 0.0, []
    for _ in range(3 * FOLLOW_ARRIVALS):
        arrival = tick + 0.0007  # the answer to this tick's setpoint
        shift = lock.on_arrival(arrival, origin, period)
        shifts.append(shift)
        origin += shift
        tick = origin + round((tick + period - origin) / period) * period
    assert lock.follows_us
    assert max(abs(s) for s in shifts[:5]) > 0.0, "it did try to lock first"
    assert all(s == 0.0 for s in shifts[FOLLOW_ARRIVALS + 2 :])


@pytest.mark.slow  # both processes on the wall clock
def test_a_lockstep_vehicle_with_the_service_on_its_timer_is_its_in_process_twin(tmp_path):
    """The vehicle steps once per setpoint computed from its current state (``--lockstep``),
    the service ticks on its own 100 Hz timer, as a paused or stalled simulator would meet it.
    The pair used to drift off its in-process twin (12 mm in 20 s): the phase lock chased the
    answers to its own ticks and stretched the period by 2 %, and the clock sync aged the
    states by the lag. Now it tracks within 3 mm of the twin (the in-process loop from the
    record's first guided state)."""
    duration = 10.0  # [s] the old drift: 6 mm by then, twice the bound
    scen = scenario_file(tmp_path, simulation__duration=duration,
                         simulation__steady_window=[0.0, duration])  # fmt: skip
    port = free_udp_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    done_r, done_w = os.pipe()
    vehicle = start_ready(
        [sys.executable, "-m", "plant_sim", "serve", "--scenario", str(scen), "--mavlink",
         f"udpin:127.0.0.1:{port}", "--lockstep", "--out", str(tmp_path), "--no-telemetry",
         "--done-fd", str(done_w)],
        (tmp_path / "vehicle.log").open("wb"), env, "vehicle", pass_fds=(done_w,),
    )  # fmt: skip
    os.close(done_w)
    service = subprocess.Popen(
        [sys.executable, "-m", "service", "--config", str(scen), "--mavlink",
         f"udpout:127.0.0.1:{port}", "--no-telemetry"],
        stdout=(tmp_path / "service.log").open("wb"), stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip
    try:
        assert select.select([done_r], [], [], duration + 60.0)[0], "the run did not end"
    finally:
        processes.stop(service)
        processes.stop(vehicle)
        os.close(done_r)
    ts = Timeseries.read_csv(tmp_path / "timeseries.csv")
    twin = ideal_twin(ts, load_scenario(scen))
    deviation = float(np.nanmax(twin.deviation))
    print(f"\nlockstep vehicle, service on its timer: {deviation * 1e3:.2f} mm from the twin")
    assert deviation < 0.003, (tmp_path / "service.log").read_text()[-2000:]


def test_a_stream_held_back_for_a_moment_is_not_taken_for_one_that_follows_us():
    """An independent 100 Hz stream delayed a little more at each of 20 arrivals (a vehicle
    that a busy machine holds back, as a CI run did) moves while the lock shifts: that is no
    proof it follows our ticks, and the lock keeps locking after."""
    lock, period, origin = PhaseLock(), 0.01, 0.0
    arrival, late = 0.0043, 0.0
    for k in range(200):
        if 40 <= k < 60:
            late += 150e-6  # [s] a little later each time
        origin += lock.on_arrival(arrival + k * period + late, origin, period)
    assert not lock.follows_us
    assert abs(lock.error) < 1e-4  # locked again: the tick 0.4 ms after the arrival
