"""The whole loop through ArduPilot in one command: ``plant_sim sitl --autopilot ardupilot``.

Processes: ``ardurover`` (a temporary working directory, ``-I N`` on free ports, ArduPilot's
rover defaults plus ``deploy/ardupilot/cybership2-omni.parm``, ``--home`` at the scenario's
``origin``, ``--speedup``) and ``ardupilot-physics`` (the truth, ``physics.csv``). The
guidance service runs in this process (`service.runtime.GuidanceService`, profile
``ardupilot``, on ArduPilot's SERIAL0 TCP port), so that a tick hook can record its view:
ArduPilot's estimate, the reference, the force asked for and the observer's estimate
(``estimate.csv``). A ground station can attach to SERIAL1 (TCP ``5762 + 10 N``).

Clock: the service runs in lockstep on ArduPilot's clock (``time_boot_ms``; a tick per state a
control period on), since with ``--speedup`` ArduPilot's time is not the wall clock; with
``speedup=1`` it may run on the wall clock instead (``realtime``).

The scenario's time 0 is the service's first tracking tick (armed, EKF origin known): this
process then signals the physics to start the disturbance, and stops the run ``duration``
later on ArduPilot's clock. The outputs are ``plant_sim.outputs.write_outputs``' over the truth
at the service's ticks (``timeseries.csv``, the same table as every other mode writes: the
truth, the reference, the force applied and the observer's estimate at each tick), plus the
physics' own record at its rate (``physics.csv``), ``estimate.csv``, a figure of the three
tracks and, in the summary, control error (estimate against reference) apart from estimation
error (estimate against truth).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from plant_sim import processes
from plant_sim.ardupilot.extnav import extnav_port
from plant_sim.ardupilot.gate import pack_tick
from plant_sim.ardupilot.json_backend import json_port
from plant_sim.outputs import write_outputs
from plant_sim.processes import SitlError, start_ready
from plant_sim.scenario import Scenario
from protocol.mavlink import LinkError
from protocol.types import wrap_angle
from service.config.guidance import load_guidance
from service.link import LinkSettings
from service.node import TickOutput
from service.record.timeseries import COLUMNS, Timeseries, TimeseriesWriter, rms, row
from service.runtime import GuidanceService, ServiceOptions
from service.session import SCALED
from service.timing import TickTiming

log = logging.getLogger("plant_sim.ardupilot")

ROOT = Path(__file__).resolve().parents[2]
PARM = ROOT / "deploy" / "ardupilot" / "cybership2-omni.parm"
PHYSICS_CSV = "physics.csv"  # the physics' record at its own rate (timeseries.csv: the ticks)
PASSTHROUGH_PARM = ROOT / "deploy" / "ardupilot" / "cybership2-passthrough.parm"  # actuators
LAB_PARM = ROOT / "deploy" / "ardupilot" / "lab-extnav.parm"  # sensors: {profile: mocap}
DEFAULT_BINARY = Path.home() / ".cache/ardupilot-sitl/ardupilot/build/sitl/bin/ardurover"
MAVLINK_PORT = 5760  # [tcp] SERIAL0 of instance 0; instance N adds 10 N
GCS_PORT = 5762  # [tcp] SERIAL1 of instance 0, for a ground station
GCS_SYSTEM = 255  # [-] ArduPilot's SYSID_MYGCS: RC overrides only from it
DEFAULT_SPEEDUP = 10.0  # [-] ArduPilot's --speedup (its time over the wall clock at most)
FS_GCS_TIMEOUT = 5.0  # [s] ArduPilot's default; scaled by the speedup (see `extra_parameters`)
CONNECT_TIMEOUT = 60.0  # [s, wall] for ardurover's TCP port
READY_TIMEOUT = 600.0  # [s, wall] for the service's first tracking tick (EKF, arming)
STOP_GRACE = 5.0  # [s, wall]
ESTIMATE_COLUMNS = (*COLUMNS, "t_vehicle")  # estimate.csv: the record, then ArduPilot's clock


def ardurover_path(path: str | Path | None = None) -> Path:
    """Where to look for ``ardurover``: ``path``, else ``$ARDUROVER``, else the build script's
    default place."""
    return Path(path or os.environ.get("ARDUROVER") or DEFAULT_BINARY).expanduser()


def ardurover_binary(path: str | Path | None = None) -> Path | None:
    """The binary at `ardurover_path` (``path``, ``$ARDUROVER``, the default); None if absent."""
    chosen = ardurover_path(path)
    return chosen if chosen.is_file() else None


def build_hint(path: str | Path | None = None) -> str:
    """One line saying where no binary was found (`ardurover_path` of ``path``) and how to
    build one."""
    path = ardurover_path(path)
    return (
        f"no ardurover at {path} (set ARDUROVER or --ardurover; to build one from ArduPilot's "
        "repository: ./waf configure --board sitl && ./waf rover, see docs/ardupilot.md)"
    )


def free_instance(first: int = 3, last: int = 40) -> int | None:
    """An ``-I`` instance whose MAVLink TCP ports and JSON UDP port are free (None if none)."""
    for instance in range(first, last):
        try:
            for port in (MAVLINK_PORT + 10 * instance, GCS_PORT + 10 * instance):
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as tcp:
                    tcp.bind(("127.0.0.1", port))
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
                udp.bind(("127.0.0.1", json_port(instance)))
        except OSError:
            continue
        return instance
    return None


def extra_parameters(speedup: float) -> str:
    """Parameters for this run on top of the parameter file.

    FS_GCS_TIMEOUT: before the service ticks, ArduPilot hears it only through its 1 Hz
    (wall) HEARTBEAT, which is ``speedup`` seconds of ArduPilot's time apart; the failsafe
    would put the boat in HOLD while the EKF starts. Once tracking, every RC override counts.
    """
    return f"FS_GCS_TIMEOUT {max(FS_GCS_TIMEOUT, 3.0 * speedup):g}\n"


@dataclass
class Recorder:
    """The service's tick hook: its view to ``estimate.csv``, the start and end of the run."""

    writer: TimeseriesWriter
    duration: float  # [s] of ArduPilot's time from the first tracking tick
    on_start: Any  # called once, at the first tracking tick
    stop: threading.Event
    tick_fd: int | None = None  # the physics' hold (plant_sim.ardupilot.gate): each tick's time
    t0: float | None = None  # [s] ArduPilot's time of the first tracking tick
    rows: int = 0
    failsafe_ticks: int = 0
    tick_reports_lost: int = 0  # pipe writes that failed (full, or the physics gone)
    why: str | None = None  # why the run was stopped early (None: it was not)

    def __call__(self, out: TickOutput, now: float, timing: TickTiming) -> None:
        st, sp, step, ref = out.state, out.setpoint, out.step, out.reference
        if self.tick_fd is not None:  # after the setpoint went out: ArduPilot may go on
            try:
                os.write(self.tick_fd, pack_tick(st.time_s))
            except OSError:  # the hold times out instead; the tick is still recorded
                self.tick_reports_lost += 1
        if step is None or ref is None:
            if self.t0 is not None:
                self.failsafe_ticks += 1
            return
        # ArduPilot's clock is the state's (time_boot_ms): the node clock only in lockstep.
        t = st.time_s
        if self.t0 is None:
            self.t0 = t
            self.on_start()
        state = (st.x, st.y, st.psi, st.u, st.v, st.r)
        record = row(
            t=out.reference_time, state=state, reference=ref.pos,
            tau=(sp.surge, sp.sway, sp.yaw), b_hat=step.b_hat,
        )  # fmt: skip
        self.writer.write_row((*record, t))  # ESTIMATE_COLUMNS: the record, then t_vehicle
        self.rows += 1
        if t - self.t0 >= self.duration:
            self.stop.set()


