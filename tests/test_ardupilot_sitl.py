"""ArduPilot Rover SITL with the omni CyberShip II as its JSON physics (needs ``ardurover``).

Runs when a binary is found: ``ARDUROVER``, else the build script's default place. The truth
must move the way the frame model says for RC overrides in MANUAL, and ArduPilot's motor
outputs must be the ones the model computes.
"""

from __future__ import annotations

import contextlib
import math
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from plant_sim.ardupilot.cli import build_physics
from plant_sim.ardupilot.json_backend import ServoPacket, json_port
from plant_sim.ardupilot.physics import OmniBoatPhysics
from plant_sim.ardupilot.server import PhysicsServer
from plant_sim.disturbance import NoDisturbance
from plant_sim.scenario import Scenario
from service.core.thrusters import Efforts, force_from_pwm, mix, rc_override_for_efforts
from tests.ardupilot_helpers import ardurover_binary, free_instance
from tests.conftest import ROOT

PARM = ROOT / "deploy" / "ardupilot" / "cybership2-omni.parm"
MAVLINK_PORT = 5760  # [tcp] SERIAL0 of instance 0; instance N adds 10 N
TWIN_RATE = 800  # [Hz] SIM_RATE_HZ of the parameter file
SPEEDUP = 10  # the facts file's measured speed with a Python physics at 400 Hz


@dataclass
class Recording:
    """Physics-side record: when each motor PWM pattern first reached the thrusters."""

    changes: list[tuple[float, tuple[int, ...]]] = field(default_factory=list)  # (t [s], pwm)


def record_pwm_changes(physics: OmniBoatPhysics, rec: Recording) -> None:
    """Wrap ``physics.on_packet`` to note the physics time of each change of motor PWM."""
    inner = physics.on_packet

    def on_packet(packet: ServoPacket) -> Any:
        pwm = physics.motor_pwm(packet)
        if not rec.changes or rec.changes[-1][1] != pwm:
            rec.changes.append((physics.t, pwm))
        return inner(packet)

    physics.on_packet = on_packet  # type: ignore[method-assign]