def run_ardupilot_sitl(
    scenario: Scenario,
    out_dir: Path,
    binary: Path,
    *,
    speedup: float = 10.0,
    realtime: bool = False,
    duration: float | None = None,
    instance: int | None = None,
    figures: bool = True,
    loop_rate: float | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """Run the scenario through ArduPilot and write its outputs (``figures``: the PNG figures
    too); returns the summary and notes.

    ``loop_rate``: ArduPilot's SCHED_LOOP_RATE [Hz] instead of the parameter file's (with
    SIM_RATE_HZ twice it: arming wants a gyro rate of 1.8x the loop's), for the trade-off of
    latency against ArduPilot's CPU (`bench/bench_ardupilot.py --loop-rates`).

    ``instance``: ArduPilot's ``-I`` (its ports; default the first free one from 3), so that a
    caller knows where a ground station attaches (`GCS_PORT` + 10 instance).

    Raises
    ------
    SitlError
        A process failed, or the run did not start or finish in time (the message says which).
    """
    if realtime and speedup != 1.0:
        raise SitlError(f"real time needs --speedup 1 (ArduPilot's clock), got {speedup:g}")
    duration = scenario.duration if duration is None else duration
    defaults = _rover_defaults(binary)
    instance = free_instance() if instance is None else instance
    if instance is None:
        raise SitlError("no free ArduPilot instance ports (-I 3..39)")
    out_dir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="ardurover-"))
    run_parm = _write_run_parameters(work, scenario, speedup, loop_rate)
    run = _Run(
        scenario=scenario,
        out_dir=out_dir,
        instance=instance,
        speedup=speedup,
        lockstep=not realtime,
        duration=duration,
        work=work,
        logs={n: (out_dir / f"{n}.log").open("wb") for n in ("physics", "ardurover")},
        # Lockstep: the physics holds ArduPilot's clock for each of the service's ticks (gate).
        pipe=_TickPipe.open() if not realtime else _TickPipe(),
    )
    start = time.perf_counter()
    try:
        run.start_physics()
        run.start_ardurover(binary, defaults, run_parm)
        service, recorder = run.serve(start)
    finally:
        run.close()
    wall = time.perf_counter() - start
    return _outputs(run, service, recorder, wall, figures)


def _rover_defaults(binary: Path) -> Path:
    """ArduPilot's rover defaults in the source tree ``binary`` was built in."""
    defaults = binary.parents[3] / "Tools" / "autotest" / "default_params" / "rover.parm"
    if not defaults.is_file():
        raise SitlError(f"no {defaults} beside the ardurover binary")
    return defaults


def _write_run_parameters(
    work: Path, scenario: Scenario, speedup: float, loop_rate: float | None = None
) -> Path:
    """The scenario's parameter file (the omni frame's, or passthrough's with
    ``guidance.actuators``; the lab's appended with mocap sensors) with this run's additions at
    the end, in ``work``.

    One file: a third --defaults file loses parameters of the second (measured:
    MAV1_POSITION back to 1 Hz).
    """
    parm = PARM if scenario.guidance.actuators is None else PASSTHROUGH_PARM
    text = parm.read_text()
    if lab_setup(scenario):
        text += "#\n" + LAB_PARM.read_text() + lab_parameters(scenario)
    run_parm = work / parm.name
    extra = extra_parameters(speedup)
    if loop_rate is not None:
        extra += f"SCHED_LOOP_RATE {loop_rate:g}\nSIM_RATE_HZ {2.0 * loop_rate:g}\n"
    run_parm.write_text(text + "#\n# This run:\n" + extra)
    return run_parm


def lab_setup(scenario: Scenario) -> bool:
    """Whether the scenario is the lab's: mocap poses to ArduPilot's ExternalNav."""
    return scenario.sensors is not None and scenario.sensors.profile == "mocap"


def lab_parameters(scenario: Scenario) -> str:
    """VISO_DELAY_MS, VISO_POS_M_NSE and VISO_YAW_M_NSE of the scenario's mocap pose stream
    (ArduPilot floors each pose's noise at the two; its EKF then at 1 cm and 5 deg)."""
    assert scenario.sensors is not None
    pose = scenario.sensors.streams["pose"]
    sigma = dict(zip(pose.measures, pose.sigma, strict=True))
    return (
        f"VISO_DELAY_MS {round(pose.latency * 1000.0)}  # [ms] the pose stream's latency\n"
        f"VISO_POS_M_NSE {max(sigma['x'], sigma['y']):g}  # [m] its position noise\n"
        f"VISO_YAW_M_NSE {sigma['psi']:g}  # [rad] its heading noise\n"
    )