@dataclass
class Sitl:
    """A running ardurover + physics pair and a MAVLink connection to it."""

    physics: OmniBoatPhysics
    server: PhysicsServer
    link: Any
    process: subprocess.Popen[bytes]
    recording: Recording
    wall_start: float
    heartbeat_stop: threading.Event
    texts: list[tuple[float, str]] = field(default_factory=list)  # (physics t [s], STATUSTEXT)

    def recv(self, types: list[str], timeout: float) -> Any:
        """The next message of ``types``, noting every STATUSTEXT on the way (None on time-out)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            msg = self.link.recv_match(type=[*types, "STATUSTEXT"], blocking=True, timeout=left)
            if msg is not None and msg.get_type() == "STATUSTEXT":
                self.texts.append((self.physics.t, msg.text))
                if "STATUSTEXT" not in types:
                    continue
            return msg

    def sim_time(self) -> float:
        return self.physics.t

    def wait_sim(self, seconds: float, timeout: float = 120.0) -> None:
        """Let ``seconds`` of physics time pass (draining MAVLink meanwhile)."""
        end, deadline = self.physics.t + seconds, time.monotonic() + timeout
        while self.physics.t < end:
            self.link.recv_match(blocking=True, timeout=0.05)
            assert time.monotonic() < deadline, "physics time stopped advancing"

    def override(self, steering: int, throttle: int, lateral: int) -> None:
        """RC_CHANNELS_OVERRIDE ch1, ch3, ch4 (others released: 0 = no change... UINT16_MAX)."""
        ignore = 65535  # UINT16_MAX: leave the channel alone
        self.link.mav.rc_channels_override_send(
            self.link.target_system, self.link.target_component,
            steering, ignore, throttle, lateral, ignore, ignore, ignore, ignore,
        )  # fmt: skip


def start_sitl(scenario: Scenario, workdir: Path, speedup: int = SPEEDUP) -> Sitl:
    """Start physics (in a thread) and ardurover (a process) and connect pymavlink."""
    from pymavlink import mavutil

    binary = ardurover_binary()
    ardupilot = binary.parents[3]
    defaults = ardupilot / "Tools" / "autotest" / "default_params" / "rover.parm"
    if not defaults.is_file():
        pytest.skip(f"no {defaults} beside the binary")
    instance = free_instance()
    physics = build_physics(scenario, disturbance_start=math.inf)  # still water
    rec = Recording()
    record_pwm_changes(physics, rec)
    server = PhysicsServer(physics, "127.0.0.1", json_port(instance))
    threading.Thread(target=server.serve, daemon=True, name="physics").start()
    log = (workdir / "ardurover.log").open("wb")
    process = subprocess.Popen(
        [
            str(binary), "--model", "JSON:127.0.0.1", "--speedup", str(speedup),
            f"-I{instance}", "--wipe", "--defaults", f"{defaults},{PARM}",
        ],
        cwd=workdir, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    port = MAVLINK_PORT + 10 * instance
    deadline = time.monotonic() + 60.0
    link = None
    while link is None:
        try:
            link = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
        except OSError:
            if time.monotonic() > deadline or process.poll() is not None:
                server.stop()
                process.kill()
                raise
            time.sleep(0.2)
    link.wait_heartbeat(timeout=60)
    stop = threading.Event()

    def heartbeats() -> None:  # FS_GCS_ENABLE 1: ArduPilot wants to hear its GCS
        while not stop.wait(0.2):
            with contextlib.suppress(OSError):
                link.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID

    threading.Thread(target=heartbeats, daemon=True, name="gcs-heartbeat").start()
    return Sitl(physics, server, link, process, rec, time.monotonic(), stop)


def stop_sitl(sitl: Sitl) -> None:
    sitl.heartbeat_stop.set()
    sitl.process.terminate()
    try:
        sitl.process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        sitl.process.kill()
        sitl.process.wait()
    sitl.server.stop()
    sitl.link.close()


def set_interval(sitl: Sitl, message_id: int, rate: float) -> None:
    sitl.link.mav.command_long_send(
        sitl.link.target_system, sitl.link.target_component, 511, 0,
        message_id, 1e6 / rate, 0, 0, 0, 0, 0,
    )  # fmt: skip


def wait_ekf_and_arm(sitl: Sitl, timeout: float = 600.0) -> dict[str, float]:
    """Wait for LOCAL_POSITION_NED (the EKF has its origin), then arm in MANUAL.

    Returns the physics times [s] of the first LOCAL_POSITION_NED and of arming.
    """
    link = sitl.link
    set_interval(sitl, 32, 50.0)  # LOCAL_POSITION_NED
    set_interval(sitl, 30, 50.0)  # ATTITUDE
    set_interval(sitl, 36, 50.0)  # SERVO_OUTPUT_RAW
    times: dict[str, float] = {}
    deadline = time.monotonic() + timeout
    while "ekf" not in times:
        msg = sitl.recv(["LOCAL_POSITION_NED"], timeout=0.5)
        if msg is not None:
            times["ekf"] = sitl.sim_time()
        assert time.monotonic() < deadline, "no LOCAL_POSITION_NED (EKF origin never set)"
    link.set_mode(0)  # MANUAL
    last_try = -math.inf
    while "armed" not in times:
        if time.monotonic() - last_try > 1.0:
            link.mav.command_long_send(
                link.target_system, link.target_component, 400, 0, 1, 0, 0, 0, 0, 0, 0
            )
            last_try = time.monotonic()
        msg = sitl.recv(["HEARTBEAT"], timeout=0.5)
        if msg is not None and msg.get_srcSystem() == link.target_system and (msg.base_mode & 128):
            times["armed"] = sitl.sim_time()
        assert time.monotonic() < deadline, "never armed"
    return times


@pytest.fixture
def sitl(paper: Scenario, tmp_path: Path) -> Iterator[Sitl]:
    ardurover_binary()  # skip early
    s = start_sitl(paper, tmp_path)
    try:
        yield s
    finally:
        stop_sitl(s)


def servo_outputs(sitl: Sitl) -> tuple[int, ...]:
    msg = sitl.link.recv_match(type="SERVO_OUTPUT_RAW", blocking=True, timeout=5)
    assert msg is not None
    return (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)


@pytest.mark.slow
def test_overrides_move_the_truth_as_the_frame_model_predicts(sitl: Sitl) -> None:
    wait_ekf_and_arm(sitl)
    frame = sitl.physics.frame
    cases = [  # (name, efforts, the state index that must grow)
        ("surge", Efforts(0.3, 0.0, 0.0), 3),
        ("sway", Efforts(0.0, 0.3, 0.0), 4),
        ("yaw", Efforts(0.0, 0.0, 0.3), 5),
    ]
    for name, efforts, axis in cases:
        # Each case from rest where the boat is (damping alone takes minutes at low speed).
        x, y, psi, *_ = sitl.physics.x
        sitl.physics.x = (x, y, psi, 0.0, 0.0, 0.0)
        rc = rc_override_for_efforts(frame, efforts)
        assert rc.efforts == efforts
        start = sitl.sim_time()
        while sitl.sim_time() < start + 3.0:
            sitl.override(rc.steering_us, rc.throttle_us, rc.lateral_us)
            sitl.wait_sim(0.1)
        # ArduPilot's motor outputs are the model's, to the microsecond.
        expected = mix(frame, efforts).pwm_us
        seen = [servo_outputs(sitl) for _ in range(3)]
        assert expected in seen, (name, expected, seen)
        state = sitl.physics.x
        assert state[axis] > 0.05, (name, state)
        # The same efforts in process, from rest, for the time the thrust acted in the loop.
        acted = sitl.sim_time() - next(t for t, pwm in sitl.recording.changes if t >= start
                                       and pwm == expected)  # fmt: skip
        twin = OmniBoatPhysics(sitl.physics.truth, frame, NoDisturbance(), (x, y, psi, 0, 0, 0))
        for _ in range(round(acted * TWIN_RATE)):
            twin.step(force_from_pwm(frame, expected), 1.0 / TWIN_RATE)
        scale = max(abs(v) for v in twin.x[3:6])
        for i in (3, 4, 5):  # u, v, r as predicted (coupling through C and D included)
            assert state[i] == pytest.approx(twin.x[i], abs=0.1 * scale + 0.01), (name, i)
        if name == "surge":  # forward along the heading
            assert (state[0] - x) * math.cos(psi) + (state[1] - y) * math.sin(psi) > 0.1
        if name == "sway":  # to starboard of the heading
            assert -(state[0] - x) * math.sin(psi) + (state[1] - y) * math.cos(psi) > 0.05
        stop = rc_override_for_efforts(frame, Efforts(0.0, 0.0, 0.0))
        sitl.override(stop.steering_us, stop.throttle_us, stop.lateral_us)
        sitl.wait_sim(0.5)
    assert sum(sitl.server.bad.values()) == 0