@dataclass
class _TickPipe:
    """The pipe that reports the service's ticks to the physics' hold (gate); -1: closed, or
    not used (real time)."""

    read: int = -1  # the physics' end, closed here once it has it
    write: int = -1  # the service's end (the `Recorder`'s)

    @classmethod
    def open(cls) -> _TickPipe:
        """A new pipe, its write end non-blocking."""
        read, write = os.pipe()
        os.set_blocking(write, False)  # a stuck physics must not stop the control loop
        return cls(read=read, write=write)

    def close_read(self) -> None:
        """Close the read end (the physics has its own copy)."""
        if self.read >= 0:
            os.close(self.read)
            self.read = -1

    def close(self) -> None:
        """Close both ends that are still open."""
        self.close_read()
        if self.write >= 0:
            os.close(self.write)
            self.write = -1


@dataclass
class _Run:
    """One run through ArduPilot: its settings and what it holds until `close`."""

    scenario: Scenario
    out_dir: Path
    instance: int  # ArduPilot's -I
    speedup: float  # [-] ArduPilot's --speedup
    lockstep: bool  # the service on ArduPilot's clock (else the wall clock)
    duration: float  # [s] of ArduPilot's time from the first tracking tick
    work: Path  # ardurover's temporary working directory
    logs: dict[str, IO[bytes]]  # each process's output, by name
    pipe: _TickPipe
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    ardupilot_cpu: float | None = None  # [s] ardurover's CPU time (user + system), at its end

    @property
    def port(self) -> int:
        """[tcp] ArduPilot's SERIAL0, the service's."""
        return MAVLINK_PORT + 10 * self.instance

    def start_physics(self) -> None:
        """``ardupilot-physics`` on the instance's JSON port, once it is ready."""
        hold = ["--tick-fd", str(self.pipe.read)] if self.pipe.read >= 0 else []
        if lab_setup(self.scenario):
            hold += ["--extnav-port", str(extnav_port(self.instance))]
        out_dir = self.out_dir
        self.procs["physics"] = start_ready(
            [sys.executable, "-m", "plant_sim", "ardupilot-physics", "--scenario",
             str(self.scenario.path), "--port", str(json_port(self.instance)), "--out",
             str(out_dir), "--disturbance-start", "signal", "--stats",
             str(out_dir / "physics.json"), *hold],
            self.logs["physics"], {**os.environ, "PYTHONUNBUFFERED": "1"}, "ArduPilot physics",
            pass_fds=(self.pipe.read,) if hold else (),
        )  # fmt: skip
        self.pipe.close_read()  # the physics has it

    def start_ardurover(self, binary: Path, defaults: Path, run_parm: Path) -> None:
        """``ardurover`` on the physics, its home at the scenario's origin."""
        lat, lon = self.scenario.origin
        self.procs["ardurover"] = subprocess.Popen(
            [str(binary), "--model", "JSON:127.0.0.1", "--speedup", f"{self.speedup:g}",
             f"-I{self.instance}", "--wipe", "--home", f"{lat:.7f},{lon:.7f},0,0",
             "--defaults", f"{defaults},{run_parm}"],
            cwd=self.work, stdout=self.logs["ardurover"], stderr=subprocess.STDOUT,
        )  # fmt: skip

    def serve(self, start: float) -> tuple[GuidanceService, Recorder]:
        """The guidance service on SERIAL0 until the run ends (``start``: its wall clock).

        Raises
        ------
        SitlError
            The service never tracked, or the run was stopped early (why).
        """
        config = load_guidance(self.scenario.path)
        if lab_setup(self.scenario):  # ArduPilot's EKF fuses the poses: the file's estimator
            config = dataclasses.replace(config, estimator=None)  # is the direct SITL's
        options = ServiceOptions(lockstep=self.lockstep, status_rate=0.0)
        service = _connect(config, self.port, options, self.procs["ardurover"], self.out_dir)
        stop = threading.Event()
        writer = TimeseriesWriter(self.out_dir / "estimate.csv", columns=ESTIMATE_COLUMNS)
        physics = self.procs["physics"]
        recorder = Recorder(
            writer=writer,
            duration=self.duration,
            on_start=lambda: physics.send_signal(signal.SIGUSR1),
            stop=stop,
            tick_fd=self.pipe.write if self.pipe.write >= 0 else None,
        )
        service.on_tick.append(recorder)
        print(
            f"ArduPilot SITL -I{self.instance}: MAVLink tcp:127.0.0.1:{self.port} (service), "
            f"ground station on tcp:127.0.0.1:{GCS_PORT + 10 * self.instance}; speedup "
            f"{self.speedup:g}",
            flush=True,
        )
        watch_args = (self.procs, recorder, stop, start, self.duration, self.speedup)
        threading.Thread(target=_watch, args=watch_args, daemon=True).start()
        try:
            _run_until_stopped(service, recorder, stop)
        finally:
            writer.close()
            service.close()
        if recorder.t0 is None:
            raise SitlError(
                "the service never tracked (no EKF origin or no arming; see ardurover.log)"
            )
        if recorder.why is not None:
            raise SitlError(recorder.why)
        return service, recorder

    def close(self) -> None:
        """Stop the processes (ardurover first), close the logs and the pipe, and remove the
        working directory."""
        if "ardurover" in self.procs:
            self.ardupilot_cpu = _cpu_time(self.procs["ardurover"].pid)
        for name in ("ardurover", "physics"):
            if name in self.procs:
                first = signal.SIGTERM if name == "ardurover" else signal.SIGINT
                processes.stop(self.procs[name], first, STOP_GRACE)
        for fh in self.logs.values():
            fh.close()
        self.pipe.close()
        shutil.rmtree(self.work, ignore_errors=True)


def _cpu_time(pid: int) -> float | None:
    """[s] user + system CPU time of process ``pid`` so far (Linux ``/proc``; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def _run_until_stopped(service: GuidanceService, recorder: Recorder, stop: threading.Event) -> None:
    """Run ``service`` until ``stop``, which SIGINT and SIGTERM set too (saying so in
    ``recorder.why``); their handlers restored after."""

    def interrupted(signum: int, frame: object) -> None:
        recorder.why = f"interrupted by signal {signum}"
        stop.set()

    handlers = {sig: signal.signal(sig, interrupted) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        service.run(stop)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def _watch(
    procs: dict[str, subprocess.Popen[bytes]],
    recorder: Recorder,
    stop: threading.Event,
    start: float,
    duration: float,
    speedup: float,
) -> None:
    """Stop the run if a process dies, or tracking does not start or end in time (wall)."""
    while not stop.wait(0.2):
        for name, proc in procs.items():
            if proc.poll() is not None:
                recorder.why = f"{name} exited with status {proc.returncode}"
                stop.set()
                return
        elapsed = time.perf_counter() - start
        if recorder.t0 is None and elapsed > READY_TIMEOUT:
            recorder.why = f"no tracking within {READY_TIMEOUT:g} s"
            stop.set()
        if elapsed > READY_TIMEOUT + 20.0 * duration:  # slower than 0.05x real time
            recorder.why = "the run did not finish in time"
            stop.set()


def _connect(
    config: Any, port: int, options: ServiceOptions, proc: subprocess.Popen[bytes], out_dir: Path
) -> GuidanceService:
    """The service on ardurover's SERIAL0 once it listens (it waits for this connection)."""
    deadline = time.monotonic() + CONNECT_TIMEOUT
    while True:
        if proc.poll() is not None:
            raise SitlError(f"ardurover exited with status {proc.returncode} (see "
                            f"{out_dir / 'ardurover.log'})")  # fmt: skip
        try:
            return GuidanceService(
                config,
                LinkSettings(f"tcp:127.0.0.1:{port}", system_id=GCS_SYSTEM),
                options,
                vehicle="ardupilot",
            )
        except LinkError:
            if time.monotonic() > deadline:
                raise SitlError(
                    f"ardurover did not open tcp:127.0.0.1:{port} within {CONNECT_TIMEOUT:g} s"
                ) from None
            time.sleep(0.2)


def _interp(t: np.ndarray, tt: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.interp(t, tt, values)


def _outputs(
    run: _Run, service: GuidanceService, recorder: Recorder, wall: float, figures: bool
) -> tuple[dict[str, Any], list[str]]:
    """The summary over the truth at the service's ticks, and the estimate's errors
    (``figures``: and the PNG figures)."""
    out_dir = run.out_dir
    truth = Timeseries.read_csv(out_dir / PHYSICS_CSV)
    est = Timeseries.read_csv(out_dir / "estimate.csv")
    assert recorder.t0 is not None
    at_ticks = _truth_at_ticks(truth, est)
    tv = est["t_vehicle"]
    extra: dict[str, Any] = {
        "mode": "ardupilot-lockstep" if service.options.lockstep else "ardupilot-realtime",
        "wall_time_s": wall,
        "speed_x_realtime": float(tv[-1] - tv[0]) / wall if len(tv) > 1 else None,
        "ardupilot": _ardupilot_figures(run, service, recorder),
        **_error_figures(run.scenario, est, at_ticks),
        "service_timing": service.timing.figures(),
    }
    s, notes = write_outputs(at_ticks, out_dir, run.scenario, extra, figures=figures)
    notes.insert(0, f"the physics' record: {out_dir / PHYSICS_CSV}; the service's view: "
                    f"{out_dir / 'estimate.csv'}; logs: physics.log, ardurover.log")  # fmt: skip
    figure = _tracks_figure(at_ticks, est, out_dir) if figures else None
    if figure is not None:
        notes.append(f"wrote {figure}")
    return s, notes


def _truth_at_ticks(truth: Timeseries, est: Timeseries) -> Timeseries:
    """The record at the service's ticks: its times, the reference and the estimate from
    ``est``, the rest (state, force applied, ``b``) from the truth at ArduPilot's time of each
    tick."""
    tv = est["t_vehicle"]  # ArduPilot's clock = the physics' (the JSON timestamps)
    tt = truth["t"]
    rows = np.empty((len(est), len(COLUMNS)))
    rows[:, 0] = est["t"]
    for i, name in enumerate(COLUMNS[1:], start=1):
        source = est if name in ("x_d", "y_d", "psi_d") or name.startswith("bhat") else truth
        rows[:, i] = source[name] if source is est else _interp(tv, tt, np.asarray(source[name]))
    # psi is continuous in the truth; interpolation across frames keeps it so.
    return Timeseries(rows)


def _ardupilot_figures(run: _Run, service: GuidanceService, recorder: Recorder) -> dict[str, Any]:
    """The summary's ``ardupilot`` section: the run, the link, the hold and the clocks."""
    physics_file = run.out_dir / "physics.json"
    physics = json.loads(physics_file.read_text()) if physics_file.is_file() else {}
    return {
        "instance": run.instance,
        "speedup": run.speedup,
        "cpu_s": run.ardupilot_cpu,  # ardurover's CPU time over the whole run, start-up too
        "armed_and_tracking_at_s": recorder.t0,
        "failsafe_ticks": recorder.failsafe_ticks,
        "tick_reports_lost": recorder.tick_reports_lost,
        "failsafe_events": service.counters.failsafe_events,
        "rc_saturated": service.errors.get(SCALED, 0),
        "ekf_origin_offset_m": service.session.vehicle.offset,
        # Lockstep: from a tick's state (time_boot_ms) to the first physics frame with the
        # motor PWM it changed, on ArduPilot's clock; the hold's waits (physics.json).
        "tick_to_thrust": physics.get("tick_to_thrust"),
        "hold": physics.get("hold"),
        # ArduPilot's clock against the service's (TIMESYNC): a SITL the machine holds
        # back runs slow, and the service then stops predicting (`service.timesync`).
        "vehicle_clock": service.clock.figures().as_json(),
        "physics_speed_x_realtime": physics.get("speed_x_realtime"),
    }


def _error_figures(scenario: Scenario, est: Timeseries, at_ticks: Timeseries) -> dict[str, Any]:
    """Steady RMS of control error (estimate - reference) apart from estimation error
    (estimate - truth); after ``observer_after``, the observer's and the frame model's."""
    lo, hi = scenario.steady_window
    w = (est["t"] >= lo) & (est["t"] <= hi)
    ex_c, ey_c = est["x"] - est["x_d"], est["y"] - est["y_d"]
    ex_e, ey_e = est["x"] - at_ticks["x"], est["y"] - at_ticks["y"]
    epsi_e = wrap_angle(est["psi"] - at_ticks["psi"])
    obs = est["t"] >= scenario.observer_after
    b_eff = {  # the disturbance plus what the frame model gets wrong (applied - asked)
        a: at_ticks[f"b_{a}"] + at_ticks[f"tau_{a}"] - est[f"tau_{a}"]
        for a in ("surge", "sway", "yaw")
    }
    return {
        "control_error_rms": {  # ArduPilot's estimate against the reference
            "x_e_m": rms(ex_c[w]), "y_e_m": rms(ey_c[w]),
            "position_m": rms(np.hypot(ex_c, ey_c)[w]),
        },
        "estimation_error_rms": {  # ArduPilot's estimate against the truth
            "x_m": rms(ex_e[w]), "y_m": rms(ey_e[w]), "position_m": rms(np.hypot(ex_e, ey_e)[w]),
            "psi_rad": rms(epsi_e[w]),
            "psi_mean_rad": float(np.mean(epsi_e[w])) if w.any() else None,
        },
        "observer_rms_error_vs_b_plus_frame_error": {
            a: rms((est[f"bhat_{a}"] - b_eff[a])[obs]) for a in ("surge", "sway", "yaw")
        },
        "frame_error_rms": {
            a: rms((at_ticks[f"tau_{a}"] - est[f"tau_{a}"])[obs]) for a in ("surge", "sway", "yaw")
        },
    }  # fmt: skip


def _tracks_figure(truth: Timeseries, est: Timeseries, out_dir: Path) -> Path | None:
    """The truth, ArduPilot's estimate and the reference in the x-y plane (y east, x north),
    and beside it the three distances between them over time (log scale: cm matter here)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, (ax, ax_e) = plt.subplots(1, 2, figsize=(11, 5), width_ratios=(1, 1.4))
    ax.plot(est["y_d"], est["x_d"], "k--", lw=1, label="reference")
    ax.plot(truth["y"], truth["x"], lw=1, label="truth (physics)")
    ax.plot(est["y"], est["x"], lw=1, label="ArduPilot's estimate (EKF)")
    ax.set_xlabel("y east [m]")
    ax.set_ylabel("x north [m]")
    ax.set_aspect("equal")
    ax.legend(loc="center", fontsize="small")
    ax.set_title("through ArduPilot Rover")
    t = est["t"]
    pairs = (
        ("truth - reference (tracking)", truth["x"] - est["x_d"], truth["y"] - est["y_d"]),
        ("estimate - reference (control)", est["x"] - est["x_d"], est["y"] - est["y_d"]),
        ("estimate - truth (estimation)", est["x"] - truth["x"], est["y"] - truth["y"]),
    )
    for label, dx, dy in pairs:
        ax_e.semilogy(t, np.maximum(np.hypot(dx, dy), 1e-4), lw=0.8, label=label)
    ax_e.set_xlabel("t [s]")
    ax_e.set_ylabel("position error [m]")
    ax_e.grid(True, which="both", lw=0.3)
    ax_e.legend(fontsize="small")
    path = out_dir / "fig5_ardupilot_tracks.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def add_autopilot_arguments(parser: Any) -> None:
    """``--autopilot``, ``--ardurover``, ``--speedup`` on the ``sitl`` subcommand."""
    parser.add_argument(
        "--autopilot", choices=("sitl", "ardupilot"), default="sitl",
        help="sitl: our SITL vehicle (default); ardupilot: ArduPilot Rover SITL with the "
        "scenario's vessel as its physics",
    )  # fmt: skip
    ardupilot = "--autopilot ardupilot"
    add_dependent_argument(
        parser, "--ardurover", ardupilot, type=Path, metavar="PATH",
        text=f"the ardurover SITL binary (default: $ARDUROVER, else {DEFAULT_BINARY})",
    )  # fmt: skip
    add_dependent_argument(
        parser, "--speedup", ardupilot, type=float, default=DEFAULT_SPEEDUP, metavar="X",
        text="ArduPilot's --speedup (default %(default)g; 1 with --realtime)",
    )  # fmt: skip


def add_dependent_argument(parser: Any, flag: str, needs: str, *, text: str, **kwargs: Any) -> None:
    """Add ``flag``, an option that only matters with another (``needs``, such as
    ``--autopilot ardupilot``); its help ``text`` is said to need it: ``(needs) text``.

    ``kwargs`` go to ``parser.add_argument``.
    """
    parser.add_argument(flag, help=f"({needs}) {text}", **kwargs)


def main_ardupilot_sitl(args: Any) -> int:
    """``plant_sim sitl --autopilot ardupilot``: run, print the summary; the exit status."""
    from plant_sim.scenario import check_runs_through_ardupilot, load_scenario
    from service.config.arguments import UsageError, output_dir
    from service.record.timeseries import format_summary

    scenario = load_scenario(args.scenario)  # what the scenario asks first, then the binary
    check_runs_through_ardupilot(scenario)
    binary = ardurover_binary(args.ardurover)
    if binary is None:
        raise UsageError("--ardurover: " + build_hint(args.ardurover))
    speedup = 1.0 if args.realtime and args.speedup == DEFAULT_SPEEDUP else args.speedup
    if not (math.isfinite(speedup) and speedup > 0):
        raise UsageError(f"--speedup: expected a positive factor, got {speedup:g}")
    if args.realtime and speedup != 1.0:
        raise UsageError(f"--speedup {speedup:g}: the wall clock needs 1 (--realtime)")
    output_dir(args.out, "--out")
    mode = "real time" if args.realtime else f"lockstep on ArduPilot's clock, speedup {speedup:g}"
    print(f"{scenario.name}: ArduPilot Rover SITL + physics + guidance service ({mode})",
          flush=True)  # fmt: skip
    try:
        s, notes = run_ardupilot_sitl(
            scenario, args.out, binary, speedup=speedup, realtime=args.realtime,
            figures=not args.no_figures,
        )  # fmt: skip
    except SitlError as exc:
        print(f"error: sitl: {exc}", file=sys.stderr)
        return 1
    print(f"{scenario.duration:g} s through ArduPilot in {s['wall_time_s']:.1f} s "
          f"({s['speed_x_realtime']:.1f}x real time)")  # fmt: skip
    print(format_summary(s))
    c, e = s["control_error_rms"], s["estimation_error_rms"]
    print(f"steady RMS: control (estimate - reference) {_mm(c['position_m'])}, estimation "
          f"(estimate - truth) {_mm(e['position_m'])}, heading bias "
          f"{_deg(e['psi_mean_rad'])}")  # fmt: skip
    delay = s["ardupilot"]["tick_to_thrust"]
    if delay and delay["count"]:
        print(f"delay from a tick's state to the thrust (ArduPilot's clock): p50 "
              f"{delay['p50_ms']:.1f} ms, p99 {delay['p99_ms']:.1f} ms, max "
              f"{delay['max_ms']:.1f} ms over {delay['count']} ticks")  # fmt: skip
    for line in notes:
        print(line)
    return 0


def _mm(x: float | None) -> str:
    return "n/a" if x is None else f"{1e3 * x:.1f} mm"


def _deg(x: float | None) -> str:
    return "n/a" if x is None else f"{math.degrees(x):+.2f} deg"
